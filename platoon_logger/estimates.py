"""Every vehicle's estimates of a run, kept as one dense array of the whole platoon's states.

A run's end reads every estimate back from the log. Kept as a dict of arrays,
one 32-vehicle estimate took 1.35 KB (its array, the array's header, a tuple,
the dict's slot) for its 768 bytes of numbers, and the run's analysis then
copied all of them into a (steps + 1, n, 3n) array: after 10 minutes at 32
vehicles, 260 MB and 175 MB more. Here they are written straight into that
array's rows, in blocks of :data:`BLOCK_STEPS` steps, and :meth:`EstimateStore.array`
hands it over without a copy.

Rows are dense only up to a frontier: :data:`BLOCK_STEPS` steps past the last
true state the log has shown so far. An estimate of a later step (a host cut
off from the plant but not from the logger, or a forgery of a far-future step)
is kept on its own, as before, so that no message can make the reader allocate
a block.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from numbers import Integral

import numpy as np

from platoon.core.model import state_indices

__all__ = ["BLOCK_STEPS", "EstimateStore", "VehicleEstimates"]

#: Steps per block of rows: 512 steps of 32 vehicles are 6.3 MB.
BLOCK_STEPS = 512
_NONE = -1  # no estimate in this row


class EstimateStore(Mapping[int, "VehicleEstimates"]):
    """The estimates of a platoon's vehicles by step, in the state layout of the whole platoon.

    Vehicle ``i``'s estimate after step ``k`` is row ``k``, slot
    ``vehicles.index(i)`` of a (steps + 1, n, 3n) array (:meth:`array`): NaN at
    the states of the vehicles it does not cover, and of those it only placed
    in formation. As a mapping, ``store[i][k]`` is ``(vehicles it covers,
    (3 len(vehicles),) array)``, and ``store`` holds the vehicles that
    estimated at least once.

    Parameters
    ----------
    vehicles : tuple of int
        The configured platoon, in state order (ids ``1..n``).
    """

    def __init__(self, vehicles: tuple[int, ...]) -> None:
        self.vehicles = tuple(vehicles)
        self._slots = {vehicle: slot for slot, vehicle in enumerate(self.vehicles)}
        self._shape = (len(self.vehicles), 3 * len(self.vehicles))
        self._rows: dict[int, np.ndarray] = {}  # block -> (BLOCK_STEPS, n, 3n)
        self._row_sets: dict[int, np.ndarray] = {}  # block -> (BLOCK_STEPS, n) index into _sets
        self._sets: list[tuple[int, ...]] = []
        self._set_index: dict[tuple[int, ...], int] = {}
        # Per set, where its states go in a row: all of it, in the usual case. Worked out per
        # estimate, that was a tenth of the time of reading a log.
        self._set_states: list[np.ndarray | slice] = []
        self._ahead: dict[tuple[int, int], tuple[int, np.ndarray]] = {}  # (vehicle, k) -> (set, xhat)
        self._estimated: set[int] = set()  # the vehicles with an estimate
        self._frontier = BLOCK_STEPS - 1  # the last step kept in rows
        self._whole: np.ndarray | None = None  # the rows of the first blocks, once array() joined them

    def in_platoon(self, vehicles: tuple[int, ...]) -> bool:
        """Whether every one of ``vehicles`` is in the platoon (an estimate of others is no estimate)."""
        return self._slots.keys() >= set(vehicles)

    def saw_step(self, k: int) -> None:
        """Note a true state of step ``k``: rows are kept dense up to :data:`BLOCK_STEPS` past it."""
        self._frontier = max(self._frontier, k + BLOCK_STEPS)

    def put(self, vehicle: int, k: int, vehicles: tuple[int, ...], xhat: np.ndarray) -> None:
        """Keep ``vehicle``'s estimate ``xhat`` (3 len(vehicles),) of ``vehicles`` after step ``k``.

        NaN entries are states it has no estimate of. ``vehicle`` and ``vehicles`` must be in the
        platoon (:meth:`in_platoon`).
        """
        self._estimated.add(vehicle)
        if k > self._frontier:
            self._ahead[vehicle, k] = (self._set(vehicles), xhat)
        else:
            self._write(vehicle, k, self._set(vehicles), xhat)

    def array(self, steps: int) -> np.ndarray:
        """(steps + 1, n, 3n) every estimate of steps ``0..steps`` (NaN where there is none).

        One array from now on, not a copy: the store's blocks become views of it,
        each copied in and let go in turn (the array's pages are touched only as
        it is filled, so the two are never held whole at once), and a second call
        that it covers returns it again. Row 0 holds no estimate (steps count
        from 1) and is the caller's to fill.
        """
        if self._whole is None or len(self._whole) <= steps:
            blocks = steps // BLOCK_STEPS + 1
            self._whole = np.empty((blocks * BLOCK_STEPS, *self._shape))
            whole_sets = np.empty((blocks * BLOCK_STEPS, self._shape[0]), dtype=np.int32)
            for block in range(blocks):
                span = slice(block * BLOCK_STEPS, (block + 1) * BLOCK_STEPS)
                self._whole[span], whole_sets[span] = self._block(block)
                self._rows[block], self._row_sets[block] = self._whole[span], whole_sets[span]
        for vehicle, k in [key for key in self._ahead if key[1] <= steps]:
            self._write(vehicle, k, *self._ahead.pop((vehicle, k)))
        return self._whole[: steps + 1]

    @property
    def vehicle_sets(self) -> list[tuple[int, ...]]:
        """Every set of vehicles an estimate covered, by the index :meth:`track` gives."""
        return self._sets

    def track(self, vehicle: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``vehicle``'s estimates by ascending step: (m,) steps, (m,) the index in
        :attr:`vehicle_sets` of the vehicles each covers, (m, 3n) their rows."""
        slot = self._slots[vehicle]
        steps, sets, rows = [], [], []
        for block, found in self._rows_of(slot):
            steps.append(block * BLOCK_STEPS + found)
            sets.append(self._row_sets[block][found, slot])
            rows.append(self._rows[block][found, slot])
        for k, (index, xhat) in self._ahead_of(vehicle):
            row = np.full((1, self._shape[1]), np.nan)
            row[0, self._set_states[index]] = xhat
            steps.append(np.array([k]))
            sets.append(np.array([index]))
            rows.append(row)
        if not steps:
            return np.zeros(0, int), np.zeros(0, int), np.zeros((0, self._shape[1]))
        order = np.argsort(np.concatenate(steps), kind="stable")  # a step kept ahead may come earlier
        return np.concatenate(steps)[order], np.concatenate(sets)[order], np.concatenate(rows)[order]

    def steps_of(self, vehicle: int) -> np.ndarray:
        """Ascending steps with an estimate of ``vehicle``."""
        steps = [block * BLOCK_STEPS + found for block, found in self._rows_of(self._slots[vehicle])]
        return np.sort(np.concatenate([*steps, np.array([k for k, _ in self._ahead_of(vehicle)], int)]))

    def __getitem__(self, vehicle: int) -> VehicleEstimates:
        if vehicle not in self._estimated:
            raise KeyError(vehicle)
        return VehicleEstimates(self, vehicle)

    def __iter__(self) -> Iterator[int]:
        return (vehicle for vehicle in self.vehicles if vehicle in self._estimated)

    def __len__(self) -> int:
        return len(self._estimated)

    def estimate(self, vehicle: int, k: int) -> tuple[tuple[int, ...], np.ndarray] | None:
        """``(vehicles, xhat)`` of ``vehicle`` after step ``k``, or None."""
        if (vehicle, k) in self._ahead:
            index, xhat = self._ahead[vehicle, k]
            return self._sets[index], xhat
        block, row = divmod(k, BLOCK_STEPS)
        if block not in self._row_sets:
            return None
        index = int(self._row_sets[block][row, self._slots[vehicle]])
        if index == _NONE:
            return None
        vehicles = self._sets[index]
        return vehicles, self._rows[block][row, self._slots[vehicle], self._set_states[index]]

    def _set(self, vehicles: tuple[int, ...]) -> int:
        """The index of ``vehicles`` among the sets of vehicles estimates have covered."""
        index = self._set_index.setdefault(vehicles, len(self._sets))
        if index == len(self._sets):
            self._sets.append(vehicles)
            self._set_states.append(slice(None) if vehicles == self.vehicles else state_indices(vehicles))
        return index

    def _write(self, vehicle: int, k: int, index: int, xhat: np.ndarray) -> None:
        """Put an estimate of the vehicles ``vehicle_sets[index]`` into row ``k`` (the last one counts)."""
        block, row = divmod(k, BLOCK_STEPS)
        rows, covers = self._block(block)
        slot = self._slots[vehicle]
        states = self._set_states[index]
        if isinstance(states, np.ndarray):
            rows[row, slot] = np.nan  # at the states it does not cover
        rows[row, slot, states] = xhat
        covers[row, slot] = index
        self._ahead.pop((vehicle, k), None)

    def _rows_of(self, slot: int) -> Iterator[tuple[int, np.ndarray]]:
        """Each block, in order, with the rows in it that hold an estimate of the vehicle in ``slot``."""
        for block, covers in sorted(self._row_sets.items()):
            yield block, np.flatnonzero(covers[:, slot] != _NONE)

    def _ahead_of(self, vehicle: int) -> list[tuple[int, tuple[int, np.ndarray]]]:
        """``vehicle``'s estimates kept ahead of the rows: (k, (set index, xhat))."""
        return [(k, kept) for (vehicle_, k), kept in self._ahead.items() if vehicle_ == vehicle]

    def _block(self, block: int) -> tuple[np.ndarray, np.ndarray]:
        if block not in self._rows:
            self._rows[block] = np.full((BLOCK_STEPS, *self._shape), np.nan)
            self._row_sets[block] = np.full((BLOCK_STEPS, self._shape[0]), _NONE, dtype=np.int32)
        return self._rows[block], self._row_sets[block]


class VehicleEstimates(Mapping[int, tuple[tuple[int, ...], np.ndarray]]):
    """One vehicle's estimates, step -> ``(vehicles, xhat)``: a view of an :class:`EstimateStore`."""

    def __init__(self, store: EstimateStore, vehicle: int) -> None:
        self._store, self._vehicle = store, vehicle

    def __getitem__(self, k: int) -> tuple[tuple[int, ...], np.ndarray]:
        found = self._store.estimate(self._vehicle, int(k)) if isinstance(k, Integral) and k >= 0 else None
        if found is None:
            raise KeyError(k)
        return found

    def __iter__(self) -> Iterator[int]:
        return iter(self._store.steps_of(self._vehicle).tolist())

    def __len__(self) -> int:
        return len(self._store.steps_of(self._vehicle))
