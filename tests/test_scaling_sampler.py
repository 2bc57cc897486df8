"""The scaling benchmark's CPU a step: a counter's growth between two samples, over the steps between them."""

from __future__ import annotations

import pytest

from benchmarks.scaling import RunTooShortError, _per_step

MS = 1_000_000  # ns


def _samples(times_ms: list[int], seconds_a_ms: float) -> list[tuple[int, dict[str, float]]]:
    """A counter that grows by ``seconds_a_ms`` CPU seconds each millisecond, sampled at ``times_ms``."""
    return [(t * MS, {"vehicle-1": seconds_a_ms * t}) for t in times_ms]


def test_a_step_is_what_the_counter_grew_over_the_steps_between_the_samples():
    # Steps every 100 ms from 0 to 3000 ms, 1 ms of CPU a step; samples once a second from 500 ms,
    # so they span 2 s of the 3 s: over all 30 steps, a step would come out at two thirds of it.
    steps = [k * 100 * MS for k in range(31)]
    spent = _per_step(_samples([500, 1500, 2500, 3500], 0.001 / 100), steps, 1.0)
    assert spent == {"vehicle-1": pytest.approx(1.0)}


def test_a_counter_only_one_sample_has_is_left_out():
    samples = _samples([0, 1000], 0.0)
    samples[0][1]["vehicle-2"] = 0.0  # a vehicle that ended after the first sample
    assert _per_step(samples, [0, 500 * MS, 1000 * MS], 1.0).keys() == {"vehicle-1"}


@pytest.mark.parametrize(
    ("times_ms", "steps_ms"),
    [
        ([0, 1000], [100, 200, 300]),  # no sample within the steps
        ([150, 1000], [100, 200, 300]),  # one
        ([210, 220], [100, 200, 300]),  # two, with no step begun between them
    ],
)
def test_too_few_samples_within_the_steps_say_so(times_ms, steps_ms):
    with pytest.raises(
        RunTooShortError, match=r"the steps took 0\.20 s, too short for what is sampled every"
    ):
        _per_step(_samples(times_ms, 0.001), [t * MS for t in steps_ms], 1.0)
