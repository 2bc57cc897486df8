"""Which links are down: a receiver's silence and recovery streaks, and every receiver's word on its in-links.

A link ``j -> i`` is down once ``i`` has missed ``silence_steps`` messages in a
row from a live ``j``, and up again once messages of as many consecutive steps
have arrived within their step's deadline (late ones count: ``i`` no longer
waits for them; but a link whose every message misses the deadline stays
down). Only the receiver judges its in-links; it announces their state in force
``SWITCH_DELAY`` steps later, so every vehicle, itself included, switches at
the same sample. Pure bookkeeping: the agent feeds it what arrived and
publishes what it announces.
"""

from __future__ import annotations

import logging
from collections import Counter, defaultdict
from collections.abc import Iterable, Set

from platoon.core.graph import SWITCH_DELAY

__all__ = ["SWITCH_DELAY", "LinkHealth", "consecutive_steps_up_to"]

log = logging.getLogger("platoon")


Link = tuple[int, int]


def consecutive_steps_up_to(steps: Set[int], k: int) -> int:
    """Length of the run of consecutive ``steps`` that ends at ``k``.

    Or at ``k - 1`` when ``k`` is missing: step k's message may still be on its way.
    """
    last = k if k in steps else k - 1
    run = 0
    while last - run in steps:
        run += 1
    return run


class LinkHealth:
    """The down links as the receivers announced them, and vehicle ``vehicle``'s judgement of its own.

    Parameters
    ----------
    vehicle : int
        The receiver whose in-links this one judges.
    in_neighbors : iterable of int
        Its in-neighbours in the nominal network (itself left out).
    silence_steps : int
        Misses in a row before a link counts as down, and steps heard in a row
        before it counts as up again.
    """

    def __init__(self, vehicle: int, in_neighbors: Iterable[int], silence_steps: int) -> None:
        self.vehicle = vehicle
        self.in_neighbors = tuple(j for j in in_neighbors if j != vehicle)
        self.silence_steps = silence_steps
        # receiver -> [(from step, its in-links that are down)], in the order announced
        self._reports: dict[int, list[tuple[int, frozenset[Link]]]] = defaultdict(list)
        self._miss_streak: Counter[int] = Counter()
        # Steps heard on each in-link declared down. Nobody waits for such a link, so its
        # messages may arrive after their step; they still show that it works.
        self._heard_on_down: dict[int, set[int]] = defaultdict(set)

    def announced(self, receiver: int, start: int, down: Iterable[Link]) -> None:
        """Take another receiver's word on its own in-links (from its announcement)."""
        if receiver != self.vehicle:
            self._reports[receiver].append((start, frozenset(link for link in down if link[1] == receiver)))

    def own_down(self) -> frozenset[Link]:
        """This vehicle's in-links that it last announced down."""
        reports = self._reports.get(self.vehicle)
        return reports[-1][1] if reports else frozenset()

    def is_down(self, src: int) -> bool:
        """Whether the link ``src -> vehicle`` is down by this vehicle's own word."""
        return (src, self.vehicle) in self.own_down()

    def down_at(self, k: int) -> set[Link]:
        """Links down at step ``k``: each receiver's latest announcement in force by then."""
        down: set[Link] = set()
        for reports in self._reports.values():
            in_force = [links for start, links in reports if start <= k]
            if in_force:
                down |= in_force[-1]
        return down

    def forget_superseded(self, k: int) -> None:
        """Drop the announcements that none of steps ``k`` on reads in :meth:`down_at`.

        Those are, per receiver, the ones announced before the last in force by
        ``k``: from ``k`` on that one or a later one rules. Otherwise a flapping
        link would add two a cycle for the whole run, and :meth:`down_at`, asked
        every step, would read them all.
        """
        for reports in self._reports.values():
            in_force = [index for index, (start, _) in enumerate(reports) if start <= k]
            if in_force:
                del reports[: in_force[-1]]

    def heard_late(self, src: int, k: int) -> None:
        """A message of step ``k`` came on the down link ``src -> vehicle`` after its step."""
        self._heard_on_down[src].add(k)

    def after_step(self, k: int, alive: Set[int], heard: Set[int]) -> tuple[int, frozenset[Link]] | None:
        """Count step ``k``'s silent and recovered in-links (``heard``: who sent a message for it).

        Only live senders count: a dead one is the liveliness watch's business.
        Returns ``(start, down)``, the announcement to make (in force from
        ``start = k + SWITCH_DELAY``, already recorded here), when this
        vehicle's down in-links changed; otherwise None.
        """
        threshold = self.silence_steps
        before = self.own_down()
        mine = set(before)
        for j in self.in_neighbors:
            if j not in alive:
                continue
            if (j, self.vehicle) in mine:
                steps = self._heard_on_down[j]
                if j in heard:
                    steps.add(k)
                if consecutive_steps_up_to(steps, k) >= threshold:
                    mine.discard((j, self.vehicle))
                    del self._heard_on_down[j]
                    log.warning("vehicle %d: link %d -> %d is back", self.vehicle, j, self.vehicle)
                else:  # only the last steps can still make a run
                    self._heard_on_down[j] = {step for step in steps if step >= k - threshold}
            else:
                self._miss_streak[j] = 0 if j in heard else self._miss_streak[j] + 1
                if self._miss_streak[j] >= threshold:
                    mine.add((j, self.vehicle))
                    self._miss_streak[j] = 0
                    log.warning("vehicle %d: link %d -> %d is silent: down", self.vehicle, j, self.vehicle)
        if mine == before:
            return None
        start = k + SWITCH_DELAY
        self._reports[self.vehicle].append((start, frozenset(mine)))
        return start, frozenset(mine)
