"""Emulated faults on a vehicle's out-links: cut links, packet loss and delay, from a seed.

The sender decides, message by message, whether the emulated network drops it
and how long it holds it back, so a run with loss or delay is reproducible
from its seed. Loss and delay draw from generators of their own, each in a
fixed order (one draw per lossy, or delayed, link per step, in the order the
links are sent on): adding a delay does not change which messages are lost.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable

import numpy as np

from platoon.core.config import LinkDelay, LinkLoss
from platoon.deploy.wire import Fault

__all__ = ["DelayLine", "LinkDropper"]


class LinkDropper:
    """Which of vehicle ``vehicle``'s messages the emulated network drops, and how late it delivers them.

    Parameters
    ----------
    vehicle : int
        The sender.
    losses : iterable of LinkLoss
        Configured loss per link (only this sender's links are kept).
    seed : int
        Run seed; the loss generator is seeded with ``(seed, vehicle)``, the
        delay generator with ``(seed, vehicle, 1)``.
    delays : iterable of LinkDelay
        Configured one-way delay per link (only this sender's links are kept).
    """

    def __init__(
        self, vehicle: int, losses: tuple[LinkLoss, ...], seed: int, delays: tuple[LinkDelay, ...] = ()
    ) -> None:
        self.vehicle = vehicle
        self._rng = np.random.default_rng([seed, vehicle])
        self._delay_rng = np.random.default_rng([seed, vehicle, 1])
        self._loss = {loss.dst: (loss.p, loss.p_bad) for loss in losses if loss.src == vehicle}
        self._delay = {
            d.dst: (d.ms, d.jitter_ms) for d in delays if d.src == vehicle and (d.ms or d.jitter_ms)
        }
        self._bad: dict[int, bool] = {}
        self.cut: set[int] = set()

    def apply(self, fault: Fault) -> bool:
        """Take a fault on one of this vehicle's links; False if it is about another sender."""
        if fault.src != self.vehicle:
            return False
        match fault.action:
            case "link-down":
                self.cut.add(fault.dst)
            case "link-up":
                self.cut.discard(fault.dst)
            case "loss":
                self._loss[fault.dst] = (fault.p, fault.p_bad)
                self._bad.pop(fault.dst, None)
            case "delay":
                self._delay[fault.dst] = (fault.ms, fault.jitter_ms)
        return True

    def drops(self, dst: int) -> bool:
        """Whether the message to ``dst`` now is lost (Bernoulli, or Gilbert-Elliott if ``p_bad > 0``)."""
        if dst in self.cut:
            return True
        p, p_bad = self._loss.get(dst, (0.0, 0.0))
        if p == 0.0 and not self._bad.get(dst, False):
            return False
        draw = self._rng.random()
        if p_bad == 0.0:
            return draw < p
        bad = self._bad.get(dst, False)
        self._bad[dst] = (draw >= p_bad) if bad else (draw < p)  # stay bad w.p. 1 - p_bad; turn bad w.p. p
        return self._bad[dst]

    def delay(self, dst: int) -> float:
        """Seconds the message to ``dst`` now spends on the link: ``ms + jitter_ms * N(0, 1)``, at least 0."""
        ms, jitter_ms = self._delay.get(dst, (0.0, 0.0))
        if ms == 0.0 and jitter_ms == 0.0:
            return 0.0
        return max(0.0, ms + jitter_ms * self._delay_rng.standard_normal()) / 1000.0


class DelayLine:
    """Calls each function handed to :meth:`send` after its delay, on one thread of its own.

    The emulated link's propagation: a step does not wait for its delayed
    messages, and each leaves when its time comes (one may overtake another).
    """

    def __init__(self) -> None:
        self._due: list[tuple[float, int, Callable[[], None]]] = []
        self._order = itertools.count()  # ties leave in the order they were sent
        self._changed = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="delay-line", daemon=True)
        self._thread.start()

    def send(self, delay: float, deliver: Callable[[], None]) -> None:
        """Run ``deliver()`` ``delay`` seconds from now."""
        with self._changed:
            heapq.heappush(self._due, (time.monotonic() + delay, next(self._order), deliver))
            self._changed.notify()

    def close(self) -> None:
        """Deliver what is still on the line now (a closing sender's last messages), then stop."""
        with self._changed:
            self._closed = True
            self._changed.notify()
        self._thread.join()

    def _run(self) -> None:
        while True:
            with self._changed:
                while not self._closed and (not self._due or self._due[0][0] > time.monotonic()):
                    self._changed.wait(None if not self._due else self._due[0][0] - time.monotonic())
                if self._closed and not self._due:
                    return
                _, _, deliver = heapq.heappop(self._due)
            deliver()
