"""The platoon plant as its own process: the clock of a run.

    python -m plant_sim --config C --run RUN [--steps N] [--seed S] [--connect EP] [--pace P]

At each step it advances the truth, publishes every vehicle's noisy position and
the true state (for evaluation only; no vehicle reads it). Over several hosts it
publishes the positions of its own host's vehicles only; each other host's
sensors process (:mod:`plant_sim.sensors`) publishes those of its vehicles. ``lockstep`` starts
step k + 1 once every live vehicle has published its estimate of step k (or
``step_timeout`` passed); ``realtime`` steps every T seconds. The first step waits
until every process is alive and every vehicle ready (it has seen all the others).
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from platoon.core.config import Config, ConfigError
from platoon.core.misbehaviour import MisbehaviourError, SensorFault
from platoon.core.plant import make_plant
from platoon.deploy.layout import measured_vehicles, sensor_roles
from platoon.deploy.process_args import (
    exit_with,
    freeze_startup_heap,
    load_process_config,
    plant_arguments,
    plant_run,
    process_parser,
    setup_logging,
)
from platoon.deploy.scenario import Event, load_scenario
from platoon.deploy.transport import NO_FILES, LivelinessWatch, Node, SessionFiles, open_node, stop_on_signals
from platoon.deploy.wire import Estimate, Fault, Keys, Measurement, Stop, Truth

__all__ = ["FAULT_LEAD_STEPS", "main"]

#: A scenario's link fault is published this many steps before its own, and takes effect at it.
#: A vehicle takes faults and measurements on subscriptions of their own, each with its own
#: callback thread, so a fault is in force at its step only if it came first. With one step of
#: lead (100 ms in real time) a loaded CI machine applied the last of nine faults of one step
#: late: the sender's links failed after the others, and the platoon passed through a scenario
#: that was never played.
FAULT_LEAD_STEPS = 10

log = logging.getLogger("platoon")


class EstimateWatch:
    """The vehicles that have published their estimate of the current step (a subscription callback).

    It wakes the plant once per step, when the last vehicle it waits for has
    been heard, not at every estimate.
    """

    def __init__(self, node: Node, watch: LivelinessWatch) -> None:
        self._node, self._watch = node, watch
        self._heard_all = threading.Condition()
        self._k = 0
        self._waiting: set[str] = set()

    def __call__(self, key: str, payload: bytes) -> None:
        message = self._node.decode(key, payload)
        with self._heard_all:
            if isinstance(message, Estimate) and message.k == self._k:
                self._waiting.discard(f"vehicle-{message.vehicle}")
                if not self._waiting:
                    self._heard_all.notify()

    def expect(self, k: int) -> None:
        """Wait for step ``k``'s estimates from every vehicle alive now (before its measurements go out).

        A vehicle that joins during the step is not waited for: it has missed the step's measurement.
        """
        with self._heard_all:
            self._k = k
            self._waiting = {role for role in self._watch.roles() if role.startswith("vehicle-")}

    def wait(self, timeout: float, stop: threading.Event) -> None:
        """Block until every expected vehicle that is still alive has estimated the step, or ``timeout``."""
        deadline = time.monotonic() + timeout
        with self._heard_all:
            while not stop.is_set():
                self._waiting &= self._watch.roles()
                if not self._waiting:
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._node.counts["late"] += len(self._waiting)
                    log.warning(
                        "step %d: no estimate from %s within %.1f s", self._k, sorted(self._waiting), timeout
                    )
                    return
                self._heard_all.wait(min(remaining, 0.05))  # wake up to notice a vanished vehicle


class SensorFaultInbox:
    """The operator's sensor faults (``platoon fault sensor``), taken on Zenoh's thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._faults: list[Fault] = []

    def take(self, message: object) -> None:
        if isinstance(message, Fault) and message.action == "sensor":
            with self._lock:
                self._faults.append(message)

    def due(self, k: int, vehicles: Sequence[int]) -> list[SensorFault]:
        """The faults come so far, as sensor faults from step ``k`` (those that cannot be played dropped)."""
        with self._lock:
            faults, self._faults = self._faults, []
        due = []
        for fault in faults:
            try:
                if fault.src not in vehicles:
                    raise MisbehaviourError(f"no vehicle {fault.src}")
                due.append(SensorFault(fault.src, fault.kind, k, fault.size, fault.steps, fault.p))
            except MisbehaviourError as error:  # a message that decoded but cannot be played
                log.warning("a sensor fault refused: %s", error)
        return due


def _logger_back(watch: LivelinessWatch, k: int, timeout: float, stop: threading.Event) -> bool:
    """Whether the logger is there for step ``k``, after waiting up to ``timeout`` s for one that left.

    In lockstep nothing hurries the run, so it waits for the launcher (or compose) to have started
    another logger rather than run steps nobody records; without one it goes on unrecorded.
    """
    if "logger" in watch.roles():
        return True
    log.warning("step %d: the logger is gone: waiting up to %.0f s for another", k, timeout)
    if watch.wait_for({"logger"}, timeout, stop):
        log.warning("step %d: a logger is back", k)
        return True
    log.error("step %d: no logger came back: the rest of the run goes unrecorded", k)
    return False


def main(
    config: Config,
    run: str,
    connect: Sequence[str],
    steps: int,
    pace: str,
    seed: int,
    events: Sequence[Event] = (),
    files: SessionFiles = NO_FILES,
) -> int:
    """Run the plant for ``steps`` samples; returns the exit status.

    The link events of a scenario (``events``) are published
    ``FAULT_LEAD_STEPS`` ahead as faults that take effect at their step, so
    they hit the same sample in every run whatever the order in which a
    vehicle's subscriptions deliver.
    """
    faults: dict[int, list[Fault]] = defaultdict(list)
    for event in events:
        if event.link is not None:
            fault = Fault(
                event.action, *event.link, event.p, event.p_bad, event.step, event.ms, event.jitter_ms
            )
            faults[max(event.step - FAULT_LEAD_STEPS, 0)].append(fault)
    # A scenario's sensor faults are the plant's own from their step on; an operator's come live.
    scenario_sensors = tuple(event.sensor for event in events if event.sensor is not None)
    config = replace(config, faults=replace(config.faults, sensor=config.faults.sensor + scenario_sensors))
    live_sensors = SensorFaultInbox()
    keys = Keys(run)
    vehicles = config.network.vehicles
    measured = set(measured_vehicles(config))
    fleet = {f"vehicle-{v}" for v in vehicles}
    expected = fleet | {"logger"} | set(sensor_roles(config))
    T = config.platoon.T
    with (
        stop_on_signals() as stop,
        open_node(
            keys, "plant", config.zenoh, connect, config.deployment.startup_timeout, files, stop
        ) as node,
    ):
        watch = LivelinessWatch(node.session, keys)
        ready = LivelinessWatch(node.session, keys, keys.all_ready)
        estimates = EstimateWatch(node, watch)
        if pace == "lockstep":  # in real time the clock paces the steps: 32 estimates a step unread
            node.subscribe(keys.all_estimates, estimates)
        node.subscribe(keys.fault, lambda key, payload: live_sensors.take(node.decode(key, payload)))
        freeze_startup_heap()
        node.announce([*(keys.meas(v) for v in vehicles if v in measured), keys.truth, keys.stop, keys.fault])
        # Every process alive, and every vehicle has seen every other (its readiness token): else a
        # vehicle that has not yet seen another's token runs the first step as if that one had failed.
        startup_ends = time.monotonic() + config.deployment.startup_timeout
        while not (stop.is_set() or (watch.wait_for(expected, 0.1) and ready.wait_for(fleet, 0.1))):
            if time.monotonic() > startup_ends:
                log.warning(
                    "starting without %s; not ready: %s",
                    sorted(expected - watch.roles()) or "nobody",
                    sorted(fleet - ready.roles()) or "nobody",
                )
                break
        ready.undeclare()
        logged = "logger" in watch.roles()  # in lockstep, the run waits for a restarted logger
        plant = make_plant(config, seed)
        node.put(keys.truth, Truth(0, 0.0, vehicles, plant.x))
        for fault in faults.get(0, []):  # due within the lead: sent now, before any measurement
            node.put(keys.fault, fault)
        start = time.monotonic()
        published, gone = 0, frozenset()
        y = plant.step()
        for k in range(1, steps + 1):
            if stop.is_set():
                break
            t = k * T
            for fault in faults.get(k, []):
                log.warning(
                    "step %d: %s %d -> %d from step %d", k, fault.action, fault.src, fault.dst, fault.k
                )
                node.put(keys.fault, fault)
            if pace == "lockstep":
                logged = logged and _logger_back(watch, k, config.deployment.startup_timeout, stop)
                estimates.expect(k)
            # Off the road (SUMO): a node failure for the others; back on it, a rejoin (the
            # vehicle's own process rejoins on its first measurement since, the others follow).
            for vehicle in plant.gone - gone:
                log.warning("step %d: vehicle %d left the road", k, vehicle)
                node.put(keys.fault, Fault("leave", vehicle, vehicle, k=k))
            for vehicle in gone - plant.gone:
                log.warning("step %d: vehicle %d entered the road", k, vehicle)
                node.put(keys.fault, Fault("enter", vehicle, vehicle, k=k))
            gone = plant.gone
            for slot, vehicle in enumerate(vehicles):
                if vehicle in measured and vehicle not in gone:
                    node.put(keys.meas(vehicle), Measurement(k, t, float(y[slot])))
            node.put(keys.truth, Truth(k, t, vehicles, plant.x))  # last: no vehicle waits for it
            published = k
            if k < steps:
                for fault in live_sensors.due(plant.k + 1, vehicles):
                    log.warning(
                        "step %d: vehicle %d's sensor: %s %g",
                        fault.start,
                        fault.vehicle,
                        fault.kind,
                        fault.size,
                    )
                    plant.fail_sensor(fault)
                # The next sample is ready before the last estimate of this one arrives (the
                # truth does not depend on the estimates), so nothing delays the next step.
                y = plant.step()
            if pace == "lockstep":
                estimates.wait(config.deployment.step_timeout, stop)
            else:
                stop.wait(max(0.0, start + t - time.monotonic()))
        node.put(keys.stop, Stop(published))
        watch.undeclare()
    return 0


if __name__ == "__main__":
    parser = process_parser(__doc__.splitlines()[0])
    plant_arguments(parser)
    parser.add_argument("--scenario", type=Path, help="timed events; the plant plays the link events")
    args = parser.parse_args()
    setup_logging("plant", args.log_level)
    config = load_process_config(args, "plant")
    steps, seed = plant_run(args, config)
    try:
        events = load_scenario(args.scenario, config) if args.scenario else []
    except ConfigError as error:
        print(f"plant: error: {error}", file=sys.stderr)
        sys.exit(2)
    exit_with(
        "plant",
        lambda: main(config, args.run, args.connect, steps, args.pace, seed, events, args.session_files),
    )
