"""Error dynamics of the distributed observer and the centralized Kalman baseline.

Every vehicle ``i`` holds an estimate of the whole platoon state (``N = 3 n``
numbers); stacking the errors ``e^i = x - xhat^i`` of all vehicles gives the
``n N`` global error of the paper,

.. math::  e_k = (I - K D_C)(W \\otimes A_g) e_{k-1} + \\eta_k ,

with ``K = blockdiag(K_1, ..., K_n)`` and ``D_C = blockdiag(H_i^T H_i)``, where
``H_i`` stacks the output rows ``C_j`` of the in-neighbours of ``i``. A gain
block only acts on the positions of the in-neighbours, so ``K_i = G_i H_i`` for
a reduced ``(N, |N(i)|)`` matrix ``G_i``; this module works with either form.

Everything here is pure numpy/scipy: arrays in, arrays out.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import networkx as nx
import numpy as np
import scipy.linalg

from platoon.graph import Network
from platoon.model import VehicleModel, selection_rows

__all__ = [
    "RHO_TOLERANCE",
    "CentralizedKalman",
    "ErrorModel",
    "FixedModeError",
    "information_limit_mse",
    "mse_by_state",
    "spectral_radius",
]

#: Eigenvalues within this distance of the unit circle count as on it. The double
#: integrator makes ``W kron A_g`` report ``1 + 4.5e-9`` in floating point.
RHO_TOLERANCE = 1e-6


class FixedModeError(ValueError):
    """The network has modes on or outside the unit circle that no block-diagonal gain moves."""


def spectral_radius(M: np.ndarray) -> float:
    """Largest eigenvalue modulus of the square matrix ``M``."""
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def mse_by_state(covariance_diagonal: np.ndarray, n: int) -> np.ndarray:
    """Mean square error per state kind from per-entry error variances.

    Parameters
    ----------
    covariance_diagonal : (..., 3 n) array
        Error variance of every entry of one platoon estimate (the leading axes
        may index vehicles or time). NaN entries are left out of the means.
    n : int
        Number of vehicles in the estimate.

    Returns
    -------
    (..., 4) array
        Mean over vehicles of the ``p``, ``v`` and ``a`` variances, then the mean
        over all ``3 n`` entries.
    """
    with warnings.catch_warnings():  # NaN entries (states an estimate lacks) are left out
        warnings.simplefilter("ignore", RuntimeWarning)
        parts = np.nanmean(covariance_diagonal.reshape(*covariance_diagonal.shape[:-1], n, 3), axis=-2)
        total = np.nanmean(covariance_diagonal, axis=-1, keepdims=True)
    return np.concatenate([parts, total], axis=-1)


@dataclass(frozen=True)
class ErrorModel:
    """The distributed observer's error dynamics on one network.

    Parameters
    ----------
    model : VehicleModel
        Vehicle dynamics.
    network : Network
        Communication network; its vehicle order is the state order.
    """

    model: VehicleModel
    network: Network

    @property
    def N(self) -> int:
        """Size ``3 n`` of one platoon estimate."""
        return 3 * self.network.n

    @property
    def consensus_dynamics(self) -> np.ndarray:
        """(n N, n N) matrix ``W kron A_g``: the error dynamics with no innovation."""
        return np.kron(self.network.W, self.model.A_g(self.network.n))

    def selections(self) -> list[np.ndarray]:
        """Per vehicle, the ``(|N(i)|, N)`` matrix ``H_i`` of its in-neighbours' outputs."""
        net = self.network
        return [selection_rows([net.slot(j) for j in net.in_neighbors(i)], net.n) for i in net.vehicles]

    def full_gains(self, reduced: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Full ``(N, N)`` blocks ``K_i = G_i H_i`` from reduced ``(N, |N(i)|)`` gains."""
        return [G @ H for G, H in zip(reduced, self.selections(), strict=True)]

    def closed_loop(self, gains: Sequence[np.ndarray]) -> np.ndarray:
        """(n N, n N) error matrix ``Ahat = (I - K D_C)(W kron A_g)`` for full blocks ``K_i``."""
        K = scipy.linalg.block_diag(*gains)
        D_C = scipy.linalg.block_diag(*(H.T @ H for H in self.selections()))
        return (np.eye(K.shape[0]) - K @ D_C) @ self.consensus_dynamics

    def rho(self, gains: Sequence[np.ndarray]) -> float:
        """Spectral radius of :meth:`closed_loop`."""
        return spectral_radius(self.closed_loop(gains))

    def fixed_modes(self, seed: int = 0, trials: int = 3) -> np.ndarray:
        """Eigenvalues on or outside the unit circle that no block-diagonal gain moves.

        An eigenvalue of ``Ahat`` that stays put under several random block-diagonal
        gains (and at ``K = 0``) is a fixed mode of the decentralised structure. A
        rank test of ``(W kron A_g, D_C)`` misses them (it passes on a directed
        path, whose first vehicle never hears anyone), so this is the test to use.

        Returns
        -------
        array of complex
            The fixed modes with ``|lambda| >= 1 - RHO_TOLERANCE`` (empty if none).
        """
        rng = np.random.default_rng(seed)
        H = self.selections()
        candidates = np.linalg.eigvals(self.consensus_dynamics)
        candidates = candidates[np.abs(candidates) >= 1.0 - RHO_TOLERANCE]
        for _ in range(trials):
            reduced = [rng.normal(scale=0.5, size=(self.N, h.shape[0])) for h in H]
            moved = np.linalg.eigvals(self.closed_loop(self.full_gains(reduced)))
            distance = np.abs(candidates[:, None] - moved[None, :]).min(axis=1)
            candidates = candidates[distance < 1e-6]
        return candidates

    def require_no_fixed_modes(self) -> None:
        """Raise :class:`FixedModeError` if some unstable mode cannot be moved."""
        modes = self.fixed_modes()
        if modes.size:
            raise FixedModeError(
                f"{modes.size} error mode(s) at |lambda| = {np.abs(modes).max():.6f} do not move "
                "under any block-diagonal gain: some vehicle never hears about some state"
            )

    def noise_covariance(
        self, gains: Sequence[np.ndarray], input_variance: float, noise_variance: float
    ) -> np.ndarray:
        """(n N, n N) covariance of ``eta_k`` for full blocks ``K_i``.

        ``eta^i = (I - K_i D_i) B_g u - K_i H_i^T r``: the input ``u`` is common to
        all vehicles' errors and neighbours share measurement noise, so both
        terms couple the blocks.
        """
        n = self.network.n
        Q_g = self.model.process_covariance(n, input_variance)
        H = self.selections()
        I_minus_KD = [np.eye(self.N) - K @ h.T @ h for K, h in zip(gains, H, strict=True)]
        # Row i of the measurement term: K_i H_i^T (selection of in-neighbours) r.
        L = np.vstack([K @ h.T @ h @ self.model.C_g(n).T for K, h in zip(gains, H, strict=True)])
        process = np.block([[Fi @ Q_g @ Fj.T for Fj in I_minus_KD] for Fi in I_minus_KD])
        return process + noise_variance * L @ L.T

    def steady_state_covariance(
        self, gains: Sequence[np.ndarray], input_variance: float, noise_variance: float
    ) -> np.ndarray:
        """(n N, n N) error covariance ``P = Ahat P Ahat^T + E[eta eta^T]`` (needs rho < 1)."""
        F = self.closed_loop(gains)
        if spectral_radius(F) >= 1.0 - RHO_TOLERANCE:
            raise ValueError("the error dynamics are not Schur stable: no steady state")
        Q = self.noise_covariance(gains, input_variance, noise_variance)
        P = scipy.linalg.solve_discrete_lyapunov(F, Q)
        return (P + P.T) / 2

    def steady_state_mse(
        self, gains: Sequence[np.ndarray], input_variance: float, noise_variance: float
    ) -> np.ndarray:
        """(n, 4) predicted MSE per vehicle: ``p``, ``v``, ``a`` and all entries."""
        P = self.steady_state_covariance(gains, input_variance, noise_variance)
        return mse_by_state(np.diag(P).reshape(self.network.n, self.N), self.network.n)


@dataclass(frozen=True)
class CentralizedKalman:
    """Steady-state Kalman filter that sees every measurement of the platoon at once.

    ``xhat_k = xpred + K (y_k - C_g xpred)`` with ``xpred = A_g xhat_{k-1}``, the
    gain from the discrete algebraic Riccati equation. The baseline every
    distributed result is compared with.
    """

    A: np.ndarray
    C: np.ndarray
    K: np.ndarray
    P: np.ndarray

    @classmethod
    def design(
        cls, model: VehicleModel, n: int, input_variance: float, noise_variance: float
    ) -> CentralizedKalman:
        """Solve the Riccati equation for ``n`` vehicles; ``P`` is the a-posteriori covariance."""
        A, C = model.A_g(n), model.C_g(n)
        Q = model.process_covariance(n, input_variance)
        R = noise_variance * np.eye(n)
        P_prior = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
        K = P_prior @ C.T @ np.linalg.inv(C @ P_prior @ C.T + R)
        P = (np.eye(3 * n) - K @ C) @ P_prior
        return cls(A=A, C=C, K=K, P=(P + P.T) / 2)

    def step(self, xhat: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One predict-update step: (3n,) estimate and (n,) measurements in, (3n,) out."""
        x_pred = self.A @ xhat  # prediction
        return x_pred + self.K @ (y - self.C @ x_pred)  # innovation

    def steady_state_mse(self) -> np.ndarray:
        """(4,) MSE of ``p``, ``v``, ``a`` and all entries."""
        return mse_by_state(np.diag(self.P), self.C.shape[0])


def information_limit_mse(
    model: VehicleModel, network: Network, input_variance: float, noise_variance: float
) -> np.ndarray:
    """(n, 4) best MSE any estimator can reach with one exchange per sample: p, v, a, all.

    With one exchange per sample, vehicle ``i`` can know vehicle ``m``'s
    measurement of step ``k - d`` only, ``d = max(hops(m -> i) - 1, 0)``. Its best
    estimate is then the steady-state Kalman filter of the state augmented with
    its last ``D = max d`` values, measuring ``C_m x_{k - d_m}``: a lower bound for
    every distributed observer on this network (the centralized filter is ``d = 0``).
    """
    n, N = network.n, 3 * network.n
    hops = nx.single_source_shortest_path_length
    reversed_graph = network.digraph.reverse()
    A, Q = model.A_g(n), model.process_covariance(n, input_variance)
    C = model.C_g(n)
    mse = np.empty((n, 4))
    for row, vehicle in enumerate(network.vehicles):
        distance = hops(reversed_graph, vehicle)
        delays = [max(distance[m] - 1, 0) for m in network.vehicles]
        D = max(delays)
        size = N * (D + 1)
        # z_k = (x_k, x_{k-1}, ..., x_{k-D}): A on the newest block, the others shift down.
        A_z = np.zeros((size, size))
        A_z[:N, :N] = A
        A_z[N:, :-N] = np.eye(N * D)
        Q_z = np.zeros((size, size))
        Q_z[:N, :N] = Q
        H = np.zeros((n, size))
        for m, d in enumerate(delays):
            H[m, d * N : (d + 1) * N] = C[m]
        P_prior = scipy.linalg.solve_discrete_are(A_z.T, H.T, Q_z, noise_variance * np.eye(n))
        K = P_prior @ H.T @ np.linalg.inv(H @ P_prior @ H.T + noise_variance * np.eye(n))
        P = (np.eye(size) - K @ H) @ P_prior
        mse[row] = mse_by_state(np.diag(P)[:N], n)
    return mse
