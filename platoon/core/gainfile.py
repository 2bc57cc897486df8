"""Reading a gain book: each vehicle's file, and the design record.

What a vehicle loads at start-up, kept apart from the design (:mod:`platoon.core.gainbook`),
whose solvers (SciPy's linalg and optimize, a third of a second to import) a vehicle that
only reads its file never needs: 32 vehicles starting at once on two cores spent five
seconds importing them. The files' layout is described in :mod:`platoon.core.gainbook`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from platoon.core.config import Config
from platoon.core.errors import PlatoonError
from platoon.core.graph import Network
from platoon.core.model import VehicleModel
from platoon.core.monitor import MonitorModel
from platoon.core.observer import LocalObserver

__all__ = [
    "DESIGN_FILE",
    "DESIGN_FORMAT",
    "GAINS_FORMAT",
    "GainBookError",
    "design_rhos",
    "designed_for",
    "gain_file",
    "is_current",
    "load_monitor_model",
    "load_vehicle_gains",
    "monitor_entry",
    "read_design",
    "scenario_network",
]

GAINS_FORMAT = "platoon-gains/4"  # 4: the nominal scenario's monitor
DESIGN_FORMAT = "platoon-design/2"
DESIGN_FILE = "design.json"


class GainBookError(PlatoonError, ValueError):
    """A gain book that is missing, stale or malformed."""


def gain_file(directory: str | Path, vehicle: int) -> Path:
    """Path of vehicle ``vehicle``'s gain file in a gain-book directory."""
    return Path(directory) / f"vehicle-{vehicle}.msgpack"


def read_design(directory: str | Path) -> dict[str, Any]:
    """The parsed ``design.json`` of a gain book, in this version's format."""
    path = Path(directory) / DESIGN_FILE
    design = _load_design(path)
    if design["format"] != DESIGN_FORMAT:
        raise GainBookError(
            f"{path}: a {design['format']} record, this version reads {DESIGN_FORMAT}:"
            f" design the book again (platoon design CONFIG --out {path.parent})"
        )
    return design


def design_rhos(directory: str | Path) -> dict[str, float]:
    """Scenario id -> ``rho``, from the ``design.json`` of a book or a run, of any format.

    A run's copy is its record: a run recorded by an earlier version still reports.
    """
    path = Path(directory) / DESIGN_FILE
    try:
        return {str(record["id"]): float(record["rho"]) for record in _load_design(path)["scenarios"]}
    except (KeyError, TypeError, ValueError) as error:
        raise GainBookError(f"{path}: malformed scenarios ({error!r})") from None


def _load_design(path: Path) -> dict[str, Any]:
    try:
        design = json.loads(path.read_text())
    except FileNotFoundError:
        raise GainBookError(f"{path}: no gain book here (run 'platoon design')") from None
    except (OSError, json.JSONDecodeError) as error:
        raise GainBookError(f"{path}: unreadable design record ({error})") from None
    if not isinstance(design, dict) or not str(design.get("format")).startswith("platoon-design/"):
        raise GainBookError(f"{path}: not a {DESIGN_FORMAT} file")
    return design


def is_current(config: Config, directory: str | Path) -> bool:
    """True when ``directory`` holds a complete book designed for this config, in this version's format."""
    try:
        design = read_design(directory)
    except GainBookError:
        return False
    return designed_for(config, directory, design)


def designed_for(config: Config, directory: str | Path, design: dict[str, Any]) -> bool:
    """True when ``design`` is of a complete book for this config, in this version's formats.

    ``design`` is ``directory``'s record as :func:`read_design` gives it, read once by a
    caller that needs it too.
    """
    files = all(gain_file(directory, v).is_file() for v in config.network.vehicles)
    current = design.get("fingerprint") == config.design_fingerprint()
    return files and current and design.get("gains_format") == GAINS_FORMAT


def _local_observer(
    model: VehicleModel, vehicle: int, scenario_id: str, entry: Any, source: Path
) -> LocalObserver:
    try:
        vehicles = [int(v) for v in entry["vehicles"]]
        in_neighbors = [int(v) for v in entry["in_neighbors"]]
        K, N = np.frombuffer(entry["K"], dtype="<f8"), 3 * len(vehicles)
        if K.size != N * N:
            raise ValueError(f"K holds {K.size} numbers, not {N} x {N}")
        K = K.reshape(N, N)
        return LocalObserver.build(model, vehicle, vehicles, in_neighbors, entry["weights"], K)
    except (KeyError, TypeError, ValueError) as error:
        raise GainBookError(f"{source}: scenario {scenario_id!r} is malformed ({error})") from None


#: The arrays of a :class:`MonitorModel` in a gain file (each as its float64 bytes and its shape).
_MONITOR_ARRAYS = (
    "innovation_var",
    "signature",
    "onset_scale",
    "difference_var",
    "spread_threshold",
    "chi2_threshold",
)


def monitor_entry(model: MonitorModel) -> dict[str, Any]:
    """The gain file's form of one vehicle's :class:`MonitorModel`."""
    entry: dict[str, Any] = {
        "senders": list(model.senders),
        "settle": model.settle,
        "z_threshold": model.z_threshold,
    }
    for name in _MONITOR_ARRAYS:
        array = np.asarray(getattr(model, name), dtype="<f8")
        entry[name] = {"shape": list(array.shape), "data": array.tobytes()}
    return entry


def load_monitor_model(directory: str | Path, vehicle: int) -> MonitorModel | None:
    """Vehicle ``vehicle``'s monitor on the nominal network, from its gain file (None: the book has none)."""
    path = gain_file(directory, vehicle)
    nominal = _read_gain_file(path, vehicle)["scenarios"]["nominal"]
    entry = nominal.get("monitor")
    if entry is None:
        return None
    try:
        arrays = {
            name: np.frombuffer(entry[name]["data"], dtype="<f8").reshape(entry[name]["shape"])
            for name in _MONITOR_ARRAYS
        }
        return MonitorModel(
            vehicle=vehicle,
            vehicles=tuple(int(v) for v in nominal["vehicles"]),
            senders=tuple(int(v) for v in entry["senders"]),
            settle=int(entry["settle"]),
            z_threshold=float(entry["z_threshold"]),
            **arrays,
        )
    except (KeyError, TypeError, ValueError) as error:
        raise GainBookError(f"{path}: the nominal scenario's monitor is malformed ({error})") from None


def load_vehicle_gains(directory: str | Path, vehicle: int, model: VehicleModel) -> dict[str, LocalObserver]:
    """Read vehicle ``vehicle``'s gain file: scenario id -> its :class:`LocalObserver`.

    Only ``vehicle-<vehicle>.msgpack`` is opened: an agent never sees another
    vehicle's gains.
    """
    path = gain_file(directory, vehicle)
    scenarios = _read_gain_file(path, vehicle)["scenarios"]
    return {
        scenario_id: _local_observer(model, vehicle, scenario_id, entry, path)
        for scenario_id, entry in scenarios.items()
    }


def _read_gain_file(path: Path, vehicle: int) -> dict[str, Any]:
    try:
        payload = msgpack.unpackb(path.read_bytes())
    except FileNotFoundError:
        raise GainBookError(f"{path}: no gain file for vehicle {vehicle}") from None
    except (OSError, ValueError, msgpack.UnpackException) as error:
        raise GainBookError(f"{path}: unreadable gain file ({error})") from None
    if not isinstance(payload, dict) or payload.get("format") != GAINS_FORMAT:
        raise GainBookError(f"{path}: not a {GAINS_FORMAT} file")
    if payload.get("vehicle") != vehicle:
        raise GainBookError(f"{path}: holds vehicle {payload.get('vehicle')!r}, not {vehicle}")
    scenarios = payload.get("scenarios")
    if not isinstance(scenarios, dict) or "nominal" not in scenarios:
        raise GainBookError(f"{path}: has no nominal scenario")
    return payload


def scenario_network(record: dict[str, Any]) -> Network:
    """The network of a ``design.json`` scenario record."""
    return Network(tuple(record["vehicles"]), tuple(tuple(link) for link in record["links"]))
