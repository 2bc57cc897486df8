"""The vehicle agent's pure parts, without processes: link health and gain selection."""

from __future__ import annotations

import multiprocessing
import time

import numpy as np
import pytest

from platoon.core.config import parse_config
from platoon.core.gainbook import load_vehicle_gains
from platoon.deploy.wire import SwitchReason
from tests.conftest import paper_data
from vehicle_agent.gain_selection import GainSelection, design_local_observer
from vehicle_agent.link_health import SWITCH_DELAY, LinkHealth, consecutive_steps_up_to

SILENCE = 3
ALIVE = {1, 2, 3, 4}


def _health() -> LinkHealth:
    return LinkHealth(1, in_neighbors=(1, 2, 4), silence_steps=SILENCE)  # vehicle 1 hears 2 and 4


def _steps(health: LinkHealth, first: int, last: int, heard: set[int], alive=ALIVE) -> list:
    """Feed steps first..last in which ``heard`` sent; the announcements made, with their step."""
    made = []
    for k in range(first, last + 1):
        change = health.after_step(k, alive, heard)
        if change is not None:
            made.append((k, change))
    return made


@pytest.mark.parametrize(
    ("steps", "k", "expected"), [({1, 2, 3}, 3, 3), ({1, 2, 3}, 4, 3), ({1, 3}, 3, 1), (set(), 5, 0)]
)
def test_consecutive_steps_end_at_k_or_just_before(steps, k, expected):
    assert consecutive_steps_up_to(steps, k) == expected


def test_a_silent_live_in_link_goes_down_after_silence_steps_in_force_later():
    health = _health()
    made = _steps(health, 1, 10, heard={4})  # vehicle 2 falls silent from step 1
    assert made == [(SILENCE, (SILENCE + SWITCH_DELAY, frozenset({(2, 1)})))]
    assert health.is_down(2) and not health.is_down(4)
    assert health.down_at(SILENCE + SWITCH_DELAY - 1) == set()
    assert health.down_at(SILENCE + SWITCH_DELAY) == {(2, 1)}


def test_a_dead_senders_silence_is_not_a_link_failure():
    health = _health()
    assert _steps(health, 1, 10, heard={4}, alive=ALIVE - {2}) == []


def test_misses_must_be_in_a_row():
    health = _health()
    for k in range(1, 13):
        heard = {4} if k % SILENCE else {2, 4}  # vehicle 2 heard every third step
        assert health.after_step(k, ALIVE, heard) is None


def test_a_down_link_comes_back_after_as_many_steps_heard_late_ones_included():
    health = _health()
    _steps(health, 1, SILENCE, heard={4})
    assert health.is_down(2)
    health.heard_late(2, SILENCE + 1)  # nobody waits for a down link: its messages may come late
    made = _steps(health, SILENCE + 1, SILENCE + 5, heard={2, 4})
    assert made == [(SILENCE + SILENCE, (SILENCE + SILENCE + SWITCH_DELAY, frozenset()))]
    assert not health.is_down(2)


def test_a_gap_restarts_the_recovery_run():
    health = _health()
    _steps(health, 1, SILENCE, heard={4})
    pattern = [{2, 4}, {2, 4}, {4}, {2, 4}, {2, 4}]  # two heard, a gap, two heard: not three in a row
    for k, heard in enumerate(pattern, start=SILENCE + 1):
        assert health.after_step(k, ALIVE, heard) is None
    assert health.is_down(2)


def test_other_receivers_speak_only_for_their_own_in_links():
    health = _health()
    health.announced(3, start=10, down=[(2, 3), (1, 2)])  # (1, 2) is vehicle 2's to announce, not 3's
    health.announced(1, start=5, down=[(2, 1)])  # its own in-links this vehicle judges itself
    assert health.down_at(9) == set() and health.down_at(10) == {(2, 3)}
    health.announced(3, start=20, down=[])
    assert health.down_at(15) == {(2, 3)} and health.down_at(20) == set()


def test_a_flapping_link_s_announcements_are_forgotten_once_superseded():
    """A vehicle asks every step which links are down; a link that flaps all run must not make
    that question, and the vehicle's memory, grow with the run."""
    kept, forgetting = _health(), _health()
    for k in range(1, 2001):
        heard = {4} if k % (4 * SILENCE) < 2 * SILENCE else {2, 4}  # down and up every 12 steps
        for health in (kept, forgetting):
            if change := health.after_step(k, ALIVE, heard):
                start, down = change
                health.announced(3, start, {(2, 3) for _ in down})  # vehicle 3's link 2 -> 3 flaps too
        forgetting.forget_superseded(k + 1)
        later = range(k + 1, k + 2 * SWITCH_DELAY + 2)
        assert [forgetting.down_at(j) for j in later] == [kept.down_at(j) for j in later]
        assert forgetting.is_down(2) == kept.is_down(2)
    assert len(kept._reports[1]) > 300
    assert max(len(reports) for reports in forgetting._reports.values()) <= 2


def test_the_book_has_the_nominal_and_single_failure_gains(fast_config, fast_gain_book):
    book = load_vehicle_gains(fast_gain_book, 1, fast_config.model)
    selection = GainSelection(fast_config, 1, book)
    try:
        local, reason = selection.select("node-3", frozenset({3}), frozenset(), book["nominal"], {1, 2, 4})
        assert local is book["node-3"] and reason is SwitchReason.BOOK
    finally:
        selection.close()


def _until_settled(selection, *arguments, timeout: float = 60):
    """Ask until the answer is no longer the stopgap that waits for a design; every answer seen."""
    answers, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        answers.append(selection.select(*arguments))
        if answers[-1][1] is not SwitchReason.STOPGAP_WAITING:
            return answers
        time.sleep(0.05)
    raise AssertionError(f"no design within {timeout} s: {answers[-1]}")


def test_a_failure_set_the_book_lacks_is_designed_meanwhile_the_old_gains_run(fast_config, fast_gain_book):
    book = load_vehicle_gains(fast_gain_book, 3, fast_config.model)
    selection = GainSelection(fast_config, 3, book)
    dead = frozenset({1, 2})
    try:
        answers = _until_settled(selection, "node-1+node-2", dead, frozenset(), book["nominal"], {3, 4})
    finally:
        selection.close()
    first, reason = answers[0]
    assert reason is SwitchReason.STOPGAP_WAITING and first.vehicles == (3, 4)  # the old gains, restricted
    designed, reason = answers[-1]
    assert reason is SwitchReason.DESIGNED and "node-1+node-2" in book
    expected = design_local_observer(fast_config, 3, dead, frozenset())
    np.testing.assert_array_equal(designed.K, expected.K)  # every survivor designs the same gains


def test_closing_ends_a_design_still_running(fast_gain_book):
    # The paper's CCL bisected six times: a design of some 20 s, as one at 32 vehicles can take.
    config = parse_config(paper_data(name="slow", design={"bisect_steps": 6}), "slow.toml")
    book = load_vehicle_gains(fast_gain_book, 3, config.model)
    del book["node-2"]
    selection = GainSelection(config, 3, book)
    try:
        _, reason = selection.select("node-2", frozenset({2}), frozenset(), book["nominal"], {1, 3, 4})
        assert reason is SwitchReason.STOPGAP_WAITING
        (designer,) = multiprocessing.active_children()
    finally:
        selection.close()
    designer.join(timeout=5)  # before, the design went on in its process, and the exit waited
    assert not designer.is_alive() and "node-2" not in book


def test_survivors_that_are_split_keep_the_stopgap_for_good(fast_config, fast_gain_book):
    # Without vehicles 2 and 4 only the link 1 -> 3 is left: vehicle 1 hears nobody, no gain exists.
    book = load_vehicle_gains(fast_gain_book, 3, fast_config.model)
    selection = GainSelection(fast_config, 3, book)
    try:
        answers = _until_settled(
            selection, "node-2+node-4", frozenset({2, 4}), frozenset(), book["nominal"], {1, 3}
        )
    finally:
        selection.close()
    assert len(answers) == 1  # no design is tried: none can mend a split
    stopgap, reason = answers[0]
    assert reason is SwitchReason.STOPGAP_NO_GAIN and stopgap.vehicles == (1, 3)
    assert "node-2+node-4" not in book


def test_a_stopgap_sums_again_over_an_in_link_that_came_back(fast_config, fast_gain_book):
    # Every link down splits the platoon; then the links into vehicle 3 work again, the others not.
    book = load_vehicle_gains(fast_gain_book, 3, fast_config.model)
    nominal = book["nominal"]
    links = fast_config.network.links
    into_3 = [(src, dst) for src, dst in links if dst == 3]
    selection = GainSelection(fast_config, 3, book)
    try:
        alone, reason = selection.select("all-down", frozenset(), frozenset(links), nominal, {3})
        assert reason is SwitchReason.STOPGAP_NO_GAIN and alone.in_neighbors == (3,)
        down = frozenset(links) - set(into_3)
        heard = {3} | {src for src, _ in into_3}
        back, reason = selection.select("into-3-back", frozenset(), down, alone, heard)
    finally:
        selection.close()
    assert reason is SwitchReason.STOPGAP_NO_GAIN  # the others are still split off
    assert back.in_neighbors == nominal.in_neighbors
    np.testing.assert_array_equal(back.K, nominal.K)
