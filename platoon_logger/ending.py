"""When the logger may end a run: after the plant's stop, once every live process's counters are in.

Every process publishes its counters (``stats/<role>``) as it closes, right
after the plant's stop message. The logger keeps recording until it has the
counters of every process still alive, and a moment of quiet has passed (a
process's counters may overtake its leaving, or trail it), or until a grace
period that grows with the number of processes has run out: seventeen
processes closing at once on two cores take longer than six. Whatever is
still missing then is said, never silently dropped.

No single message ends a run: a stop counts only once the plant has also
finished (its counters are in, or it is gone). A stop from anyone else while
the plant runs changes nothing, however long it waits.
"""

from __future__ import annotations

from collections.abc import Set
from dataclasses import dataclass, field

__all__ = ["GRACE_BASE", "GRACE_PER_PROCESS", "QUIET", "RunEnd"]

#: The role whose stop ends a run.
PLANT = "plant"
#: Seconds after the plant finished that the logger waits at most, for a run of no processes...
GRACE_BASE = 2.0
#: ... and this much more for each process seen during the run.
GRACE_PER_PROCESS = 0.25
#: Seconds without a message before the logger may end (a replay has no live processes).
QUIET = 0.3


@dataclass
class RunEnd:
    """The logger's view of a run's end: who took part, whose counters are in, when the stop came.

    Times are seconds on one monotonic clock. ``seen`` gathers every role
    whose liveliness token was present at some point (the logger excluded);
    ``counted`` the roles whose counters arrived.
    """

    seen: set[str] = field(default_factory=set)
    counted: set[str] = field(default_factory=set)
    stopped_at: float | None = None
    plant_done_at: float | None = None  # when, after the stop, the plant was first seen finished

    def saw_alive(self, roles: Set[str]) -> None:
        """Note the roles alive now."""
        self.seen |= roles

    def saw_counters(self, role: str) -> None:
        """Note that ``role``'s counters arrived."""
        self.counted.add(role)

    def saw_stop(self, now: float) -> None:
        """Note the plant's stop message (only the first one counts)."""
        if self.stopped_at is None:
            self.stopped_at = now

    @property
    def grace(self) -> float:
        """How long after the stop the logger waits at most: ``GRACE_BASE + GRACE_PER_PROCESS * seen``."""
        return GRACE_BASE + GRACE_PER_PROCESS * len(self.seen)

    def awaited(self, alive: Set[str]) -> set[str]:
        """Roles alive now whose counters have not arrived."""
        return (set(alive) & self.seen) - self.counted

    def missing(self) -> list[str]:
        """Roles seen during the run whose counters never arrived, sorted."""
        return sorted(self.seen - self.counted)

    def is_over(self, now: float, alive: Set[str], last_message: float) -> bool:
        """Whether the run is over: stopped and the plant finished, then either nobody alive is
        awaited and all is quiet, or the grace (counted from the plant's finish) has run out."""
        if self.stopped_at is None:
            return False
        if PLANT in alive and PLANT not in self.counted:  # it still runs: that stop was not its
            self.plant_done_at = None
            return False
        if self.plant_done_at is None:
            self.plant_done_at = now
        if now - self.plant_done_at > self.grace:
            return True
        return not self.awaited(alive) and now - last_message > QUIET
