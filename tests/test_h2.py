"""The minimum-covariance design: exact gradients, the covariance it minimises, its limits, the rho bound."""

import json
import subprocess
import sys

import networkx as nx
import numpy as np
import pytest
import scipy.linalg

from platoon.core.estimation import CentralizedKalman, ErrorModel, information_limit_mse
from platoon.core.graph import Network, automorphisms, failure_scenarios
from platoon.core.h2 import design_h2, h2_cost, local_kalman_gains, routing_weights, warm_start
from platoon.core.model import VehicleModel
from platoon.core.survivable import ring_with_chords
from tests.conftest import PAPER

MODEL = VehicleModel(T=0.1, tau=0.5)
NETWORK = Network((1, 2, 3, 4), ((1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3), (4, 1), (1, 4), (1, 3)))
Q, R = 0.1, 0.04


def _ring(n: int) -> Network:
    return Network(tuple(range(1, n + 1)), tuple(tuple(link) for link in ring_with_chords(n)))


def _mse_ratio(error_model: ErrorModel, result) -> np.ndarray:
    designed = ErrorModel(error_model.model, error_model.network, result.weights)
    mse = designed.steady_state_mse(designed.full_gains(result.reduced_gains), Q, R).mean(axis=0)
    return mse[:3] / CentralizedKalman.design(MODEL, error_model.network.n, Q, R).steady_state_mse()[:3]


@pytest.mark.parametrize("max_rho", [None, 0.95])
def test_gradients_match_finite_differences(max_rho):
    rng = np.random.default_rng(3)
    n = 6
    network = _ring(n)
    weights = routing_weights(network, leak=0.3)  # well inside: no weight near zero
    error_model = ErrorModel(MODEL, network, weights)
    g = local_kalman_gains(error_model, Q, R) * rng.uniform(0.8, 1.2, size=(n, n, 3))
    _, gradient_g, gradient_w = h2_cost(error_model, g, Q, R, max_rho)
    h = 1e-6
    for _ in range(3):
        direction = rng.normal(size=g.shape)
        plus = h2_cost(error_model, g + h * direction, Q, R, max_rho)[0]
        minus = h2_cost(error_model, g - h * direction, Q, R, max_rho)[0]
        assert (plus - minus) / (2 * h) == pytest.approx(np.sum(gradient_g * direction), rel=1e-5)
        # Weights move along directions that keep every row stochastic and on the links.
        turn = rng.normal(size=weights.shape) * (network.W > 0)
        turn -= (network.W > 0) * turn.sum(axis=2, keepdims=True) / (network.W > 0).sum(axis=1)
        plus = h2_cost(ErrorModel(MODEL, network, weights + h * turn), g, Q, R, max_rho)[0]
        minus = h2_cost(ErrorModel(MODEL, network, weights - h * turn), g, Q, R, max_rho)[0]
        assert (plus - minus) / (2 * h) == pytest.approx(np.sum(gradient_w * turn), rel=1e-5)


def test_the_per_target_cost_is_the_full_error_covariance():
    """The n small systems give exactly the covariance of the paper's n N system."""
    network = _ring(5)
    error_model = ErrorModel(MODEL, network, routing_weights(network, leak=0.2))
    g = local_kalman_gains(error_model, Q, R)
    gains = error_model.separable_gains(g)
    np.testing.assert_array_equal(error_model.target_gains(gains), g)
    full = error_model.steady_state_covariance(gains, Q, R)  # dense: (n N)^2 Lyapunov
    np.testing.assert_allclose(
        error_model.steady_state_variances(gains, Q, R).ravel(), np.diag(full), rtol=1e-9
    )
    assert error_model.rho(gains) == pytest.approx(
        max(abs(np.linalg.eigvals(error_model.closed_loop(gains)))), abs=1e-9
    )
    centralized = np.tile(np.diag(CentralizedKalman.design(MODEL, 5, Q, R).P), 5)
    assert h2_cost(error_model, g, Q, R)[0] == pytest.approx(np.sum(np.diag(full) / centralized), rel=1e-9)


def test_the_separable_optimum_is_stationary_for_every_block_diagonal_gain():
    """Cross terms (vehicle m's states corrected with j's position) would not help at the optimum."""
    error_model = ErrorModel(MODEL, _ring(5))
    result = design_h2(error_model, Q, R, consensus="average")
    gains = error_model.full_gains(result.reduced_gains)
    centralized = np.tile(np.diag(CentralizedKalman.design(MODEL, 5, Q, R).P), 5)

    def cost(blocks):
        return np.sum(np.diag(error_model.steady_state_covariance(blocks, Q, R)) / centralized)

    H = error_model.selections()
    rng = np.random.default_rng(5)
    h = 1e-5
    for _ in range(3):
        # A random cross term: vehicle i's states of m corrected by the position of a j != m.
        i = int(rng.integers(5))
        senders = error_model.network.in_neighbors(i + 1)
        column = int(rng.integers(len(senders)))
        j = senders[column] - 1
        m = int(rng.choice([s for s in range(5) if s != j]))
        bump = np.zeros((error_model.N, H[i].shape[0]))
        bump[3 * m : 3 * m + 3, column] = rng.normal(size=3)
        plus = [K + (h * bump @ H[i] if row == i else 0) for row, K in enumerate(gains)]
        minus = [K - (h * bump @ H[i] if row == i else 0) for row, K in enumerate(gains)]
        assert abs(cost(plus) - cost(minus)) / (2 * h) < 1e-4 * cost(gains)


def test_h2_gains_come_close_to_the_centralized_filter():
    error_model = ErrorModel(MODEL, NETWORK)
    result = design_h2(error_model, Q, R, consensus="average")
    assert result.rho < 1
    assert _mse_ratio(error_model, result)[0] <= 1.15  # CCL is at 2-3.5x here
    start = h2_cost(error_model, local_kalman_gains(error_model, Q, R), Q, R)[0]
    assert result.objective < start


@pytest.mark.parametrize("n", [6, 8, 12])
def test_per_target_weights_reach_the_information_limit(n):
    """No observer with one exchange per sample does better; averaging falls behind as n grows."""
    error_model = ErrorModel(MODEL, _ring(n))
    limit = information_limit_mse(MODEL, error_model.network, Q, R).mean(axis=0)[:3]
    centralized = CentralizedKalman.design(MODEL, n, Q, R).steady_state_mse()[:3]
    ratios = {
        c: _mse_ratio(error_model, design_h2(error_model, Q, R, consensus=c))
        for c in ("average", "shared", "per-target")
    }
    np.testing.assert_allclose(ratios["per-target"], limit / centralized, rtol=2e-3)
    assert np.all(ratios["shared"] <= ratios["average"] + 1e-9)
    assert ratios["average"][0] > 1.05 * ratios["per-target"][0]


def test_routing_weights_stabilise_large_platoons_where_averaging_does_not():
    """At 24 vehicles the local Kalman gains with averaging diverge; on the routing tree they cannot."""
    error_model = ErrorModel(MODEL, _ring(24))
    g = local_kalman_gains(error_model, Q, R)
    assert error_model.rho(error_model.separable_gains(g)) > 1 - 1e-6
    routed = ErrorModel(MODEL, error_model.network, routing_weights(error_model.network))
    assert routed.rho(routed.separable_gains(g)) < 0.9
    result = design_h2(error_model, Q, R)  # per target
    assert result.rho < 1 and np.isfinite(result.objective)


@pytest.mark.parametrize("consensus", ["average", "per-target"])
def test_the_rho_bound_is_kept(consensus):
    error_model = ErrorModel(MODEL, NETWORK)
    bounded = design_h2(error_model, Q, R, consensus=consensus, max_rho=0.76)
    assert bounded.rho <= 0.76
    assert _mse_ratio(error_model, bounded)[0] <= 1.5


@pytest.mark.parametrize(
    ("n", "consensus", "max_rho", "failure"),
    [
        (12, "per-target", None, "node-5"),
        (12, "per-target", None, "link-3-4"),
        (8, "per-target", 0.9, "node-2"),
        (8, "shared", None, "link-1-2"),
    ],
)
def test_a_failure_started_from_the_nominal_design_reaches_the_same_optimum(n, consensus, max_rho, failure):
    """From the nominal design on the survivors, and at 12 vehicles in fewer iterations (at 8 the
    routing tree already starts next to the optimum)."""
    network = _ring(n)
    nominal = design_h2(ErrorModel(MODEL, network), Q, R, consensus=consensus, max_rho=max_rho)
    scenario = next(s for s in failure_scenarios(network) if s.id == failure).network
    error_model = ErrorModel(MODEL, scenario)
    cold = design_h2(error_model, Q, R, consensus=consensus, max_rho=max_rho)
    designed = ErrorModel(MODEL, network, nominal.weights)
    g = designed.target_gains(designed.full_gains(nominal.reduced_gains))
    start = warm_start(g, nominal.weights, network, scenario)
    ErrorModel(MODEL, scenario, start[1])  # row-stochastic, on the scenario's links only
    warm = design_h2(error_model, Q, R, consensus=consensus, max_rho=max_rho, start=start)
    assert warm.objective <= cold.objective * 1.001, (warm.objective, cold.objective)
    if n >= 12:
        assert warm.iterations < cold.iterations, (warm.iterations, cold.iterations)
    if max_rho is not None:
        assert warm.rho <= max_rho


@pytest.mark.parametrize(("network", "designed"), [(NETWORK, 3), (_ring(8), 1)], ids=["paper", "ring-8"])
@pytest.mark.parametrize("max_rho", [None, 0.8])
def test_targets_that_a_symmetry_maps_onto_others_take_their_design_renamed(network, designed, max_rho):
    error_model = ErrorModel(MODEL, network)
    symmetries = automorphisms(network)  # the paper's: swapping vehicles 2 and 4; the ring's: rotations
    renamed = design_h2(error_model, Q, R, max_rho=max_rho, symmetries=symmetries)
    direct = design_h2(error_model, Q, R, max_rho=max_rho)
    designed_model = ErrorModel(MODEL, network, renamed.weights)
    g = designed_model.target_gains(designed_model.full_gains(renamed.reduced_gains))
    # Symmetric as the network is (a target a symmetry keeps in place only to the optimiser's precision).
    for sigma in symmetries:
        pi = np.array([network.slot(sigma[v]) for v in network.vehicles])
        np.testing.assert_allclose(g[np.ix_(pi, pi)], g, atol=1e-9)
        np.testing.assert_allclose(renamed.weights[np.ix_(pi, pi, pi)], renamed.weights, atol=1e-9)
    # Only the first target of each set was designed, and the design is as good as the direct one
    # to the optimiser's precision: either run may stop a little early (L-BFGS-B stops once an
    # iteration gains less than 1e-7 of the objective; on one machine the renamed design came out
    # 5e-6 above the direct one, the direct one 4e-4 above it with the bound on rho).
    assert renamed.iterations < direct.iterations * (designed + 0.5) / network.n
    assert renamed.objective <= direct.objective * (1 + 1e-5)
    if max_rho is not None:
        assert renamed.rho < max_rho


def test_unknown_consensus_is_refused():
    with pytest.raises(ValueError, match="consensus must be one of average, shared, per-target"):
        design_h2(ErrorModel(MODEL, NETWORK), Q, R, consensus="median")


@pytest.mark.slow
def test_platoon_design_h2_with_a_rho_bound_for_every_scenario(tmp_path):
    command = [
        sys.executable,
        "-m",
        "platoon.cli",
        "design",
        str(PAPER),
        "--method",
        "h2",
        "--max-rho",
        "0.8",
        "--out",
        str(tmp_path),
    ]
    done = subprocess.run(command, capture_output=True, text=True, check=False, timeout=600)
    assert done.returncode == 0, done.stderr
    design = json.loads((tmp_path / "design.json").read_text())
    assert len(design["scenarios"]) == 14
    for record in design["scenarios"]:
        assert record["method"] == "h2" and record["max_rho"] == 0.8
        assert record["consensus"] == "per-target"
        assert record["rho"] <= 0.8, record["id"]
        assert 1.0 <= record["mse_ratio"]["p"] < 5.0  # a tight bound costs accuracy on weak links


def _augmented_state_limit(model, network, q, r):
    """The information limit the long way: one Kalman filter per vehicle on delayed measurements."""
    n, N = network.n, 3 * network.n
    reversed_graph = network.digraph.reverse()
    A, Qg, C = model.A_g(n), model.process_covariance(n, q), model.C_g(n)
    rows = []
    for vehicle in network.vehicles:
        distance = nx.single_source_shortest_path_length(reversed_graph, vehicle)
        delays = [max(distance[m] - 1, 0) for m in network.vehicles]
        D = max(delays)
        size = N * (D + 1)
        A_z = np.zeros((size, size))
        A_z[:N, :N] = A
        A_z[N:, :-N] = np.eye(N * D)  # z_k = (x_k, ..., x_{k-D})
        Q_z = np.zeros((size, size))
        Q_z[:N, :N] = Qg
        H = np.zeros((n, size))
        for m, d in enumerate(delays):
            H[m, d * N : (d + 1) * N] = C[m]
        P_prior = scipy.linalg.solve_discrete_are(A_z.T, H.T, Q_z, r * np.eye(n))
        K = P_prior @ H.T @ np.linalg.inv(H @ P_prior @ H.T + r * np.eye(n))
        rows.append(np.diag((np.eye(size) - K @ H) @ P_prior)[:N])
    return np.array(rows)


def test_information_limit_lies_between_the_centralized_filter_and_every_distributed_gain():
    centralized = CentralizedKalman.design(MODEL, 4, Q, R).steady_state_mse()
    limit = information_limit_mse(MODEL, NETWORK, Q, R)
    assert limit[:, 0].mean() / centralized[0] == pytest.approx(1.12, abs=0.01)
    np.testing.assert_allclose(limit[2], centralized, rtol=1e-6)  # vehicle 3 hears everyone directly
    for network in (NETWORK, _ring(6)):
        reference = _augmented_state_limit(MODEL, network, Q, R)
        np.testing.assert_allclose(
            information_limit_mse(MODEL, network, Q, R)[:, :3],
            reference.reshape(network.n, network.n, 3).mean(axis=1),
            rtol=1e-6,
        )
    error_model = ErrorModel(MODEL, NETWORK)
    h2 = error_model.steady_state_mse(
        error_model.full_gains(design_h2(error_model, Q, R, consensus="average").reduced_gains), Q, R
    )
    assert np.all(h2[:, :3] >= limit[:, :3] * (1 - 1e-9))  # a lower bound, as it must be
