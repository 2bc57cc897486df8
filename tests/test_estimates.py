"""The dense store of a run's estimates that the run's end reads the log into."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from platoon_logger.estimates import BLOCK_STEPS, EstimateStore

PLATOON = (1, 2, 3, 4)


def _xhat(k: int, vehicles: tuple[int, ...]) -> np.ndarray:
    return np.arange(3.0 * len(vehicles)) + 100 * k


def test_an_estimate_reads_back_as_published_and_its_row_is_nan_where_it_covers_nobody():
    store = EstimateStore(PLATOON)
    store.put(2, 1, PLATOON, _xhat(1, PLATOON))
    store.put(2, 2, (2, 4), _xhat(2, (2, 4)))  # vehicles 1 and 3 lost
    assert list(store) == [2] and list(store[2]) == [1, 2] and 3 not in store[2]
    vehicles, xhat = store[2][2]
    assert vehicles == (2, 4)
    np.testing.assert_array_equal(xhat, _xhat(2, (2, 4)))
    row = store.array(2)[2, PLATOON.index(2)]
    np.testing.assert_array_equal(row[3:6], _xhat(2, (2, 4))[:3])
    assert np.isnan(row[:3]).all() and np.isnan(row[6:9]).all()
    with pytest.raises(KeyError):
        store[1]


def test_the_array_is_the_store_itself_not_a_copy():
    store = EstimateStore(PLATOON)
    steps = BLOCK_STEPS + 10  # two blocks
    for k in range(1, steps + 1):
        store.put(1, k, PLATOON, _xhat(k, PLATOON))
    whole = store.array(steps)
    assert whole.shape == (steps + 1, 4, 12)
    store.put(1, 7, PLATOON, np.zeros(12))  # an estimate of step 7 again: the last one counts
    np.testing.assert_array_equal(whole[7, 0], np.zeros(12))
    np.testing.assert_array_equal(store[1][7][1], np.zeros(12))
    np.testing.assert_array_equal(whole[steps, 0], _xhat(steps, PLATOON))
    assert np.isnan(whole[:, 1:]).all()  # nobody else estimated
    assert np.shares_memory(store.array(steps - 1), whole)  # asked again: the same array


def test_an_estimate_past_the_frontier_is_kept_aside_then_read_in_step_order():
    """Rows are dense only to BLOCK_STEPS past the last true state; a later estimate is kept on
    its own until the array takes it in."""
    store = EstimateStore(PLATOON)
    far = 3 * BLOCK_STEPS
    store.put(3, far, PLATOON, _xhat(far, PLATOON))
    store.put(3, 2, PLATOON, _xhat(2, PLATOON))
    store.saw_step(far)  # the true states caught up
    store.put(3, far + 1, PLATOON, _xhat(far + 1, PLATOON))
    steps, sets, rows = store.track(3)
    np.testing.assert_array_equal(steps, [2, far, far + 1])
    assert [store.vehicle_sets[index] for index in sets] == [PLATOON] * 3
    np.testing.assert_array_equal(rows[1], _xhat(far, PLATOON))
    whole = store.array(far + 1)
    np.testing.assert_array_equal(whole[far, 2], _xhat(far, PLATOON))
    assert list(store[3]) == [2, far, far + 1]


def test_a_flood_of_far_future_estimates_allocates_no_rows():
    """Each forged step of a new block would cost a block of rows (196 KB at 4 vehicles, 6.3 MB at
    32) for a message of some 150 bytes; kept aside, 2000 of them stay under 2 MB."""
    store = EstimateStore(PLATOON)
    store.put(1, 1, PLATOON, _xhat(1, PLATOON))
    tracemalloc.start()
    try:
        for forged in range(2000):
            store.put(1, 10**12 + forged * BLOCK_STEPS, PLATOON, np.zeros(12))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2 << 20, peak
    assert store.array(1).shape == (2, 4, 12) and len(store[1]) == 2001


@pytest.mark.parametrize(
    ("vehicles", "fits"), [((1, 2, 3, 4), True), ((2, 4), True), ((1, 99), False), ((5,), False)]
)
def test_only_estimates_of_the_platoon_s_vehicles_fit(vehicles, fits):
    assert EstimateStore(PLATOON).in_platoon(vehicles) is fits
