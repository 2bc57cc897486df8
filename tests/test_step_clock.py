"""The step clock of a vehicle, without processes: when a step and its rounds run, and from what."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from vehicle_agent.step_clock import STEP_WINDOW, StepClock

SILENCE = 3


@dataclass(frozen=True)
class Message:
    k: int
    src: int


def _clock(rounds: int = 1) -> StepClock:
    return StepClock(T=0.1, wait=0.05, round_wait=0.008, rounds=rounds, silence_steps=SILENCE)


def _begin(clock: StepClock, now: float = 0.0) -> tuple[int, float]:
    k, y = clock.next_measurement()
    clock.begin(k, y, now)
    return k, y


def _after_step_one() -> StepClock:
    clock = _clock()
    clock.measurement(1, 0.0)
    _begin(clock)
    clock.end()
    clock.done(1)
    return clock


def test_the_oldest_measured_step_runs_first_until_its_neighbours_are_in_or_its_deadline():
    clock = _clock()
    clock.measurement(1, 10.0)
    assert clock.k == 0 and clock.next_measurement() is not None  # joining at step 1
    clock = _clock()
    for k in (1, 3, 2):
        clock.measurement(k, float(k))
    assert _begin(clock, now=5.0) == (1, 1.0) and clock.deadline == pytest.approx(5.05)
    assert clock.next_measurement() is None  # one step at a time
    clock.fresh = False  # its first step: it starts the platoon, nobody else can have gone ahead
    assert clock.link(Message(1, 4), 1, gap=False) == (None, "taken")
    assert not clock.round_over({2, 4}, now=5.01, stopped=False)
    assert clock.round_over({2, 4}, now=5.06, stopped=False)  # its deadline
    assert clock.link(Message(1, 2), 1, gap=False) == (None, "taken")
    assert clock.round_over({2, 4}, now=5.01, stopped=False)  # everyone's in
    k, y, first, last, late, judge = clock.end()
    assert (k, y, set(first), late) == (1, 1.0, {2, 4}, []) and first is last
    assert not judge  # the next step's measurement is in: it ran behind its own clock
    clock.done(1)
    assert clock.k == 1 and _begin(clock) == (2, 2.0)


def test_a_neighbour_that_sent_a_later_step_went_past_and_is_not_waited_for():
    clock = _clock()
    clock.measurement(1, 0.0)
    _begin(clock)
    clock.link(Message(2, 3), 1, gap=False)
    assert clock.gone_past(1) == {3}
    assert clock.round_over({3}, now=0.0, stopped=False)


def test_a_fresh_vehicle_behind_its_own_clock_goes_ahead_at_once():
    clock = _clock()
    clock.measurement(5, 0.0)  # joins at 5
    clock.measurement(6, 0.0)
    _begin(clock)
    assert clock.fresh and clock.round_over({2}, now=0.0, stopped=False)
    clock.fresh = False
    assert not clock.round_over({2}, now=0.0, stopped=False)


def test_rounds_run_by_the_steps_schedule_and_late_messages_go_to_the_next_round():
    clock = _clock(rounds=3)
    clock.measurement(1, 0.0)
    _begin(clock, now=1.0)
    clock.link(Message(1, 2), 1, gap=False)
    assert clock.more_rounds
    received, late = clock.next_round()
    assert set(received) == {2} and late == [] and clock.running[2] == 2
    assert clock.deadline == pytest.approx(1.0 + 0.05 + 0.008)  # not from when round 1 ended
    straggler = Message(1, 4)
    assert clock.link(straggler, 1, gap=False) == (None, "late")  # round 1 is over
    assert clock.link(Message(1, 4), 1, gap=True) == (None, "taken")  # a gap is not late news
    clock.link(Message(1, 2), 2, gap=False)
    _, late = clock.next_round()
    assert late == [straggler] and clock.deadline == pytest.approx(1.0 + 0.05 + 2 * 0.008)
    assert not clock.more_rounds
    clock.link(Message(1, 2), 3, gap=False)
    k, _, first, last, late, _ = clock.end()
    assert (k, set(first), set(last), late) == (1, {2, 4}, {2}, [])  # the gap stands in round 1


@pytest.mark.parametrize(
    ("k", "reason"), [(1, "stale"), (2 + STEP_WINDOW + 1, "ahead")], ids=["done", "too far ahead"]
)
def test_inputs_of_a_step_done_or_too_far_ahead_are_refused(k, reason):
    for take in (
        lambda clock: clock.measurement(k, 0.0),
        lambda clock: clock.link(Message(k, 2), 1, gap=True),
    ):
        clock = _clock()
        clock.measurement(1, 0.0)
        _begin(clock)
        clock.end()
        clock.done(1)
        assert take(clock)[0].reason == reason


def test_a_second_message_of_a_round_is_a_duplicate():
    clock = _clock()
    clock.measurement(1, 0.0)
    assert clock.measurement(1, 0.0)[0].reason == "duplicate"
    clock.link(Message(1, 2), 1, gap=False)
    assert clock.link(Message(1, 2), 1, gap=False)[0].reason == "duplicate"


def test_a_vehicle_left_behind_rejoins_where_its_measurements_are_and_one_far_ahead_is_refused():
    clock = _after_step_one()
    far = 2 + STEP_WINDOW + 50
    assert clock.measurement(far + 40, 0.0) == (clock.measurement(far + 40, 0.0)[0], False)
    outcomes = [clock.measurement(k, float(k)) for k in range(far, far + SILENCE)]
    assert [rejoined for _, rejoined in outcomes] == [False] * (SILENCE - 1) + [True]
    assert clock.k == far + SILENCE - 2 and clock.fresh  # its next step is the last far-ahead one


def test_a_neighbours_message_beside_its_own_far_ahead_measurement_rejoins_at_once():
    clock = _after_step_one()
    far = 2 + STEP_WINDOW + 50
    assert clock.measurement(far, 7.0)[0].reason == "ahead"
    assert clock.link(Message(far + 1, 2), 1, gap=False) == (None, "rejoined")
    assert clock.k == far - 1 and clock.next_measurement() == (far, 7.0)  # its refused one, taken now


def test_between_steps_it_sleeps_until_the_next_deadline_can_come_by_the_plants_clock():
    clock = _clock()
    clock.measurement(1, 0.0)
    _begin(clock, now=10.0)
    clock.end()
    clock.done(1)
    assert clock.earliest_deadline(now=10.02) == pytest.approx(10.0 + 0.1 + 0.05)
    assert clock.earliest_deadline(now=11.0) == pytest.approx(11.05)
