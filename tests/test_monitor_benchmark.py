"""The misbehaviour benchmark's count of independent false alarms: a vehicle's excursions."""

from __future__ import annotations

import pytest

from benchmarks.monitor import _excursions


@pytest.mark.parametrize(
    ("alarmed", "excursions"),
    [
        (set(), 0),
        ({(100, 1)}, 1),
        ({(100, 1), (101, 1), (109, 1)}, 1),  # each within the window of the one before
        ({(100, 1), (109, 1), (118, 1)}, 1),  # a chain: the first and the last 18 steps apart
        ({(100, 1), (110, 1)}, 2),  # a window apart: two
        ({(100, 1), (100, 2), (101, 2)}, 2),  # another vehicle's alarm is its own excursion
    ],
)
def test_a_vehicles_alarms_closer_than_the_window_are_one_excursion(alarmed, excursions):
    assert _excursions(alarmed, window=10) == excursions
