"""Key expressions and the wire schema: the one module that knows what travels on Zenoh.

Every kind of message is declared here once: its key expression
(:data:`KEY_EXPRESSIONS`, under ``platoon/<run>/``), its fields with their types
and meaning (:data:`JSON_SCHEMAS`), its Python form (the dataclasses below), and
how it is encoded and checked (:func:`encode`, :func:`decode`). The formats
reference, ``docs/formats.md``, is generated from these declarations
(``python -m platoon.deploy.reference``); the tests hold encode, decode and the
schemas to each other.

Payloads are msgpack maps; arrays are msgpack arrays of float64; ``v`` is the
format version. :func:`decode` checks everything a hostile or broken sender
could get wrong and raises :class:`WireError` with the reason; receivers count
and log those and carry on.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property

import msgpack
import numpy as np

from platoon.core.errors import PlatoonError

__all__ = [
    "ENCODING",
    "FAULT_ACTIONS",
    "FORMAT_VERSION",
    "JSON_SCHEMAS",
    "KEY_EXPRESSIONS",
    "Estimate",
    "Fault",
    "Keys",
    "LinkGap",
    "LinkMessage",
    "Measurement",
    "Stats",
    "Stop",
    "SwitchReason",
    "Topology",
    "Truth",
    "WireError",
    "decode",
    "encode",
    "message_kind",
    "validate_run_name",
]

FORMAT_VERSION = 1
ENCODING = "application/msgpack"
_RUN_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: Largest payload a receiver unpacks (a 32-vehicle estimate is ~900 B).
MAX_PAYLOAD = 1 << 20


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
        return f"{self.root}/topology/{vehicle}"

    @property
    def all_topology(self) -> str:
        return f"{self.root}/topology/*"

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


@dataclass(frozen=True)
class LinkGap:
    """Stand-in for a link message the emulated network dropped (so lockstep need not time out)."""

    k: int
    src: int


@dataclass(frozen=True)
class Estimate:
    k: int
    vehicle: int
    vehicles: tuple[int, ...]
    xhat: np.ndarray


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


#: Fault actions: cut or restore a link; set its loss (``p`` Bernoulli, or Gilbert-Elliott).
FAULT_ACTIONS = ("link-down", "link-up", "loss")


@dataclass(frozen=True)
class Fault:
    """A fault injected into the emulated network by ``platoon fault`` or a scenario.

    ``loss`` is Bernoulli with drop probability ``p`` when ``p_bad`` is 0, else
    Gilbert-Elliott: good -> bad with ``p``, bad -> good with ``p_bad``, dropping
    every message in the bad state. The sender applies it from its step ``k``
    on (0: at once), so a scenario's fault hits the same sample in every run.
    """

    action: str
    src: int
    dst: int
    p: float = 0.0
    p_bad: float = 0.0
    k: int = 0


Message = Measurement | Truth | LinkMessage | LinkGap | Estimate | Stop | Stats | Topology | Fault


def _floats(values: np.ndarray) -> list[float]:
    return np.asarray(values, dtype=np.float64).tolist()


def encode(message: Message) -> bytes:
    """msgpack bytes of ``message`` (arrays as float64 lists, plus the format version)."""
    match message:
        case Measurement(k, t, y):
            data = {"k": k, "t": t, "y": float(y)}
        case Truth(k, t, vehicles, x):
            data = {"k": k, "t": t, "vehicles": list(vehicles), "x": _floats(x)}
        case LinkMessage(k, src, y, xhat, vehicles):
            data = {"k": k, "src": src, "y": float(y), "xhat": _floats(xhat), "vehicles": list(vehicles)}
        case Estimate(k, vehicle, vehicles, xhat):
            data = {"k": k, "vehicle": vehicle, "vehicles": list(vehicles), "xhat": _floats(xhat)}
        case Stop(k):
            data = {"k": k}
        case Stats(role, counts):
            data = {"role": role, "counts": dict(counts)}
        case LinkGap(k, src):
            data = {"k": k, "src": src, "gap": True}
        case Topology(k, vehicle, scenario, vehicles, dead, down, reason):
            data = {
                "k": k,
                "vehicle": vehicle,
                "scenario": scenario,
                "vehicles": list(vehicles),
                "dead": list(dead),
                "down": [list(link) for link in down],
                "reason": str(reason),
            }
        case Fault(action, src, dst, p, p_bad, k):
            data = {"action": action, "src": src, "dst": dst, "p": p, "p_bad": p_bad, "k": k}
    return msgpack.packb({"v": FORMAT_VERSION, **data}, use_single_float=False)


_INT_ONLY, _FLOAT_ONLY = frozenset({int}), frozenset({float})
_REASONS = tuple(reason.value for reason in SwitchReason)


def _int(data: dict, name: str, low: int = 0) -> int:
    value = data.get(name)
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise WireError(f"'{name}' must be an integer >= {low}, got {value!r}")
    return value


def _finite(data: dict, name: str) -> float:
    value = data.get(name)
    if not isinstance(value, float | int) or isinstance(value, bool) or not math.isfinite(value):
        raise WireError(f"'{name}' must be a finite number, got {value!r}")
    return float(value)


def _vehicles(data: dict) -> tuple[int, ...]:
    value = data.get("vehicles")
    if (
        type(value) is not list
        or not value
        or set(map(type, value)) != _INT_ONLY  # bool is an int, but not its type
        or min(value) < 1
        or len(set(value)) != len(value)
    ):
        raise WireError(f"'vehicles' must be a list of distinct ids >= 1, got {value!r}")
    return tuple(value)


def _ids(data: dict, name: str) -> tuple[int, ...]:
    value = data.get(name)
    if not isinstance(value, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value
    ):
        raise WireError(f"'{name}' must be a list of vehicle ids")
    return tuple(value)


def _links(data: dict) -> tuple[tuple[int, int], ...]:
    value = data.get("down")
    if not isinstance(value, list) or not all(
        isinstance(link, list)
        and len(link) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in link)
        for link in value
    ):
        raise WireError("'down' must be a list of [src, dst] links")
    return tuple((src, dst) for src, dst in value)


def _state(data: dict, name: str, size: int) -> np.ndarray:
    value = data.get(name)
    if type(value) is not list or len(value) != size:
        raise WireError(f"'{name}' must be a list of {size} numbers")
    # Checked in Python: for a few dozen numbers that is faster than numpy, and numpy would
    # take a string such as "1.5" for a number.
    if set(map(type, value)) != _FLOAT_ONLY:
        raise WireError(f"'{name}' must hold float64 numbers only")
    if not all(map(math.isfinite, value)):
        raise WireError(f"'{name}' must hold {size} finite numbers")
    return np.array(value)


def _key_int(part: str, what: str) -> int:
    if not part.isdigit():
        raise WireError(f"{what} {part!r} in the key is not a vehicle id")
    return int(part)


def decode(keys: Keys, key: str, payload: bytes) -> Message:
    """Parse and validate one message received on ``key``.

    Raises
    ------
    WireError
        Unknown key, oversized or non-msgpack payload, wrong format version,
        missing or mistyped fields, non-finite numbers, array lengths that do
        not match ``vehicles``, or a sender that does not match the key.
    """
    if not key.startswith(keys.root + "/"):
        raise WireError(f"key {key!r} is not in run {keys.run!r}")
    parts = key[len(keys.root) + 1 :].split("/")
    if len(payload) > MAX_PAYLOAD:
        raise WireError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several unrelated types on garbage
        raise WireError(f"payload is not msgpack ({type(error).__name__})") from None
    if not isinstance(data, dict):
        raise WireError("payload is not a msgpack map")
    if data.get("v") != FORMAT_VERSION:
        raise WireError(f"format version {data.get('v')!r} is not {FORMAT_VERSION}")
    match parts:
        case ["plant", "meas", vehicle]:
            _key_int(vehicle, "vehicle")
            return Measurement(_int(data, "k"), _finite(data, "t"), _finite(data, "y"))
        case ["plant", "truth"]:
            vehicles = _vehicles(data)
            return Truth(_int(data, "k"), _finite(data, "t"), vehicles, _state(data, "x", 3 * len(vehicles)))
        case ["link", src, dst]:
            src_id, dst_id = _key_int(src, "sender"), _key_int(dst, "receiver")
            sender = _int(data, "src", 1)
            if sender != src_id:
                raise WireError(f"sender {sender} does not match the key's {src_id}")
            if data.get("gap") is True:
                return LinkGap(_int(data, "k", 1), sender)
            vehicles = _vehicles(data)
            if src_id not in vehicles or dst_id not in vehicles:
                raise WireError(f"link {src_id} -> {dst_id} is outside the estimate's vehicles {vehicles}")
            xhat = _state(data, "xhat", 3 * len(vehicles))
            return LinkMessage(_int(data, "k", 1), sender, _finite(data, "y"), xhat, vehicles)
        case ["est", vehicle]:
            vehicle_id = _key_int(vehicle, "vehicle")
            if _int(data, "vehicle", 1) != vehicle_id:
                raise WireError(f"vehicle {data.get('vehicle')!r} does not match the key's {vehicle_id}")
            vehicles = _vehicles(data)
            return Estimate(_int(data, "k", 1), vehicle_id, vehicles, _state(data, "xhat", 3 * len(vehicles)))
        case ["control", "stop"]:
            return Stop(_int(data, "k"))
        case ["topology", vehicle]:
            vehicle_id = _key_int(vehicle, "vehicle")
            if _int(data, "vehicle", 1) != vehicle_id:
                raise WireError(f"vehicle {data.get('vehicle')!r} does not match the key's {vehicle_id}")
            scenario, reason = data.get("scenario"), data.get("reason")
            if not isinstance(scenario, str):
                raise WireError("'scenario' must be a string")
            if reason not in _REASONS:
                raise WireError(f"'reason' must be one of {', '.join(map(repr, _REASONS))}, got {reason!r}")
            return Topology(
                _int(data, "k"),
                vehicle_id,
                scenario,
                _vehicles(data),
                _ids(data, "dead"),
                _links(data),
                SwitchReason(reason),
            )
        case ["control", "fault"]:
            action = data.get("action")
            if action not in FAULT_ACTIONS:
                raise WireError(f"'action' must be one of {', '.join(FAULT_ACTIONS)}, got {action!r}")
            p, p_bad = _finite(data, "p"), _finite(data, "p_bad")
            if not (0 <= p <= 1 and 0 <= p_bad <= 1):
                raise WireError("loss probabilities must lie in [0, 1]")
            return Fault(action, _int(data, "src", 1), _int(data, "dst", 1), p, p_bad, _int(data, "k"))
        case ["stats", role]:
            counts = data.get("counts")
            if data.get("role") != role or not isinstance(counts, dict):
                raise WireError(f"stats must name role {role!r} and hold a map of counts")
            if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts.values()):
                raise WireError("stats counts must be integers >= 0")
            return Stats(role, {str(name): count for name, count in counts.items()})
    raise WireError(f"unknown key {key!r}")


#: Key expression of each kind of message, under ``platoon/<run>/`` (``<i>``: a vehicle id).
KEY_EXPRESSIONS = {
    "meas": "plant/meas/<i>",
    "truth": "plant/truth",
    "link": "link/<src>/<dst>",
    "est": "est/<i>",
    "stop": "control/stop",
    "stats": "stats/<role>",
    "topology": "topology/<i>",
    "fault": "control/fault",
}

_NUMBER = {"type": "number"}
_STEP = {"type": "integer", "minimum": 0}
_ID = {"type": "integer", "minimum": 1}
_IDS = {"type": "array", "items": _ID}
_NUMBERS = {"type": "array", "items": _NUMBER}
_LINKS = {"type": "array", "items": {"type": "array", "items": _ID, "minItems": 2, "maxItems": 2}}
_PROBABILITY = {"type": "number", "minimum": 0, "maximum": 1}


def _means(schema: dict, description: str) -> dict:
    """``schema`` with what the field means."""
    return {**schema, "description": description}


def _object(title: str, description: str, **properties: dict) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": {"v": _means({"const": FORMAT_VERSION}, "format version"), **properties},
        "required": ["v", *properties],
        "additionalProperties": False,
    }


_VEHICLES = _means(_IDS, "the vehicles the state covers, in state order")
_XHAT = _means(_NUMBERS, "estimate of the vehicles' (p, v, a), 3 per vehicle")

#: JSON schema of each kind of message (its payload as JSON), for viewers that cannot read msgpack.
JSON_SCHEMAS = {
    "meas": _object(
        "platoon measurement",
        "vehicle i's own position sensor",
        k=_means(_STEP, "step"),
        t=_means(_NUMBER, "time [s]"),
        y=_means(_NUMBER, "measured position [m]"),
    ),
    "truth": _object(
        "platoon true state",
        "the true state, for evaluation only: no vehicle reads it",
        k=_means(_STEP, "step"),
        t=_means(_NUMBER, "time [s]"),
        vehicles=_VEHICLES,
        x=_means(_NUMBERS, "true (p, v, a) of every vehicle"),
    ),
    "link": {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "platoon link message",
        "description": "one key per link of the network",
        "oneOf": [
            _object(
                "link message",
                "the sender's measurement of step k and its estimate of step k - 1",
                k=_means(_ID, "step"),
                src=_means(_ID, "sender (must match the key)"),
                y=_means(_NUMBER, "the sender's measured position [m]"),
                xhat=_XHAT,
                vehicles=_VEHICLES,
            ),
            _object(
                "link gap",
                "the emulated network dropped this step's message (lockstep runs only)",
                k=_means(_ID, "step"),
                src=_means(_ID, "sender (must match the key)"),
                gap=_means({"const": True}, "marks a gap"),
            ),
        ],
    },
    "est": _object(
        "platoon estimate",
        "vehicle i's estimate after step k",
        k=_means(_ID, "step"),
        vehicle=_means(_ID, "the estimating vehicle (must match the key)"),
        vehicles=_VEHICLES,
        xhat=_XHAT,
    ),
    "stop": _object(
        "platoon stop", "the plant's last step: every process ends", k=_means(_STEP, "last step")
    ),
    "stats": _object(
        "platoon counters",
        "a process's message counters, sent as it ends",
        role=_means({"type": "string"}, "the process (must match the key)"),
        counts=_means(
            {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}},
            "sent, received, rejected and rejected:<why>, missed and missed:<src>, dropped, switches...",
        ),
    ),
    "topology": _object(
        "platoon topology switch",
        "vehicle i switched gains from step k on, or announced its in-links down from step k",
        k=_means(_STEP, "first step in force"),
        vehicle=_means(_ID, "the vehicle (must match the key)"),
        scenario=_means({"type": "string"}, "the gain book scenario, e.g. nominal, node-3, link-1-3"),
        vehicles=_means(_IDS, "the vehicles its estimate covers from then on"),
        dead=_means(_IDS, "vehicles it counts as dead"),
        down=_means(_LINKS, "links it counts as down ([src, dst])"),
        reason=_means({"enum": list(_REASONS)}, "why (announce: not a switch)"),
    ),
    "fault": _object(
        "platoon fault",
        "cut or restore a link, or set its loss, from step k (platoon fault, scenarios)",
        action=_means({"enum": list(FAULT_ACTIONS)}, "what to do to the link"),
        src=_means(_ID, "the link's sender, who applies it"),
        dst=_means(_ID, "the link's receiver"),
        p=_means(_PROBABILITY, "loss: drop probability (Bernoulli), or good -> bad (Gilbert-Elliott)"),
        p_bad=_means(_PROBABILITY, "loss: bad -> good (0: Bernoulli)"),
        k=_means(_STEP, "first step in force (0: at once)"),
    ),
}


def message_kind(keys: Keys, key: str) -> str:
    """Which of :data:`JSON_SCHEMAS` a key carries (``meas``, ``link``, ...)."""
    parts = key[len(keys.root) + 1 :].split("/") if key.startswith(keys.root + "/") else []
    match parts:
        case ["plant", "meas", _]:
            return "meas"
        case ["plant", "truth"]:
            return "truth"
        case ["control", "stop"]:
            return "stop"
        case ["control", "fault"]:
            return "fault"
        case [("link" | "est" | "stats" | "topology") as kind, *_]:
            return kind
    raise WireError(f"unknown key {key!r}")
