import random

import networkx as nx
import numpy as np
import pytest

from platoon.core.graph import Network, NetworkError, automorphisms, failure_scenarios, first_isomorphic
from platoon.core.survivable import circulant

PAPER_LINKS = ((1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3), (4, 1), (1, 4), (1, 3))
PAPER = Network((1, 2, 3, 4), PAPER_LINKS)


def test_weights_average_over_in_neighbours_with_self_loop():
    W = PAPER.W
    np.testing.assert_allclose(W.sum(axis=1), 1.0)
    # Vehicle 3 hears 2, 4, 1 and itself.
    np.testing.assert_allclose(W[2], [0.25, 0.25, 0.25, 0.25])
    # Vehicle 1 hears 2, 4 and itself.
    np.testing.assert_allclose(W[0], [1 / 3, 1 / 3, 0, 1 / 3])
    assert PAPER.in_neighbors(3) == (1, 2, 3, 4)
    assert PAPER.out_neighbors(1) == (2, 3, 4)


def test_paper_network_survives_every_single_failure():
    ids = [s.id for s in failure_scenarios(PAPER)]
    assert ids[0] == "nominal"
    assert len(ids) == 1 + len(PAPER_LINKS) + 4
    assert "link-1-3" in ids and "node-3" in ids


def test_removing_a_vehicle_drops_its_links_and_renormalises():
    reduced = PAPER.without_vehicle(3)
    assert reduced.vehicles == (1, 2, 4)
    assert all(3 not in link for link in reduced.links)
    np.testing.assert_allclose(reduced.W.sum(axis=1), 1.0)
    np.testing.assert_allclose(reduced.W[1], [0.5, 0.5, 0.0])  # vehicle 2 now hears only 1


@pytest.mark.parametrize(
    ("links", "strong", "node", "link"),
    [
        (((1, 2), (2, 3), (3, 1)), True, 1, 1),  # directed ring
        (((1, 2), (2, 1), (2, 3), (3, 2), (3, 1), (1, 3)), True, 2, 2),  # complete
        (((1, 2), (2, 3)), False, 0, 0),  # directed path
    ],
)
def test_connectivity_of_known_graphs(links, strong, node, link):
    network = Network((1, 2, 3), links)
    assert network.is_strongly_connected() is strong
    assert network.node_connectivity() == node
    assert network.link_connectivity() == link


def test_not_strongly_connected_names_unreachable_vehicles():
    path = Network((1, 2, 3), ((1, 2), (2, 3)))
    with pytest.raises(NetworkError, match=r"vehicle\(s\) 1 cannot be reached from vehicle 2"):
        path.require_strongly_connected()
    # A failure that disconnects is not a scenario.
    ring = Network((1, 2, 3), ((1, 2), (2, 3), (3, 1)))
    assert [s.id for s in failure_scenarios(ring)] == ["nominal"]


def test_strong_connectivity_and_reach_agree_with_networkx():
    """Our own search (a vehicle's process does without networkx) against networkx, on random digraphs."""
    rng = np.random.default_rng(7)
    verdicts = []
    for density in np.repeat([0.15, 0.3, 0.5], 60):
        n = int(rng.integers(2, 12))
        vehicles = tuple(int(v) for v in rng.permutation(np.arange(1, n + 1)))  # state order is not id order
        links = tuple((i, j) for i in vehicles for j in vehicles if i != j and rng.random() < density)
        network = Network(vehicles, links)
        graph = nx.DiGraph(links)
        graph.add_nodes_from(vehicles)
        verdicts.append(nx.is_strongly_connected(graph))
        assert network.is_strongly_connected() is verdicts[-1]
        missed = {v: set(vehicles) - nx.descendants(graph, v) - {v} for v in vehicles}
        first_gap = next(((v, missed[v]) for v in vehicles if missed[v]), None)
        ours = network.unreachable()
        assert (None if ours is None else (ours[0], set(ours[1]))) == first_gap
    assert 0.2 < np.mean(verdicts) < 0.8  # both kinds, often


@pytest.mark.parametrize(
    ("vehicles", "links", "message"),
    [
        ((1, 2), ((1, 3),), "not in"),
        ((1, 2), ((1, 1),), "self loop"),
        ((1, 2), ((1, 2), (1, 2)), "duplicate links"),
    ],
)
def test_bad_networks_are_refused(vehicles, links, message):
    with pytest.raises(NetworkError, match=message):
        Network(vehicles, links)


def test_the_paper_network_is_symmetric_under_swapping_vehicles_2_and_4_only():
    assert automorphisms(PAPER) == [{1: 1, 2: 2, 3: 3, 4: 4}, {1: 1, 2: 4, 3: 3, 4: 2}]


#: Each failure of the paper's network that is an earlier one with its vehicles renamed.
PAPER_RENAMED = {
    "link-3-4": ("link-3-2", {1: 1, 2: 4, 3: 3, 4: 2}),
    "link-4-3": ("link-2-3", {1: 1, 2: 4, 3: 3, 4: 2}),
    "link-4-1": ("link-2-1", {1: 1, 2: 4, 3: 3, 4: 2}),
    "link-1-4": ("link-1-2", {1: 1, 2: 4, 3: 3, 4: 2}),
    # Not a symmetry of the whole network: without vehicle 1 or 3 the others form the same star.
    "node-3": ("node-1", {2: 2, 3: 1, 4: 4}),
    "node-4": ("node-2", {1: 1, 3: 3, 4: 2}),
}


@pytest.mark.parametrize("symmetries", [automorphisms(PAPER), []], ids=["symmetries", "search-only"])
def test_the_paper_failures_that_are_earlier_ones_renamed(symmetries):
    scenarios = failure_scenarios(PAPER)
    firsts = first_isomorphic([s.network for s in scenarios], symmetries)
    renamed = {
        scenario.id: (scenarios[first].id, renaming)
        for index, (scenario, (first, renaming)) in enumerate(zip(scenarios, firsts, strict=True))
        if first != index
    }
    assert renamed == PAPER_RENAMED
    for scenario, (first, renaming) in zip(scenarios, firsts, strict=True):
        source = scenarios[first].network
        assert {(renaming[s], renaming[d]) for s, d in source.links} == set(scenario.network.links)


@pytest.mark.parametrize("seed", range(5))
def test_a_network_with_its_vehicles_shuffled_is_found_with_the_shuffle(seed):
    rng = random.Random(seed)
    # Links to the vehicles 1, 2 and 4 ahead and behind; one cut, and its vehicles shuffled.
    circle = Network(tuple(range(1, 9)), tuple(tuple(link) for link in circulant(8)))
    cut_from = rng.randint(1, 8)
    original = circle.without_link(cut_from, cut_from % 8 + 1)
    names = list(original.vehicles)
    rng.shuffle(names)
    shuffle = dict(zip(original.vehicles, names, strict=True))
    shuffled = Network(original.vehicles, tuple(sorted((shuffle[s], shuffle[d]) for s, d in original.links)))
    other_cut = circle.without_link(cut_from, (cut_from + 1) % 8 + 1)  # 2 ahead: not a renaming of it
    (_, _), (first, renaming), (last, _) = first_isomorphic([original, shuffled, other_cut])
    assert first == 0
    assert {(renaming[s], renaming[d]) for s, d in original.links} == set(shuffled.links)
    assert last == 2
