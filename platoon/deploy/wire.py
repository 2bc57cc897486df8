"""Key expressions and the wire schema: the one module that knows what travels on Zenoh.

Every kind of message is declared once, in :data:`KINDS`: its key expression
under ``platoon/<run>/``, its Python form (the dataclasses below), and its
fields, each with a kind that says how it is checked, encoded and described.
:func:`encode`, :func:`decode`, :func:`parse_key`, the JSON schemas of the
Foxglove export (:data:`JSON_SCHEMAS`) and the formats reference,
``docs/formats.md`` (``python -m platoon.deploy.reference``), are all derived
from it.

Payloads are msgpack maps; a state (``x``, ``xhat``) is the bytes of its
float64 numbers, little-endian, in a msgpack bin; ``v`` is the format version.
:func:`decode` checks everything a hostile or broken sender could get wrong and
raises :class:`WireError` with the reason; receivers count and log those and
carry on.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property
from typing import ClassVar

import msgpack
import numpy as np

from platoon.core.errors import PlatoonError
from platoon.core.misbehaviour import SENSOR_FAULTS
from platoon.core.monitor import TESTS, Alarm

__all__ = [
    "ENCODING",
    "FAULT_ACTIONS",
    "FORMAT_VERSION",
    "JSON_SCHEMAS",
    "KEY_EXPRESSIONS",
    "KINDS",
    "ROAD_ACTIONS",
    "SIGNATURE_BYTES",
    "Alarm",
    "Estimate",
    "Fault",
    "Field",
    "Keys",
    "LinkGap",
    "LinkMessage",
    "LogDecoder",
    "Measurement",
    "MessageKind",
    "NewsItem",
    "RoundMessage",
    "Stats",
    "Stop",
    "SwitchReason",
    "Topology",
    "Truth",
    "WireError",
    "decode",
    "encode",
    "json_form",
    "message_kind",
    "parse_key",
    "validate_run_name",
]

#: The format this code writes. Format 2 carries a state as the bytes of its float64 numbers;
#: format 1 carried it as a list of floats, a float object each: a 32-vehicle link message took
#: 15.6 us to decode and 6.7 us to encode, 10.8 and 2.5 now, and 947 bytes, 851 now.
#: :func:`decode` reads both: older logs, and older peers.
FORMAT_VERSION = 2
_READ_VERSIONS = (1, 2)
ENCODING = "application/msgpack"
_RUN_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: Largest payload a receiver unpacks (a 32-vehicle estimate is ~840 B).
MAX_PAYLOAD = 1 << 20
#: Longest one-way delay a fault may set [ms]: a message held longer is a lost one.
MAX_DELAY_MS = 60_000.0
#: Bytes of a relayed measurement's signature (Ed25519).
SIGNATURE_BYTES = 64


class WireError(PlatoonError, ValueError):
    """A message that is rejected: malformed, from the wrong sender, or the wrong shape."""


def validate_run_name(run: str) -> str:
    """Return ``run`` if it is safe inside a key expression (letters, digits, ``_``, ``-``)."""
    if not _RUN_NAME.match(run):
        raise ValueError(f"run name {run!r} must be 1-64 letters, digits, '_' or '-'")
    return run


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        validate_run_name(self.run)

    @cached_property
    def root(self) -> str:
        return f"platoon/{self.run}"

    @property
    def everything(self) -> str:
        """All keys of the run (what the logger subscribes to)."""
        return f"{self.root}/**"

    def meas(self, vehicle: int) -> str:
        return f"{self.root}/plant/meas/{vehicle}"

    @property
    def truth(self) -> str:
        return f"{self.root}/plant/truth"

    def link(self, src: int, dst: int) -> str:
        return f"{self.root}/link/{src}/{dst}"

    def links_to(self, dst: int) -> str:
        """Every link into ``dst`` (a vehicle's one subscription for its in-neighbours)."""
        return f"{self.root}/link/*/{dst}"

    def links_from(self, src: int) -> str:
        """Every link out of ``src``."""
        return f"{self.root}/link/{src}/*"

    def reports(self, vehicle: int) -> tuple[str, str, str, str]:
        """What ``vehicle`` publishes besides its links and its counters: its estimate, its
        switches, its announcements and its alarms (one list for its publishers and its grant)."""
        return (self.est(vehicle), self.topology(vehicle), self.announcement(vehicle), self.alarm(vehicle))

    def alarm(self, vehicle: int) -> str:
        """Vehicle ``vehicle``'s alarms about what its in-neighbours sent, which every vehicle follows."""
        return f"{self.root}/alarm/{vehicle}"

    @property
    def all_alarms(self) -> str:
        return f"{self.root}/alarm/*"

    def est(self, vehicle: int) -> str:
        return f"{self.root}/est/{vehicle}"

    @property
    def all_estimates(self) -> str:
        return f"{self.root}/est/*"

    @property
    def stop(self) -> str:
        return f"{self.root}/control/stop"

    def stats(self, role: str) -> str:
        return f"{self.root}/stats/{role}"

    def topology(self, vehicle: int) -> str:
        """Vehicle ``vehicle``'s switches of gains (for the log: no vehicle needs another's)."""
        return f"{self.root}/topology/{vehicle}"

    def announcement(self, vehicle: int) -> str:
        """Vehicle ``vehicle``'s announcements of its in-links down or back, which every vehicle follows."""
        return f"{self.root}/announce/{vehicle}"

    @property
    def all_announcements(self) -> str:
        return f"{self.root}/announce/*"

    @property
    def fault(self) -> str:
        return f"{self.root}/control/fault"

    @property
    def recorded(self) -> str:
        """The logger's queryable: its reply means every message sent before the query reached it."""
        return f"{self.root}/logger/recorded"

    def alive(self, role: str) -> str:
        return f"{self.root}/alive/{role}"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/*"

    def ready(self, role: str) -> str:
        """A vehicle's second token: it has seen every vehicle alive (the plant starts on them)."""
        return f"{self.root}/ready/{role}"

    @property
    def all_ready(self) -> str:
        return f"{self.root}/ready/*"


@dataclass(frozen=True)
class Measurement:
    k: int
    t: float
    y: float


@dataclass(frozen=True)
class Truth:
    k: int
    t: float
    vehicles: tuple[int, ...]
    x: np.ndarray


@dataclass(frozen=True)
class LinkMessage:
    k: int
    src: int
    y: float
    xhat: np.ndarray
    vehicles: tuple[int, ...]
    placed: tuple[int, ...] = ()  # vehicles whose states in xhat are a guess (back after a partition)
    # The step from which xhat is again exactly what the design makes it: news was missed, here or
    # in an estimate mixed in since (0: it always was). Until then no exact agreement is tested.
    exact_from: int = 0


@dataclass(frozen=True)
class LinkGap:
    """Stand-in for a link message the emulated network dropped (so lockstep need not time out)."""

    k: int
    src: int
    round: int = 1  # the round of the step whose message it stands for (rounds > 1)


@dataclass(frozen=True)
class NewsItem:
    """One vehicle's measurement as it is relayed, signed by that vehicle (empty: the bus is open)."""

    vehicle: int
    k: int
    y: float
    signature: bytes = b""


@dataclass(frozen=True)
class RoundMessage:
    """Round ``round`` of step ``k`` on a link: the news its sender learned in the round before."""

    k: int
    round: int
    src: int
    news: tuple[NewsItem, ...]


@dataclass(frozen=True)
class Estimate:
    k: int
    vehicle: int
    vehicles: tuple[int, ...]
    xhat: np.ndarray
    placed: tuple[int, ...] = ()  # vehicles whose states in xhat are a guess, not an estimate


@dataclass(frozen=True)
class Stop:
    k: int


@dataclass(frozen=True)
class Stats:
    """Counters of one process: ``sent``, ``received``, ``missed``, ``rejected:<reason>``..."""

    role: str
    counts: dict[str, int]


class SwitchReason(StrEnum):
    """Why a vehicle runs the gains it switched to (``reason`` of a topology message)."""

    #: The gain book has the survivors' scenario.
    BOOK = "gain book"
    #: The vehicle designed the survivors' gains itself (a failure set the book lacks).
    DESIGNED = "designed on demand"
    #: Its old gains restricted to the survivors, while the design runs.
    STOPGAP_WAITING = "old gains over the survivors, until the design is ready"
    #: Its old gains restricted to the survivors, for good: no gain exists (the survivors are split).
    STOPGAP_NO_GAIN = "old gains over the survivors, no gain exists"
    #: Rounds within the sample: the survivors' network, with no gains to switch (relayed news).
    RELAY = "relayed news over the survivors"
    #: Not a switch: a receiver announces which of its in-links are down from step ``k``.
    ANNOUNCE = "announce"


@dataclass(frozen=True)
class Topology:
    """A vehicle's switch to the network of the surviving vehicles and working links.

    Or, with reason :attr:`SwitchReason.ANNOUNCE`, a receiver's word on its own
    in-links (``down``) from step ``k`` on.
    """

    k: int
    vehicle: int
    scenario: str
    vehicles: tuple[int, ...]
    dead: tuple[int, ...]
    down: tuple[tuple[int, int], ...]
    reason: SwitchReason

    @property
    def is_switch(self) -> bool:
        """Whether the vehicle switched gains (every reason but an announcement)."""
        return self.reason is not SwitchReason.ANNOUNCE


#: Fault actions: cut or restore a link; set its loss (``p`` Bernoulli, or Gilbert-Elliott) or
#: its one-way delay (``ms``, with Gaussian jitter ``jitter_ms``); fail vehicle ``src``'s sensor
#: (``sensor``: ``kind``, ``size``, ``steps``, ``p`` its spikes' probability, the plant applies it);
#: let an isolated vehicle ``src`` back in (``clear``); vehicle ``src`` has left the road (``leave``,
#: the SUMO plant's: it is out of the platoon, a node failure for the others) or entered it again
#: (``enter``: measured again, it rejoins).
FAULT_ACTIONS = ("link-down", "link-up", "loss", "delay", "sensor", "clear", "leave", "enter")
#: The faults only the plant puts (its vehicles' comings and goings), not an operator's.
ROAD_ACTIONS = ("leave", "enter")


@dataclass(frozen=True)
class Fault:
    """A fault injected into the emulated network by ``platoon fault`` or a scenario.

    ``loss`` is Bernoulli with drop probability ``p`` when ``p_bad`` is 0, else
    Gilbert-Elliott: good -> bad with ``p``, bad -> good with ``p_bad``, dropping
    every message in the bad state. ``delay`` holds every message back ``ms``
    plus Gaussian jitter of standard deviation ``jitter_ms``. The sender
    applies it from its step ``k`` on (0: at once), so a scenario's fault hits
    the same sample in every run.
    """

    action: str
    src: int
    dst: int
    p: float = 0.0
    p_bad: float = 0.0
    k: int = 0
    ms: float = 0.0
    jitter_ms: float = 0.0
    kind: str = ""
    size: float = 0.0
    steps: int = 0


Message = (
    Measurement
    | Truth
    | LinkMessage
    | LinkGap
    | RoundMessage
    | Estimate
    | Stop
    | Stats
    | Topology
    | Fault
    | Alarm
)


_INT_ONLY, _FLOAT_ONLY = frozenset({int}), frozenset({float})
_FLOAT64 = np.dtype("<f8")
_REASONS = tuple(reason.value for reason in SwitchReason)
_SCHEMA = "https://json-schema.org/draft/2020-12/schema"


# -- field kinds: how one field is checked, encoded and described -------------------------------


class _FieldKind:
    """How one kind of field is read from a decoded map (with every check), written, and described."""

    schema: ClassVar[dict] = {}

    def load(self, data: dict, name: str, loaded: dict) -> object:
        """The field's value from ``data``; ``loaded`` holds the fields read before it."""
        raise NotImplementedError

    def dump(self, value: object) -> object:
        return value


class _Integer(_FieldKind):
    def __init__(self, low: int) -> None:
        self.low, self.schema = low, {"type": "integer", "minimum": low}

    def load(self, data, name, loaded):
        value = data.get(name)
        if not isinstance(value, int) or isinstance(value, bool) or value < self.low:
            raise WireError(f"'{name}' must be an integer >= {self.low}, got {value!r}")
        return value


class _Number(_FieldKind):
    def __init__(self, low: float | None = None, high: float | None = None) -> None:
        self.low, self.high = low, high
        bounds = {"minimum": low, "maximum": high}
        self.schema = {"type": "number", **{k: v for k, v in bounds.items() if v is not None}}

    def load(self, data, name, loaded):
        value = data.get(name)
        if not isinstance(value, float | int) or isinstance(value, bool) or not math.isfinite(value):
            raise WireError(f"'{name}' must be a finite number, got {value!r}")
        if (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
            raise WireError(f"'{name}' must lie in [{self.low}, {self.high}], got {value!r}")
        return float(value)

    def dump(self, value):
        return float(value)


class _Text(_FieldKind):
    schema: ClassVar[dict] = {"type": "string"}

    def load(self, data, name, loaded):
        value = data.get(name)
        if not isinstance(value, str):
            raise WireError(f"'{name}' must be a string, got {value!r}")
        return value


class _Choice(_FieldKind):
    """One of a fixed set of strings; loaded as ``convert(value)`` (an enum, say)."""

    def __init__(self, values: tuple[str, ...], convert=str) -> None:
        self.values, self.convert, self.schema = values, convert, {"enum": list(values)}

    def load(self, data, name, loaded):
        value = data.get(name)
        if value not in self.values:
            raise WireError(f"'{name}' must be one of {', '.join(map(repr, self.values))}, got {value!r}")
        return self.convert(value)

    def dump(self, value):
        return str(value)


class _Vehicles(_FieldKind):
    """The vehicles a state covers: distinct ids >= 1, in state order."""

    schema: ClassVar[dict] = {"type": "array", "items": {"type": "integer", "minimum": 1}}

    def load(self, data, name, loaded):
        value = data.get(name)
        if (
            type(value) is not list
            or not value
            or set(map(type, value)) != _INT_ONLY  # bool is an int, but not its type
            or min(value) < 1
            or len(set(value)) != len(value)
        ):
            raise WireError(f"'{name}' must be a list of distinct ids >= 1, got {value!r}")
        return tuple(value)

    def dump(self, value):
        return list(value)


class _Ids(_FieldKind):
    schema: ClassVar[dict] = {"type": "array", "items": {"type": "integer", "minimum": 1}}

    def load(self, data, name, loaded):
        value = data.get(name)
        if not isinstance(value, list) or not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value
        ):
            raise WireError(f"'{name}' must be a list of vehicle ids")
        return tuple(value)

    def dump(self, value):
        return list(value)


class _Links(_FieldKind):
    schema: ClassVar[dict] = {
        "type": "array",
        "items": {"type": "array", "items": {"type": "integer", "minimum": 1}, "minItems": 2, "maxItems": 2},
    }

    def load(self, data, name, loaded):
        value = data.get(name)
        if not isinstance(value, list) or not all(
            isinstance(link, list)
            and len(link) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in link)
            for link in value
        ):
            raise WireError(f"'{name}' must be a list of [src, dst] links")
        return tuple((src, dst) for src, dst in value)

    def dump(self, value):
        return [list(link) for link in value]


class _State(_FieldKind):
    """float64 numbers, 3 per vehicle of the field ``vehicles`` (read before it): the bytes of
    each, little-endian, in a msgpack bin (format 1: a list of floats; the JSON export: a list)."""

    schema: ClassVar[dict] = {"type": "array", "items": {"type": "number"}, "x-msgpack": "bin"}

    def load(self, data, name, loaded):
        size = 3 * len(loaded["vehicles"])
        value = data.get(name)
        if data["v"] == 1:
            return _state_of_floats(value, name, size)
        if type(value) is not bytes or len(value) != 8 * size:
            raise WireError(f"'{name}' must be the bytes of {size} float64 numbers")
        x = np.frombuffer(value, dtype=_FLOAT64)  # read-only: a message's arrays are not to be written
        if not np.isfinite(x).all():
            raise WireError(f"'{name}' must hold {size} finite numbers")
        return x

    def dump(self, value):
        return np.asarray(value, dtype=_FLOAT64).tobytes()


def _state_of_floats(value: object, name: str, size: int) -> np.ndarray:
    """A format-1 state: a list of ``size`` finite floats."""
    if type(value) is not list or len(value) != size:
        raise WireError(f"'{name}' must be a list of {size} numbers")
    # Checked in Python: for a few dozen numbers that is faster than numpy, and numpy would
    # take a string such as "1.5" for a number.
    if set(map(type, value)) != _FLOAT_ONLY:
        raise WireError(f"'{name}' must hold float64 numbers only")
    if not all(map(math.isfinite, value)):
        raise WireError(f"'{name}' must hold {size} finite numbers")
    return np.array(value)


class _News(_FieldKind):
    """Relayed measurements: ``[vehicle, step, position, signature]`` each, none of a step after
    the message's own (``k``, read before it)."""

    schema: ClassVar[dict] = {
        "type": "array",
        "items": {
            "type": "array",
            "prefixItems": [
                {"type": "integer", "minimum": 1},
                {"type": "integer", "minimum": 1},
                {"type": "number"},
                {
                    "type": "string",
                    "x-msgpack": "bytes",
                    "description": f"{SIGNATURE_BYTES} bytes, or none (JSON: hex digits)",
                },
            ],
            "minItems": 4,
            "maxItems": 4,
        },
    }

    def load(self, data, name, loaded):
        value = data.get(name)
        if type(value) is not list:
            raise WireError(f"'{name}' must be a list of [vehicle, step, position, signature]")
        news = []
        for item in value:
            if not (type(item) is list and len(item) == 4):
                raise WireError(f"'{name}' must be a list of [vehicle, step, position, signature]")
            vehicle, step, y, signature = item
            if not (type(vehicle) is int and vehicle >= 1 and type(step) is int and 1 <= step <= loaded["k"]):
                raise WireError(
                    f"'{name}': news of vehicle {vehicle!r} at step {step!r} (message of {loaded['k']})"
                )
            if type(y) is not float or not math.isfinite(y):
                raise WireError(f"'{name}': a position must be a finite float, got {y!r}")
            if type(signature) is not bytes or len(signature) not in (0, SIGNATURE_BYTES):
                raise WireError(f"'{name}': a signature must be {SIGNATURE_BYTES} bytes or none")
            news.append(NewsItem(vehicle, step, y, signature))
        return tuple(news)

    def dump(self, value):
        return [[item.vehicle, item.k, float(item.y), item.signature] for item in value]


class _Counts(_FieldKind):
    schema: ClassVar[dict] = {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}}

    def load(self, data, name, loaded):
        counts = data.get(name)
        if not isinstance(counts, dict):
            raise WireError(f"'{name}' must be a map of counts")
        if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts.values()):
            raise WireError("stats counts must be integers >= 0")
        return {str(key): count for key, count in counts.items()}

    def dump(self, value):
        return dict(value)


_STEP, _STEP_1, _ID, _ROUND = _Integer(0), _Integer(1), _Integer(1), _Integer(1)


@dataclass(frozen=True)
class Field:
    """One field of a message: its name on the wire (and in the dataclass), kind and meaning."""

    name: str
    kind: _FieldKind
    description: str
    #: What a payload without the field means (a field added after logs were recorded without
    #: it); ``None``: the field is required.
    default: object = None


@dataclass(frozen=True)
class MessageKind:
    """Everything about one kind of message, declared once.

    ``key`` is its key expression under ``platoon/<run>/`` (``<name>`` a part
    taken from the key); ``fields`` its map's fields in wire order, beside
    ``v``; ``marker`` a field of constant value that tells this form from
    another on the same key (a link's gap); ``check`` what must hold between
    the payload and the key (the sender of a link is the key's, say).
    """

    name: str
    key: str
    type: type
    description: str
    fields: tuple[Field, ...]
    marker: tuple[str, object] | None = None
    check: Callable[[dict, dict[str, str]], None] | None = None

    @cached_property
    def loaders(self) -> tuple[tuple[str, Callable[[dict, str, dict], object]], ...]:
        """``(name, load)`` of every field, in order: what :func:`decode` runs."""
        return tuple((field.name, _loader(field)) for field in self.fields)

    def json_schema(self, title: str) -> dict:
        """The JSON schema of this kind's payload (``v``, the marker and every field)."""
        properties = {"v": {"const": FORMAT_VERSION, "description": "format version"}}
        if self.marker is not None:
            properties[self.marker[0]] = {"const": self.marker[1], "description": "marks this form"}
        properties |= {f.name: {**f.kind.schema, "description": f.description} for f in self.fields}
        return {
            "$schema": _SCHEMA,
            "title": title,
            "description": self.description,
            "type": "object",
            "properties": properties,
            "required": [name for name in properties if name not in self._optional],
            "additionalProperties": False,
        }

    @cached_property
    def _optional(self) -> frozenset[str]:
        return frozenset(field.name for field in self.fields if field.default is not None)


def _loader(field: Field) -> Callable[[dict, str, dict], object]:
    """The field's kind's ``load``, or, for a field with a default, one that takes its absence too."""
    if field.default is None:
        return field.kind.load
    load, default = field.kind.load, field.default
    return lambda data, name, loaded: load(data, name, loaded) if name in data else default


def _sender_is_the_keys(part: str, field: str):
    def check(values: dict, key: dict[str, str]) -> None:
        if values[field] != int(key[part]):
            what = "sender" if field == "src" else field
            raise WireError(f"{what} {values[field]} does not match the key's {key[part]}")

    return check


_link_sender_check = _sender_is_the_keys("src", "src")
_vehicle_check = _sender_is_the_keys("i", "vehicle")


def _announcement_check(values: dict, key: dict[str, str]) -> None:
    _vehicle_check(values, key)
    if values["reason"] is not SwitchReason.ANNOUNCE:
        raise WireError(f"an announcement's reason is {values['reason'].value!r}, not 'announce'")


def _link_check(values: dict, key: dict[str, str]) -> None:
    _link_sender_check(values, key)
    src, dst = int(key["src"]), int(key["dst"])
    if src not in values["vehicles"] or dst not in values["vehicles"]:
        raise WireError(f"link {src} -> {dst} is outside the estimate's vehicles {values['vehicles']}")
    _placed_check(values)


def _placed_check(values: dict) -> None:
    if not set(values["placed"]) <= set(values["vehicles"]):
        raise WireError(f"placed vehicles {values['placed']} are not all in {values['vehicles']}")


def _estimate_check(values: dict, key: dict[str, str]) -> None:
    _sender_is_the_keys("i", "vehicle")(values, key)
    _placed_check(values)


def _stats_check(values: dict, key: dict[str, str]) -> None:
    if values["role"] != key["role"]:
        raise WireError(f"stats must name role {key['role']!r} and hold a map of counts")


_K = Field("k", _STEP, "step")
_VEHICLES = Field("vehicles", _Vehicles(), "the vehicles the state covers, in state order")
_XHAT = Field("xhat", _State(), "estimate of the vehicles' (p, v, a), 3 per vehicle")
_SRC = Field("src", _ID, "sender (must match the key)")
_PLACED = Field(
    "placed",
    _Ids(),
    "vehicles whose states in xhat are only placed in formation, not estimated (just back after a"
    " partition or a rejoin): receivers leave them out of those vehicles' consensus (absent: none)",
    (),
)
#: A vehicle's switches and its announcements carry the same fields, on keys of their own.
_TOPOLOGY_FIELDS = (
    Field("k", _STEP, "first step in force"),
    Field("vehicle", _ID, "the vehicle (must match the key)"),
    Field("scenario", _Text(), "the gain book scenario, e.g. nominal, node-3, link-1-3"),
    Field("vehicles", _Vehicles(), "the vehicles its estimate covers from then on"),
    Field("dead", _Ids(), "vehicles it counts as dead"),
    Field("down", _Links(), "links it counts as down ([src, dst])"),
    Field("reason", _Choice(_REASONS, SwitchReason), "why (announce: not a switch)"),
)

#: Every kind of message, in the order of the formats reference. Forms that share a key (a link
#: and its gap) stand together, the one with a marker first.
KINDS: tuple[MessageKind, ...] = (
    MessageKind(
        "meas",
        "plant/meas/<i>",
        Measurement,
        "vehicle i's own position sensor",
        (_K, Field("t", _Number(), "time [s]"), Field("y", _Number(), "measured position [m]")),
    ),
    MessageKind(
        "truth",
        "plant/truth",
        Truth,
        "the true state, for evaluation only: no vehicle reads it",
        (
            _K,
            Field("t", _Number(), "time [s]"),
            _VEHICLES,
            Field("x", _State(), "true (p, v, a) of every vehicle"),
        ),
    ),
    MessageKind(
        "link",
        "link/<src>/<dst>",
        LinkGap,
        "the emulated network dropped this step's message (lockstep runs only)",
        (
            Field("k", _STEP_1, "step"),
            _SRC,
            Field("round", _ROUND, "the round of the step it stands for (absent: 1)", 1),
        ),
        marker=("gap", True),
        check=_link_sender_check,
    ),
    MessageKind(
        "link",
        "link/<src>/<dst>",
        RoundMessage,
        "round `round` of step k ([network] rounds > 1): the news the sender learned in the round before",
        (
            Field("k", _STEP_1, "step"),
            Field("round", _ROUND, "the round, 1 .. rounds"),
            _SRC,
            Field(
                "news",
                _News(),
                "measurements [vehicle, step, position, signature], each signed by its vehicle (Ed25519,"
                " none on an open bus)",
            ),
        ),
        marker=("relay", True),
        check=_link_sender_check,
    ),
    MessageKind(
        "link",
        "link/<src>/<dst>",
        LinkMessage,
        "the sender's measurement of step k and its estimate of step k - 1",
        (
            Field("k", _STEP_1, "step"),
            _SRC,
            Field("y", _Number(), "the sender's measured position [m]"),
            _VEHICLES,
            _XHAT,
            _PLACED,
            Field(
                "exact_from",
                _STEP,
                "the step from which xhat is again as designed (news missed here or upstream; absent: 0)",
                0,
            ),
        ),
        check=_link_check,
    ),
    MessageKind(
        "est",
        "est/<i>",
        Estimate,
        "vehicle i's estimate after step k",
        (
            Field("k", _STEP_1, "step"),
            Field("vehicle", _ID, "the estimating vehicle (must match the key)"),
            _VEHICLES,
            _XHAT,
            _PLACED,
        ),
        check=_estimate_check,
    ),
    MessageKind(
        "stop",
        "control/stop",
        Stop,
        "the plant's last step: every process ends",
        (Field("k", _STEP, "last step"),),
    ),
    MessageKind(
        "stats",
        "stats/<role>",
        Stats,
        "a process's message counters, sent as it ends",
        (
            Field("role", _Text(), "the process (must match the key)"),
            Field(
                "counts",
                _Counts(),
                "sent, received, rejected and rejected:<why>, missed and missed:<src>, sessions lost,"
                " dropped...",
            ),
        ),
        check=_stats_check,
    ),
    MessageKind(
        "topology",
        "topology/<i>",
        Topology,
        "vehicle i switched gains from step k on (in logs of earlier versions, also its announcements)",
        _TOPOLOGY_FIELDS,
        check=_vehicle_check,
    ),
    MessageKind(
        "announce",
        "announce/<i>",
        Topology,
        "vehicle i announced its in-links down (or back) from step k: reason announce",
        _TOPOLOGY_FIELDS,
        check=_announcement_check,
    ),
    MessageKind(
        "fault",
        "control/fault",
        Fault,
        "cut or restore a link, or set its loss or delay, from step k (platoon fault, scenarios)",
        (
            Field("action", _Choice(FAULT_ACTIONS), "what to do to the link"),
            Field("src", _ID, "the link's sender, who applies it"),
            Field("dst", _ID, "the link's receiver"),
            Field("p", _Number(0, 1), "loss: drop probability (Bernoulli), or good -> bad (Gilbert-Elliott)"),
            Field("p_bad", _Number(0, 1), "loss: bad -> good (0: Bernoulli)"),
            Field("k", _STEP, "first step in force (0: at once)"),
            Field("ms", _Number(0, MAX_DELAY_MS), "delay: one-way delay [ms] (absent: 0)", 0.0),
            Field("jitter_ms", _Number(0, MAX_DELAY_MS), "delay: its jitter's standard deviation [ms]", 0.0),
            Field("kind", _Choice(("", *SENSOR_FAULTS)), "sensor: the kind of fault (absent: none)", ""),
            Field("size", _Number(-1e6, 1e6), "sensor: its size, m, m/s or a factor (absent: 0)", 0.0),
            Field("steps", _STEP, "sensor: how long, 0 to the end (absent: 0)", 0),
        ),
    ),
    MessageKind(
        "alarm",
        "alarm/<i>",
        Alarm,
        "vehicle i found a neighbour's message of step k off (platoon.core.monitor): who, by which test",
        (
            _K,
            Field("vehicle", _ID, "the vehicle that raised it (must match the key)"),
            Field("suspect", _ID, "the in-neighbour whose message was off"),
            Field("test", _Choice(TESTS), "the test it failed"),
            Field("target", _ID, "the vehicle the off part is about"),
            Field("statistic", _Number(), "the test's statistic"),
            Field("threshold", _Number(), "its threshold at the configured false-alarm rate"),
        ),
        check=_vehicle_check,
    ),
)

_BY_TYPE = {kind.type: kind for kind in reversed(KINDS)}  # (the first of a type: they encode alike)
_BY_NAME: dict[str, list[MessageKind]] = {}
for _kind in KINDS:
    _BY_NAME.setdefault(_kind.name, []).append(_kind)
_BY_KEY: dict[str, list[MessageKind]] = {}
for _kind in KINDS:
    _BY_KEY.setdefault(_kind.key, []).append(_kind)
_KEY_PATTERNS = [(pattern.split("/"), kinds) for pattern, kinds in _BY_KEY.items()]

#: Key expression of each kind of message, under ``platoon/<run>/`` (``<i>``: a vehicle id).
KEY_EXPRESSIONS = {kind.name: kind.key for kind in KINDS}

#: JSON schema of each kind of message (its payload as JSON), for viewers that cannot read msgpack.
JSON_SCHEMAS = {
    name: kinds[0].json_schema(f"platoon {name}")
    if len(kinds) == 1
    else {
        "$schema": _SCHEMA,
        "title": f"platoon {name}",
        "description": " or ".join(kind.description for kind in kinds),
        "oneOf": [kind.json_schema(kind.type.__name__) for kind in kinds],
    }
    for name, kinds in {kinds[0].name: kinds for kinds in _BY_KEY.values()}.items()
}


def parse_key(keys: Keys, key: str) -> tuple[str, dict[str, str]]:
    """Which kind of message ``key`` carries, and the parts it names (``{"src": "2", "dst": "1"}``).

    Raises
    ------
    WireError
        A key outside run ``keys``, of no kind, or with a vehicle id that is not one.
    """
    name, named = _split_key(keys, key)
    return name, dict(named)


def _split_key(keys: Keys, key: str) -> tuple[str, tuple[tuple[str, str], ...]]:
    if not key.startswith(keys.root + "/"):
        raise WireError(f"key {key!r} is not in run {keys.run!r}")
    return _parse_in_run(key[len(keys.root) + 1 :])


@functools.lru_cache(maxsize=4096)  # a run has a few keys per vehicle, each parsed once; bounded for floods
def _parse_in_run(rest: str) -> tuple[str, tuple[tuple[str, str], ...]]:
    parts = rest.split("/")
    for pattern, kinds in _KEY_PATTERNS:
        if len(pattern) == len(parts) and all(
            p == q or p[0] == "<" for p, q in zip(pattern, parts, strict=True)
        ):
            named = tuple((p[1:-1], q) for p, q in zip(pattern, parts, strict=True) if p[0] == "<")
            for part, value in named:
                if part != "role" and not value.isdigit():
                    raise WireError(f"{_PART_NAMES[part]} {value!r} in the key is not a vehicle id")
            return kinds[0].name, named
    raise WireError(f"unknown key {rest!r}")


_PART_NAMES = {"i": "vehicle", "src": "sender", "dst": "receiver"}


def message_kind(keys: Keys, key: str) -> str:
    """Which of :data:`JSON_SCHEMAS` a key carries (``meas``, ``link``, ...)."""
    return parse_key(keys, key)[0]


def json_form(payload: bytes) -> dict[str, object]:
    """What the JSON export writes of ``payload``, a message that decodes: its map, a state as a
    list of floats (a state is the one bin of a map's own), a signature as hex digits."""
    data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    return {
        name: np.frombuffer(v, _FLOAT64).tolist() if type(v) is bytes else _hex(v) for name, v in data.items()
    }


def _hex(value: object) -> object:
    """``value`` with every bin inside its lists as hex digits."""
    if type(value) is bytes:
        return value.hex()
    return [_hex(item) for item in value] if type(value) is list else value


def encode(message: Message) -> bytes:
    """msgpack bytes of ``message``: the format version, its marker if any, then its fields."""
    kind = _BY_TYPE[type(message)]
    data: dict[str, object] = {"v": FORMAT_VERSION}
    if kind.marker is not None:
        data[kind.marker[0]] = kind.marker[1]
    for field in kind.fields:
        data[field.name] = field.kind.dump(getattr(message, field.name))
    return msgpack.packb(data, use_single_float=False)


def decode(keys: Keys, key: str, payload: bytes) -> Message:
    """Parse and validate one message received on ``key``.

    Raises
    ------
    WireError
        Unknown key, oversized or non-msgpack payload, wrong format version,
        missing or mistyped fields, non-finite numbers, array lengths that do
        not match ``vehicles``, or a sender that does not match the key.
    """
    name, named = _split_key(keys, key)
    return _checked(*_parse_payload(name, payload), named)


class LogDecoder:
    """:func:`decode` for a reader of a run's whole log, which parses a repeated payload once.

    A vehicle sends the same bytes on each of its out-links, so a log holds
    every link payload once per out-link, the copies side by side: each is
    parsed once, and checked against each key it came on. The last ``size``
    payloads parsed are held. Messages of one payload share its arrays: do not
    write to them.
    """

    def __init__(self, keys: Keys, size: int = 256) -> None:
        self.keys = keys
        self._parse_payload = functools.lru_cache(maxsize=size)(_parse_payload)

    def __call__(self, key: str, payload: bytes) -> Message:
        """The message ``payload`` holds on ``key``, as :func:`decode` gives it (raises WireError alike)."""
        name, named = _split_key(self.keys, key)
        return _checked(*self._parse_payload(name, payload), named)


def _parse_payload(name: str, payload: bytes) -> tuple[MessageKind, dict[str, object]]:
    """The kind of message on a key of kind ``name`` that ``payload`` holds, and its checked fields."""
    if len(payload) > MAX_PAYLOAD:
        raise WireError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several unrelated types on garbage
        raise WireError(f"payload is not msgpack ({type(error).__name__})") from None
    if not isinstance(data, dict):
        raise WireError("payload is not a msgpack map")
    if data.get("v") not in _READ_VERSIONS:
        raise WireError(f"format version {data.get('v')!r} is not {FORMAT_VERSION} (nor 1, of older logs)")
    for kind in _BY_NAME[name]:  # the form with a marker first (a link's gap)
        if kind.marker is None or data.get(kind.marker[0]) == kind.marker[1]:
            break
    values: dict[str, object] = {}
    for field, load in kind.loaders:
        values[field] = load(data, field, values)
    return kind, values


def _checked(kind: MessageKind, values: dict[str, object], named: tuple[tuple[str, str], ...]) -> Message:
    """The message of ``values``, once what must hold between them and the key's parts does."""
    if kind.check is not None:
        kind.check(values, dict(named))
    return kind.type(**values)
