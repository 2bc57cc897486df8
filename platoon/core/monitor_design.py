"""What each vehicle's monitor expects, worked out from the design: variances, signatures, thresholds.

The tests and their distributions are :mod:`platoon.core.monitor`'s; here the design's error
covariances (one discrete Lyapunov equation per target) give every statistic's variance, and its
false-alarm rate every threshold, once, when the gain book is written: a vehicle then needs
neither the Lyapunov solver nor a statistics library.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg
import scipy.stats

from platoon.core.estimation import ErrorModel, spectral_radius
from platoon.core.monitor import EQUAL_VARIANCE, TESTS, MonitorModel

__all__ = ["monitor_models"]


def monitor_models(
    error_model: ErrorModel,
    gains: Sequence[np.ndarray],
    input_variance: float,
    noise_variance: float,
    window: int,
    false_alarm_rate: float,
) -> dict[int, MonitorModel]:
    """Per vehicle, the :class:`MonitorModel` of the design (``gains``, the error model's weights).

    Each of the four statistical tests of a sender gets ``false_alarm_rate / (4 |senders|)``.
    """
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
        models[vehicle] = _model(network, vehicle, senders, rows, settle, window, false_alarm_rate)
    return models


def _model(
    network, vehicle, senders, rows, settle: int, window: int, false_alarm_rate: float
) -> MonitorModel:
    """The model of one vehicle from each sender's ``(S, rho, h, D)``, its thresholds worked out."""
    n = network.n
    if rows:
        S, rho, h, D = (np.array(column) for column in zip(*rows, strict=True))
    else:
        S, rho, h, D = np.zeros(0), np.zeros((0, window)), np.zeros((0, window)), np.zeros((0, n))
    alpha = false_alarm_rate / max((len(TESTS) - 1) * len(senders), 1)  # the statistical tests
    lags = np.abs(np.subtract.outer(np.arange(window), np.arange(window)))
    R = rho[:, lags]  # (s, W, W): the innovations' correlation in a window
    spread_var = 2 * (R**2).sum(axis=(1, 2)) / window**2  # of the mean of z^2, whose mean is 1
    free = (D > EQUAL_VARIANCE).sum(axis=1)  # targets the design does not make equal
    return MonitorModel(
        vehicle=vehicle,
        vehicles=network.vehicles,
        senders=senders,
        innovation_var=S,
        signature=h,
        onset_scale=np.sqrt(np.einsum("sa,sab,sb->s", h, R, h)),
        difference_var=D,
        settle=settle,
        z_threshold=float(scipy.stats.norm.isf(alpha / 2)),  # two-sided
        # The scaled chi-square with the mean and variance of the mean of z^2.
        spread_threshold=scipy.stats.chi2.isf(alpha, 2 / spread_var) * spread_var / 2,
        chi2_threshold=scipy.stats.chi2.isf(alpha, np.maximum(free, 1)),
    )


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
