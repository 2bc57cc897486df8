"""The information consensus filter baseline, against its paper's equations and the centralized filter."""

import itertools

import numpy as np
import pytest

from platoon.core.config import load_config
from platoon.core.estimation import CentralizedKalman, information_limit_mse
from platoon.core.graph import Network
from platoon.core.icf import ConsensusFilter, icf_position_mse, tune_consensus_rate
from platoon.core.model import VehicleModel
from platoon.core.plant import Plant
from tests.conftest import PAPER

MODEL = VehicleModel(T=0.1, tau=0.5)
Q, R = 0.1, 0.04
PAPER_NETWORK = load_config(PAPER).network  # a directed ring with the chord 1 -> 3


def _paper_step(x, J, z, network, epsilon):
    """Algorithm 2 of Kamal et al. (one round), written out node by node with Python loops."""
    n = network.n
    V0, v0 = [], []
    for i in range(n):
        U, u = np.zeros((3 * n, 3 * n)), np.zeros(3 * n)
        U[3 * i, 3 * i], u[3 * i] = 1 / R, z[i] / R  # H_i^T R^-1 H_i, H_i^T R^-1 z_i
        V0.append(J[i] / n + U)
        v0.append(J[i] @ x[i] / n + u)
    A, Qg = MODEL.A_g(n), MODEL.process_covariance(n, Q)
    posts, priors, informations = [], [], []
    for i, vehicle in enumerate(network.vehicles):
        heard = [network.slot(j) for j in network.in_neighbors(vehicle) if j != vehicle]
        V = V0[i] + epsilon * sum(V0[j] - V0[i] for j in heard)
        v = v0[i] + epsilon * sum(v0[j] - v0[i] for j in heard)
        post = np.linalg.inv(V) @ v
        posts.append(post)
        priors.append(A @ post)
        informations.append(np.linalg.inv(A @ np.linalg.inv(n * V) @ A.T + Qg))
    return np.array(posts), np.array(priors), np.array(informations)


def test_one_step_is_the_papers_algorithm_on_a_directed_network():
    rng = np.random.default_rng(5)
    n = PAPER_NETWORK.n
    icf = ConsensusFilter(MODEL, PAPER_NETWORK, Q, R, epsilon=0.3)
    x = rng.normal(size=(n, 3 * n))
    J = np.array([np.linalg.inv(M @ M.T + np.eye(3 * n)) for M in rng.normal(size=(n, 3 * n, 3 * n))])
    z = rng.normal(size=n)
    for ours, papers in zip(icf.step(x, J, z), _paper_step(x, J, z, PAPER_NETWORK, 0.3), strict=True):
        np.testing.assert_allclose(ours, papers, rtol=1e-9, atol=1e-12)


def test_one_round_on_a_complete_graph_is_the_centralized_filter():
    n = 4
    complete = Network(tuple(range(1, n + 1)), tuple(itertools.permutations(range(1, n + 1), 2)))
    icf = ConsensusFilter(MODEL, complete, Q, R, epsilon=1 / n)
    kalman = CentralizedKalman.design(MODEL, n, Q, R)
    A_g = MODEL.A_g(n)
    P_prior = A_g @ kalman.P @ A_g.T + MODEL.process_covariance(n, Q)  # the filter's steady prior
    config = load_config(PAPER)
    plant = Plant(config, seed=11)
    central = np.zeros(3 * n)
    x, J = icf.start(A_g @ central, P_prior)
    for _ in range(50):
        z = plant.step()
        x_post, x, J = icf.step(x, J, z)
        central = kalman.step(central, z)
        np.testing.assert_allclose(x_post, np.tile(central, (n, 1)), atol=1e-8)


@pytest.mark.parametrize(
    ("epsilon", "rounds", "match"),
    [(0.0, 1, r"epsilon must be in \(0, 1/3\]"), (0.34, 1, r"epsilon must be in"), (0.3, 0, "rounds")],
)
def test_a_rate_that_is_no_average_is_refused(epsilon, rounds, match):
    with pytest.raises(ValueError, match=match):
        ConsensusFilter(MODEL, PAPER_NETWORK, Q, R, epsilon, rounds)


def test_on_the_papers_platoon_the_tuned_icf_is_near_but_not_below_the_information_limit():
    """The issue measured 1.145x the centralized filter here (20 runs); the limit is 1.116x."""
    config = load_config(PAPER)
    epsilon, ratio = tune_consensus_rate(config, config.network, steps=3000, seed=7, steady_from=500)
    limit = information_limit_mse(MODEL, config.network, Q, R)[:, 0].mean()
    limit_ratio = limit / CentralizedKalman.design(MODEL, 4, Q, R).steady_state_mse()[0]
    assert limit_ratio < ratio < 1.25 * limit_ratio
    assert epsilon <= 1 / 3  # vehicle 3 hears three neighbours
    # One rate too slow is worse: the tuning chose.
    assert icf_position_mse(config, config.network, 0.05, 3000, 7, 500) > ratio
