"""The gain book: observer gains for every topology, split into one file per vehicle.

``platoon design`` writes a directory holding

- ``design.json``: for each scenario its id, vehicles, links, the consensus
  weights ``W`` (per vehicle ``i`` of ``vehicles``, a row per in-neighbour ``j`` in
  summation order, a column per vehicle ``m``: ``i``'s weight on ``j``'s estimate
  of ``m``, as ``i``'s gain file holds them; the same for every ``m`` unless
  ``consensus`` is ``per-target``), method (h2: its ``objective``, ``tr(Omega P)``), ``rho``,
  ``trace_P`` (``tr(P)``), ``mse_ratio``
  (predicted p/v/a MSE over the centralized filter's) and ``limit_ratio`` (over
  the information limit of one exchange per sample), design iterations and
  seconds, connectivity, the config fingerprint and the vehicle files' format;
- ``vehicle-<i>.msgpack``: ONLY vehicle ``i``'s part, what its agent loads::

      {"format": "platoon-gains/4", "vehicle": i, "fingerprint": "...",
       "scenarios": {ID: {"vehicles": [...state order...],
                          "in_neighbors": [...self included, summation order...],
                          "weights": [[...]], "K": b"...",
                          "monitor": {...}}}}    # nominal only: what its tests expect

  ``weights`` has a row per in-neighbour and a column per vehicle of the
  estimate; ``K`` is the ``3n' x 3n'`` block ``K_i`` of the scenario's ``n'``
  vehicles, as the bytes of its little-endian float64 entries, row by row: read
  as lists of floats, a 32-vehicle book (96 scenarios of 96 x 96) took a vehicle
  from 52 to 99 MB at its peak; as bytes, to 65 MB. A vehicle's file has no
  entry for the scenario in which it has failed.

Scenario ids are ``nominal``, ``link-<src>-<dst>`` and ``node-<id>``.

A scenario whose network is an earlier one's with the vehicles renamed (the
paper's network is symmetric under swapping vehicles 2 and 4, so losing link
1 -> 4 is losing link 1 -> 2) is not designed again: the earlier design is
renamed (:func:`renamed_design`), and its record says ``renamed_from`` (that
scenario's id) and ``renaming`` (``[[its vehicle, this one's], ...]``), with
0 iterations and the seconds the renaming took.
"""

from __future__ import annotations

import json
import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from platoon.core.config import Config
from platoon.core.errors import DesignError
from platoon.core.estimation import (
    ErrorModel,
    FixedModeError,
    information_limit_mse,
    mse_by_state,
    per_vehicle_filter,
)
from platoon.core.gainfile import (
    DESIGN_FILE,
    DESIGN_FORMAT,
    GAINS_FORMAT,
    GainBookError,
    design_rhos,
    designed_for,
    gain_file,
    is_current,
    load_vehicle_gains,
    monitor_entry,
    read_design,
    scenario_network,
)
from platoon.core.graph import (
    Network,
    Scenario,
    automorphisms,
    failure_scenarios,
    first_isomorphic,
    maps_onto,
)
from platoon.core.h2 import design_h2, warm_start
from platoon.core.model import VehicleModel
from platoon.core.monitor import MonitorModel
from platoon.core.monitor_design import monitor_models
from platoon.core.observer import LocalObserver
from platoon.core.threads import single_threaded_children

__all__ = [
    "DESIGN_FILE",
    "GAINS_FORMAT",
    "DesignedScenario",
    "GainBookError",
    "design_rhos",
    "design_scenario",
    "designed_for",
    "gain_file",
    "is_current",
    "load_vehicle_gains",
    "read_design",
    "renamed_design",
    "scenario_network",
    "write_gain_book",
]


@dataclass(frozen=True)
class DesignedScenario:
    """One scenario of the book: full gain blocks, consensus weights ``w[m, i, j]``, record."""

    scenario: Scenario
    gains: list[np.ndarray]
    weights: np.ndarray
    record: dict[str, Any]

    def local_weights(self, vehicle: int) -> np.ndarray:
        """(|N(i)|, n) weights of vehicle ``vehicle``: a row per in-neighbour, a column per vehicle."""
        return _local_weights(self.scenario.network, self.weights, vehicle)

    def local_observer(self, model: VehicleModel, vehicle: int) -> LocalObserver:
        """What vehicle ``vehicle``'s agent runs on this scenario."""
        network = self.scenario.network
        return LocalObserver.build(
            model,
            vehicle,
            network.vehicles,
            network.in_neighbors(vehicle),
            self.local_weights(vehicle),
            self.gains[network.slot(vehicle)],
        )


def _local_weights(network: Network, weights: np.ndarray, vehicle: int) -> np.ndarray:
    """(|N(i)|, n) rows ``weights[:, i, j]`` of vehicle ``i``'s in-neighbours ``j`` (summation order)."""
    senders = [network.slot(j) for j in network.in_neighbors(vehicle)]
    return weights[:, network.slot(vehicle), senders].T


def design_scenario(
    config: Config,
    scenario: Scenario,
    nominal: DesignedScenario | None = None,
    *,
    symmetric: bool = True,
) -> DesignedScenario:
    """Design the gains of one scenario with the config's method and record the outcome.

    With ``nominal`` (the nominal network's design) an h2 design starts from
    its gains and weights on the survivors (:func:`platoon.core.h2.warm_start`).
    Both methods design target by target, and a target that a symmetry of the
    scenario's network (:func:`platoon.core.graph.automorphisms`) maps an
    earlier target onto takes that design, renamed: on a ring, one target of n.
    ``symmetric=False`` designs every target, as a network without symmetries
    needs (what the design benchmark measures).

    Raises
    ------
    DesignError, FixedModeError
        As the design method does, the message prefixed with the scenario's id.
    """
    try:
        return _design_scenario(config, scenario, nominal, symmetric)
    except (DesignError, FixedModeError) as error:
        raise type(error)(f"scenario {scenario.id}: {error}") from None


def _design_scenario(
    config: Config, scenario: Scenario, nominal: DesignedScenario | None, symmetric: bool
) -> DesignedScenario:
    network = scenario.network
    symmetries = automorphisms(network) if symmetric else []
    error_model = ErrorModel(config.model, network)
    settings = config.design
    q, r = config.inputs.variance, config.noise_variance
    if settings.method == "h2":
        fixed_modes = error_model.require_no_fixed_modes(separable=True)
        start = None
        if nominal is not None:
            designed = ErrorModel(config.model, nominal.scenario.network, nominal.weights)
            g = designed.target_gains(nominal.gains)
            start = warm_start(g, nominal.weights, nominal.scenario.network, network)
        max_rho = settings.max_rho or None
        result = design_h2(
            error_model,
            q,
            r,
            consensus=settings.consensus,
            max_rho=max_rho,
            start=start,
            symmetries=symmetries,
        )
        details = {
            "max_rho": max_rho,
            "objective": result.objective,
            "started_from": "scratch" if start is None else "nominal",
        }
        weights = result.weights
    else:
        # Imported here: cvxpy takes about a second to import, and a vehicle that only
        # loads its gain file (every vehicle, at every start) never designs by CCL.
        from platoon.core.ccl import design_ccl_min_rho

        fixed_modes = error_model.require_no_fixed_modes(separable=True)  # per-target CCL is separable
        result = design_ccl_min_rho(
            error_model,
            solver=settings.solver,
            max_iterations=settings.max_iterations,
            eps=settings.eps,
            bisect_steps=settings.bisect_steps,
            alpha=settings.alpha,
            symmetries=symmetries,
        )
        details = {"solver": settings.solver, "alpha": result.alpha, "trace_gap": result.trace_gap}
        weights = np.array(error_model.consensus)
    designed = ErrorModel(config.model, network, weights)
    gains = designed.full_gains(result.reduced_gains)
    variances = designed.steady_state_variances(gains, q, r)
    predicted = mse_by_state(variances, network.n)
    centralized = per_vehicle_filter(config.model, q, r).steady_state_mse()
    limit = information_limit_mse(config.model, network, q, r)
    record = {
        "id": scenario.id,
        "vehicles": list(network.vehicles),
        "links": [list(link) for link in network.links],
        # Vehicle by vehicle, as its gain file holds them: the full (n, n, n) array is mostly zeros,
        # and at 32 vehicles it made design.json 60 MB, read at every `platoon up`.
        "W": [_local_weights(network, weights, vehicle).tolist() for vehicle in network.vehicles],
        "method": settings.method,
        "consensus": settings.consensus,
        **details,
        "rho": result.rho,
        "trace_P": float(variances.sum()),
        "mse_ratio": {kind: float(predicted[:, i].mean() / centralized[i]) for i, kind in enumerate("pva")},
        "limit_ratio": {
            kind: float(predicted[:, i].mean() / limit[:, i].mean()) for i, kind in enumerate("pva")
        },
        "iterations": result.iterations,
        "seconds": result.seconds,
        "strongly_connected": network.is_strongly_connected(),
        "node_connectivity": network.node_connectivity(),
        "link_connectivity": network.link_connectivity(),
        "fixed_modes": fixed_modes,
    }
    if config.exchanges > 1:  # what the vehicles run instead: relayed news, on the r-round limit
        relayed = information_limit_mse(config.model, network, q, r, config.exchanges)
        record["rounds"] = config.exchanges
        record["round_limit_ratio"] = {
            kind: float(relayed[:, i].mean() / centralized[i]) for i, kind in enumerate("pva")
        }
    return DesignedScenario(scenario, gains, weights, record)


def _nominal_monitors(config: Config, nominal: DesignedScenario | None) -> dict[int, MonitorModel]:
    """What each vehicle's monitor expects on the nominal network (none for a design CCL made:
    its gains mix vehicles; nor for a book without the nominal network)."""
    if nominal is None or not config.monitor.enabled:
        return {}
    error_model = ErrorModel(config.model, nominal.scenario.network, nominal.weights)
    if error_model.target_gains(nominal.gains) is None:
        return {}
    q, r, settings = config.inputs.variance, config.noise_variance, config.monitor
    return monitor_models(error_model, nominal.gains, q, r, settings.window, settings.false_alarm_rate)


def renamed_design(done: DesignedScenario, scenario: Scenario, renaming: dict[int, int]) -> DesignedScenario:
    r"""``done``'s design carried over to ``scenario``, whose network is ``done``'s renamed.

    With the permutation ``pi`` of the state slots that ``renaming`` makes
    (``done``'s vehicle ``v`` is ``scenario``'s ``renaming[v]``), the gain block
    and weights of ``scenario``'s vehicle ``pi(i)`` are vehicle ``i``'s, renamed:

    .. math::  K'_{\pi(i)} = P K_i P^T, \qquad w'[\pi(m), \pi(i), \pi(j)] = w[m, i, j],

    ``P`` permuting the ``3 n`` states by ``pi``. The error dynamics are those of
    ``done`` with the vehicles' errors permuted, so ``rho``, ``tr(P)`` and the
    MSE ratios (means over all vehicles) are ``done``'s, and the record copies them.

    Parameters
    ----------
    done : DesignedScenario
    scenario : Scenario
        A network isomorphic to ``done``'s under ``renaming``
        (:func:`platoon.core.graph.first_isomorphic` finds such pairs).
    renaming : dict
        ``done``'s vehicle -> ``scenario``'s.

    Raises
    ------
    ValueError
        If ``renaming`` does not map ``done``'s network onto ``scenario``'s.
    """
    start = time.perf_counter()
    source, network = done.scenario.network, scenario.network
    if not maps_onto(source, network, renaming):
        raise ValueError(f"the renaming {renaming} does not map {done.scenario.id} onto {scenario.id}")
    named_from = {new: old for old, new in renaming.items()}
    slots = np.array([source.slot(named_from[vehicle]) for vehicle in network.vehicles])  # pi^-1
    states = (3 * slots[:, None] + np.arange(3)).ravel()
    gains = [done.gains[slot][np.ix_(states, states)] for slot in slots]
    weights = done.weights[np.ix_(slots, slots, slots)]
    record = {
        **done.record,
        "id": scenario.id,
        "vehicles": list(network.vehicles),
        "links": [list(link) for link in network.links],
        "W": [_local_weights(network, weights, vehicle).tolist() for vehicle in network.vehicles],
        "renamed_from": done.scenario.id,
        "renaming": [[old, renaming[old]] for old in source.vehicles],
        "iterations": 0,
        "seconds": time.perf_counter() - start,
    }
    return DesignedScenario(scenario, gains, weights, record)


def write_gain_book(
    config: Config,
    directory: str | Path,
    progress: Callable[[int, int, str], None] | None = None,
    workers: int = 1,
    only: Sequence[str] | None = None,
) -> list[DesignedScenario]:
    """Design every failure scenario of ``config`` and write the book to ``directory``.

    Scenarios are independent, so ``workers > 1`` designs them in that many
    spawned processes (one SDP solver each); one that is an earlier one with
    the vehicles renamed takes its design, renamed (:func:`renamed_design`).
    ``only`` restricts the book to the named scenario ids (a benchmark that
    needs the nominal gains, say).
    ``progress(done, total, line)`` is told as each scenario is designed.
    """
    directory = Path(directory)
    scenarios = [s for s in failure_scenarios(config.network) if only is None or s.id in only]
    # A scenario that is an earlier one renamed takes that one's design, renamed, and is not designed.
    firsts = first_isomorphic([s.network for s in scenarios], automorphisms(config.network))
    to_design = [scenario for index, scenario in enumerate(scenarios) if firsts[index][0] == index]
    designed: dict[str, DesignedScenario] = {}
    # An h2 failure scenario starts from the nominal design on its survivors: design that first.
    warm = config.design.method == "h2" and bool(scenarios) and scenarios[0].id == "nominal"

    def report(done: DesignedScenario) -> None:
        designed[done.scenario.id] = done
        if progress is not None:
            record = done.record
            how = (
                f"renamed {record['renamed_from']}"
                if "renamed_from" in record
                else f"{record['iterations']} iterations, {record['seconds']:.1f} s"
            )
            progress(len(designed), len(scenarios), f"{record['id']}: rho = {record['rho']:.4f} ({how})")

    rest = to_design
    if warm:
        report(design_scenario(config, scenarios[0]))
        rest = to_design[1:]
    nominal = designed.get("nominal") if warm else None
    if workers > 1 and len(rest) > 1:
        context = multiprocessing.get_context("spawn")
        with (
            single_threaded_children(),
            ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool,
        ):
            futures = [pool.submit(design_scenario, config, scenario, nominal) for scenario in rest]
            for future in as_completed(futures):
                report(future.result())
    else:
        for scenario in rest:
            report(design_scenario(config, scenario, nominal))
    for scenario, (first, renaming) in zip(scenarios, firsts, strict=True):
        if scenario.id not in designed:
            report(renamed_design(designed[scenarios[first].id], scenario, renaming))
    ordered = [designed[scenario.id] for scenario in scenarios]
    directory.mkdir(parents=True, exist_ok=True)
    fingerprint = config.design_fingerprint()
    monitors = _nominal_monitors(config, designed.get("nominal"))
    for vehicle in config.network.vehicles:
        entries = {}
        for done in ordered:
            network = done.scenario.network
            if vehicle in network.vehicles:
                entries[done.scenario.id] = {
                    "vehicles": list(network.vehicles),
                    "in_neighbors": list(network.in_neighbors(vehicle)),
                    "weights": done.local_weights(vehicle).tolist(),
                    "K": done.gains[network.slot(vehicle)].astype("<f8").tobytes(),
                }
        if vehicle in monitors:
            entries["nominal"]["monitor"] = monitor_entry(monitors[vehicle])
        payload = {
            "format": GAINS_FORMAT,
            "vehicle": vehicle,
            "fingerprint": fingerprint,
            "scenarios": entries,
        }
        gain_file(directory, vehicle).write_bytes(msgpack.packb(payload))
    design = {
        "format": DESIGN_FORMAT,
        "config": config.name,
        "fingerprint": fingerprint,
        "gains_format": GAINS_FORMAT,
        "scenarios": [done.record for done in ordered],
    }
    (directory / DESIGN_FILE).write_text(json.dumps(design, indent=2) + "\n")
    return ordered
