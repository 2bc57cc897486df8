r"""Hybrid consensus on measurements and information (HCMCI): the peer with several rounds a sample.

Battistelli, Chisci, Mugnai, Farina and Graziano, "Consensus-Based Linear and Nonlinear
Filtering", IEEE TAC 60(5), 2015 (after Battistelli and Chisci, Automatica 50(3), 2014), with
``L`` consensus steps a sample. Every node ``i`` holds its prior in information form,
``(Omega_i, q_i) = (P_i^{-1}, P_i^{-1} x_i)``; its measurement brings
``delta Omega_i = H_i^T R_i^{-1} H_i`` and ``delta q_i = H_i^T R_i^{-1} y_i``. Per sample,

.. math::

    (\Omega, q, \delta\Omega, \delta q)^{l+1}_i &= \sum_{j \in N(i)} \pi_{ij}
        (\Omega, q, \delta\Omega, \delta q)^l_j, \qquad l = 0 .. L - 1 \\
    \Omega_{i,k|k} &= \Omega^L_i + \omega\, \delta\Omega^L_i, \qquad
        q_{i,k|k} = q^L_i + \omega\, \delta q^L_i \\
    \hat x_{i,k|k} &= \Omega_{i,k|k}^{-1} q_{i,k|k}, \qquad
        P_{i,k+1|k} = A \Omega_{i,k|k}^{-1} A^T + Q, \qquad
        (\Omega, q)_{i,k+1|k} = (P^{-1}_{i,k+1|k}, P^{-1}_{i,k+1|k} A \hat x_{i,k|k})

with the network's averaging weights ``pi_ij = 1 / |N(i)|`` over the in-neighbours (itself
included) and ``omega = n``, the paper's choice: on a complete graph one step averages exactly,
and HCMCI is the centralized filter. On a platoon a node is a vehicle and its measurement its
own position. Vehicles move and sense independently, so every information matrix stays block
diagonal over the vehicles (the consensus mixes blocks of the same vehicle only, and a
measurement adds to its own vehicle's block): each node keeps ``n`` blocks of 3 x 3, and a
message carries those blocks and vectors, not the ``(3n)^2`` numbers of a dense matrix.
"""

from __future__ import annotations

import numpy as np

from platoon.core.config import Config
from platoon.core.estimation import CentralizedKalman
from platoon.core.graph import Network
from platoon.core.model import state_indices
from platoon.core.plant import make_plant, planned_formation
from platoon.core.simulation import SimulationResult

__all__ = ["hcmci_message_numbers", "simulate_hcmci"]


def hcmci_message_numbers(n: int) -> int:
    """Numbers a node sends in one consensus step: ``Omega`` and ``delta Omega`` (6 of each
    symmetric 3 x 3 block, ``n`` blocks), ``q`` and ``delta q`` (3 a vehicle)."""
    return 2 * 6 * n + 2 * 3 * n


def simulate_hcmci(
    config: Config, network: Network, steps: int, seed: int, consensus_steps: int, runs: int = 1
) -> SimulationResult:
    """Run HCMCI with ``consensus_steps`` (``L``) steps a sample on ``network``, against the plant.

    Every node starts from the planned formation with the configured spread, as
    the other observers do. Parameters as :func:`platoon.core.simulation.simulate`'s.
    """
    vehicles = network.vehicles
    n = len(vehicles)
    A, C = config.model.A, config.model.C[0]
    Q = config.model.process_covariance(1, config.inputs.variance)
    r = config.noise_variance
    W = network.W  # pi_ij: row i averages over i's in-neighbours
    states = state_indices(vehicles)
    measured = np.array(vehicles) - 1
    prior = planned_formation(config)[states].reshape(n, 3)
    kalman = CentralizedKalman.design(config.model, n, config.inputs.variance, r)
    truth = np.empty((runs, steps + 1, 3 * n))
    estimates = np.empty((runs, steps + 1, n, 3 * n))
    central = np.empty((runs, steps + 1, 3 * n))
    own = np.arange(n)
    for run in range(runs):
        plant = make_plant(config, seed + run)
        truth[run, 0], central[run, 0] = plant.x[states], prior.ravel()
        estimates[run, 0] = prior.ravel()
        # [node, vehicle] blocks: every node's information about every vehicle, predicted from the
        # formation at step 0 to step 1.
        P_prior = np.tile(A @ np.diag(np.square(config.initial.std)) @ A.T + Q, (n, n, 1, 1))
        Omega = np.linalg.inv(P_prior)
        q = np.einsum("imab,mb->ima", Omega, prior @ A.T)
        for k in range(1, steps + 1):
            y = plant.step()[measured]
            truth[run, k] = plant.x[states]
            dOmega, dq = np.zeros_like(Omega), np.zeros_like(q)
            dOmega[own, own] = np.outer(C, C) / r  # node i measures vehicle i's position
            dq[own, own] = np.outer(y, C) / r
            for _ in range(consensus_steps):  # consensus on all four, with the same weights
                Omega, q, dOmega, dq = (
                    np.einsum("ij,j...->i...", W, part) for part in (Omega, q, dOmega, dq)
                )
            Omega_post, q_post = Omega + n * dOmega, q + n * dq
            P_post = np.linalg.inv(Omega_post)
            x_post = np.einsum("imab,imb->ima", P_post, q_post)
            estimates[run, k] = x_post.reshape(n, 3 * n)
            P_prior = A @ P_post @ A.T + Q
            Omega = np.linalg.inv(P_prior)
            q = np.einsum("imab,imb->ima", Omega, x_post @ A.T)
            central[run, k] = kalman.step(central[run, k - 1], y)
    return SimulationResult(vehicles, truth, estimates, central)
