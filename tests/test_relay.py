"""Rounds within the sample: the relay filter against the Kalman filter's equations and the r-round limit."""

from __future__ import annotations

import numpy as np
import pytest

from platoon.core.config import parse_config
from platoon.core.estimation import information_limit_mse, per_vehicle_filter
from platoon.core.model import VehicleModel
from platoon.core.netdesign import directed_circulant
from platoon.core.plant import Plant
from platoon.core.relay import RelayFilter
from platoon.core.simulation import simulate_rounds
from tests.conftest import paper_data

MODEL = VehicleModel(T=0.1, tau=0.5)
Q, R = 0.1, 0.04


def _kalman_by_the_book(x, P, steps_ahead, y):
    """Predict ``steps_ahead`` samples one at a time, then update with ``y``: the textbook filter."""
    A, B, C = MODEL.A, MODEL.B, MODEL.C
    for _ in range(steps_ahead):
        x, P = A @ x, A @ P @ A.T + Q * B @ B.T
    S = C @ P @ C.T + R
    K = P @ C.T / S
    return x + (K * (y - C @ x)).ravel(), (np.eye(3) - K @ C) @ P


def test_a_heard_measurement_is_a_kalman_update_after_predicting_to_its_step():
    prior, std = np.array([10.0, 20.0, 0.5]), (3.0, 1.0, 1.0)
    filters = RelayFilter(MODEL, Q, R, (7,), prior, std)
    assert filters.hear([(7, 3, 71.5)]) == [(7, 3, 71.5)]
    estimate = filters.estimate(5)
    x, P = _kalman_by_the_book(prior, np.diag(np.square(std)), 3, 71.5)
    np.testing.assert_allclose(filters.x[0], x, rtol=1e-12)
    np.testing.assert_allclose(filters.P[0], P, rtol=1e-12)
    np.testing.assert_allclose(estimate, MODEL.A @ MODEL.A @ x, rtol=1e-12)  # predicted to step 5


def test_news_is_passed_on_once_and_old_news_not_at_all():
    filters = RelayFilter(MODEL, Q, R, (1, 2), np.zeros(6), (1.0, 1.0, 1.0))
    assert filters.hear([(2, 4, 1.0), (1, 4, 2.0), (2, 4, 1.0)]) == [(1, 4, 2.0), (2, 4, 1.0)]
    assert filters.hear([(2, 3, 5.0), (2, 4, 1.0), (9, 5, 0.0)]) == []  # older, a copy, a stranger
    assert filters.hear([(2, 5, 1.5)]) == [(2, 5, 1.5)]


def test_the_order_of_a_rounds_news_does_not_matter():
    # A round's messages come from several in-neighbours' threads in any order.
    news = [(1, 1, 0.3), (2, 2, -4.9), (1, 2, 0.8), (2, 1, -5.2)]
    estimates = []
    for order in (news, news[::-1]):
        filters = RelayFilter(MODEL, Q, R, (1, 2), np.array([0.0, 20, 0, -5, 20, 0]), (3.0, 1.0, 1.0))
        assert filters.hear(order) == sorted(news)
        estimates.append(filters.estimate(3))
    np.testing.assert_array_equal(*estimates)


def _config(n: int, links) -> object:
    return parse_config(
        paper_data(platoon={"vehicles": n}, network={"links": [list(link) for link in links]})
    )


def test_with_as_many_rounds_as_the_diameter_every_vehicle_runs_the_centralized_filter():
    config = _config(4, directed_circulant(4, (1,)).links)  # a directed ring: 3 hops at most
    run = simulate_rounds(config, config.network, 40, seed=3, rounds=3)
    for slot in range(1, 4):
        np.testing.assert_array_equal(run.estimates[0, :, slot], run.estimates[0, :, 0])
    # ... and that is every vehicle's own Kalman filter on all its measurements, sample by sample.
    plant = Plant(config, 3)
    prior = run.estimates[0, 0, 0].reshape(4, 3)
    x, P = prior.copy(), np.tile(np.diag(np.square(config.initial.std)), (4, 1, 1))
    for k in range(1, 41):
        y = plant.step()
        for m in range(4):
            x[m], P[m] = _kalman_by_the_book(x[m], P[m], 1, y[m])
        np.testing.assert_allclose(run.estimates[0, k, 0], x.ravel(), rtol=1e-10, atol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("rounds", [1, 2, 3])
def test_the_relay_filter_reaches_the_r_round_limit(rounds):
    network = directed_circulant(8, (1, 3))  # diameter 3
    config = _config(8, network.links)
    run = simulate_rounds(config, network, 3000, seed=11, rounds=rounds)
    simulated = np.nanmean(run.mse()[500:, :, 0], axis=0) / run.kalman_mse()[500:, 0].mean()
    limit = (
        information_limit_mse(MODEL, network, Q, R, rounds)[:, 0] / per_vehicle_filter(MODEL, Q, R).P[0, 0]
    )
    np.testing.assert_allclose(simulated.mean(), limit.mean(), rtol=0.03)
    if rounds == 3:
        assert limit.max() == pytest.approx(1.0)
