"""Pure pieces of failure handling: scenario ids, surviving networks, estimate carry-over, loss models."""

import numpy as np
import pytest

from platoon.core.config import LinkLoss
from platoon.core.graph import Network, scenario_id, surviving_network
from platoon.core.model import VehicleModel
from platoon.core.observer import LocalObserver
from platoon.deploy.wire import Fault
from vehicle_agent.faults import LinkDropper
from vehicle_agent.topology import project_estimate, restrict_observer

PAPER = Network((1, 2, 3, 4), ((1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3), (4, 1), (1, 4), (1, 3)))


@pytest.mark.parametrize(
    ("dead", "down", "expected"),
    [
        ((), (), "nominal"),
        ((3,), (), "node-3"),
        ((), ((1, 3),), "link-1-3"),
        ((2, 1), ((4, 3),), "node-1+node-2+link-4-3"),
    ],
)
def test_scenario_ids_match_the_gain_book(dead, down, expected):
    assert scenario_id(dead, down) == expected


def test_surviving_network_drops_dead_vehicles_and_down_links():
    network = surviving_network(PAPER, {3}, {(1, 2), (2, 3)})  # (2, 3) went with vehicle 3
    assert network.vehicles == (1, 2, 4)
    assert (1, 2) not in network.links and all(3 not in link for link in network.links)


def test_projection_keeps_known_states_and_places_newcomers_in_formation():
    xhat = np.array([100.0, 20.0, 0.5, 75.0, 19.0, 0.1, 40.0, 18.0, 0.0])  # vehicles 1, 2, 4
    carried = project_estimate(xhat, (1, 2, 4), (1, 2, 3, 4), h=1.0, D=5.0)
    np.testing.assert_array_equal(carried[[0, 1, 2, 3, 4, 5, 9, 10, 11]], xhat)
    np.testing.assert_allclose(carried[6:9], [75.0 - (19.0 + 5.0), 19.0, 0.0])
    leaderless = project_estimate(xhat[3:], (2, 4), (1, 2, 4), h=1.0, D=5.0)
    np.testing.assert_allclose(leaderless[:3], [75.0 + 1 * (19.0 + 5.0), 19.0, 0.0])
    np.testing.assert_array_equal(project_estimate(xhat, (1, 2, 4), (2, 4), 1.0, 5.0), xhat[3:])


def test_restricting_an_observer_renormalises_over_what_is_heard():
    model = VehicleModel(0.1, 0.5)
    K = np.arange(144.0).reshape(12, 12)
    # Rows: in-neighbours 1, 2, 4; columns: the vehicles the weights are about.
    weights = [[0.5, 0.0, 0.2, 0.5], [0.25, 1.0, 0.4, 0.0], [0.25, 0.0, 0.4, 0.5]]
    local = LocalObserver.build(model, 1, (1, 2, 3, 4), (1, 2, 4), weights, K)
    stopgap = restrict_observer(local, (1, 2, 4), heard={1, 4})
    assert stopgap.vehicles == (1, 2, 4) and stopgap.in_neighbors == (1, 4)
    # About vehicle 2 it trusted only vehicle 2, now unheard: it falls back on its own estimate.
    np.testing.assert_allclose(stopgap.weights, [[2 / 3, 1.0, 0.5], [1 / 3, 0.0, 0.5]])
    keep = [0, 1, 2, 3, 4, 5, 9, 10, 11]
    np.testing.assert_array_equal(stopgap.K, K[np.ix_(keep, keep)])
    np.testing.assert_array_equal(stopgap.A_g, model.A_g(3))


def _drop_rate(dropper: LinkDropper, dst: int, n: int) -> tuple[float, float]:
    drops = np.array([dropper.drops(dst) for _ in range(n)])
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], drops.astype(int), [0]]))))[::2]
    return drops.mean(), runs.mean()


def test_bernoulli_loss_drops_at_its_rate_and_is_reproducible():
    dropper = LinkDropper(1, (LinkLoss(1, 2, 0.2),), seed=5)
    rate, burst = _drop_rate(dropper, 2, 20000)
    assert rate == pytest.approx(0.2, abs=0.01)
    assert burst == pytest.approx(1 / 0.8, rel=0.05)  # independent drops: geometric runs
    again = LinkDropper(1, (LinkLoss(1, 2, 0.2),), seed=5)
    first = LinkDropper(1, (LinkLoss(1, 2, 0.2),), seed=5)
    assert [again.drops(2) for _ in range(100)] == [first.drops(2) for _ in range(100)]
    assert not dropper.drops(3)  # other links are clean


def test_gilbert_elliott_loss_comes_in_bursts():
    dropper = LinkDropper(1, (LinkLoss(1, 2, 0.05, 0.25),), seed=9)
    rate, burst = _drop_rate(dropper, 2, 40000)
    assert rate == pytest.approx(0.05 / (0.05 + 0.25), abs=0.02)  # stationary share of the bad state
    assert burst == pytest.approx(1 / 0.25, rel=0.1)  # bad spells last 1 / p_bad on average


def test_faults_cut_restore_and_set_loss_only_for_their_sender():
    dropper = LinkDropper(2, (), seed=0)
    assert not dropper.apply(Fault("link-down", 1, 3))
    assert dropper.apply(Fault("link-down", 2, 3)) and dropper.drops(3)
    dropper.apply(Fault("link-up", 2, 3))
    assert not dropper.drops(3)
    dropper.apply(Fault("loss", 2, 1, p=1.0))
    assert dropper.drops(1)
