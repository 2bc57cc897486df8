r"""The information consensus filter (ICF): the published peer our observer is compared with.

Kamal, Farrell and Roy-Chowdhury, "Information Weighted Consensus Filters and
Their Application in Distributed Camera Networks", IEEE TAC 58(12), 2013,
Algorithm 2, with ``K`` consensus rounds per sample. Every node ``i`` of ``N_C``
holds a prior estimate ``x^-_i`` of the whole state and its information matrix
``J^-_i``; with its own measurement's information ``U_i = H_i^T R_i^{-1} H_i``
and ``u_i = H_i^T R_i^{-1} z_i``:

.. math::

    V^0_i &= J^-_i / N_C + U_i, \qquad v^0_i = J^-_i x^-_i / N_C + u_i \\
    V^k_i &= V^{k-1}_i + \epsilon \sum_{j \in N(i)} (V^{k-1}_j - V^{k-1}_i)
        \quad \text{(the same for } v\text{)}, \qquad k = 1..K \\
    x^+_i &= (V^K_i)^{-1} v^K_i, \qquad J^+_i = N_C V^K_i \\
    x^-_i &\leftarrow \Phi x^+_i, \qquad J^-_i \leftarrow (\Phi (J^+_i)^{-1} \Phi^T + Q)^{-1}

On a platoon a node is a vehicle, its measurement its own position, ``Phi`` is
``A_g``, and ``N(i)`` its in-neighbours: with ``K = 1`` a vehicle hears each
neighbour once per sample, the information pattern of our observer (which
sends an estimate and a measurement where the ICF sends ``v`` and ``V``). On a
complete graph with ``epsilon = 1 / N_C`` one round is the exact average, and
the ICF is the centralized Kalman filter in information form.

Everything here is pure numpy: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from platoon.core.config import Config
from platoon.core.estimation import CentralizedKalman
from platoon.core.graph import Network
from platoon.core.model import VehicleModel
from platoon.core.plant import make_plant, planned_formation

__all__ = ["RATE_FRACTIONS", "ConsensusFilter", "icf_position_mse", "tune_consensus_rate"]

#: Consensus rates tried by :func:`tune_consensus_rate`, as fractions of ``1 / max in-degree``.
RATE_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)


@dataclass(frozen=True)
class ConsensusFilter:
    """The ICF of one platoon on one network (see the module's equations).

    Parameters
    ----------
    model : VehicleModel
        Vehicle dynamics; ``Phi = A_g``.
    network : Network
        Who hears whom; its vehicle order is the state order.
    input_variance, noise_variance : float
        Variance of each vehicle's input and of its position measurement.
    epsilon : float
        Consensus rate, in ``(0, 1 / max in-degree]`` so that a round is an
        average (non-negative weights).
    rounds : int
        Consensus rounds ``K`` per sample.
    """

    model: VehicleModel
    network: Network
    input_variance: float
    noise_variance: float
    epsilon: float
    rounds: int = 1

    def __post_init__(self) -> None:
        degree = max(len(self.network.in_neighbors(v)) - 1 for v in self.network.vehicles)
        if not 0 < self.epsilon <= 1 / degree:
            raise ValueError(f"epsilon must be in (0, 1/{degree}] on this network, got {self.epsilon}")
        if self.rounds < 1:
            raise ValueError(f"rounds must be at least 1, got {self.rounds}")

    @cached_property  # used at every sample
    def consensus(self) -> np.ndarray:
        """(n, n) matrix ``I - epsilon L`` of one round: ``V^k = consensus @ V^{k-1}`` over nodes."""
        adjacency = (self.network.W > 0) & ~np.eye(self.network.n, dtype=bool)
        L = np.diag(adjacency.sum(axis=1)) - adjacency  # in-degree Laplacian
        return np.eye(self.network.n) - self.epsilon * L

    @cached_property  # used at every sample
    def Phi(self) -> np.ndarray:
        """(N, N) transition ``A_g`` of the whole platoon."""
        return self.model.A_g(self.network.n)

    def start(self, x0: np.ndarray, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every node's prior: (n, N) estimates ``x0`` and (n, N, N) information ``P0^{-1}``."""
        n = self.network.n
        return np.tile(x0, (n, 1)), np.tile(np.linalg.inv(P0), (n, 1, 1))

    def information(self, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The data-free half of a sample: the combined information and the next prior's.

        Parameters
        ----------
        J : (n, N, N) array
            Every node's prior information matrix ``J^-_i``.

        Returns
        -------
        V : (n, N, N) array
            ``V^K_i`` after the consensus rounds.
        J_prior : (n, N, N) array
            The priors' information of the next sample.
        """
        n = self.network.n
        own = 3 * np.arange(n)  # node i measures entry 3 i, its own position
        V = J / n  # V^0_i = J^-_i / N_C + U_i
        V[np.arange(n), own, own] += 1 / self.noise_variance
        for _ in range(self.rounds):  # V^k = V^{k-1} + epsilon sum_j (V^{k-1}_j - V^{k-1}_i)
            V = np.tensordot(self.consensus, V, axes=(1, 0))
        P_prior = self.Phi @ np.linalg.inv(n * V) @ self.Phi.T
        P_prior += self.model.process_covariance(n, self.input_variance)
        # J^-_i = (Phi (J^+_i)^{-1} Phi^T + Q)^{-1} with J^+_i = N_C V^K_i
        return V, np.linalg.inv((P_prior + P_prior.transpose(0, 2, 1)) / 2)

    def estimate(
        self, x: np.ndarray, J: np.ndarray, V_inverse: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The data half of a sample: (n, N) priors ``x``, their ``J``, ``(V^K)^{-1}`` and (n,) ``z`` in.

        Returns the (n, N) a-posteriori estimates ``x^+_i`` and the next priors ``Phi x^+_i``.
        """
        n = self.network.n
        v = np.einsum("iab,ib->ia", J, x) / n  # v^0_i = J^-_i x^-_i / N_C + u_i
        v[np.arange(n), 3 * np.arange(n)] += z / self.noise_variance
        for _ in range(self.rounds):
            v = self.consensus @ v
        x_post = np.einsum("iab,ib->ia", V_inverse, v)  # x^+_i = (V^K_i)^{-1} v^K_i
        return x_post, x_post @ self.Phi.T

    def step(self, x: np.ndarray, J: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sample of Algorithm 2: (n, N) priors ``x``, (n, N, N) ``J`` and (n,) positions ``z`` in.

        Returns the a-posteriori estimates and the next sample's ``x`` and ``J``.
        """
        V, J_prior = self.information(J)
        x_post, x_prior = self.estimate(x, J, np.linalg.inv(V), z)
        return x_post, x_prior, J_prior


def icf_position_mse(
    config: Config, network: Network, epsilon: float, steps: int, seed: int, steady_from: int
) -> float:
    """Position MSE of the ICF (one round) over the centralized filter's, on the plant of ``config``.

    The mean over every node's estimate of every vehicle's position and over
    samples ``steady_from..steps``, over the same mean of the steady-state
    centralized Kalman filter on the same measurements (``seed``).
    """
    n = network.n
    model, q, r = config.model, config.inputs.variance, config.noise_variance
    icf = ConsensusFilter(model, network, q, r, epsilon)
    kalman = CentralizedKalman.design(model, n, q, r)
    prior = planned_formation(config)  # and the spread the plant draws the start from
    x, J = icf.start(prior, np.diag(np.tile(np.square(config.initial.std), n)))
    central = prior
    plant = make_plant(config, seed)
    icf_error = kalman_error = 0.0
    settled = False  # the information matrices do not depend on the data: once they settle,
    for k in range(1, steps + 1):  # the filter is linear and time invariant
        if not settled:
            V, J_next = icf.information(J)
            V_inverse = np.linalg.inv(V)
            settled = np.abs(J_next - J).max() <= 1e-12 * np.abs(J).max()
        z = plant.step()
        x_post, x = icf.estimate(x, J, V_inverse, z)
        J = J_next
        central = kalman.step(central, z)
        if k >= steady_from:
            truth = plant.x[0::3]
            icf_error += np.mean((x_post[:, 0::3] - truth) ** 2)
            kalman_error += np.mean((central[0::3] - truth) ** 2)
    return float(icf_error / kalman_error)


def tune_consensus_rate(
    config: Config, network: Network, steps: int, seed: int, steady_from: int
) -> tuple[float, float]:
    """The consensus rate of :data:`RATE_FRACTIONS` with the lowest :func:`icf_position_mse`.

    Every rate is tried on the same measurements. Returns ``(epsilon, ratio)``.
    """
    degree = max(len(network.in_neighbors(v)) - 1 for v in network.vehicles)
    tried = {
        fraction / degree: icf_position_mse(config, network, fraction / degree, steps, seed, steady_from)
        for fraction in RATE_FRACTIONS
    }
    epsilon = min(tried, key=tried.__getitem__)
    return epsilon, tried[epsilon]
