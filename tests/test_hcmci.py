"""HCMCI against its equations: a dense implementation of them, and the centralized filter."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from platoon.core.config import parse_config
from platoon.core.hcmci import simulate_hcmci
from platoon.core.netdesign import directed_circulant
from platoon.core.plant import Plant, planned_formation
from platoon.core.simulation import simulate_rounds
from tests.conftest import paper_data


def _config(n: int, links):
    return parse_config(
        paper_data(platoon={"vehicles": n}, network={"links": [list(link) for link in links]})
    )


def _by_the_book(config, network, steps: int, seed: int, L: int) -> np.ndarray:
    """The paper's algorithm with dense (3n, 3n) information matrices: (steps + 1, n, 3n) estimates."""
    n = network.n
    A = config.model.A_g(n)
    Q = config.model.process_covariance(n, config.inputs.variance)
    R = config.noise_variance
    W = network.W
    P0 = np.diag(np.tile(np.square(config.initial.std), n))
    x0 = planned_formation(config)
    Omega = [np.linalg.inv(A @ P0 @ A.T + Q) for _ in range(n)]  # the prior of step 1
    q = [Omega[i] @ A @ x0 for i in range(n)]
    plant = Plant(config, seed)
    estimates = [np.tile(x0, (n, 1))]
    for _ in range(steps):
        y = plant.step()
        H = [config.model.C_g(n)[i : i + 1] for i in range(n)]  # node i senses vehicle i
        dOmega = [H[i].T @ H[i] / R for i in range(n)]
        dq = [(H[i].T * y[i] / R).ravel() for i in range(n)]
        for _ in range(L):
            Omega, q, dOmega, dq = (
                [sum(W[i, j] * part[j] for j in range(n)) for i in range(n)]
                for part in (Omega, q, dOmega, dq)
            )
        posterior = [(Omega[i] + n * dOmega[i], q[i] + n * dq[i]) for i in range(n)]
        x = [np.linalg.solve(O, v) for O, v in posterior]
        estimates.append(np.array(x))
        P = [A @ np.linalg.inv(O) @ A.T + Q for O, _ in posterior]
        Omega = [np.linalg.inv(p) for p in P]
        q = [Omega[i] @ A @ x[i] for i in range(n)]
    return np.array(estimates)


@pytest.mark.parametrize("L", [1, 2])
def test_the_block_by_vehicle_filter_is_the_dense_one(L):
    network = directed_circulant(3, (1,))
    config = _config(3, network.links)
    run = simulate_hcmci(config, network, 30, seed=5, consensus_steps=L)
    np.testing.assert_allclose(
        run.estimates[0], _by_the_book(config, network, 30, 5, L), rtol=1e-9, atol=1e-9
    )


def test_on_a_complete_graph_one_step_is_the_centralized_filter():
    n = 4
    links = [(i, j) for i, j in itertools.permutations(range(1, n + 1), 2)]
    config = _config(n, links)
    hcmci = simulate_hcmci(config, config.network, 60, seed=2, consensus_steps=1)
    # With every vehicle one hop from every other, the relay filter is the centralized filter.
    centralized = simulate_rounds(config, config.network, 60, seed=2, rounds=1)
    np.testing.assert_allclose(hcmci.estimates, centralized.estimates, rtol=1e-9, atol=1e-9)
