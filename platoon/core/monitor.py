r"""Every vehicle tests what it hears against what the design says it should be; a confirmed suspect is out.

The design knows the steady-state error covariance of every vehicle's estimate, so every
statistic below has a known distribution when everyone is honest and every sensor works, and its
threshold follows from a false-alarm rate, not from tuning. Per target ``m`` the errors of all
vehicles about ``m`` obey ``e_k = Z_m (M_m e_{k-1} + 1 (x) B u) - g_m r_k`` with posterior
covariance ``P_m`` (:mod:`platoon.core.estimation`) and prior ``P^-_m = M_m P_m M_m^T + q 1 1^T
(x) B B^T``. Vehicle ``i`` tests each in-neighbour ``j``, with ``c`` picking ``i``'s position:

- **measurement**: ``z_k = (y_j - C xhat^{i,j}_{k|k-1}) / sqrt(S)``, ``S = c^T P^-_j c + r``:
  ``j``'s position against ``i``'s own prediction of it, ``z ~ N(0, 1)``, with autocorrelation
  ``rho_t = (c^T (M Z)^t P^- c - c^T (M Z)^{t-1} M g r) / S`` (``t >= 1``);
- **onset**: a bias that starts at step ``s`` moves the innovations by ``b h_{k-s}``, ``h`` the
  observer's response to a unit bias in ``y_j``; the matched filter
  ``G = h^T z_{k-W+1..k} / sqrt(h^T R h)`` (``R`` the Toeplitz matrix of ``rho``) is ``N(0, 1)``
  and tests the onset ``W - 1`` steps back: every step, the onset of one step;
- **spread**: the mean of the last ``W`` ``z^2``, of mean 1 and variance ``(2 / W^2) sum_{a,b}
  rho_{a-b}^2``, against the scaled chi-square of the same two moments: a noisier sensor;
- **estimate**: ``T = sum_m d_m^2 / D_m`` over the targets the design does not make equal, with
  ``d_m`` the position ``j`` estimates for ``m`` less ``i``'s own (both of the step before) and
  ``D_m = P_{m,jj} + P_{m,ii} - 2 P_{m,ij}``: ``T ~ chi^2``, the targets being independent;
- **agreement**: where the design makes the two estimates of ``m`` equal, or all but (both
  vehicles have the same news of it, ``D_m ~ 0``), a difference past ``1e-6 + 10 sqrt(D_m)``
  metres is a lie: ten of the design's standard deviations beyond rounding, never honest.

Each of the four statistical tests of a sender gets ``alpha / (4 |senders|)`` of the configured
false-alarm rate ``alpha`` (a union bound: a vehicle-step raises a false alarm with probability at
most ``alpha``). The best any test can do with ``j``'s measurements alone bounds the onset test:
a bias of ``b`` metres is ``b sqrt(sum_t h_t^2 / S)`` standard deviations, 5.3 for 1 m on the
paper's platoon (the filters take a bias in as motion within a few steps).

:class:`Isolation` turns alarms into suspects out of the platoon: a vehicle is isolated once
``confirm`` other vehicles have raised alarms about it within ``window`` steps, by its
measurements or by disagreeing where the design says it must agree. A suspect's lie or fault
spreads: once it is confirmed, later alarms about what it was suspected of (its target) are its
doing, not the neighbours' that passed it on. The ``estimate`` test only raises alarms (it cannot
tell a lie about ``m`` from ``m``'s own sensor, which its neighbours trusted). Every vehicle hears
the same alarms and decides alike, ``SWITCH_DELAY`` steps on.

Honest limits: a vehicle senses only its own position, so one that lies about itself
consistently from the start, or whose sensor is off by a constant from the start, cannot be told
from one that is where it says.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "AGREEMENT_SIGMAS",
    "AGREEMENT_TOLERANCE",
    "EQUAL_VARIANCE",
    "ISOLATING",
    "TESTS",
    "Alarm",
    "Isolation",
    "MonitorModel",
    "VehicleMonitor",
]

#: The tests a vehicle runs on each in-neighbour; the first four are statistical.
TESTS = ("measurement", "onset", "spread", "estimate", "agreement")
#: The tests whose confirmed alarms isolate their suspect.
ISOLATING = frozenset({"measurement", "onset", "spread", "agreement"})
#: Variance [m^2] below which two vehicles' estimates of a vehicle are equal by design.
EQUAL_VARIANCE = 1e-12
#: How far [m] estimates equal by design may differ (the same sums in another order round apart
#: by far less).
AGREEMENT_TOLERANCE = 1e-6
#: The design's standard deviations a difference of estimates all but equal by design may also
#: reach: on larger networks some pairs are equal only to a variance of 1e-13 m^2, whose honest
#: differences pass 1e-6 m. Ten of them happen by chance once in 10^23 steps.
AGREEMENT_SIGMAS = 10.0


@dataclass(frozen=True)
class Alarm:
    """Vehicle ``vehicle`` found ``suspect``'s message of step ``k`` off: ``statistic > threshold``.

    ``target`` is the vehicle the off part is about (the suspect itself for its measurement).
    """

    k: int
    vehicle: int
    suspect: int
    test: str
    target: int
    statistic: float
    threshold: float


@dataclass(frozen=True)
class MonitorModel:
    """What vehicle ``vehicle`` expects of what its in-neighbours send, on one network, and where
    each test's threshold lies (:func:`platoon.core.monitor_design.monitor_models` works them out
    from the design: a vehicle needs no statistics library).

    Attributes
    ----------
    vehicles : tuple of int
        The vehicles of the estimate, in state order.
    senders : tuple of int
        Its in-neighbours (itself left out), in summation order.
    innovation_var : (s,) array
        ``S`` of each sender's measurement against this vehicle's prediction.
    signature : (s, W) array
        ``h_0 .. h_{W-1}``: the normalised innovations' response to a unit bias of the sender's sensor.
    onset_scale : (s,) array
        ``sqrt(h^T R h)``, the matched filter's standard deviation.
    difference_var : (s, n) array
        ``D_m`` of each sender's position estimate of each vehicle ``m`` against its own.
    settle : int
        Steps until an estimate started off the design is on it (``rho^settle < 1e-3``): no test
        runs in the first ones of a run or after a switch.
    z_threshold : float
        Of ``|z|`` and of the onset's ``|G|``.
    spread_threshold, chi2_threshold : (s,) arrays
        Of the mean of ``z^2`` and of the estimate's ``T``, per sender.
    """

    vehicle: int
    vehicles: tuple[int, ...]
    senders: tuple[int, ...]
    innovation_var: np.ndarray
    signature: np.ndarray
    onset_scale: np.ndarray
    difference_var: np.ndarray
    settle: int
    z_threshold: float
    spread_threshold: np.ndarray
    chi2_threshold: np.ndarray

    @property
    def window(self) -> int:
        return self.signature.shape[1]


@dataclass
class VehicleMonitor:
    """One vehicle's tests, step after step, on one network's :class:`MonitorModel`."""

    model: MonitorModel
    _recent: dict[int, deque] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._equal = self.model.difference_var <= EQUAL_VARIANCE
        self._variance = np.where(self._equal, np.inf, self.model.difference_var)
        equal_var = np.where(self._equal, np.maximum(self.model.difference_var, 0.0), 0.0)
        self._agreement_limit = AGREEMENT_TOLERANCE + AGREEMENT_SIGMAS * np.sqrt(equal_var)
        self._recent = {j: deque(maxlen=self.model.window) for j in self.model.senders}

    def forget(self) -> None:
        """Start the windows again (after a step off the design: a miss, a switch)."""
        for recent in self._recent.values():
            recent.clear()

    def test(
        self,
        k: int,
        predicted: np.ndarray,
        measured: np.ndarray,
        estimates: np.ndarray,
        own: np.ndarray,
        exact: np.ndarray | None = None,
    ) -> list[Alarm]:
        """Step ``k``'s alarms.

        Parameters
        ----------
        predicted : (s,) array
            This vehicle's prediction of each sender's position (its consensus, before the innovation).
        measured : (s,) array
            Each sender's measured position.
        estimates : (s, 3 n) array
            Each sender's estimate of the step before.
        own : (3 n,) array
            This vehicle's own estimate of the step before.
        exact : (s,) bool array, optional
            Which senders' estimates are exactly the design's (none missed news lately, nor mixed
            in one that did): only those are held to the exact agreement. Default: all.
        """
        model, alarms, me = self.model, [], self.model.vehicle
        z_threshold = model.z_threshold
        z = (measured - predicted) / np.sqrt(model.innovation_var)
        offsets = estimates[:, 0::3] - own[0::3]
        for row, sender in enumerate(model.senders):
            recent = self._recent[sender]
            recent.append(float(z[row]))
            if abs(z[row]) > z_threshold:
                alarms.append(Alarm(k, me, sender, "measurement", sender, abs(float(z[row])), z_threshold))
            if len(recent) == model.window:
                window = np.array(recent)
                onset = abs(float(model.signature[row] @ window)) / model.onset_scale[row]
                if onset > z_threshold:
                    alarms.append(Alarm(k, me, sender, "onset", sender, onset, z_threshold))
                    recent.clear()  # one alarm an onset, not one every step it is in the window
                spread, limit = float(np.mean(window**2)), float(model.spread_threshold[row])
                if spread > limit:
                    alarms.append(Alarm(k, me, sender, "spread", sender, spread, limit))
                    recent.clear()
            normalised = offsets[row] ** 2 / self._variance[row]
            total, threshold = float(normalised.sum()), float(model.chi2_threshold[row])
            if total > threshold:
                target = model.vehicles[int(np.argmax(normalised))]
                alarms.append(Alarm(k, me, sender, "estimate", target, total, threshold))
            apart = np.where(self._equal[row], np.abs(offsets[row]), 0.0)
            beyond = apart - self._agreement_limit[row]  # negative where nothing is equal by design
            if (exact is None or exact[row]) and beyond.max(initial=-1.0) > 0:
                worst = int(np.argmax(beyond))
                limit = float(self._agreement_limit[row, worst])
                alarms.append(
                    Alarm(k, me, sender, "agreement", model.vehicles[worst], float(apart[worst]), limit)
                )
        return alarms


class Isolation:
    """The vehicles out of the platoon by the alarms every vehicle hears (see the module).

    Alarms of step ``s`` are weighed once step ``s + delay`` has come (by then every vehicle
    has heard them, in whatever order they came), in step order; a suspect confirmed at ``s``
    is out from ``s + delay``. Alarms that come later than that are dropped.

    Parameters
    ----------
    confirm : int
        Distinct vehicles whose alarms about a suspect put it out.
    window : int
        Steps within which they must agree.
    delay : int
        Steps from the confirming alarm to the isolation in force.
    readmit_after : int
        Steps an isolated vehicle stays out before it is let back in (and tested again: one still
        at fault is found again); 0: until the operator clears it.
    """

    def __init__(self, confirm: int, window: int, delay: int, readmit_after: int = 0) -> None:
        self.confirm, self.window, self.delay, self.readmit_after = confirm, window, delay, readmit_after
        self.isolated: dict[int, int] = {}  # suspect -> the step its isolation is in force from
        self._pending: dict[int, list[Alarm]] = {}  # step -> its alarms, not yet weighed
        self._accusers: dict[int, dict[int, int]] = {}  # suspect -> accuser -> its last alarm's step
        self._targets: dict[int, set[int]] = {}  # suspect -> what its alarms were about
        self._culprits: dict[int, int] = {}  # target -> the step its culprit was confirmed at
        self._weighed = 0  # the last step whose alarms were weighed

    def hear(self, alarms: Iterable[Alarm]) -> None:
        """Take alarms (anyone's, its own too, in any order)."""
        for alarm in alarms:
            if alarm.test in ISOLATING and alarm.k > self._weighed:
                self._pending.setdefault(alarm.k, []).append(alarm)

    def out_at(self, k: int) -> frozenset[int]:
        """The vehicles isolated at step ``k`` (weighing the alarms of the steps up to ``k - delay``)."""
        for step in sorted(s for s in self._pending if s <= k - self.delay):
            self._weigh(step, self._pending.pop(step))
        self._weighed = max(self._weighed, k - self.delay)
        if self.readmit_after:
            for vehicle in [v for v, start in self.isolated.items() if start + self.readmit_after <= k]:
                self.clear(vehicle)
        return frozenset(v for v, start in self.isolated.items() if start <= k)

    def _weigh(self, step: int, alarms: list[Alarm]) -> None:
        for alarm in sorted(alarms, key=lambda a: (a.vehicle, a.suspect, a.test, a.target)):
            explained = self._culprits.get(alarm.target)
            if explained is not None and explained < step:
                continue  # what a culprit was confirmed of, passed on by a neighbour
            if alarm.suspect in self.isolated or alarm.vehicle == alarm.suspect:
                continue
            accusers = self._accusers.setdefault(alarm.suspect, {})
            accusers[alarm.vehicle] = step
            self._targets.setdefault(alarm.suspect, set()).add(alarm.target)
            if sum(last > step - self.window for last in accusers.values()) >= self.confirm:
                self.isolated[alarm.suspect] = step + self.delay
                for target in self._targets[alarm.suspect] | {alarm.suspect}:
                    self._culprits.setdefault(target, step)

    def clear(self, vehicle: int) -> None:
        """Let ``vehicle`` back in (the operator's word), forgetting the alarms about it."""
        self.isolated.pop(vehicle, None)
        self._accusers.pop(vehicle, None)
        self._targets.pop(vehicle, None)
        self._culprits = {t: s for t, s in self._culprits.items() if t != vehicle}
