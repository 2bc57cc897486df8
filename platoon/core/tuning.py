r"""A model fitted to what was recorded: the input and noise variances by innovation likelihood.

The observer's model gives every vehicle the same white input of variance ``q`` and position noise
of variance ``r`` (``[inputs] variance``, ``[sensing] noise_variance``). On real traffic (SUMO's,
or a car's) they are whatever the config guessed. Each vehicle's own Kalman filter on its own
measurements has innovations ``nu_k ~ N(0, S_k)`` when the model is right, so

.. math::  \ell(q, r) = -\frac12 \sum_{i, k} \left( \log S_{i,k} + \nu_{i,k}^2 / S_{i,k} \right)

is the measurements' log-likelihood, and its maximum the fit (:func:`fit_variances`). When the
truth was recorded too, ``r`` is the mean square of ``y - p`` instead, and only ``q`` is fitted.
The confidence interval is the likelihood's curvature at the fit (the observed Fisher
information of ``log q`` and ``log r``), 95%.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from platoon.core.model import VehicleModel

__all__ = ["VarianceFit", "fit_variances", "innovation_log_likelihood"]

#: Samples each vehicle's filter takes to forget its start before its innovations count.
BURN_IN = 20


@dataclass(frozen=True)
class VarianceFit:
    """The fitted ``q`` and ``r``, each with its 95% interval (``r``'s from the residuals when the
    truth was known), and the log-likelihood at the fit."""

    input_variance: float
    input_interval: tuple[float, float]
    noise_variance: float
    noise_interval: tuple[float, float]
    noise_from_truth: bool
    log_likelihood: float
    samples: int


def innovation_log_likelihood(
    model: VehicleModel, measurements: np.ndarray, input_variance: float, noise_variance: float
) -> float:
    """``l(q, r)`` of ``(steps, vehicles)`` measurements (every vehicle measured every step).

    The filters start from each vehicle's first measurement with a wide spread (its speed and
    acceleration unknown); the first ``BURN_IN`` innovations are left out.
    """
    A, C = model.A, model.C[0]
    Q = model.process_covariance(1, input_variance)
    x = np.zeros((measurements.shape[1], 3))
    x[:, 0] = measurements[0]
    P = np.diag([noise_variance, 100.0, 10.0])  # the same for every vehicle: they share the model
    total = 0.0
    for k in range(1, len(measurements)):
        x, P = x @ A.T, A @ P @ A.T + Q  # predict
        S = C @ P @ C + noise_variance
        nu = measurements[k] - x[:, 0]
        if k > BURN_IN:
            total -= 0.5 * (len(nu) * math.log(S) + float(nu @ nu) / S)
        gain = P @ C / S
        x = x + np.outer(nu, gain)  # update
        P = P - np.outer(gain, C @ P)
    return total


def fit_variances(
    model: VehicleModel, measurements: np.ndarray, positions: np.ndarray | None = None
) -> VarianceFit:
    """Fit ``q`` (and ``r``, unless the true ``positions`` are given) to ``(steps, vehicles)`` measurements.

    Vehicles not measured every step (a gap, one that left) are left out.
    """
    complete = ~np.isnan(measurements).any(axis=0)
    y = measurements[:, complete]
    samples = y.shape[0] * y.shape[1]
    if positions is not None:
        residuals = y - positions[:, complete]
        r = float(np.mean(residuals**2))
        spread = 1.96 * math.sqrt(2 / samples)  # of r's estimate, relative (chi-square)
        r_interval = (r * (1 - spread), r * (1 + spread))

        def nll(theta):
            return -innovation_log_likelihood(model, y, math.exp(theta[0]), r)

        start = [math.log(0.1)]
    else:

        def nll(theta):
            return -innovation_log_likelihood(model, y, math.exp(theta[0]), math.exp(theta[1]))

        start = [math.log(0.1), math.log(float(np.var(np.diff(y, axis=0))) / 2)]
    best = scipy.optimize.minimize(nll, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6})
    spread = 1.96 * np.sqrt(np.diag(np.linalg.inv(_hessian(nll, best.x))))
    q = math.exp(best.x[0])
    q_interval = (math.exp(best.x[0] - spread[0]), math.exp(best.x[0] + spread[0]))
    if positions is None:
        r = math.exp(best.x[1])
        r_interval = (math.exp(best.x[1] - spread[1]), math.exp(best.x[1] + spread[1]))
    return VarianceFit(q, q_interval, r, r_interval, positions is not None, -float(best.fun), samples)


def _hessian(f, x: np.ndarray, step: float = 1e-3) -> np.ndarray:
    """``f``'s second derivatives at ``x`` by central differences."""
    n = len(x)
    H = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            e_i, e_j = np.eye(n)[i] * step, np.eye(n)[j] * step
            H[i, j] = (f(x + e_i + e_j) - f(x + e_i - e_j) - f(x - e_i + e_j) + f(x - e_i - e_j)) / (
                4 * step**2
            )
    return H
