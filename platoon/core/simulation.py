"""In-process reference simulation of the whole platoon and its summary.

The plant is :class:`platoon.core.plant.Plant` and every vehicle runs
:func:`platoon.core.observer.observer_step`, the same code the processes of a
deployment run, so a deployment must reproduce these numbers exactly.

A scenario that has lost a vehicle tracks only the remaining vehicles: the plant
always simulates the whole configured platoon (the same truth for every
scenario) and the observers see the states and measurements of their vehicles.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from platoon.core.config import Config
from platoon.core.estimation import CentralizedKalman, ErrorModel, mse_by_state
from platoon.core.graph import Network
from platoon.core.model import state_indices
from platoon.core.observer import LocalObserver, observer_step
from platoon.core.plant import Plant, planned_formation
from platoon.core.relay import News, RelayFilter

__all__ = [
    "PAPER_RHO",
    "SimulationResult",
    "by_state_kind",
    "predicted_mse",
    "simulate",
    "simulate_rounds",
    "summarize",
]

#: Spectral radii the paper reports for its three experiments.
PAPER_RHO = {"nominal": 0.76, "link-1-3": 0.81, "node-3": 0.79}

_STATE_KINDS = ("p", "v", "a", "all")


@dataclass(frozen=True)
class SimulationResult:
    """Trajectories of one scenario, over one or several seeded runs.

    Attributes
    ----------
    vehicles : tuple of int
        Vehicles of the scenario, in state order.
    truth : (runs, steps + 1, N) array
        True states of those vehicles, sample 0 included.
    estimates : (runs, steps + 1, n, N) array
        Every vehicle's estimate of the whole (scenario) platoon.
    kalman : (runs, steps + 1, N) array
        Centralized Kalman filter estimates on the same measurements.
    """

    vehicles: tuple[int, ...]
    truth: np.ndarray
    estimates: np.ndarray
    kalman: np.ndarray

    @property
    def n(self) -> int:
        return len(self.vehicles)

    def mse(self) -> np.ndarray:
        """(steps + 1, n, 4) squared error per vehicle, averaged over runs: p, v, a, all.

        A step a vehicle has no estimate for (NaN, in a deployed run) stays NaN.
        Worked out once (a run's summary and its plot both ask), and read-only.
        """
        return self._mse

    def kalman_mse(self) -> np.ndarray:
        """(steps + 1, 4) squared error of the centralized filter, averaged over runs (once, read-only)."""
        return self._kalman_mse

    @cached_property
    def _mse(self) -> np.ndarray:
        # A vehicle at a time: the squared errors of all of them at once, and nanmean's copies of
        # them, were three more arrays the size of ``estimates`` (95 MB for 2 minutes of 32).
        return _read_only(
            np.stack(
                [
                    mse_by_state(((self.truth - self.estimates[:, :, slot]) ** 2).mean(axis=0), self.n)
                    for slot in range(self.n)
                ],
                axis=1,
            )
        )

    @cached_property
    def _kalman_mse(self) -> np.ndarray:
        return _read_only(mse_by_state(((self.truth - self.kalman) ** 2).mean(axis=0), self.n))


def _read_only(array: np.ndarray) -> np.ndarray:
    """``array``, which may be handed out again: shared, so nobody may write into it."""
    array.flags.writeable = False
    return array


def simulate(
    config: Config,
    observers: Mapping[int, LocalObserver],
    steps: int,
    seed: int,
    runs: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Run the distributed observer of one scenario against the plant.

    Parameters
    ----------
    config : Config
        Platoon, noise and inputs.
    observers : mapping vehicle id -> LocalObserver
        The scenario's local observers (all with the same ``vehicles``).
    steps : int
        Samples to simulate.
    seed : int
        Plant seed of the first run; run ``r`` uses ``seed + r``.
    runs : int
        Independent runs to average the MSE over.
    progress : callable, optional
        Told ``progress(runs done, runs)`` after every run.
    """
    vehicles = next(iter(observers.values())).vehicles
    n, N = len(vehicles), 3 * len(vehicles)
    slots = {v: vehicles.index(v) for v in vehicles}
    states = state_indices(vehicles)
    measured = np.array(vehicles) - 1
    kalman = CentralizedKalman.design(config.model, n, config.inputs.variance, config.noise_variance)
    prior = planned_formation(config)[states]
    truth = np.empty((runs, steps + 1, N))
    estimates = np.empty((runs, steps + 1, n, N))
    central = np.empty((runs, steps + 1, N))
    order = [observers[v] for v in vehicles]
    for run in range(runs):
        plant = Plant(config, seed + run)
        truth[run, 0], estimates[run, 0], central[run, 0] = plant.x[states], prior, prior
        for k in range(1, steps + 1):
            y = plant.step()[measured]
            truth[run, k] = plant.x[states]
            previous = estimates[run, k - 1]
            for slot, local in enumerate(order):
                rows = [slots[j] for j in local.in_neighbors]
                estimates[run, k, slot] = observer_step(local, previous[rows], y[rows])
            central[run, k] = kalman.step(central[run, k - 1], y)
        if progress is not None:
            progress(run + 1, runs)
    return SimulationResult(vehicles, truth, estimates, central)


def simulate_rounds(
    config: Config,
    network: Network,
    steps: int,
    seed: int,
    rounds: int,
    runs: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Run ``rounds`` exchanges a sample of relayed measurements on ``network``, against the plant.

    Every vehicle of ``network`` runs a :class:`~platoon.core.relay.RelayFilter` of
    the network's vehicles from the planned formation. Per sample it hears its own
    measurement, then in each round hears what its in-neighbours learned in the
    round before (the last round's, in the next sample's first), and estimates.
    Parameters as :func:`simulate`'s.
    """
    vehicles = network.vehicles
    n, N = len(vehicles), 3 * len(vehicles)
    states = state_indices(vehicles)
    measured = np.array(vehicles) - 1
    kalman = CentralizedKalman.design(config.model, n, config.inputs.variance, config.noise_variance)
    prior = planned_formation(config)[states]
    truth = np.empty((runs, steps + 1, N))
    estimates = np.empty((runs, steps + 1, n, N))
    central = np.empty((runs, steps + 1, N))
    senders = {v: [j for j in network.in_neighbors(v) if j != v] for v in vehicles}
    noise = (config.model, config.inputs.variance, config.noise_variance)
    for run in range(runs):
        plant = Plant(config, seed + run)
        truth[run, 0], estimates[run, 0], central[run, 0] = plant.x[states], prior, prior
        filters = {v: RelayFilter(*noise, vehicles, prior, config.initial.std) for v in vehicles}
        learned: dict[int, list[News]] = {v: [] for v in vehicles}  # in the last round, to pass on
        for k in range(1, steps + 1):
            y = plant.step()[measured]
            truth[run, k] = plant.x[states]
            for slot, v in enumerate(vehicles):
                learned[v] = learned[v] + filters[v].hear([(v, k, float(y[slot]))])
            for _ in range(rounds):
                sent = learned
                learned = {v: filters[v].hear(item for j in senders[v] for item in sent[j]) for v in vehicles}
            for slot, v in enumerate(vehicles):
                estimates[run, k, slot] = filters[v].estimate(k)
            central[run, k] = kalman.step(central[run, k - 1], y)
        if progress is not None:
            progress(run + 1, runs)
    return SimulationResult(vehicles, truth, estimates, central)


def predicted_mse(config: Config, observers: Mapping[int, LocalObserver]) -> np.ndarray:
    """(n, 4) steady-state MSE per vehicle (p, v, a, all) that the Lyapunov equation predicts.

    Network, weights and gains are read off the local observers themselves, so
    this is the prediction for exactly what the vehicles run.
    """
    vehicles = next(iter(observers.values())).vehicles
    n = len(vehicles)
    links = tuple((j, v) for v in vehicles for j in observers[v].in_neighbors if j != v)
    weights = np.zeros((n, n, n))  # w[m, i, j]
    for i, vehicle in enumerate(vehicles):
        local = observers[vehicle]
        for row, sender in enumerate(local.in_neighbors):
            weights[:, i, vehicles.index(sender)] = local.weights[row]
    error_model = ErrorModel(config.model, Network(vehicles, links), weights)
    gains = [observers[v].K for v in vehicles]
    return error_model.steady_state_mse(gains, config.inputs.variance, config.noise_variance)


def by_state_kind(values: np.ndarray) -> dict[str, float]:
    """``{p, v, a, all}`` of a (4,) row of :func:`~platoon.core.estimation.mse_by_state`."""
    return {kind: float(value) for kind, value in zip(_STATE_KINDS, values, strict=True)}


def summarize(
    result: SimulationResult,
    scenario_id: str,
    rho: float,
    steady_from: int,
    predicted: np.ndarray | None = None,
) -> dict[str, Any]:
    """The ``summary.json`` entry of one scenario.

    Steady-state MSE is the mean over samples ``k >= steady_from`` (and runs)
    that have an estimate;
    ``ratio`` divides each vehicle's MSE by the centralized filter's.
    ``predicted`` is the (n, 4) Lyapunov prediction for the same gains, if given.
    """
    with warnings.catch_warnings():  # a vehicle without any estimate there gets NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mse = np.nanmean(result.mse()[steady_from:], axis=0)
    kalman = result.kalman_mse()[steady_from:].mean(axis=0)
    entry: dict[str, Any] = {
        "scenario": scenario_id,
        "vehicles": list(result.vehicles),
        "rho": rho,
        "paper_rho": PAPER_RHO.get(scenario_id),
        "runs": int(result.truth.shape[0]),
        "steps": int(result.truth.shape[1] - 1),
        "steady_from": steady_from,
        "mse": {str(v): by_state_kind(mse[slot]) for slot, v in enumerate(result.vehicles)},
        "kalman_mse": by_state_kind(kalman),
        "ratio": {str(v): by_state_kind(mse[slot] / kalman) for slot, v in enumerate(result.vehicles)},
    }
    if predicted is not None:
        entry["predicted_mse"] = {
            str(v): by_state_kind(predicted[slot]) for slot, v in enumerate(result.vehicles)
        }
    return entry
