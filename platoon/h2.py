"""Block-diagonal gain that minimises the distributed observer's steady-state error.

With ``Z = I - K D_C``, ``F = Z M`` (``M = W kron A_g``) the error covariance solves

.. math::  P = F P F^T + Z \\bar Q Z^T + K \\bar R K^T ,

``Qbar = 1 1^T kron Q_g`` (every vehicle's error sees the same input) and
``Rbar = sigma^2 E E^T`` (neighbours share measurements). The objective is
``J = tr(Omega P)`` with ``Omega`` the inverse of the centralized Kalman filter's
error variance per entry, so every state counts by its ratio to the best
achievable (unweighted, the barely observable accelerations would swamp the
positions); with ``S = F^T S F + Omega`` (the adjoint Lyapunov equation) its
gradient in the full gain is

.. math::  \\nabla_K J = 2 S (K \\bar R - Z \\bar Q D_C - F P M^T D_C) ,

of which each vehicle's reduced block ``G_i`` (``K_i = G_i H_i``) takes
``[\\nabla_K J]_{ii} H_i^T``. L-BFGS-B runs on the stacked ``G_i`` from a
stabilising start.

A bound ``rho(Ahat) <= max_rho`` is kept by a barrier: the discounted
covariance ``P_a = (F / a) P_a (F / a)^T + Q`` with ``a = max_rho`` is finite only
while ``rho(F) < a``, so ``J + barrier * tr(P_a)`` cannot cross the bound.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from platoon.estimation import RHO_TOLERANCE, CentralizedKalman, ErrorModel, spectral_radius

__all__ = ["H2Result", "design_h2", "h2_cost", "local_kalman_gains"]

#: Weight of the discounted-covariance barrier that keeps rho below ``max_rho``.
BARRIER = 1e-3
_UNSTABLE = 1e12


@dataclass(frozen=True)
class H2Result:
    """Outcome of :func:`design_h2`: reduced gains, rho, ``tr(Omega P)``, iterations, seconds."""

    reduced_gains: list[np.ndarray]
    rho: float
    objective: float
    iterations: int
    seconds: float


@functools.lru_cache(maxsize=8)  # every cost evaluation of a design needs the same terms
def _noise_terms(error_model: ErrorModel, input_variance: float, noise_variance: float):
    """``D_C``, ``Qbar``, ``Rbar`` and ``M`` of the module docstring."""
    n = error_model.network.n
    H = error_model.selections()
    D = scipy.linalg.block_diag(*(h.T @ h for h in H))
    Q_g = error_model.model.process_covariance(n, input_variance)
    Qbar = np.kron(np.ones((n, n)), Q_g)
    E = np.vstack([h.T @ h @ error_model.model.C_g(n).T for h in H])
    Rbar = noise_variance * E @ E.T
    centralized = CentralizedKalman.design(error_model.model, n, input_variance, noise_variance)
    Omega = np.diag(np.tile(1.0 / np.diag(centralized.P), n))
    return D, Qbar, Rbar, error_model.consensus_dynamics, Omega


def _lyapunov_cost(K, D, Qbar, Rbar, M, Omega, scale: float):
    """``tr(Omega P)`` and its gradient in ``K`` for the error dynamics ``F / scale``."""
    size = K.shape[0]
    Z = np.eye(size) - K @ D
    F = Z @ M / scale
    if spectral_radius(F) >= 1.0 - RHO_TOLERANCE:
        return None
    Q = Z @ Qbar @ Z.T + K @ Rbar @ K.T
    P = scipy.linalg.solve_discrete_lyapunov(F, Q)
    S = scipy.linalg.solve_discrete_lyapunov(F.T, Omega)
    gradient = 2 * S @ (K @ Rbar - Z @ Qbar @ D - F @ P @ M.T @ D / scale)
    return float(np.sum(np.diag(Omega) * np.diag(P))), gradient


def h2_cost(
    error_model: ErrorModel,
    reduced: list[np.ndarray],
    input_variance: float,
    noise_variance: float,
    max_rho: float | None = None,
    discounted_only: bool = False,
) -> tuple[float, list[np.ndarray]]:
    """``tr(Omega P)`` (plus the barrier if ``max_rho``) and its gradient in each ``G_i``.

    ``discounted_only`` leaves out ``tr(P)``: minimising the discounted
    covariance alone pulls rho below ``max_rho`` (a start for the bounded design).
    Returns ``(inf, zeros)`` when the gains do not meet the stability (or rho) bound.
    """
    D, Qbar, Rbar, M, Omega = _noise_terms(error_model, input_variance, noise_variance)
    H = error_model.selections()
    K = scipy.linalg.block_diag(*error_model.full_gains(reduced))
    terms = [] if discounted_only else [_lyapunov_cost(K, D, Qbar, Rbar, M, Omega, 1.0)]
    if max_rho is not None:
        barrier = _lyapunov_cost(K, D, Qbar, Rbar, M, Omega, max_rho)
        terms.append(None if barrier is None else (BARRIER * barrier[0], BARRIER * barrier[1]))
    if any(term is None for term in terms):
        return np.inf, [np.zeros_like(G) for G in reduced]
    value = sum(term[0] for term in terms)
    gradient = sum(term[1] for term in terms)
    N = error_model.N
    blocks = [gradient[i * N : (i + 1) * N, i * N : (i + 1) * N] @ h.T for i, h in enumerate(H)]
    return value, blocks


def local_kalman_gains(
    error_model: ErrorModel, input_variance: float, noise_variance: float
) -> list[np.ndarray]:
    """Start gains: each vehicle applies one vehicle's steady-state Kalman gain to every position it hears."""
    model = error_model.model
    P = scipy.linalg.solve_discrete_are(
        model.A.T, model.C.T, input_variance * model.B @ model.B.T, np.array([[noise_variance]])
    )
    k = (P @ model.C.T / (model.C @ P @ model.C.T + noise_variance)).ravel()
    network = error_model.network
    reduced = []
    for vehicle in network.vehicles:
        senders = network.in_neighbors(vehicle)
        G = np.zeros((error_model.N, len(senders)))
        for column, j in enumerate(senders):
            slot = network.slot(j)
            G[3 * slot : 3 * slot + 3, column] = k
        reduced.append(G)
    return reduced


def design_h2(
    error_model: ErrorModel,
    input_variance: float,
    noise_variance: float,
    start: list[np.ndarray] | None = None,
    max_rho: float | None = None,
    max_iterations: int = 500,
) -> H2Result:
    """Minimise ``tr(Omega P)`` over block-diagonal gains (L-BFGS-B, exact gradient).

    Parameters
    ----------
    error_model : ErrorModel
        Model and network.
    input_variance, noise_variance : float
        Noise of the plant and the sensors.
    start : list of (N, |N(i)|) arrays, optional
        Stabilising start (meeting ``max_rho`` if given); default :func:`local_kalman_gains`.
    max_rho : float, optional
        Keep ``rho(Ahat) < max_rho`` by the discounted-covariance barrier.

    Raises
    ------
    ValueError
        The start is not stabilising (or violates ``max_rho``).
    """
    began = time.perf_counter()
    start = start if start is not None else local_kalman_gains(error_model, input_variance, noise_variance)
    shapes = [G.shape for G in start]
    sizes = np.cumsum([0] + [G.size for G in start])

    def unpack(x: np.ndarray) -> list[np.ndarray]:
        return [x[sizes[i] : sizes[i + 1]].reshape(shape) for i, shape in enumerate(shapes)]

    def minimise(
        x: np.ndarray, bound: float | None, discounted_only: bool = False, iterations=max_iterations
    ):
        def cost(x: np.ndarray) -> tuple[float, np.ndarray]:
            value, blocks = h2_cost(
                error_model, unpack(x), input_variance, noise_variance, bound, discounted_only
            )
            if not np.isfinite(value):
                return _UNSTABLE, np.zeros_like(x)
            return value, np.concatenate([b.ravel() for b in blocks])

        if cost(x)[0] >= _UNSTABLE:
            raise ValueError(
                "the start gains are not stabilising" + (f" below rho {bound:.3f}" if bound else "")
            )
        return scipy.optimize.minimize(
            cost, x, jac=True, method="L-BFGS-B", options={"maxiter": iterations, "gtol": 1e-10}
        )

    x = np.concatenate([G.ravel() for G in start])
    iterations = 0
    if max_rho is not None:
        # Homotopy: minimise the covariance discounted just above the current rho, which pulls
        # rho down, until the start meets the bound.
        for _ in range(50):
            rho = error_model.rho(error_model.full_gains(unpack(x)))
            if rho < max_rho - 1e-3:
                break
            step = minimise(x, rho + 0.01, discounted_only=True, iterations=50)
            x, iterations = step.x, iterations + step.nit
        else:
            raise ValueError(f"could not bring rho below {max_rho} (reached {rho:.3f})")
    result = minimise(x, max_rho)
    iterations += result.nit
    gains = unpack(result.x)
    rho = error_model.rho(error_model.full_gains(gains))
    objective = h2_cost(error_model, gains, input_variance, noise_variance)[0]
    return H2Result(gains, rho, objective, int(iterations), time.perf_counter() - began)
