"""Networks designed for the estimate: constraints kept, limits checked independently of the designer.

The connectivities are networkx's, the limits :func:`platoon.core.estimation.information_limit_mse`'s
(shortest paths by networkx, the per-vehicle filter predicted step by step): neither is the
designer's own bit masks or matrix powers.
"""

from __future__ import annotations

import subprocess
import sys

import networkx as nx
import numpy as np
import pytest

from platoon.core.config import load_config
from platoon.core.estimation import information_limit_mse, per_vehicle_filter
from platoon.core.gainbook import read_design, write_gain_book
from platoon.core.graph import Network
from platoon.core.model import VehicleModel
from platoon.core.netdesign import (
    NetworkDesignError,
    best_circulant,
    delay_costs,
    design_network,
    directed_circulant,
    information_limits,
    ring,
    zigzag_ring,
)

MODEL = VehicleModel(T=0.1, tau=0.5)
Q, R = 0.1, 0.04


def independent_limit(network: Network) -> np.ndarray:
    """(n,) every vehicle's position-MSE limit over the centralized filter's, by estimation's route."""
    centralized = per_vehicle_filter(MODEL, Q, R).P[0, 0]
    return information_limit_mse(MODEL, network, Q, R)[:, 0] / centralized


def test_the_limit_is_the_information_limit_of_estimation():
    network = load_config("configs/paper.toml").network
    np.testing.assert_allclose(
        information_limits(network, MODEL, Q, R), independent_limit(network), rtol=1e-12
    )


def test_rounds_shorten_the_delay_to_ceil_h_over_r_minus_one():
    # On a directed ring of 7 the vehicle 6 hops upstream is 5 samples old with one exchange,
    # 2 with two (ceil(6/2) - 1) and none with six.
    costs = delay_costs(MODEL, Q, R, 7)
    directed_ring = directed_circulant(7, (1,))
    for rounds, delays in [(1, [0, 0, 1, 2, 3, 4, 5]), (2, [0, 0, 0, 1, 1, 2, 2]), (6, [0] * 7)]:
        expected = costs[delays].mean()
        np.testing.assert_allclose(information_limits(directed_ring, MODEL, Q, R, rounds), expected)


def _check_constraints(designed, vehicles, kappa, in_degree, reach):
    graph = designed.network.digraph
    assert set(graph.nodes) == set(range(1, vehicles + 1))
    assert all(degree == in_degree for _, degree in graph.in_degree())
    assert nx.node_connectivity(graph) >= kappa and nx.edge_connectivity(graph) >= kappa
    if reach is not None:
        assert all(abs(src - dst) <= reach for src, dst in graph.edges)
    np.testing.assert_allclose(designed.limits, independent_limit(designed.network), rtol=1e-9)


def _random_cases(count: int, seed: int) -> list[tuple[int, int, int, int | None]]:
    """(vehicles, kappa, in-degree, reach) drawn from a seeded generator: the reach feasible."""
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(count):
        vehicles = int(rng.integers(5, 15))
        kappa = int(rng.integers(1, 3))
        in_degree = kappa + int(rng.integers(0, 2))
        reach = None if rng.random() < 0.5 else 2 * -(-in_degree // 2) + int(rng.integers(0, 4))
        cases.append((vehicles, kappa, in_degree, reach))
    return cases


@pytest.mark.parametrize(("vehicles", "kappa", "in_degree", "reach"), _random_cases(8, seed=47))
def test_the_designer_keeps_in_degree_reach_and_both_connectivities(vehicles, kappa, in_degree, reach):
    designed = design_network(vehicles, kappa, in_degree, reach, evaluations=1500, seed=vehicles)
    _check_constraints(designed, vehicles, kappa, in_degree, reach)


def test_three_connected_networks_keep_their_connectivity():
    designed = design_network(9, 3, evaluations=500)
    _check_constraints(designed, 9, 3, 3, None)


@pytest.mark.parametrize("vehicles", [8, 12, 16])
def test_a_designed_network_beats_the_ring(vehicles):
    designed = design_network(vehicles, 2, evaluations=5000)
    assert independent_limit(designed.network).max() < independent_limit(ring(vehicles)).max()
    again = design_network(vehicles, 2, evaluations=5000)
    assert again.network == designed.network  # seeded: the same arguments, the same network


@pytest.mark.slow
def test_thirty_two_vehicles_two_in_links_two_connected_reach_the_target():
    designed = design_network(32, 2)
    _check_constraints(designed, 32, 2, 2, None)
    assert independent_limit(designed.network).max() <= 3.6
    assert nx.diameter(designed.network.digraph) <= 6


@pytest.mark.slow
def test_a_reach_of_eight_places_beats_the_zigzag_ring():
    designed = design_network(32, 2, reach=8)
    _check_constraints(designed, 32, 2, 2, 8)
    zigzag = zigzag_ring(32)
    assert max(abs(src - dst) for src, dst in zigzag.links) == 2
    assert independent_limit(designed.network).max() < independent_limit(zigzag).max() / 5


def test_the_best_circulant_of_two_in_links_at_32_is_one_and_six():
    network, limit = best_circulant(32, 2, 2)
    assert network == directed_circulant(32, (1, 6))
    assert limit == pytest.approx(independent_limit(network).max()) == pytest.approx(6.52, abs=0.01)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ((4, 4), "kappa must be in 1..3 for 4 vehicles"),
        ((4, 0), "kappa must be in 1..3"),
        ((8, 3, 2), "in-degree must be in 3..7"),
        ((8, 2, 2, 1), "reach must be at least 2 for 2 in-links"),
    ],
)
def test_impossible_constraints_are_refused(arguments, message):
    with pytest.raises(NetworkDesignError, match=message):
        design_network(*arguments)


def _platoon(*arguments: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "platoon.cli", *arguments], capture_output=True, text=True, check=False
    )


def test_the_written_config_designs_as_it_is_and_reaches_the_limit(tmp_path):
    out = tmp_path / "d8.toml"
    done = _platoon("network", "design", "--vehicles", "8", "--kappa", "2", "--reach", "3", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "the ring of 8: 1.926" in done.stdout
    config = load_config(out)  # from configs/paper.toml, whose own design is CCL's
    assert (config.design.method, config.design.consensus) == ("h2", "per-target")
    assert all(abs(src - dst) <= 3 for src, dst in config.links)
    write_gain_book(config, tmp_path / "gains", only=["nominal"])
    (nominal,) = read_design(tmp_path / "gains")["scenarios"]
    assert nominal["limit_ratio"]["p"] == pytest.approx(1.0, abs=1e-3)

    done = _platoon("network", "check", str(out))
    assert done.returncode == 0, done.stderr
    worst = independent_limit(config.network).max()
    assert f"information limit (position MSE over the centralized filter's, one exchange a sample): " \
        f"worst {worst:.3f}" in done.stdout  # fmt: skip
    assert "the ring of 8: 1.926" in done.stdout
