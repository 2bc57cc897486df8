r"""Rounds within the sample: every vehicle relays the measurements it hears and filters every vehicle.

With ``r`` exchanges a sample (``[network] rounds``), vehicle ``i`` sends its out-neighbours, in
round ``t`` of sample ``k``, the news it learned in round ``t - 1`` (round 0: its own measurement
``(i, k, y^i_k)`` and what came in the last round of sample ``k - 1``). News from ``h`` hops away
then arrives ``ceil(h / r) - 1`` samples after it was measured: the ``r``-round information
limit, which no observer on the network beats
(:func:`platoon.core.estimation.information_limit_mse`). Vehicles move and sense independently,
so ``i``'s best estimate of vehicle ``m`` is ``m``'s own Kalman filter run on the measurements of
``m`` that ``i`` has heard, and :class:`RelayFilter` runs one for every vehicle:

.. math::

    x_s &= A^{s - s_m} x_{s_m}, \quad P_s = A^{s - s_m} P_{s_m} (A^{s - s_m})^T + \sum_{j < s - s_m}
           A^j q B B^T (A^j)^T  && \text{predict to a heard step } s \\
    K &= P_s C^T / (C P_s C^T + r), \quad x_s \mathrel{+}= K (y_s - C x_s), \quad
           P_s \mathrel{-}= K C P_s && \text{update} \\
    \hat x^{i,m}_{k|k} &= A^{k - s_m} x_{s_m} && \text{estimate, } s_m \text{ the last heard step}

In steady state that is the per-vehicle filter predicted ``ceil(h / r) - 1`` samples: the limit
itself. Nothing is designed and nothing depends on the network: a kill, a cut link or a lost
message only lengthens some delays. Against the paper: its vehicles exchange estimates once a
sample and mix them by consensus (its single time-scale, for cheap radios); these exchange
measurements ``r`` times a sample and mix nothing. The reference simulation
(:func:`platoon.core.simulation.simulate_rounds`) and every agent run the same filter on the same
news, so both compute the same numbers bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from platoon.core.model import VehicleModel

__all__ = ["REJOIN_STD", "News", "RelayFilter"]

#: One vehicle's measurement as it is relayed: ``(vehicle, step, position)``.
News = tuple[int, int, float]

#: Spread of what a vehicle that (re)joins a running platoon assumes of every vehicle before it
#: hears of it: its position is unknown, its speed and acceleration those of the formation, loosely.
REJOIN_STD = (1e3, 10.0, 2.0)


class RelayFilter:
    """One vehicle's Kalman filters of every vehicle of the platoon, fed with relayed measurements.

    Parameters
    ----------
    model : VehicleModel
    input_variance, noise_variance : float
        ``q`` and ``r`` of every vehicle.
    vehicles : tuple of int
        The vehicles filtered, in state order (the whole fleet: one that comes
        back keeps its filter).
    prior : (3 n,) array
        The estimate of every vehicle at step ``start``.
    prior_std : (3,) sequence
        Its standard deviation per state (p, v, a), the same for every vehicle.
    start : int
        The step ``prior`` is of (0 at the start of a run; a rejoin's step before its first).
    """

    def __init__(
        self,
        model: VehicleModel,
        input_variance: float,
        noise_variance: float,
        vehicles: Sequence[int],
        prior: np.ndarray,
        prior_std: Sequence[float],
        start: int = 0,
    ) -> None:
        n = len(vehicles)
        self.vehicles = tuple(vehicles)
        self.slots = {vehicle: slot for slot, vehicle in enumerate(self.vehicles)}
        self.A, self.C, self.r = model.A, model.C[0], noise_variance
        self.Q = model.process_covariance(1, input_variance)
        self.x = np.array(prior, dtype=float).reshape(n, 3)  # x[m]: the filter of vehicle m at s[m]
        self.P = np.tile(np.diag(np.square(prior_std)), (n, 1, 1))
        self.s = np.full(n, start)  # the step each filter is at: its last heard measurement's
        self.known = np.full(n, start)  # the newest step heard of each vehicle (applied or not)
        self.heard = np.zeros(n, dtype=bool)  # whether anything was heard of it since the prior
        self._pending: list[tuple[int, int, float]] = []  # (slot, step, y) heard, not yet applied
        self._powers = [np.eye(3)]  # A^d
        self._noise = [np.zeros((3, 3))]  # sum_{j < d} A^j Q (A^j)^T

    def hear(self, news: Iterable[News]) -> list[News]:
        """Take news; return what was new, sorted: what this vehicle passes on next round.

        News of a step no newer than one heard before of that vehicle (a copy
        that came another way, or later than newer news) is left out. News of
        vehicles it does not filter is ignored.
        """
        fresh = []
        for vehicle, step, y in sorted(news):
            slot = self.slots.get(vehicle)
            if slot is not None and step > self.known[slot]:
                self.known[slot] = step
                self._pending.append((slot, step, y))
                fresh.append((vehicle, step, y))
        return fresh

    def estimate(self, k: int, vehicles: Sequence[int] | None = None) -> np.ndarray:
        """Apply the news heard; every filter predicted to step ``k``, as one (3 n,) state.

        ``vehicles`` (default: all filtered) picks and orders the vehicles of the estimate.
        """
        for slot, step, y in sorted(self._pending):  # a vehicle's news in step order
            self._update(slot, step, y)
        self._pending.clear()
        slots = np.array([self.slots[v] for v in vehicles or self.vehicles])
        ahead = [self._power(d) for d in k - self.s[slots]]
        return np.einsum("mij,mj->mi", np.array(ahead), self.x[slots]).ravel()

    def guessed(self, vehicles: Sequence[int]) -> tuple[int, ...]:
        """The ``vehicles`` nothing was heard of since a rejoin's prior: their estimate is a guess."""
        return tuple(v for v in vehicles if not self.heard[self.slots[v]])

    def _update(self, slot: int, step: int, y: float) -> None:
        d = step - self.s[slot]
        F = self._power(d)
        x = F @ self.x[slot]  # predict to the measured step
        P = F @ self.P[slot] @ F.T + self._noise[d]
        gain = P @ self.C / (self.C @ P @ self.C + self.r)  # K = P C^T / (C P C^T + r)
        self.x[slot] = x + gain * (y - self.C @ x)  # x += K (y - C x)
        self.P[slot] = P - np.outer(gain, self.C @ P)  # P = (I - K C) P
        self.s[slot] = step
        self.heard[slot] = True

    def _power(self, d: int) -> np.ndarray:
        """``A^d``, and the noise it accumulates, for every ``d`` up to this one (kept)."""
        while len(self._powers) <= d:
            last = self._powers[-1]
            self._noise.append(self._noise[-1] + last @ self.Q @ last.T)
            self._powers.append(self.A @ last)
        return self._powers[d]
