"""Emulated faults on a vehicle's out-links: cut links and packet loss, from a seed.

The sender decides, message by message, whether the emulated network drops it,
so a run with loss is reproducible from its seed. Draws happen in a fixed order
(one per lossy link per step, in the order the links are sent on).
"""

from __future__ import annotations

import numpy as np

from platoon.core.config import LinkLoss
from platoon.deploy.wire import Fault

__all__ = ["LinkDropper"]


class LinkDropper:
    """Which of vehicle ``vehicle``'s messages the emulated network drops.

    Parameters
    ----------
    vehicle : int
        The sender.
    losses : iterable of LinkLoss
        Configured loss per link (only this sender's links are kept).
    seed : int
        Run seed; the generator is seeded with ``(seed, vehicle)``.
    """

    def __init__(self, vehicle: int, losses: tuple[LinkLoss, ...], seed: int) -> None:
        self.vehicle = vehicle
        self._rng = np.random.default_rng([seed, vehicle])
        self._loss = {loss.dst: (loss.p, loss.p_bad) for loss in losses if loss.src == vehicle}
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
