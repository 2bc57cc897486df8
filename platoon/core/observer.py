r"""The observer step of one vehicle: the only estimation code an agent runs.

Vehicle ``i`` combines its in-neighbours' previous estimates and their fresh
position measurements (the paper's eqs. (7)-(8)):

.. math::

    \hat x^{i,m}_{k|k-1} &= \sum_{j \in N(i)} w^m_{ij} A \hat x^{j,m}_{k-1|k-1}
        \quad \text{for every vehicle } m \text{ of the estimate} \\
    \hat x^i_{k|k}   &= \hat x^i_{k|k-1}
        + K_i \sum_{j \in N(i)} C_j^T (y^j_k - C_j \hat x^i_{k|k-1})

The paper's weights are the same for every ``m`` (``sum_j w_ij A_g xhat^j``);
designed weights may differ per ``m``: a vehicle trusts each neighbour most
about the vehicles that neighbour hears sooner.

The in-process reference simulation and every agent process call
:func:`observer_step`, so both compute the same numbers bit for bit. It applies
the step as one precomputed linear map (two small matrix products, the fast
path); :func:`predict_then_correct` is the same step written out equation by
equation, which the tests hold it to.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from platoon.core.model import VehicleModel, selection_rows

__all__ = [
    "LocalObserver",
    "normalise_weights",
    "observer_step",
    "predict_then_correct",
    "prediction_matrix",
    "step_matrices",
]


@dataclass(frozen=True)
class LocalObserver:
    """What one vehicle needs to run its observer on one topology.

    Parameters
    ----------
    vehicle : int
        This vehicle's id.
    vehicles : tuple of int
        Ids of the vehicles in the estimate, in state order (``N = 3 len(vehicles)``).
    in_neighbors : tuple of int
        In-neighbours, itself included, in summation order.
    weights : (m, n) array
        Consensus weights ``w^l_ij``: row per in-neighbour ``j``, column per vehicle ``l``
        of the estimate; non-negative, every column summing to 1.
    A_g : (N, N) array
        Platoon state matrix.
    K : (N, N) array
        This vehicle's gain block ``K_i``.
    """

    vehicle: int
    vehicles: tuple[int, ...]
    in_neighbors: tuple[int, ...]
    weights: np.ndarray
    A_g: np.ndarray
    K: np.ndarray

    @classmethod
    def build(
        cls,
        model: VehicleModel,
        vehicle: int,
        vehicles: Sequence[int],
        in_neighbors: Sequence[int],
        weights: Sequence[float] | np.ndarray,
        K: np.ndarray,
    ) -> LocalObserver:
        """Assemble a local observer, checking shapes and the weights' sum."""
        vehicles, in_neighbors = tuple(vehicles), tuple(in_neighbors)
        N = 3 * len(vehicles)
        weights = np.asarray(weights, dtype=float)
        K = np.asarray(K, dtype=float)
        if vehicle not in in_neighbors or not set(in_neighbors) <= set(vehicles):
            raise ValueError(f"in-neighbours {in_neighbors} must include {vehicle} and lie in {vehicles}")
        if weights.ndim == 1:  # the same weights about every vehicle
            weights = np.repeat(weights[:, None], len(vehicles), axis=1)
        if (
            weights.shape != (len(in_neighbors), len(vehicles))
            or np.any(weights < 0)
            or not np.allclose(weights.sum(axis=0), 1.0)
        ):
            raise ValueError(
                f"need non-negative weights for {len(in_neighbors)} in-neighbours (one row each, "
                f"or one column per vehicle of the estimate), each column summing to 1; got {weights}"
            )
        if K.shape != (N, N):
            raise ValueError(f"gain block must be {N}x{N}, got {K.shape}")
        return cls(vehicle, vehicles, in_neighbors, weights, model.A_g(len(vehicles)), K)

    @cached_property
    def H(self) -> np.ndarray:
        """(m, N) output rows ``C_j`` of the in-neighbours, in summation order."""
        return selection_rows([self.vehicles.index(j) for j in self.in_neighbors], len(self.vehicles))

    @cached_property
    def position_predictor(self) -> np.ndarray:
        """(m, m N) ``H P``: the in-neighbours' positions this vehicle predicts from the stacked
        estimates, before the innovation (what the monitor tests their measurements against)."""
        return self.H @ prediction_matrix(self, self.weights)

    @cached_property
    def full_step_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``(F, G)`` of a step in which every in-neighbour was heard (:func:`step_matrices`)."""
        return step_matrices(self, self.weights, self.H)


def step_matrices(local: LocalObserver, weights: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""The observer step as one linear map: ``xhat^i_{k|k} = F vec(xhat_in) + G y_in``.

    With ``P`` the prediction ``sum_j w^l_ij A xhat^{j,l}`` written as an
    ``(N, m N)`` matrix on the stacked estimates,

    .. math::

        F = (I - K H^T H) P = P - G (H P), \qquad G = K H^T.

    ``F`` is formed the second way: ``H P`` is only ``m`` rows, so the products take ``N / 2m``
    times fewer operations than the first way's ``(N, N)`` one (16 at 32 vehicles; 0.12 ms
    against 0.54 in all). A step with a neighbour missing forms them anew, and so does the
    first step on a new network.

    Parameters
    ----------
    local : LocalObserver
        The vehicle's weights and gain block.
    weights : (m, n) array
        Consensus weights to use (``local.weights``, or renormalised ones).
    H : (m, N) array
        Output rows of the in-neighbours (rows of missing ones zeroed).

    Returns
    -------
    F : (N, m N) array
    G : (N, m) array
    """
    P = prediction_matrix(local, weights)
    G = local.K @ H.T
    return P - G @ (H @ P), G


def prediction_matrix(local: LocalObserver, weights: np.ndarray) -> np.ndarray:
    """(N, m N) consensus prediction ``xhat^i_{k|k-1} = P vec(xhat_in)`` for ``(m, n)`` ``weights``."""
    # Row (l, s) of P's block j is w^l_ij times row (l, s) of A_g: A_g is block diagonal.
    return np.hstack([np.repeat(weights[j], 3)[:, None] * local.A_g for j in range(len(weights))])


def observer_step(
    local: LocalObserver,
    xhat_in: np.ndarray,
    y_in: np.ndarray,
    arrived: np.ndarray | None = None,
    trusted: np.ndarray | None = None,
) -> np.ndarray:
    """One sample of vehicle ``i``'s distributed observer.

    Parameters
    ----------
    local : LocalObserver
        The vehicle's weights and gain block.
    xhat_in : (m, N) array
        Previous estimates ``xhat^j_{k-1|k-1}`` of the in-neighbours, in
        ``local.in_neighbors`` order (rows of missing neighbours are ignored).
    y_in : (m,) array
        Position measurements ``y^j_k`` of the in-neighbours, same order.
    arrived : (m,) bool array, optional
        Which in-neighbours were heard this step (default: all). The vehicle's
        own row must be present. Missing ones drop out of both sums and the
        consensus weights are renormalised over those that arrived.
    trusted : (m, n) bool array, optional
        Which in-neighbour's estimate of which vehicle enters that vehicle's
        consensus (default: all). An estimate that is only a guess (a vehicle
        back after a partition, placed in formation) is left out of that
        vehicle's sum ``sum_j w^l_ij A xhat^{j,l}``, whose weights are
        renormalised over the rest, the own row included; with none left the
        own estimate is used.

    Returns
    -------
    (N,) array
        The new estimate ``xhat^i_{k|k}``, computed as ``F vec(xhat_in) + G y_in``
        (:func:`step_matrices`; the matrices of a full step are computed once).
    """
    if arrived is None and trusted is None:
        F, G = local.full_step_matrices
        return F @ xhat_in.reshape(-1) + G @ y_in
    m, n = len(local.in_neighbors), len(local.vehicles)
    heard = np.ones(m, dtype=bool) if arrived is None else np.asarray(arrived, dtype=bool)
    own = local.in_neighbors.index(local.vehicle)
    if not heard[own]:
        raise ValueError("a vehicle always has its own estimate and measurement")
    used = heard[:, None] & (np.ones((m, n), dtype=bool) if trusted is None else trusted)
    weights = normalise_weights(np.where(used, local.weights, 0.0), own)
    F, G = step_matrices(local, weights, local.H * heard[:, None])
    kept = used.copy()
    kept[own] = True  # the fallback of a vehicle with no estimate of it left
    xhat_in = np.where(np.repeat(kept, 3, axis=1), xhat_in, 0.0)  # what is left out may be NaN
    y_in = np.where(heard, y_in, 0.0)
    return F @ xhat_in.reshape(-1) + G @ y_in


def predict_then_correct(
    local: LocalObserver,
    xhat_in: np.ndarray,
    y_in: np.ndarray,
    arrived: np.ndarray | None = None,
    trusted: np.ndarray | None = None,
) -> np.ndarray:
    r"""The observer step as the paper writes it: consensus prediction, then innovation.

    The readable twin of :func:`observer_step`, with the same parameters and
    result (equal to rounding): one line per equation, a loop per sum. Too slow
    for an agent's every sample; the tests hold the fast path to it.
    """
    m, n = len(local.in_neighbors), len(local.vehicles)
    heard = np.ones(m, dtype=bool) if arrived is None else np.asarray(arrived, dtype=bool)
    own = local.in_neighbors.index(local.vehicle)
    if not heard[own]:
        raise ValueError("a vehicle always has its own estimate and measurement")
    senders = [j for j in range(m) if heard[j]]
    used = heard[:, None] if trusted is None else heard[:, None] & trusted
    w = normalise_weights(np.where(used, local.weights, 0.0), own)  # w^l_ij over what is used
    x = np.asarray(xhat_in, dtype=float).reshape(m, n, 3)  # x[j, l] = xhat^{j,l}_{k-1|k-1}: (p, v, a)
    A = local.A_g[:3, :3]  # A_g = I_n kron A
    # xhat^{i,l}_{k|k-1} = A sum_j w^l_ij xhat^{j,l}_{k-1|k-1}, for every vehicle l of the estimate
    x_pred = np.concatenate([A @ sum(w[j, l] * x[j, l] for j in senders) for l in range(n)])
    C = local.H  # row j is C_j: picks in-neighbour j's position out of the platoon's state
    # z = sum_j C_j^T (y^j_k - C_j xhat^i_{k|k-1})
    z = sum(C[j] * (y_in[j] - C[j] @ x_pred) for j in senders)
    return x_pred + local.K @ z  # xhat^i_{k|k} = xhat^i_{k|k-1} + K_i z


def normalise_weights(weights: np.ndarray, own: int) -> np.ndarray:
    """Rescale each column of ``(m, n)`` weights to sum to 1 over what is left of it.

    A column left with no weight (all the neighbours it trusted are gone) falls
    back to the vehicle's own estimate, row ``own``.
    """
    total = weights.sum(axis=0)
    fallback = np.zeros_like(weights)
    fallback[own] = 1.0
    return np.where(total > 0, weights / np.where(total > 0, total, 1.0), fallback)
