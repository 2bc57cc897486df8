"""Which gains a vehicle runs on a topology: its gain book, a design of its own, or a stopgap.

A failure set the book lacks is designed on demand, the same way on every
survivor (same inputs, same gains), in a process of its own at the lowest CPU
priority: at 32 vehicles a design holds Python's lock for seconds, and 31
vehicles designing in a thread beside their steps, on two cores, put the platoon
seconds behind its clock, which took more links down and asked for more designs. Until
the design is ready, or for good if no gain exists (a design failed, or the
survivors are split, which no gain can mend and none is tried for), the vehicle
runs a stopgap: the book's gains for the dead vehicles (links all up), else the
nominal ones, restricted to the survivors and the in-links still up. No design,
possibly poor, but it keeps every sub-group tracking, and it is built from the
book every time, so an in-link that comes back is summed over again.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Set
from concurrent.futures import Future, ProcessPoolExecutor

from platoon.core.config import Config
from platoon.core.graph import Scenario, scenario_id, surviving_network
from platoon.core.observer import LocalObserver
from platoon.deploy.wire import SwitchReason
from vehicle_agent.topology import restrict_observer

__all__ = ["DESIGN_NICENESS", "GainSelection", "design_local_observer"]

log = logging.getLogger("platoon")

#: Niceness of the process that designs on demand: it gets only the CPU the steps leave.
DESIGN_NICENESS = 19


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
        # Started at the first design: a vehicle that never designs has no such process.
        self._designer = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=os.nice,
            initargs=(DESIGN_NICENESS,),
        )
        self._designs: dict[str, Future] = {}
        self._no_gain: set[str] = set()  # failed designs, split survivors

    def select(
        self, wanted: str, dead: frozenset[int], down: frozenset, current: LocalObserver, heard: Set[int]
    ) -> tuple[LocalObserver | None, SwitchReason | None]:
        """The gains for scenario ``wanted`` and why; ``(None, None)`` when ``current`` stays.

        ``heard`` holds the live vehicles whose in-links into this one are up,
        over which a stopgap may sum.
        """
        if wanted in self.book:
            return self.book[wanted], SwitchReason.BOOK
        if wanted not in self._designs and wanted not in self._no_gain:
            if surviving_network(self.config.network, dead, down).is_strongly_connected():
                self._designs[wanted] = self._designer.submit(
                    design_local_observer, self.config, self.vehicle, dead, down
                )
            else:
                self._no_gain.add(wanted)  # the agent reports the split as it switches
        design = self._designs.get(wanted)
        if design is not None and design.done() and wanted not in self._no_gain:
            if design.exception() is None:
                self.book[wanted] = design.result()
                return self.book[wanted], SwitchReason.DESIGNED
            self._no_gain.add(wanted)
            log.error("vehicle %d: no gains for %s: %s", self.vehicle, wanted, design.exception())
        # From the book, not from ``current``: a stopgap of a stopgap would never sum over a
        # recovered in-link again (32 vehicles that had all lost their in-links stayed alone).
        base = self.book.get(scenario_id(dead, frozenset()), self.book["nominal"])
        survivors = tuple(v for v in base.vehicles if v not in dead)
        stopgap = restrict_observer(base, survivors, heard)
        if stopgap.vehicles == current.vehicles and stopgap.in_neighbors == current.in_neighbors:
            return None, None
        waiting = wanted not in self._no_gain
        return stopgap, SwitchReason.STOPGAP_WAITING if waiting else SwitchReason.STOPGAP_NO_GAIN

    def close(self) -> None:
        """Stop the designer, and end a design still running: at 32 vehicles one takes up to a
        minute, which the vehicle's exit would wait for (the executor itself cannot end it)."""
        self._designer.shutdown(wait=False, cancel_futures=True)
        for worker in multiprocessing.active_children():  # the designer's: the vehicle has no other
            worker.terminate()
            worker.join()
