r"""Error dynamics of the distributed observer and the centralized Kalman baseline.

Every vehicle ``i`` holds an estimate of the whole platoon state (``N = 3 n``
numbers); stacking the errors ``e^i = x - xhat^i`` of all vehicles gives the
``n N`` global error of the paper,

.. math::  e_k = (I - K D_C) M e_{k-1} + \eta_k ,

with ``K = blockdiag(K_1, ..., K_n)`` and ``D_C = blockdiag(H_i^T H_i)``, where
``H_i`` stacks the output rows ``C_j`` of the in-neighbours of ``i``. A gain
block only acts on the positions of the in-neighbours, so ``K_i = G_i H_i`` for
a reduced ``(N, |N(i)|)`` matrix ``G_i``; this module works with either form.

``M`` is the consensus: the paper's ``W kron A_g``, or, with per-target weights
``w[m, i, j]`` (how much vehicle ``i`` trusts neighbour ``j`` about vehicle
``m``), the block ``M_ij = diag_m(w[m, i, j]) kron A``.

Per-target decomposition. Vehicles move and sense independently, so when every
vehicle corrects its estimate of vehicle ``m`` only with ``m``'s own position
(``K_i`` separable: ``g[m, i] = K_i[3m:3m+3, 3m]`` and zeros elsewhere), the
global error splits into ``n`` independent systems of size ``3 n``, one per
target ``m`` (all vehicles' errors about ``m``):

.. math::  e^m_k = Z_m (W_m \otimes A) e^m_{k-1} + Z_m (1 \otimes B u^m_k) - g_m r^m_k,
           \qquad Z_m = I - blockdiag_i(g[m, i] C) .

Their spectral radii and covariances are those of the global system, at a cost
of ``n`` problems of size ``3 n`` instead of one of size ``3 n^2``.

Everything here is pure numpy/scipy: arrays in, arrays out.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import networkx as nx
import numpy as np
import scipy.linalg

from platoon.core.errors import PlatoonError
from platoon.core.graph import Network
from platoon.core.model import VehicleModel, selection_rows

__all__ = [
    "RHO_TOLERANCE",
    "CentralizedKalman",
    "ErrorModel",
    "FixedModeError",
    "information_limit_mse",
    "mse_by_state",
    "per_vehicle_filter",
    "spectral_radius",
]

#: Eigenvalues within this distance of the unit circle count as on it. The double
#: integrator makes ``W kron A_g`` report ``1 + 4.5e-9`` in floating point.
RHO_TOLERANCE = 1e-6


class FixedModeError(PlatoonError, ValueError):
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


def _unmoved_modes(open_loop: np.ndarray, draw_closed_loop, trials: int) -> np.ndarray:
    """Eigenvalues of ``open_loop`` on or outside the unit circle found again in ``trials`` draws."""
    candidates = np.linalg.eigvals(open_loop)
    candidates = candidates[np.abs(candidates) >= 1.0 - RHO_TOLERANCE]
    for _ in range(trials):
        moved = np.linalg.eigvals(draw_closed_loop())
        distance = np.abs(candidates[:, None] - moved[None, :]).min(axis=1)
        candidates = candidates[distance < 1e-6]
    return candidates


@dataclass(frozen=True)
class ErrorModel:
    """The distributed observer's error dynamics on one network.

    Parameters
    ----------
    model : VehicleModel
        Vehicle dynamics.
    network : Network
        Communication network; its vehicle order is the state order.
    weights : (n, n, n) array, optional
        Consensus weights ``w[m, i, j]``: the weight vehicle ``i`` gives in-neighbour
        ``j``'s estimate of vehicle ``m`` (slots in state order). Each ``w[m]`` is
        row-stochastic with the network's sparsity. Default: the network's
        averaging ``W`` for every target.
    """

    model: VehicleModel
    network: Network
    weights: np.ndarray | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.weights is None:
            return
        n = self.network.n
        w = np.asarray(self.weights, dtype=float)
        pattern = np.broadcast_to(self.network.W > 0, (n, n, n))
        if w.shape != (n, n, n):
            raise ValueError(f"consensus weights must be {n}x{n}x{n}, got {w.shape}")
        if np.any(w < 0) or np.any(w[~pattern] != 0) or not np.allclose(w.sum(axis=2), 1.0):
            raise ValueError("consensus weights must be non-negative, row-stochastic, on the links only")
        object.__setattr__(self, "weights", w)

    @property
    def N(self) -> int:
        """Size ``3 n`` of one platoon estimate."""
        return 3 * self.network.n

    @cached_property
    def consensus(self) -> np.ndarray:
        """(n, n, n) consensus weights ``w[m, i, j]`` (see the class parameters)."""
        n = self.network.n
        return self.weights if self.weights is not None else np.broadcast_to(self.network.W, (n, n, n))

    @property
    def consensus_dynamics(self) -> np.ndarray:
        """(n N, n N) matrix ``M``: the error dynamics with no innovation (``W kron A_g``)."""
        n = self.network.n
        blocks = np.einsum("mij,mp,ab->imajpb", self.consensus, np.eye(n), self.model.A)
        return blocks.reshape(n * self.N, n * self.N)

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
        """Spectral radius of :meth:`closed_loop` (per target if the gains are separable)."""
        g = self.target_gains(gains)
        if g is None:
            return spectral_radius(self.closed_loop(gains))
        return max(spectral_radius(self.target_closed_loop(m, g[m])) for m in range(self.network.n))

    def target_gains(self, gains: Sequence[np.ndarray]) -> np.ndarray | None:
        """(n, n, 3) gains ``g[m, i]`` of separable full blocks ``K_i``; None if some block mixes vehicles."""
        n = self.network.n
        slots = np.arange(n)
        g = np.empty((n, n, 3))
        for i, K in enumerate(gains):
            blocks = np.asarray(K).reshape(n, 3, n, 3)
            g[:, i] = blocks[slots, :, slots, 0]
            separable = np.zeros_like(blocks)
            separable[slots, :, slots, 0] = g[:, i]
            if not np.array_equal(separable, blocks):
                return None
        return g

    def separable_gains(self, g: np.ndarray) -> list[np.ndarray]:
        """Full blocks ``K_i`` from per-target gains ``g[m, i]`` (inverse of :meth:`target_gains`)."""
        n = self.network.n
        slots = np.arange(n)
        gains = []
        for i in range(n):
            blocks = np.zeros((n, 3, n, 3))
            blocks[slots, :, slots, 0] = g[:, i]
            gains.append(blocks.reshape(self.N, self.N))
        return gains

    def target_closed_loop(self, m: int, g_m: np.ndarray) -> np.ndarray:
        """(3n, 3n) error dynamics ``F_m = Z_m (W_m kron A)`` of all vehicles about target slot ``m``."""
        return self.correction(g_m) @ np.kron(self.consensus[m], self.model.A)

    def target_system(
        self,
        m: int,
        g_m: np.ndarray,
        input_variance: float,
        noise_variance: float,
        weights: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``Z_m``, ``M_m = W_m kron A`` and the noise covariance of target slot ``m``'s errors.

        ``e^m_k = Z_m M_m e^m_{k-1} + eta^m_k`` with ``E[eta eta^T] = Z Qbar Z^T + r g g^T``:
        ``Qbar = 1 1^T kron q B B^T`` (every vehicle's error about ``m`` sees ``m``'s
        input) and ``g = vec(g_m)`` (all that hear ``m`` share its sensor noise).
        ``weights`` is the ``(n, n)`` ``W_m`` to use instead of the model's own.
        """
        Z = self.correction(g_m)
        common = Z @ np.kron(np.ones((self.network.n, 1)), self.model.B)
        gain = g_m.reshape(-1, 1)
        Q = input_variance * common @ common.T + noise_variance * gain @ gain.T
        W_m = self.consensus[m] if weights is None else weights
        return Z, np.kron(W_m, self.model.A), Q

    def correction(self, g_m: np.ndarray) -> np.ndarray:
        """``Z_m = I - blockdiag_i(g[m, i] C)``."""
        n = self.network.n
        slots = np.arange(n)
        blocks = np.zeros((n, 3, n, 3))
        blocks[slots, :, slots, :] = g_m[:, :, None] * self.model.C[0]
        return np.eye(self.N) - blocks.reshape(self.N, self.N)

    def fixed_modes(self, seed: int = 0, trials: int = 3, separable: bool = False) -> np.ndarray:
        """Eigenvalues on or outside the unit circle that no block-diagonal gain moves.

        An eigenvalue of ``Ahat`` that stays put under several random block-diagonal
        gains (and at ``K = 0``) is a fixed mode of the decentralised structure. A
        rank test of ``(W kron A_g, D_C)`` misses them (it passes on a directed
        path, whose first vehicle never hears anyone), so this is the test to use.
        ``separable`` draws separable gains only, target by target (cheap for large
        platoons; it finds every fixed mode of the general structure, and those of
        the separable one besides).

        Returns
        -------
        array of complex
            The fixed modes with ``|lambda| >= 1 - RHO_TOLERANCE`` (empty if none).
        """
        rng = np.random.default_rng(seed)
        if separable:
            n = self.network.n
            hears = self.network.W > 0  # hears[i, m]: m is an in-neighbour of i
            return np.concatenate(
                [
                    _unmoved_modes(
                        self.target_closed_loop(m, np.zeros((n, 3))),
                        lambda m=m: self.target_closed_loop(
                            m, rng.normal(scale=0.5, size=(n, 3)) * hears[:, m, None]
                        ),
                        trials,
                    )
                    for m in range(n)
                ]
            )
        H = self.selections()
        return _unmoved_modes(
            self.consensus_dynamics,
            lambda: self.closed_loop(
                self.full_gains([rng.normal(scale=0.5, size=(self.N, h.shape[0])) for h in H])
            ),
            trials,
        )

    def require_no_fixed_modes(self, separable: bool = False, trials: int = 3) -> dict[str, object]:
        """Raise :class:`FixedModeError` if some unstable mode cannot be moved; else say what was checked.

        Returns
        -------
        dict
            ``{"gains": "separable" | "block-diagonal", "trials": trials, "unmoved": 0}``:
            the structure of the random gains drawn, how many draws, and how many
            modes on or outside the unit circle none of them moved.
        """
        modes = self.fixed_modes(trials=trials, separable=separable)
        kind = "separable" if separable else "block-diagonal"
        if modes.size:
            raise FixedModeError(
                f"{modes.size} error mode(s) at |lambda| = {np.abs(modes).max():.6f} do not move "
                f"under any {kind} gain: some vehicle never hears about some state"
            )
        return {"gains": kind, "trials": trials, "unmoved": int(modes.size)}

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

    def steady_state_variances(
        self, gains: Sequence[np.ndarray], input_variance: float, noise_variance: float
    ) -> np.ndarray:
        """(n, N) error variance of every entry of every vehicle's estimate (needs rho < 1).

        Separable gains take the per-target route, far cheaper for large platoons.
        """
        g = self.target_gains(gains)
        if g is None:
            return np.diag(self.steady_state_covariance(gains, input_variance, noise_variance)).reshape(
                self.network.n, self.N
            )
        n = self.network.n
        variances = np.empty((n, n, 3))  # [vehicle, target, state]
        for m in range(n):
            Z, M, Q = self.target_system(m, g[m], input_variance, noise_variance)
            F = Z @ M
            if spectral_radius(F) >= 1.0 - RHO_TOLERANCE:
                raise ValueError("the error dynamics are not Schur stable: no steady state")
            variances[:, m] = np.diag(scipy.linalg.solve_discrete_lyapunov(F, Q)).reshape(n, 3)
        return variances.reshape(n, self.N)

    def steady_state_mse(
        self, gains: Sequence[np.ndarray], input_variance: float, noise_variance: float
    ) -> np.ndarray:
        """(n, 4) predicted MSE per vehicle: ``p``, ``v``, ``a`` and all entries."""
        variances = self.steady_state_variances(gains, input_variance, noise_variance)
        return mse_by_state(variances, self.network.n)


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
        """One predict-update step: (3n,) estimate and (n,) measurements in, (3n,) out.

        A NaN measurement (one not heard: a gap in a log, a host cut off) adds
        no innovation, so that vehicle's states are predicted only: the
        vehicles are independent, so ``K`` is block diagonal and the others'
        updates are those of the full step.
        """
        x_pred = self.A @ xhat  # prediction
        innovation = y - self.C @ x_pred
        return x_pred + self.K @ np.where(np.isnan(innovation), 0.0, innovation)

    def steady_state_mse(self) -> np.ndarray:
        """(4,) MSE of ``p``, ``v``, ``a`` and all entries."""
        return mse_by_state(np.diag(self.P), self.C.shape[0])

    @property
    def rho(self) -> float:
        """Spectral radius of its error dynamics ``(I - K C) A``: how fast it forgets an error."""
        return spectral_radius((np.eye(len(self.A)) - self.K @ self.C) @ self.A)


@functools.lru_cache(maxsize=16)  # every cost evaluation of a design weighs by its P
def per_vehicle_filter(
    model: VehicleModel, input_variance: float, noise_variance: float
) -> CentralizedKalman:
    """One vehicle's steady-state Kalman filter (its arrays are shared: do not modify them).

    Vehicles move and sense independently, so the centralized filter of a
    platoon is ``n`` copies of it: its ``P`` is every vehicle's block.
    """
    return CentralizedKalman.design(model, 1, input_variance, noise_variance)


def information_limit_mse(
    model: VehicleModel,
    network: Network,
    input_variance: float,
    noise_variance: float,
    rounds: int = 1,
) -> np.ndarray:
    """(n, 4) best MSE any estimator can reach with ``rounds`` exchanges per sample: p, v, a, all.

    With one exchange per sample, vehicle ``i`` can know vehicle ``m``'s
    measurement of step ``k - d`` only, ``d = max(hops(m -> i) - 1, 0)``; with
    ``r`` exchanges, each passing on what the one before brought,
    ``d = max(ceil(hops(m -> i) / r) - 1, 0)``. As vehicles are independent,
    its best estimate of ``x^m_k`` is the per-vehicle Kalman filter's of step
    ``k - d`` predicted ``d`` steps ahead, with error covariance
    ``P_d = A P_{d-1} A^T + q B B^T`` from the filter's ``P_0``: a lower bound for
    every distributed observer on this network (the centralized filter is ``d = 0``).
    """
    n = network.n
    A, Q = model.A, model.process_covariance(1, input_variance)
    reversed_graph = network.digraph.reverse()
    predicted = [per_vehicle_filter(model, input_variance, noise_variance).P]
    variances = np.empty((n, n, 3))  # [vehicle, target, state]
    for row, vehicle in enumerate(network.vehicles):
        distance = nx.single_source_shortest_path_length(reversed_graph, vehicle)
        for m, target in enumerate(network.vehicles):
            delay = max(-(-distance[target] // rounds) - 1, 0)
            while len(predicted) <= delay:
                predicted.append(A @ predicted[-1] @ A.T + Q)
            variances[row, m] = np.diag(predicted[delay])
    return mse_by_state(variances.reshape(n, 3 * n), n)
