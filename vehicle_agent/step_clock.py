"""When a vehicle's step runs, and from what: its measurements, its in-neighbours' messages, the clock.

A step ``k`` begins once the vehicle's own measurement of ``k`` is in (the oldest first), and
has ``rounds`` rounds (one without rounds within the sample). A round ends once every live
in-neighbour's message of it is in, or will never come (the neighbour sent a later one: it went
past without this vehicle), or at its deadline: ``wait`` after the step began for the first, and
``round_wait`` more for each later one, by the step's schedule. A vehicle behind its own clock
(the next step's measurement is in) that nobody has answered yet goes ahead at once.

Its inputs are refused when they are of a step done (``stale``) or too far ahead (``ahead``),
or a second one (``duplicate``); a neighbour's message that comes after its round went ahead is
``late`` (counted, not refused: on a slow link that is the weather). A vehicle **left behind**,
its own measurements all far ahead ``silence_steps`` times in a row (a cut held them back, the
next it can hear are far on), or one of them beside an in-neighbour's message near it, rejoins
there as a restarted vehicle would. Pure bookkeeping: the agent tells it what came and when, and
runs what it says.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

__all__ = ["STEP_WINDOW", "Refusal", "StepClock"]

#: Messages more than this many steps ahead are refused, so no sender can fill our memory; a
#: neighbour's message up to this many steps behind counts as late, older ones as stale.
STEP_WINDOW = 64


@dataclass(frozen=True)
class Refusal:
    """Why an input is not taken: ``reason`` (stale, ahead, duplicate) and a line for the log."""

    reason: str
    detail: str


class StepClock:
    """The running step of one vehicle, its round and deadline, and the inputs waiting for theirs.

    Parameters
    ----------
    T : float
        The sample; in real time the plant publishes step ``k`` at its start plus ``k T``.
    wait : float
        Seconds a step's first round waits for its in-neighbours after it began.
    round_wait : float
        Seconds each later round adds to the step's deadline.
    rounds : int
        Rounds a step.
    silence_steps : int
        Far-ahead measurements in a row that make a vehicle left behind.
    """

    def __init__(self, T: float, wait: float, round_wait: float, rounds: int, silence_steps: int) -> None:
        self.T, self.wait, self.round_wait, self.rounds, self.silence = (
            T,
            wait,
            round_wait,
            rounds,
            silence_steps,
        )
        self.k = 0  # the last step run
        self.fresh = True  # nothing run yet since it (re)joined: nobody may know it yet
        self.running: tuple[int, float, int] | None = None  # (k, y, round) waiting for its inputs
        self.deadline: float | None = None  # when that round goes ahead with what came
        self._measurements: dict[int, float] = {}
        self._inbox: dict[tuple[int, int], dict[int, Any]] = defaultdict(dict)  # (k, round) -> sender -> it
        self._late: list[Any] = []  # messages of the running step that came after their round
        self._deadlines: dict[int, float] = {}  # of the recent steps: was a late message within it?
        # A step k is not expected to begin before step_zero + k T, step_zero the least
        # (begun - k T) so far: the plant's clock as heard.
        self._step_zero = math.inf
        self._far_ahead = (0, 0, 0.0)  # (last step, length, last y) of own measurements far ahead
        self._neighbour_far_ahead = 0  # the step of the last in-neighbour's message that far ahead

    # -- inputs -------------------------------------------------------------------------------

    def measurement(self, k: int, y: float) -> tuple[Refusal | None, bool]:
        """Its own measurement of step ``k``: why it is refused (None: taken), and whether it rejoins."""
        rejoined = False
        if self.fresh and self.k == 0 and not self._measurements:
            self.k = k - 1  # joining a running platoon: its first step is ours
        elif self._left_behind(k, y):
            self.rejoin_at(k)
            rejoined = True
        if k in self._measurements:
            return Refusal("duplicate", f"second measurement for step {k}"), rejoined
        refusal = self._window(k)
        if refusal is None:
            self._measurements[k] = y
        return refusal, rejoined

    def link(self, message: Any, round_: int, gap: bool) -> tuple[Refusal | None, str]:
        """An in-neighbour's message (``message.k``, ``message.src``) of round ``round_``.

        Returns why it is refused (None otherwise) and what became of it: ``taken``, ``late``
        (its round went ahead without it), ``rejoined`` (taken, beside its own far-ahead
        measurement: this vehicle was left behind and starts again there) or ``refused``.
        """
        k, src = message.k, message.src
        rejoined = k > self.k + STEP_WINDOW and self._witness_far_ahead(k)
        slot = (k, round_)
        running = (self.k + 1, 1) if self.running is None else (self.running[0], self.running[2])
        if self.k - STEP_WINDOW < k and slot < running and not gap:
            if k == running[0]:
                self._late.append(message)  # the running step's next round takes what it brings
            return None, "late"
        refusal = self._window(k)
        if refusal is None and src in self._inbox[slot]:
            refusal = Refusal("duplicate", f"second message from {src} for step {k} round {round_}")
        if refusal is not None:
            return refusal, "refused"
        self._inbox[slot][src] = message
        return None, "rejoined" if rejoined else "taken"

    def within_deadline(self, k: int, now: float) -> bool:
        """Whether ``now`` is within step ``k``'s first deadline (a late message of a down link that
        still counts for its recovery)."""
        return now <= self._deadlines.get(k, 0.0)

    def _window(self, k: int) -> Refusal | None:
        if k <= self.k:
            return Refusal("stale", f"step {k} is done (now at {self.k})")
        if k > self.k + STEP_WINDOW:
            return Refusal("ahead", f"step {k} is more than {STEP_WINDOW} ahead of {self.k}")
        return None

    # -- being left behind ----------------------------------------------------------------------

    @property
    def idle(self) -> bool:
        """No step running and none waiting for it."""
        return self.running is None and not self._measurements

    def _left_behind(self, k: int, y: float) -> bool:
        """Count its own measurement of step ``k``; True once it has been left behind (see the module)."""
        if k <= self.k + STEP_WINDOW:
            self._far_ahead = (0, 0, 0.0)
            return False
        last, length, _ = self._far_ahead
        self._far_ahead = (k, length + 1 if length and k == last + 1 else 1, y)
        witnessed = abs(self._neighbour_far_ahead - k) < self.silence
        return self.idle and (self._far_ahead[1] >= self.silence or witnessed)

    def _witness_far_ahead(self, k: int) -> bool:
        """Note an in-neighbour's message of step ``k``, far ahead; True if it rejoins there.

        The measurement and the links come on subscriptions of their own, each with its own
        callback thread, so either may be first.
        """
        self._neighbour_far_ahead = k
        last, _, y = self._far_ahead
        if last and self.idle and abs(k - last) < self.silence:
            self.rejoin_at(last)
            self._measurements[last] = y  # refused when it came, before its witness
            return True
        return False

    def rejoin_at(self, k: int) -> None:
        """Start again at step ``k``, as a restarted vehicle would."""
        self.k, self.fresh, self._far_ahead, self._neighbour_far_ahead = k - 1, True, (0, 0, 0.0), 0
        self._inbox.clear()
        self._deadlines.clear()

    # -- the steps --------------------------------------------------------------------------------

    def next_measurement(self) -> tuple[int, float] | None:
        """The oldest step whose measurement is in, taken out (None: none, or a step runs)."""
        if self.running is not None or not self._measurements:
            return None
        k = min(self._measurements)
        return k, self._measurements.pop(k)

    def begin(self, k: int, y: float, now: float) -> None:
        """Step ``k`` runs from ``now`` (its measurement, as the vehicle takes it, is ``y``)."""
        self.running = (k, y, 1)
        self.deadline = self._deadlines[k] = now + self.wait
        self._step_zero = min(self._step_zero, now - k * self.T)

    @property
    def more_rounds(self) -> bool:
        """Whether the running step has a round after the running one."""
        return self.running is not None and self.running[2] < self.rounds

    def round_over(self, awaited: set[int], now: float, stopped: bool) -> bool:
        """Whether the running round may end: the live in-neighbours ``awaited`` have sent, or
        will not (see the module), it is behind and fresh, its deadline has passed, or the run stopped."""
        k, _, round_ = self.running
        behind = bool(self._measurements)  # the next step's measurement is in already
        # A rejoining vehicle that nobody has answered yet may be one the others do not know yet
        # (its first measurements came before its token): once behind, the platoon went on
        # without it. Any other waits: after a partition heals a burst of steps comes at once,
        # and its neighbours' messages for each come too.
        return (
            stopped or self.inputs_in(k, round_, awaited) or (self.fresh and behind) or now >= self.deadline
        )

    def inputs_in(self, k: int, round_: int, awaited: set[int]) -> bool:
        """Whether every one of ``awaited`` sent its message of round ``round_`` of step ``k``, or
        went past it (its message of a later step or round is in: a link delivers in order)."""
        missing = awaited - self._inbox[(k, round_)].keys()
        return not missing or missing <= self.gone_past(k, round_)  # (the usual case needs no search)

    def gone_past(self, k: int, round_: int = 1) -> set[int]:
        """The senders whose message of a round after ``(k, round_)`` is in."""
        return {j for later, messages in self._inbox.items() if later > (k, round_) for j in messages}

    def next_round(self) -> tuple[dict[int, Any], list[Any]]:
        """End the running round; the next runs, its deadline ``round_wait`` further by the schedule.

        Returns the round's messages by sender (the first round's stay: the step's links are
        judged by them) and those of earlier rounds that came late.
        """
        k, y, round_ = self.running
        received = self._inbox.get((k, round_), {}) if round_ == 1 else self._inbox.pop((k, round_), {})
        late, self._late = self._late, []
        self.running = (k, y, round_ + 1)
        self.deadline = self._deadlines[k] + round_ * self.round_wait
        return received, late

    def end(self) -> tuple[int, float, dict[int, Any], dict[int, Any], list[Any], bool]:
        """End the running step's last round.

        Returns ``(k, y, first, last, late, judge_links)``: the first round's messages by
        sender (what its links are judged by), the last round's, those that came after their
        round, and whether the links are to be judged (not when it ran behind its own clock, a
        burst after a partition or a thaw: the neighbours went on without it, and the silence is
        theirs about steps long gone).
        """
        k, y, round_ = self.running
        first = self._inbox.pop((k, 1), {})
        last = first if round_ == 1 else self._inbox.pop((k, round_), {})
        late, self._late = self._late, []
        judge = not self._measurements
        self.running = self.deadline = None
        return k, y, first, last, late, judge

    def done(self, k: int) -> None:
        """Step ``k`` is done: forget what belonged to it and before."""
        self.k = k
        for old in [slot for slot in self._inbox if slot[0] <= k]:
            del self._inbox[old]
        for old in [step for step in self._measurements if step <= k]:
            del self._measurements[old]
        for old in [step for step in self._deadlines if step <= k - STEP_WINDOW]:
            del self._deadlines[old]

    def earliest_deadline(self, now: float) -> float:
        """When the next step's deadline can come at the earliest, no step running: ``max(now,
        its earliest begin) + wait``, its earliest begin by the plant's clock as heard so far.

        A step that begins sooner still (a source of measurements earlier than any before) is
        no harm: its message wakes the loop. Against a plant whose clock runs slower than this
        vehicle's, on another host, this falls ever further behind, and the loop wakes twice a
        step.
        """
        return max(now, self._step_zero + (self.k + 1) * self.T) + self.wait
