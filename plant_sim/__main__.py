"""The platoon plant as its own process: the clock of a run.

    python -m plant_sim --config C --run RUN [--steps N] [--seed S] [--connect EP] [--pace P]

At each step it advances the truth, publishes every vehicle's noisy position and
the true state (for evaluation only; no vehicle reads it). ``lockstep`` starts
step k + 1 once every live vehicle has published its estimate of step k (or
``step_timeout`` passed); ``realtime`` steps every T seconds.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

from plant_sim.plant import Plant
from platoon.config import Config, ConfigError
from platoon.process_args import exit_with, load_process_config, process_parser, setup_logging
from platoon.scenario import Event, load_scenario
from platoon.transport import Inbox, LivelinessWatch, Node, open_node, stop_on_signals
from platoon.wire import Estimate, Fault, Keys, Measurement, Stop, Truth

__all__ = ["main"]

log = logging.getLogger("platoon")


def _wait_for_estimates(
    node: Node, inbox: Inbox, watch: LivelinessWatch, k: int, timeout: float, stop: threading.Event
) -> None:
    """Block until every vehicle alive at the start of step ``k`` (and still alive) has estimated it.

    A vehicle that joins during the step is not waited for: it has missed the step's measurement.
    """
    heard: set[str] = set()
    started = {role for role in watch.roles() if role.startswith("vehicle-")}
    deadline = time.monotonic() + timeout
    while not stop.is_set():
        waiting = (started & watch.roles()) - heard
        if not waiting:
            return
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            node.counts["late"] += len(waiting)
            log.warning("step %d: no estimate from %s within %.1f s", k, sorted(waiting), timeout)
            return
        item = inbox.get(timeout=min(remaining, 0.05))  # wake up to notice a vanished vehicle
        if item is not None:
            message = node.decode(*item)
            if isinstance(message, Estimate) and message.k == k:
                heard.add(f"vehicle-{message.vehicle}")


def main(
    config: Config, run: str, connect: str, steps: int, pace: str, seed: int, events: Sequence[Event] = ()
) -> int:
    """Run the plant for ``steps`` samples; returns the exit status.

    The link events of a scenario (``events``) are published a step ahead as
    faults that take effect at their step, so they hit the same sample in every
    run whatever the order in which a vehicle's subscriptions deliver.
    """
    faults: dict[int, list[Fault]] = defaultdict(list)
    for event in events:
        if event.link is not None:
            fault = Fault(event.action, *event.link, event.p, event.p_bad, k=event.step)
            faults[max(event.step - 1, 0)].append(fault)
    keys = Keys(run)
    vehicles = config.network.vehicles
    expected = {f"vehicle-{v}" for v in vehicles} | {"logger"}
    T = config.platoon.T
    with (
        stop_on_signals() as stop,
        open_node(keys, "plant", config.zenoh, connect, config.deployment.startup_timeout) as node,
    ):
        inbox = Inbox()
        node.subscribe(keys.all_estimates, inbox)
        watch = LivelinessWatch(node.session, keys)
        node.announce()
        startup_ends = time.monotonic() + config.deployment.startup_timeout
        while not (stop.is_set() or watch.wait_for(expected, 0.1)):
            if time.monotonic() > startup_ends:
                log.warning("starting without %s", sorted(expected - watch.roles()))
                break
        plant = Plant(config, seed)
        node.put(keys.truth, Truth(0, 0.0, vehicles, plant.x))
        for fault in faults.get(0, []):  # due at step 1: sent now, before its measurements
            node.put(keys.fault, fault)
        start = time.monotonic()
        for k in range(1, steps + 1):
            if stop.is_set():
                break
            y = plant.step()
            t = k * T
            for fault in faults.get(k, []):
                log.warning(
                    "step %d: %s %d -> %d from step %d", k, fault.action, fault.src, fault.dst, fault.k
                )
                node.put(keys.fault, fault)
            node.put(keys.truth, Truth(k, t, vehicles, plant.x))
            for slot, vehicle in enumerate(vehicles):
                node.put(keys.meas(vehicle), Measurement(k, t, float(y[slot])))
            if pace == "lockstep":
                _wait_for_estimates(node, inbox, watch, k, config.deployment.step_timeout, stop)
            else:
                stop.wait(max(0.0, start + t - time.monotonic()))
        node.put(keys.stop, Stop(plant.k))
        watch.undeclare()
    return 0


if __name__ == "__main__":
    parser = process_parser(__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, help="samples to run (default: [simulation] steps)")
    parser.add_argument("--seed", type=int, help="plant seed (default: the config's)")
    parser.add_argument("--scenario", type=Path, help="timed events; the plant plays the link events")
    args = parser.parse_args()
    setup_logging("plant")
    config = load_process_config(args, "plant")
    steps = args.steps or config.simulation.steps
    seed = config.seed if args.seed is None else args.seed
    try:
        events = load_scenario(args.scenario, config) if args.scenario else []
    except ConfigError as error:
        print(f"plant: error: {error}", file=sys.stderr)
        sys.exit(2)
    exit_with("plant", lambda: main(config, args.run, args.connect, steps, args.pace, seed, events))
