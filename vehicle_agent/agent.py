"""The loop of one vehicle's process.

Per sample ``k`` the vehicle

1. receives its own position measurement ``y^i_k`` from the plant;
2. sends ``{k, y^i_k, xhat^i_{k-1}}`` on each of its out-links;
3. waits for the same from each in-neighbour (lockstep: up to ``step_timeout``;
   realtime: up to ``deadline`` after its measurement), then proceeds with what
   arrived, counting every miss;
4. calls :func:`vehicle_agent.observer.observer_step` and publishes its estimate.

Messages it cannot use are counted and logged, never fatal: malformed ones, ones
from a vehicle that is not an in-neighbour, estimates over other vehicles, steps
already done or too far ahead, duplicates.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict

import numpy as np

from platoon.transport import Inbox, Node
from platoon.wire import Estimate, LinkMessage, Measurement, Stop
from vehicle_agent.observer import LocalObserver, observer_step

__all__ = ["STEP_WINDOW", "VehicleAgent"]

log = logging.getLogger("platoon")

#: Messages more than this many steps ahead are refused, so no sender can fill our memory.
STEP_WINDOW = 64


class VehicleAgent:
    """State and loop of one vehicle.

    Parameters
    ----------
    node : Node
        The vehicle's Zenoh presence (publishing, counters).
    local : LocalObserver
        Its weights and gain block for the current topology.
    prior : (N,) array
        The estimate it starts from (the planned formation).
    out_neighbors : tuple of int
        Vehicles it sends to (one link key each).
    wait : float
        Seconds to wait for in-neighbours after its own measurement.
    """

    def __init__(
        self, node: Node, local: LocalObserver, prior: np.ndarray, out_neighbors: tuple[int, ...], wait: float
    ) -> None:
        self.node, self.local, self.wait = node, local, wait
        self.vehicle = local.vehicle
        self.xhat = np.asarray(prior, dtype=float)
        self.k = 0  # last completed step
        self.stopped = False
        self._measurements: dict[int, float] = {}
        self._links: dict[int, dict[int, LinkMessage]] = defaultdict(dict)
        self._senders = set(local.in_neighbors) - {self.vehicle}
        self._out = [node.keys.link(self.vehicle, dst) for dst in out_neighbors]

    def accept(self, key: str, payload: bytes) -> None:
        """Decode, check and buffer one received message."""
        message = self.node.decode(key, payload)
        match message:
            case None:
                return
            case Stop():
                self.stopped = True
            case Measurement(k=k, y=y):
                if k in self._measurements:
                    self.node.reject(key, "duplicate", f"second measurement for step {k}")
                elif self._in_window(key, k):
                    self._measurements[k] = y
            case LinkMessage(k=k, src=src):
                if src not in self._senders:
                    self.node.reject(key, "foreign", f"vehicle {src} is not an in-neighbour")
                elif message.vehicles != self.local.vehicles:
                    self.node.reject(
                        key, "foreign", f"estimate over {message.vehicles}, not {self.local.vehicles}"
                    )
                elif self._in_window(key, k):
                    if src in self._links[k]:
                        self.node.reject(key, "duplicate", f"second message from {src} for step {k}")
                    else:
                        self._links[k][src] = message
            case _:
                self.node.reject(key, "unexpected", type(message).__name__)

    def _in_window(self, key: str, k: int) -> bool:
        if k <= self.k:
            self.node.reject(key, "stale", f"step {k} is done (now at {self.k})")
            return False
        if k > self.k + STEP_WINDOW:
            self.node.reject(key, "ahead", f"step {k} is more than {STEP_WINDOW} ahead of {self.k}")
            return False
        return True

    def run(self, inbox: Inbox, stop: threading.Event) -> None:
        """Process steps until the plant's stop message or a signal."""
        while not (self.stopped or stop.is_set()):
            if not self._measurements:
                item = inbox.get(timeout=0.1)
                if item is not None:
                    self.accept(*item)
                continue
            k = min(self._measurements)
            self._step(k, self._measurements.pop(k), inbox)

    def _step(self, k: int, y: float, inbox: Inbox) -> None:
        for key in self._out:
            self.node.put(key, LinkMessage(k, self.vehicle, y, self.xhat, self.local.vehicles))
        deadline = time.monotonic() + self.wait
        while not self.stopped and not self._senders <= set(self._links[k]):
            item = inbox.get(timeout=deadline - time.monotonic())
            if item is None:
                break
            self.accept(*item)
        received = self._links.pop(k, {})
        received[self.vehicle] = LinkMessage(k, self.vehicle, y, self.xhat, self.local.vehicles)
        order = self.local.in_neighbors
        arrived = np.array([j in received for j in order])
        # Rows of missing neighbours are placeholders: observer_step ignores them.
        xhat_in = np.vstack([received[j].xhat if j in received else self.xhat for j in order])
        y_in = np.array([received[j].y if j in received else 0.0 for j in order])
        missed = sorted(self._senders - set(received))
        for j in missed:
            self.node.counts[f"missed:{j}"] += 1
        if missed:
            self.node.counts["missed"] += len(missed)
            log.info("vehicle %d step %d: no message from %s", self.vehicle, k, missed)
        self.xhat = observer_step(self.local, xhat_in, y_in, None if arrived.all() else arrived)
        self.k = k
        for old in [s for s in self._links if s <= k]:
            del self._links[old]
        for old in [s for s in self._measurements if s <= k]:
            del self._measurements[old]
        self.node.put(
            self.node.keys.est(self.vehicle), Estimate(k, self.vehicle, self.local.vehicles, self.xhat)
        )
