r"""Vehicle and platoon models of the paper (third-order longitudinal dynamics).

Every vehicle ``i`` has the state ``x^i = (p^i, v^i, a^i)`` and, sampled with
interval ``T``, follows

.. math::  x^i_{k+1} = A x^i_k + B u^i_k,\qquad y^i_k = C x^i_k + r^i_k

with ``A = [[1, T, 0], [0, 1, T], [0, 0, 1 - T/tau]]``, ``B = [0, 0, 1/tau]^T``
and ``C = [1, 0, 0]``. The platoon stacks the vehicles in a fixed order, so the
global state has ``3 n`` entries and ``A_g = I_n kron A``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VehicleModel", "position_index", "selection_rows", "state_indices"]


@dataclass(frozen=True)
class VehicleModel:
    """Discrete-time model of one vehicle and of a homogeneous platoon.

    Parameters
    ----------
    T : float
        Sampling interval in seconds, > 0.
    tau : float
        Driveline time constant in seconds, > 0.
    """

    T: float
    tau: float

    @property
    def A(self) -> np.ndarray:
        """(3, 3) state matrix ``[[1, T, 0], [0, 1, T], [0, 0, 1 - T/tau]]``."""
        T, tau = self.T, self.tau
        return np.array([[1.0, T, 0.0], [0.0, 1.0, T], [0.0, 0.0, 1.0 - T / tau]])

    @property
    def B(self) -> np.ndarray:
        """(3, 1) input matrix ``[0, 0, 1/tau]^T``."""
        return np.array([[0.0], [0.0], [1.0 / self.tau]])

    @property
    def C(self) -> np.ndarray:
        """(1, 3) output matrix: each vehicle senses its own position."""
        return np.array([[1.0, 0.0, 0.0]])

    def A_g(self, n: int) -> np.ndarray:
        """(3n, 3n) platoon state matrix ``I_n kron A``."""
        return np.kron(np.eye(n), self.A)

    def B_g(self, n: int) -> np.ndarray:
        """(3n, n) platoon input matrix ``I_n kron B``."""
        return np.kron(np.eye(n), self.B)

    def C_g(self, n: int) -> np.ndarray:
        """(n, 3n) platoon output matrix; row ``m`` is ``C_m``, vehicle m's position."""
        return np.kron(np.eye(n), self.C)

    def process_covariance(self, n: int, input_variance: float) -> np.ndarray:
        """(3n, 3n) covariance ``q B_g B_g^T`` of the white input of every vehicle."""
        B_g = self.B_g(n)
        return input_variance * B_g @ B_g.T


def position_index(slot: int) -> int:
    """Index of the position of the vehicle in state slot ``slot`` (0-based)."""
    return 3 * slot


def selection_rows(slots: list[int] | tuple[int, ...], n: int) -> np.ndarray:
    """(m, 3n) matrix ``H`` whose rows are ``C_j`` for the vehicles in ``slots``.

    ``H x`` picks the positions of those vehicles out of a platoon state, in the
    given order; ``H^T H`` is the paper's ``sum_j C_j^T C_j``.
    """
    H = np.zeros((len(slots), 3 * n))
    for row, slot in enumerate(slots):
        H[row, position_index(slot)] = 1.0
    return H


def state_indices(vehicles: tuple[int, ...]) -> np.ndarray:
    """Indices of the states of ``vehicles`` (1-based ids) in the configured platoon's state."""
    return np.concatenate([np.arange(3 * (v - 1), 3 * v) for v in vehicles])
