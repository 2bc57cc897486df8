"""The on-board sensors of one host's vehicles, for a platoon spread over several hosts.

    python -m plant_sim.sensors --config C --run RUN --host NAME [--steps N] [--seed S]
        [--connect EP] [--pace P]

A vehicle senses its own position on board; the plant process, which
simulates the whole platoon, runs on one host. On every other host with
vehicles this process replays the same seeded plant (the truth and the noise
depend on the seed alone) and publishes its host's vehicles' measurements, so
they equal, to the bit, what the plant would have sent. It follows the plant's
step on the truth key: in lockstep it publishes step k once the plant has
published it; in real time also on its own clock, half a sample after step
k was due, when the plant's truth has not come (the host is cut off, or the
plant is late), so the host's vehicles go on estimating what they still hear.
It ends with the plant (its stop heard and its token gone), or after the
run's last step.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence

import numpy as np

from platoon.core.config import Config, ConfigError
from platoon.core.plant import make_plant
from platoon.deploy.layout import sensor_roles
from platoon.deploy.process_args import (
    exit_with,
    freeze_startup_heap,
    load_process_config,
    plant_arguments,
    plant_run,
    process_parser,
    setup_logging,
)
from platoon.deploy.transport import NO_FILES, LivelinessWatch, SessionFiles, open_node, stop_on_signals
from platoon.deploy.wire import Keys, Measurement, Stop, Truth

__all__ = ["PlantClock", "main"]

log = logging.getLogger("platoon")


class PlantClock:
    """The plant's step as its truth messages tell it (a subscription callback), and when the next is due.

    Parameters
    ----------
    T : float
        The sample time [s].
    """

    def __init__(self, T: float) -> None:
        self.T = T
        self.k = 0  # the plant's latest step heard
        self.origin: float | None = None  # monotonic time of the plant's step 0, as last heard
        self.stopped = False  # the plant's stop was heard
        self.changed = threading.Condition()

    def heard(self, message: Truth | Stop) -> None:
        """Take the plant's truth (its step) or its stop."""
        with self.changed:
            if isinstance(message, Stop):
                self.stopped = True
            elif message.k > self.k or self.origin is None:
                self.k = max(self.k, message.k)
                self.origin = time.monotonic() - message.k * self.T
            self.changed.notify_all()

    def due(self, k: int) -> float | None:
        """When step ``k`` goes out without the plant's word: half a sample after it was due."""
        return None if self.origin is None else self.origin + (k + 0.5) * self.T


def main(
    config: Config,
    run: str,
    connect: Sequence[str],
    host: str,
    steps: int,
    pace: str,
    seed: int,
    files: SessionFiles = NO_FILES,
) -> int:
    """Publish host ``host``'s vehicles' measurements for ``steps`` samples; returns the exit status."""
    role = f"sensors-{host}"
    vehicles = sensor_roles(config).get(role)
    if vehicles is None:
        raise ConfigError(f"[hosts] host {host!r} has no sensors process (no vehicles, or the plant)")
    slots = np.array([config.network.vehicles.index(v) for v in vehicles])
    keys = Keys(run)
    clock = PlantClock(config.platoon.T)
    with (
        stop_on_signals() as stop,
        open_node(keys, role, config.zenoh, connect, config.deployment.startup_timeout, files, stop) as node,
    ):

        def on_plant(key: str, payload: bytes) -> None:
            message = node.decode(key, payload)
            if isinstance(message, Truth | Stop):
                clock.heard(message)

        watch = LivelinessWatch(node.session, keys)
        node.subscribe(keys.truth, on_plant)
        node.subscribe(keys.stop, on_plant)
        freeze_startup_heap()
        node.announce(keys.meas(vehicle) for vehicle in vehicles)
        plant, k = make_plant(config, seed), 0
        while not stop.is_set() and k < steps:
            with clock.changed:
                if clock.stopped and "plant" not in watch.roles():
                    break
                due = clock.due(k + 1) if pace == "realtime" else None
                if clock.k <= k and (due is None or time.monotonic() < due):
                    clock.changed.wait(0.05 if due is None else min(0.05, due - time.monotonic()))
                    continue
                target = max(clock.k, k + 1)  # the plant's step, or the next one on our own clock
            if target > clock.k:
                node.counts["coasted"] += 1
            while plant.k < min(target, steps):
                y = plant.step()  # y_k, as the plant draws it
            k = plant.k
            for slot, vehicle in zip(slots, vehicles, strict=True):
                node.put(keys.meas(vehicle), Measurement(k, k * config.platoon.T, float(y[slot])))
        watch.undeclare()
    return 0


if __name__ == "__main__":
    parser = process_parser(__doc__.splitlines()[0])
    parser.add_argument("--host", required=True, help="the host whose vehicles' sensors this is")
    plant_arguments(parser)
    args = parser.parse_args()
    setup_logging(f"sensors-{args.host}", args.log_level)
    config = load_process_config(args, f"sensors-{args.host}")
    steps, seed = plant_run(args, config)
    exit_with(
        f"sensors-{args.host}",
        lambda: main(config, args.run, args.connect, args.host, steps, args.pace, seed, args.session_files),
    )
