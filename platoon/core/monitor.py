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
- **agreement**: where the design makes the two estimates of ``m`` equal (both vehicles have the
  same news of it, ``D_m ~ 0``), any difference is a lie.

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

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.stats

from platoon.core.estimation import ErrorModel, spectral_radius

__all__ = [
    "EQUAL_VARIANCE",
    "ISOLATING",
    "TESTS",
    "Alarm",
    "Isolation",
    "MonitorModel",
    "VehicleMonitor",
    "monitor_models",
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
    """What vehicle ``vehicle`` expects of what its in-neighbours send, on one network.

    Attributes
    ----------
    vehicles : tuple of int
        The vehicles of the estimate, in state order.
    senders : tuple of int
        Its in-neighbours (itself left out), in summation order.
    innovation_var : (s,) array
        ``S`` of each sender's measurement against this vehicle's prediction.
    autocorrelation : (s, W) array
        ``rho_0 .. rho_{W-1}`` of each sender's normalised innovations.
    signature : (s, W) array
        ``h_0 .. h_{W-1}``: the normalised innovations' response to a unit bias of the sender's sensor.
    difference_var : (s, n) array
        ``D_m`` of each sender's position estimate of each vehicle ``m`` against its own.
    settle : int
        Steps until an estimate started off the design is on it (``rho^settle < 1e-3``): no test
        runs in the first ones of a run or after a switch.
    """

    vehicle: int
    vehicles: tuple[int, ...]
    senders: tuple[int, ...]
    innovation_var: np.ndarray
    autocorrelation: np.ndarray
    signature: np.ndarray
    difference_var: np.ndarray
    settle: int

    @property
    def window(self) -> int:
        return self.autocorrelation.shape[1]


def monitor_models(
    error_model: ErrorModel,
    gains: Sequence[np.ndarray],
    input_variance: float,
    noise_variance: float,
    window: int,
) -> dict[int, MonitorModel]:
    """Per vehicle, the :class:`MonitorModel` of the design (``gains``, the error model's weights)."""
    network = error_model.network
    n = network.n
    g = error_model.target_gains(gains)
    if g is None:
        raise ValueError("the monitor needs separable gains (a design done target by target)")
    common = np.kron(np.ones((n, 1)), error_model.model.B)
    targets, rho = [], 0.0
    for m in range(n):
        Z, M, Q = error_model.target_system(m, g[m], input_variance, noise_variance)
        rho = max(rho, spectral_radius(Z @ M))
        P = scipy.linalg.solve_discrete_lyapunov(Z @ M, Q)
        targets.append((P, M @ P @ M.T + input_variance * common @ common.T, M @ Z, -M @ g[m].reshape(-1)))
    settle = math.ceil(math.log(1e-3) / math.log(rho))
    models = {}
    for vehicle in network.vehicles:
        i = network.slot(vehicle)
        senders = tuple(j for j in network.in_neighbors(vehicle) if j != vehicle)
        rows = []
        for sender in senders:
            j = network.slot(sender)
            P_prior, MZ, Mg = targets[j][1:]
            c = np.zeros(3 * n)
            c[3 * i] = 1.0  # vehicle i's position error about target j
            S = float(c @ P_prior @ c + noise_variance)
            rows.append(
                (
                    S,
                    _autocorrelation(c, P_prior, MZ, Mg * noise_variance, S, window),
                    _bias_signature(c, MZ, Mg, S, window),
                    [_difference_variance(targets[m][0], i, j) for m in range(n)],
                )
            )
        S, autocorrelation, signature, D = (
            (np.array(column) for column in zip(*rows, strict=True))
            if rows
            else (np.zeros((0,)), np.zeros((0, window)), np.zeros((0, window)), np.zeros((0, n)))
        )
        models[vehicle] = MonitorModel(
            vehicle, network.vehicles, senders, S, autocorrelation, signature, D, settle
        )
    return models


def _autocorrelation(c, P_prior, MZ, Mgr, S, window: int) -> np.ndarray:
    """``rho_0 .. rho_{W-1}`` of the normalised innovations ``(c^T e^- + r) / sqrt(S)``."""
    rho = [1.0]
    power = np.eye(len(MZ))  # (M Z)^(t - 1)
    for _ in range(1, window):
        lagged = c @ power @ Mgr  # c^T (M Z)^(t-1) (-M g r): the noise of the step t back
        power_next = power @ MZ
        rho.append(float((c @ power_next @ P_prior @ c + lagged) / S))
        power = power_next
    return np.array(rho)


def _bias_signature(c, MZ, Mg, S, window: int) -> np.ndarray:
    """``h_0 .. h_{W-1}``: the normalised innovations after a unit bias of the sensor starts.

    The bias enters as the measurement noise does: the prior error moves by
    ``d_{t+1} = M Z d_t - M g`` from ``d_0 = 0``, the innovation by ``1 + c^T d_t``.
    """
    d, h = np.zeros(len(MZ)), []
    for _ in range(window):
        h.append((1.0 + c @ d) / math.sqrt(S))
        d = MZ @ d + Mg
    return np.array(h)


def _difference_variance(P: np.ndarray, i: int, j: int) -> float:
    """Variance of vehicle ``j``'s position error less ``i``'s, about one target of covariance ``P``."""
    return float(P[3 * j, 3 * j] + P[3 * i, 3 * i] - 2 * P[3 * i, 3 * j])


@dataclass
class VehicleMonitor:
    """One vehicle's tests, step after step, on one network's :class:`MonitorModel`.

    Parameters
    ----------
    model : MonitorModel
    false_alarm_rate : float
        ``alpha``: at most this share of honest vehicle-steps raises an alarm.
    """

    model: MonitorModel
    false_alarm_rate: float
    _recent: dict[int, deque] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        model, W = self.model, self.model.window
        alpha = self.false_alarm_rate / max(4 * len(model.senders), 1)
        self.z_threshold = float(scipy.stats.norm.isf(alpha / 2))  # two-sided: measurement, onset
        lags = np.abs(np.subtract.outer(np.arange(W), np.arange(W)))
        R = model.autocorrelation[:, lags]  # (s, W, W): the innovations' correlation in a window
        self._onset_scale = np.sqrt(np.einsum("sa,sab,sb->s", model.signature, R, model.signature))
        spread_var = 2 * (R**2).sum(axis=(1, 2)) / W**2  # of the mean of z^2 (mean 1)
        dof = 2 / spread_var  # the scaled chi-square of the same mean and variance
        self.spread_thresholds = scipy.stats.chi2.isf(alpha, dof) * spread_var / 2
        self._equal = model.difference_var <= EQUAL_VARIANCE
        free = (~self._equal).sum(axis=1)
        self.chi2_thresholds = scipy.stats.chi2.isf(alpha, np.maximum(free, 1))
        self._variance = np.where(self._equal, np.inf, model.difference_var)
        self._recent = {j: deque(maxlen=W) for j in model.senders}

    def forget(self) -> None:
        """Start the windows again (after a step off the design: a miss, a switch)."""
        for recent in self._recent.values():
            recent.clear()

    def test(
        self, k: int, predicted: np.ndarray, measured: np.ndarray, estimates: np.ndarray, own: np.ndarray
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
        """
        model, alarms, me = self.model, [], self.model.vehicle
        z = (measured - predicted) / np.sqrt(model.innovation_var)
        offsets = estimates[:, 0::3] - own[0::3]
        for row, sender in enumerate(model.senders):
            recent = self._recent[sender]
            recent.append(float(z[row]))
            if abs(z[row]) > self.z_threshold:
                alarms.append(
                    Alarm(k, me, sender, "measurement", sender, abs(float(z[row])), self.z_threshold)
                )
            if len(recent) == model.window:
                window = np.array(recent)
                onset = abs(float(model.signature[row] @ window)) / self._onset_scale[row]
                if onset > self.z_threshold:
                    alarms.append(Alarm(k, me, sender, "onset", sender, onset, self.z_threshold))
                    recent.clear()  # one alarm an onset, not one every step it is in the window
                spread = float(np.mean(window**2))
                if spread > self.spread_thresholds[row]:
                    alarms.append(
                        Alarm(k, me, sender, "spread", sender, spread, float(self.spread_thresholds[row]))
                    )
                    recent.clear()
            normalised = offsets[row] ** 2 / self._variance[row]
            total, threshold = float(normalised.sum()), float(self.chi2_thresholds[row])
            if total > threshold:
                target = model.vehicles[int(np.argmax(normalised))]
                alarms.append(Alarm(k, me, sender, "estimate", target, total, threshold))
            apart = np.where(self._equal[row], np.abs(offsets[row]), 0.0)
            if apart.max(initial=0.0) > AGREEMENT_TOLERANCE:
                target = model.vehicles[int(np.argmax(apart))]
                alarms.append(
                    Alarm(k, me, sender, "agreement", target, float(apart.max()), AGREEMENT_TOLERANCE)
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
    """

    def __init__(self, confirm: int, window: int, delay: int) -> None:
        self.confirm, self.window, self.delay = confirm, window, delay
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
