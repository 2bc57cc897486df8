r"""What goes wrong without a failure: a sensor that fails, and a vehicle that lies.

A **sensor fault** changes what vehicle ``v``'s position sensor reports, ``y = p + r``, from
step ``start`` for ``steps`` steps (0: to the end), while the truth goes on as it was:

=========  ==========================================================================
``bias``   ``y + size`` (a jump of ``size`` metres)
``drift``  ``y + size (k - start + 1) T`` (``size`` metres a second)
``stuck``  the last value before ``start``, repeated
``spikes`` ``y + size`` or ``y - size``, each step with ``probability``
``noise``  ``y`` with its noise's variance times ``size``
=========  ==========================================================================

A **lie** is what a vehicle says that is not what it knows, from step ``start`` on: its
measurement (``what = "measurement"``) or its estimate of vehicle ``of`` (0: of all of them,
``what = "estimate"``), moved by ``offset + growth (k - start) T`` metres in position: the liar
runs the observer honestly on what it hears and sends the false content on its links. Or where it
is (``what = "position"``): it takes its own measurement as moved, in its observer too, and
tells what follows, a consistent lie.

Both draw from generators of their own, seeded from the run's seed and the vehicle, so the truth
and every honest measurement are those of the run without them. Pure functions of the step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from platoon.core.errors import PlatoonError

__all__ = ["LIES", "SENSOR_FAULTS", "Lie", "MisbehaviourError", "SensorFault", "SensorFaults"]

#: Kinds of sensor fault.
SENSOR_FAULTS = ("bias", "drift", "stuck", "spikes", "noise")
#: What a liar can lie about.
LIES = ("measurement", "estimate", "position")


class MisbehaviourError(PlatoonError, ValueError):
    """A sensor fault or a lie that cannot be played (an unknown kind, a vehicle not in the platoon)."""


@dataclass(frozen=True)
class SensorFault:
    """Vehicle ``vehicle``'s sensor reports wrong from step ``start`` for ``steps`` (0: to the end)."""

    vehicle: int
    kind: str
    start: int
    size: float
    steps: int = 0
    probability: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in SENSOR_FAULTS:
            raise MisbehaviourError(
                f"sensor fault kind must be one of {', '.join(SENSOR_FAULTS)}, got {self.kind!r}"
            )
        if self.start < 1 or self.steps < 0 or not 0 <= self.probability <= 1 or not math.isfinite(self.size):
            raise MisbehaviourError(
                f"sensor fault of vehicle {self.vehicle}: start >= 1, steps >= 0, probability in [0, 1]"
            )
        if self.kind == "noise" and self.size < 1:
            raise MisbehaviourError("a noise fault's size is the factor on its variance, at least 1")

    def active(self, k: int) -> bool:
        """Whether the fault is on at step ``k``."""
        return k >= self.start and (self.steps == 0 or k < self.start + self.steps)

    @classmethod
    def from_dict(cls, entry: Mapping, where: str) -> SensorFault:
        """From a ``[faults] sensor`` entry or a scenario's ``sensor`` event (``from`` is the start)."""
        known = {"vehicle", "kind", "from", "steps", "size", "probability", "step", "action"}
        if (
            not isinstance(entry, Mapping)
            or set(entry) - known
            or "vehicle" not in entry
            or "kind" not in entry
        ):
            raise MisbehaviourError(
                f"{where}: a sensor fault is {{vehicle = V, kind = K, from = STEP, size = S}} "
                "(and optionally steps, probability)"
            )
        return cls(
            vehicle=int(entry["vehicle"]),
            kind=str(entry["kind"]),
            start=int(entry.get("from", entry.get("step", 1))),
            size=float(entry.get("size", 0.0)),
            steps=int(entry.get("steps", 0)),
            probability=float(entry.get("probability", 0.0)),
        )

    def to_dict(self) -> dict:
        return {
            "vehicle": self.vehicle,
            "kind": self.kind,
            "from": self.start,
            "size": self.size,
            "steps": self.steps,
            "probability": self.probability,
        }


class SensorFaults:
    """The sensor faults of a run, applied to each step's measurements (the plant's and the sensors').

    Parameters
    ----------
    faults : sequence of SensorFault
    vehicles : tuple of int
        The measured vehicles, in the order of the measurements.
    T, noise_variance : float
    seed : int
        The run's seed: each vehicle's faults draw from ``default_rng((seed, vehicle))``.
    """

    def __init__(self, faults, vehicles, T: float, noise_variance: float, seed: int) -> None:
        self.faults = tuple(faults)
        self.vehicles, self.T, self.noise_std = tuple(vehicles), T, math.sqrt(noise_variance)
        self._seed = seed
        self._rng = {f.vehicle: np.random.default_rng((seed, 1, f.vehicle)) for f in self.faults}
        self._held: dict[int, float] = {}  # the stuck sensors' last value before the fault

    def add(self, fault: SensorFault) -> None:
        """A fault more, from its start on (an operator's, live)."""
        self.faults += (fault,)
        self._rng.setdefault(fault.vehicle, np.random.default_rng((self._seed, 1, fault.vehicle)))

    def apply(self, k: int, y: np.ndarray) -> np.ndarray:
        """Step ``k``'s measurements ``y`` as the faulty sensors report them (a copy)."""
        if not self.faults:
            return y
        y = np.array(y, dtype=float)
        for fault in self.faults:
            slot = self.vehicles.index(fault.vehicle) if fault.vehicle in self.vehicles else None
            if slot is None:
                continue
            if not fault.active(k):
                if fault.kind == "stuck":
                    self._held[fault.vehicle] = float(y[slot])
                continue
            match fault.kind:
                case "bias":
                    y[slot] += fault.size
                case "drift":
                    y[slot] += fault.size * (k - fault.start + 1) * self.T
                case "stuck":  # at its last reading before; one played live, at its first
                    y[slot] = self._held.setdefault(fault.vehicle, float(y[slot]))
                case "spikes":
                    rng = self._rng[fault.vehicle]
                    if rng.random() < fault.probability:
                        y[slot] += fault.size if rng.random() < 0.5 else -fault.size
                case "noise":
                    extra = math.sqrt(fault.size - 1.0) * self.noise_std
                    y[slot] += extra * self._rng[fault.vehicle].standard_normal()
        return y


@dataclass(frozen=True)
class Lie:
    """Vehicle ``vehicle`` says what it does not know from step ``start`` on (see the module)."""

    vehicle: int
    what: str
    start: int
    offset: float
    growth: float = 0.0
    of: int = 0

    def __post_init__(self) -> None:
        if self.what not in LIES:
            raise MisbehaviourError(f"a lie is about one of {', '.join(LIES)}, got {self.what!r}")
        if self.start < 1 or not (math.isfinite(self.offset) and math.isfinite(self.growth)):
            raise MisbehaviourError(
                f"the lie of vehicle {self.vehicle}: start >= 1, finite offset and growth"
            )

    def amount(self, k: int, T: float) -> float:
        """How far off it is at step ``k`` (0 before it starts) [m]."""
        return 0.0 if k < self.start else self.offset + self.growth * (k - self.start) * T

    def told(self, k: int, T: float, y: float, xhat: np.ndarray, vehicles: tuple[int, ...]):
        """``(y, xhat)`` as the liar tells them at step ``k`` (``xhat`` over ``vehicles``, a copy)."""
        amount = self.amount(k, T)
        if amount == 0.0:
            return y, xhat
        if self.what == "measurement":
            return y + amount, xhat
        if self.what == "position":  # its observer ran on it: what it tells follows from it
            return y, xhat
        xhat = np.array(xhat, dtype=float)
        for vehicle in vehicles if self.of == 0 else (self.of,):
            xhat[3 * vehicles.index(vehicle)] += amount
        return y, xhat

    def measured(self, k: int, T: float, y: float) -> float:
        """What the liar's own observer takes for its measurement at step ``k`` (moved: a position lie)."""
        return y + self.amount(k, T) if self.what == "position" else y

    @classmethod
    def from_dict(cls, entry: Mapping, where: str) -> Lie:
        """From a ``[faults] lie`` entry."""
        known = {"vehicle", "what", "from", "offset", "growth", "of"}
        if (
            not isinstance(entry, Mapping)
            or set(entry) - known
            or "vehicle" not in entry
            or "what" not in entry
        ):
            raise MisbehaviourError(
                f"{where}: a lie is {{vehicle = V, what = measurement | estimate | position, from = STEP,"
                " offset = M} (and optionally growth [m/s], of = VEHICLE)"
            )
        return cls(
            vehicle=int(entry["vehicle"]),
            what=str(entry["what"]),
            start=int(entry.get("from", 1)),
            offset=float(entry.get("offset", 0.0)),
            growth=float(entry.get("growth", 0.0)),
            of=int(entry.get("of", 0)),
        )

    def to_dict(self) -> dict:
        return {
            "vehicle": self.vehicle,
            "what": self.what,
            "from": self.start,
            "offset": self.offset,
            "growth": self.growth,
            "of": self.of,
        }
