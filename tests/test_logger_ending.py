"""When the logger ends a run: the counters of every live process, or a grace that grows with the run;
and when it writes what it received."""

from __future__ import annotations

import pytest

from platoon_logger.__main__ import AFTER_DEADLINE, BATCH_PERIOD, batch_wait
from platoon_logger.ending import GRACE_BASE, GRACE_PER_PROCESS, QUIET, RunEnd

ROLES = {"plant", "vehicle-1", "vehicle-2"}


def _run_end(counted=()) -> RunEnd:
    end = RunEnd()
    end.saw_alive(ROLES)
    for role in counted:
        end.saw_counters(role)
    return end


def test_a_run_is_not_over_before_the_stop_however_quiet():
    end = _run_end(counted=ROLES)
    assert not end.is_over(now=100.0, alive=set(), last_message=0.0)


def test_it_waits_for_a_live_process_whose_counters_are_missing():
    end = _run_end(counted={"plant", "vehicle-1"})
    end.saw_stop(10.0)
    assert end.awaited(ROLES) == {"vehicle-2"}
    assert not end.is_over(now=10.0 + QUIET * 3, alive=ROLES, last_message=10.0)
    end.saw_counters("vehicle-2")
    assert end.is_over(now=10.0 + QUIET * 3, alive=ROLES, last_message=10.0)
    assert end.missing() == []


def test_it_ends_only_after_a_moment_of_quiet():
    end = _run_end(counted=ROLES)
    end.saw_stop(10.0)
    assert not end.is_over(now=10.0 + QUIET / 2, alive=set(), last_message=10.0)
    assert end.is_over(now=10.0 + QUIET * 2, alive=set(), last_message=10.0)


def test_a_process_that_died_without_counters_is_not_awaited_but_named_missing():
    end = _run_end(counted={"plant", "vehicle-1"})
    end.saw_stop(10.0)
    alive = {"plant", "vehicle-1"}  # vehicle-2 was killed during the run
    assert end.is_over(now=10.0 + QUIET * 2, alive=alive, last_message=10.0)
    assert end.missing() == ["vehicle-2"]


@pytest.mark.parametrize("processes", [6, 17, 35])
def test_the_grace_grows_with_the_number_of_processes(processes):
    end = RunEnd()
    end.saw_alive({f"vehicle-{i}" for i in range(processes)})
    end.saw_stop(0.0)
    grace = GRACE_BASE + GRACE_PER_PROCESS * processes
    assert end.grace == pytest.approx(grace)
    assert not end.is_over(now=0.0, alive=end.seen, last_message=0.0)  # no plant here: done at once
    assert not end.is_over(now=grace - 0.01, alive=end.seen, last_message=0.0)
    assert end.is_over(now=grace + 0.01, alive=end.seen, last_message=grace)
    assert len(end.missing()) == processes


def test_only_the_first_stop_counts():
    end = _run_end()
    end.saw_stop(1.0)
    end.saw_stop(5.0)
    assert end.stopped_at == 1.0


def test_a_stop_while_the_plant_runs_ends_nothing_however_long_it_waits():
    end = _run_end(counted={"vehicle-1", "vehicle-2"})  # a forged stop: the plant has not finished
    end.saw_stop(10.0)
    for now in (10.5, 20.0, 1000.0):
        assert not end.is_over(now=now, alive=ROLES, last_message=0.0)
    # Then the plant finishes: its counters arrive, and the run ends after a moment of quiet.
    end.saw_counters("plant")
    assert not end.is_over(now=1000.1, alive=ROLES, last_message=1000.1)
    assert end.is_over(now=1000.1 + 2 * QUIET, alive=ROLES, last_message=1000.1)


def test_a_plant_that_left_without_its_counters_has_finished_too():
    end = _run_end(counted={"vehicle-1", "vehicle-2"})
    end.saw_stop(10.0)
    assert end.is_over(now=10.0 + 2 * QUIET, alive={"vehicle-1", "vehicle-2"}, last_message=10.0)
    assert end.missing() == ["plant"]


@pytest.mark.parametrize(
    ("pace", "step_routed", "since", "wait"),
    [
        ("lockstep", 10**18, 0.0, BATCH_PERIOD),  # steps follow one another at once
        ("realtime", 0, 0.0, BATCH_PERIOD),  # no step yet
        ("realtime", 10**18, 0.0, 0.05 + AFTER_DEADLINE),  # the step has just begun
        ("realtime", 10**18, 0.03, 0.02 + AFTER_DEADLINE),  # its traffic still coming
        ("realtime", 10**18, 0.07, 0.09),  # written already: the next step's quiet part
        ("realtime", 10**18, 0.25, 0.01),  # no new step for two: their quiet part all the same
        ("realtime", 10**18, -0.02, 0.07 + AFTER_DEADLINE),  # stamped on a host whose clock is ahead
    ],
)
def test_in_real_time_the_logger_writes_in_the_quiet_part_of_a_step(
    fast_config, pace, step_routed, since, wait
):
    assert (fast_config.platoon.T, fast_config.deployment.deadline) == (0.1, 0.05)
    now = step_routed + round(since * 1e9)
    assert batch_wait(fast_config, pace, step_routed, now) == pytest.approx(wait)
