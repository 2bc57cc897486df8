"""The observer step against a 2-vehicle case worked out by hand (T = 0.1, tau = 0.5)."""

import numpy as np
import pytest

from platoon.core.model import VehicleModel
from platoon.core.observer import LocalObserver, observer_step, predict_then_correct

MODEL = VehicleModel(T=0.1, tau=0.5)
XHAT_1 = np.array([0.0, 1.0, 0.0, -5.0, 1.0, 0.0])
XHAT_2 = np.array([2.0, 1.0, 0.0, -3.0, 1.0, 0.0])
Y = np.array([1.5, -3.5])


def local(K: np.ndarray) -> LocalObserver:
    return LocalObserver.build(MODEL, 1, (1, 2), (1, 2), [0.5, 0.5], K)


def test_hand_worked_two_vehicle_step():
    # Average of the two estimates: [1, 1, 0, -4, 1, 0]; A moves p by T v: [1.1, 1, 0, -3.9, 1, 0].
    # Innovations: 1.5 - 1.1 = 0.4 and -3.5 - (-3.9) = 0.4 on the two positions.
    K = 0.5 * np.eye(6)
    K[1, 0] = 2.0  # vehicle 1's position innovation also corrects its speed
    xhat = observer_step(local(K), np.vstack([XHAT_1, XHAT_2]), Y)
    np.testing.assert_allclose(xhat, [1.3, 1.8, 0.0, -3.7, 1.0, 0.0], atol=1e-12)


def test_missing_neighbour_drops_out_and_weights_renormalise():
    # Only vehicle 1 itself: prediction [0.1, 1, 0, -4.9, 1, 0], innovation 1.4 on p1 only.
    xhat = observer_step(
        local(0.5 * np.eye(6)),
        np.vstack([XHAT_1, np.full(6, np.nan)]),
        np.array([1.5, np.nan]),
        arrived=np.array([True, False]),
    )
    np.testing.assert_allclose(xhat, [0.8, 1.0, 0.0, -4.9, 1.0, 0.0], atol=1e-12)


def test_per_target_weights_blend_each_vehicle_separately():
    # About vehicle 1 trust vehicle 1 only; about vehicle 2 trust vehicle 2 only:
    # prediction [0.1, 1, 0, -2.9, 1, 0], innovations 1.4 and -0.6.
    weights = [[1.0, 0.0], [0.0, 1.0]]  # rows: in-neighbours 1, 2; columns: about vehicles 1, 2
    observer = LocalObserver.build(MODEL, 1, (1, 2), (1, 2), weights, 0.5 * np.eye(6))
    xhat = observer_step(observer, np.vstack([XHAT_1, XHAT_2]), Y)
    np.testing.assert_allclose(xhat, [0.8, 1.0, 0.0, -3.2, 1.0, 0.0], atol=1e-12)
    # Without vehicle 2, the column about vehicle 2 falls back on vehicle 1's own estimate.
    alone = observer_step(
        observer, np.vstack([XHAT_1, np.full(6, np.nan)]), np.array([1.5, np.nan]), np.array([True, False])
    )
    np.testing.assert_allclose(alone, [0.8, 1.0, 0.0, -4.9, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    "arrived",
    [None, np.array([True, True, False]), np.array([False, True, False]), np.array([True, True, True])],
)
def test_one_linear_map_equals_prediction_then_innovation(arrived):
    # observer_step applies F vec(xhat) + G y; predict_then_correct writes out the paper's (7)-(8).
    rng = np.random.default_rng(11)
    weights = rng.uniform(0.1, 1.0, size=(3, 3))
    weights /= weights.sum(axis=0)
    K = rng.normal(scale=0.3, size=(9, 9))
    observer = LocalObserver.build(MODEL, 2, (1, 2, 3), (1, 2, 3), weights, K)
    xhat_in, y_in = rng.normal(size=(3, 9)), rng.normal(size=3)
    if arrived is not None:  # what a missing neighbour's row holds must not matter
        xhat_in[~arrived], y_in[~arrived] = np.nan, np.nan
    fast = observer_step(observer, xhat_in, y_in, arrived)
    np.testing.assert_allclose(fast, predict_then_correct(observer, xhat_in, y_in, arrived), atol=1e-12)


@pytest.mark.parametrize(
    ("arrived", "trusted"),
    [
        (None, np.array([[True, True, True], [True, False, True], [False, True, True]])),
        (
            np.array([True, True, False]),
            np.array([[True, False, True], [True, True, True], [True, True, True]]),
        ),
        (None, np.array([[True, True, False], [True, True, False], [True, True, False]])),  # none left
    ],
)
def test_a_guessed_estimate_is_left_out_of_its_vehicles_consensus_alone(arrived, trusted):
    rng = np.random.default_rng(12)
    weights = rng.uniform(0.1, 1.0, size=(3, 3))
    weights /= weights.sum(axis=0)
    observer = LocalObserver.build(
        MODEL, 2, (1, 2, 3), (1, 2, 3), weights, rng.normal(scale=0.3, size=(9, 9))
    )
    xhat_in, y_in = rng.normal(size=(3, 9)), rng.normal(size=3)
    fast = observer_step(observer, xhat_in, y_in, arrived, trusted)
    np.testing.assert_allclose(
        fast, predict_then_correct(observer, xhat_in, y_in, arrived, trusted), atol=1e-12
    )
    # What a neighbour's estimate left out holds does not matter (the own row, with nothing left
    # for a vehicle, is used as the fallback).
    guessed = xhat_in.copy()
    for j, l in zip(*np.nonzero(~trusted), strict=True):
        if j != observer.in_neighbors.index(2):
            guessed[j, 3 * l : 3 * l + 3] = np.nan
    np.testing.assert_allclose(observer_step(observer, guessed, y_in, arrived, trusted), fast, atol=1e-12)
    assert not np.allclose(fast, observer_step(observer, xhat_in, y_in, arrived))  # it did leave some out


def test_the_readable_step_is_the_hand_worked_one():
    K = 0.5 * np.eye(6)
    K[1, 0] = 2.0
    xhat = predict_then_correct(local(K), np.vstack([XHAT_1, XHAT_2]), Y)
    np.testing.assert_allclose(xhat, [1.3, 1.8, 0.0, -3.7, 1.0, 0.0], atol=1e-12)


def test_own_row_is_mandatory():
    with pytest.raises(ValueError, match="own estimate"):
        observer_step(local(np.eye(6)), np.vstack([XHAT_1, XHAT_2]), Y, arrived=np.array([False, True]))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"weights": [0.7, 0.7]}, "summing to 1"),
        ({"weights": [1.5, -0.5]}, "non-negative"),
        ({"weights": [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]}, "one column per vehicle"),
        ({"in_neighbors": (2,)}, "must include 1"),
        ({"K": np.eye(5)}, "must be 6x6"),
    ],
)
def test_build_checks_its_inputs(kwargs, message):
    args = {"vehicle": 1, "vehicles": (1, 2), "in_neighbors": (1, 2), "weights": [0.5, 0.5], "K": np.eye(6)}
    if "in_neighbors" in kwargs:
        args["weights"] = [1.0]
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        LocalObserver.build(MODEL, **args)
