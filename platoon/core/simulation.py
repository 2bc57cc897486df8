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
from typing import TYPE_CHECKING, Any

import numpy as np

from platoon.core.config import Config
from platoon.core.estimation import CentralizedKalman, ErrorModel, mse_by_state
from platoon.core.graph import SWITCH_DELAY, Network, scenario_id
from platoon.core.model import state_indices
from platoon.core.monitor import Alarm, Isolation, VehicleMonitor
from platoon.core.monitor_design import monitor_models
from platoon.core.observer import LocalObserver, observer_step
from platoon.core.plant import make_plant, planned_formation
from platoon.core.relay import News, RelayFilter

if TYPE_CHECKING:
    from platoon.core.gainbook import DesignedScenario

__all__ = [
    "PAPER_RHO",
    "MonitoredRun",
    "SimulationResult",
    "by_state_kind",
    "predicted_mse",
    "simulate",
    "simulate_monitored",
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


def _run_setup(config: Config, vehicles: tuple[int, ...], steps: int, runs: int):
    """What a simulation of ``vehicles`` needs: their states' indices and measurements' slots, the
    centralized filter, the prior, and the (empty) truth, estimate and filter trajectories."""
    n, N = len(vehicles), 3 * len(vehicles)
    states = state_indices(vehicles)
    kalman = CentralizedKalman.design(config.model, n, config.inputs.variance, config.noise_variance)
    trajectories = (
        np.empty((runs, steps + 1, N)),
        np.empty((runs, steps + 1, n, N)),
        np.empty((runs, steps + 1, N)),
    )
    return states, np.array(vehicles) - 1, kalman, planned_formation(config)[states], trajectories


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
    slots = {v: vehicles.index(v) for v in vehicles}
    states, measured, kalman, prior, (truth, estimates, central) = _run_setup(config, vehicles, steps, runs)
    order = [observers[v] for v in vehicles]
    for run in range(runs):
        plant = make_plant(config, seed + run)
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
    states, measured, kalman, prior, (truth, estimates, central) = _run_setup(config, vehicles, steps, runs)
    senders = {v: [j for j in network.in_neighbors(v) if j != v] for v in vehicles}
    noise = (config.model, config.inputs.variance, config.noise_variance)
    for run in range(runs):
        plant = make_plant(config, seed + run)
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


@dataclass(frozen=True)
class MonitoredRun:
    """A run of :func:`simulate_monitored`: the trajectories, every alarm, who was isolated when."""

    result: SimulationResult
    alarms: list[Alarm]
    isolated: dict[int, int]
    scenario_at: list[str]  # the scenario each step ran on (index: step)


def simulate_monitored(
    config: Config, designs: Mapping[str, DesignedScenario], steps: int, seed: int
) -> MonitoredRun:
    """The platoon with its sensor faults and liars (``[faults]``), every vehicle testing its
    in-neighbours and the confirmed suspects isolated (:mod:`platoon.core.monitor`).

    ``designs`` holds the gain book's ``nominal`` design and its ``node-<j>`` ones: an isolated
    vehicle is treated as failed and stays out (no ``readmit_after`` here), and the survivors
    switch to ``node-<j>`` (a second isolation, which the book lacks, leaves them where they
    are). A liar runs the observer on what it hears and tells its out-neighbours what
    ``[faults] lie`` says. The vehicles test on the nominal network only, and not in its first
    steps (the design's transient, :attr:`~platoon.core.monitor.MonitorModel.settle`), as the
    agents do. Every vehicle's estimate covers the whole platoon, NaN where a vehicle is out of it.
    """
    fleet = config.network.vehicles
    n, q, r = len(fleet), config.inputs.variance, config.noise_variance
    settings, T = config.monitor, config.platoon.T
    lies = {lie.vehicle: lie for lie in config.faults.lies}
    design = designs["nominal"]
    error_model = ErrorModel(config.model, design.scenario.network, design.weights)
    models = monitor_models(error_model, design.gains, q, r, settings.window, settings.false_alarm_rate)
    monitors = {v: VehicleMonitor(model) for v, model in models.items()}
    settle = max(model.settle for model in models.values())
    plant = make_plant(config, seed)
    prior = planned_formation(config)
    truth = np.empty((1, steps + 1, 3 * n))
    estimates = np.full((1, steps + 1, n, 3 * n), np.nan)
    central = np.empty((1, steps + 1, 3 * n))
    kalman = CentralizedKalman.design(config.model, n, q, r)
    truth[0, 0], estimates[0, 0], central[0, 0] = plant.x, prior, prior
    isolation = Isolation(settings.confirm, settings.window, SWITCH_DELAY)  # out for good, here
    scenario = "nominal"
    observers = {v: design.local_observer(config.model, v) for v in fleet}
    xhat = {v: prior.copy() for v in fleet}
    alarms: list[Alarm] = []
    scenario_at = [scenario]
    for k in range(1, steps + 1):
        y = plant.step()
        truth[0, k] = plant.x
        central[0, k] = kalman.step(central[0, k - 1], y)
        wanted = scenario_id(isolation.out_at(k), ())
        if wanted != scenario and wanted in designs:  # from the nominal network: one switch
            scenario, design = wanted, designs[wanted]
            survivors = design.scenario.network.vehicles
            observers = {v: design.local_observer(config.model, v) for v in survivors}
            xhat = {v: xhat[v][state_indices(survivors)] for v in survivors}
        vehicles = design.scenario.network.vehicles
        slots = {v: fleet.index(v) for v in vehicles}
        own = {v: y[slots[v]] if v not in lies else lies[v].measured(k, T, y[slots[v]]) for v in vehicles}
        told = {}  # what each vehicle sends: a liar's lie, the others' truth
        for v in vehicles:
            lie = lies.get(v)
            told[v] = (own[v], xhat[v]) if lie is None else lie.told(k, T, own[v], xhat[v], vehicles)
        step_alarms = []
        for v in vehicles:
            local = observers[v]
            rows = np.array([xhat[v] if j == v else told[j][1] for j in local.in_neighbors])
            ys = np.array([own[v] if j == v else told[j][0] for j in local.in_neighbors])
            if settings.enabled and scenario == "nominal" and k > settle:
                senders = [local.in_neighbors.index(j) for j in monitors[v].model.senders]
                predicted = local.position_predictor @ rows.ravel()
                step_alarms += monitors[v].test(k, predicted[senders], ys[senders], rows[senders], xhat[v])
            xhat[v] = observer_step(local, rows, ys)
        alarms += step_alarms
        if settings.enabled:
            isolation.hear(step_alarms)
        states = state_indices(vehicles)
        for v in vehicles:
            estimates[0, k, fleet.index(v), states] = xhat[v]
        scenario_at.append(scenario)
    result = SimulationResult(fleet, truth, estimates, central)
    return MonitoredRun(result, alarms, dict(isolation.isolated), scenario_at)
