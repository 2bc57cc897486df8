"""Which gains a vehicle runs on a topology: its gain book, a design of its own, or a stopgap.

A failure set the book lacks is designed on demand, in a worker thread and the
same way on every survivor (same inputs, same gains). Until that design is
ready, or for good if no gain exists, the vehicle runs its current gains
restricted to the survivors and the in-links still up: no design, possibly
poor, but it keeps every sub-group tracking.
"""

from __future__ import annotations

import logging
from collections.abc import Set
from concurrent.futures import Future, ThreadPoolExecutor

from platoon.core.config import Config
from platoon.core.graph import Scenario, scenario_id, surviving_network
from platoon.core.observer import LocalObserver
from platoon.deploy.wire import SwitchReason
from vehicle_agent.topology import restrict_observer

__all__ = ["GainSelection", "design_local_observer"]

log = logging.getLogger("platoon")


def design_local_observer(config: Config, vehicle: int, dead: frozenset, down: frozenset) -> LocalObserver:
    """Gains for a failure set the gain book lacks, designed as ``platoon design`` would.

    Every survivor runs this on the same inputs, so all arrive at the same gains.
    """
    from platoon.core.gainbook import design_scenario  # a vehicle that never designs skips its imports

    network = surviving_network(config.network, dead, down)
    return design_scenario(config, Scenario(scenario_id(dead, down), network)).local_observer(
        config.model, vehicle
    )


class GainSelection:
    """The gains of one vehicle for each topology it meets.

    Parameters
    ----------
    config : Config
        The run's config (the design settings an on-demand design uses).
    vehicle : int
        This vehicle's id.
    book : dict of scenario id -> LocalObserver
        Its gain file; designs done on demand are added to it.
    """

    def __init__(self, config: Config, vehicle: int, book: dict[str, LocalObserver]) -> None:
        self.config, self.vehicle, self.book = config, vehicle, book
        self._designer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="design")
        self._designs: dict[str, Future] = {}
        self._failed: set[str] = set()

    def select(
        self, wanted: str, dead: frozenset[int], down: frozenset, current: LocalObserver, heard: Set[int]
    ) -> tuple[LocalObserver | None, SwitchReason | None]:
        """The gains for scenario ``wanted`` and why; ``(None, None)`` when ``current`` stays.

        ``heard`` holds the live vehicles whose in-links into this one are up,
        over which a stopgap may sum.
        """
        if wanted in self.book:
            return self.book[wanted], SwitchReason.BOOK
        if wanted not in self._designs:
            self._designs[wanted] = self._designer.submit(
                design_local_observer, self.config, self.vehicle, dead, down
            )
        design = self._designs[wanted]
        if design.done() and design.exception() is None:
            self.book[wanted] = design.result()
            return self.book[wanted], SwitchReason.DESIGNED
        if design.done() and wanted not in self._failed:
            self._failed.add(wanted)
            log.error("vehicle %d: no gains for %s: %s", self.vehicle, wanted, design.exception())
        survivors = tuple(v for v in current.vehicles if v not in dead)
        stopgap = restrict_observer(current, survivors, heard)
        if stopgap.vehicles == current.vehicles and stopgap.in_neighbors == current.in_neighbors:
            return None, None
        return stopgap, SwitchReason.STOPGAP_NO_GAIN if design.done() else SwitchReason.STOPGAP_WAITING

    def close(self) -> None:
        """Stop the designer; a design still running is abandoned."""
        self._designer.shutdown(wait=False, cancel_futures=True)
