"""Loading and validating a platoon configuration (TOML).

This module is the only place that reads a config file. Every check a user's
mistake can fail raises :class:`ConfigError` with one sentence that names the
file, the key and what is wrong; the command line prints it and exits with
status 2, never with a traceback.

Every section and key is declared once, in :data:`SCHEMA`: type, default, rule
and meaning. ``docs/formats.md`` is generated from it (``python -m
platoon.deploy.reference``), and a test keeps the two the same.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from platoon.core.errors import PlatoonError
from platoon.core.graph import Network, NetworkError
from platoon.core.misbehaviour import Lie, MisbehaviourError, SensorFault
from platoon.core.model import VehicleModel

#: Consensus weights a design may use: the network's average, one optimised W for all
#: targets, one per target (see platoon.core.h2).
CONSENSUS = ("average", "shared", "per-target")
#: How closed the bus is: ``open`` (anyone who reaches the router), ``auth`` (a password per
#: role and access control per key), ``tls`` (auth over mutual TLS, certificate per role).
SECURITY_MODES = ("open", "auth", "tls")

__all__ = [
    "CONSENSUS",
    "HOST_KEYS",
    "MAX_ROUNDS",
    "PLANT_SOURCES",
    "SCHEMA",
    "SECURITY_MODES",
    "SUMO_FOLLOWER_MODELS",
    "TOP_LEVEL",
    "Config",
    "ConfigError",
    "DeploymentSettings",
    "DesignSettings",
    "FaultSettings",
    "HostSettings",
    "InitialSettings",
    "InputSettings",
    "Key",
    "LinkDelay",
    "LinkLoss",
    "MonitorSettings",
    "PlantSettings",
    "PlatoonSettings",
    "SecuritySettings",
    "SimulationSettings",
    "ZenohSettings",
    "dump_toml",
    "load_config",
    "parse_config",
]


class ConfigError(PlatoonError, ValueError):
    """A configuration that cannot be used, with a message meant for the user."""


_REQUIRED = object()
#: Only the shape ``<protocol>/<address>``: Zenoh itself validates an endpoint when a session
#: is configured with it (platoon.deploy.transport.check_endpoints), so every protocol it
#: supports (``tcp/[::1]:7447``, ``unixsock-stream//tmp/r.sock``...) works.
_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/\S+")


#: Most exchanges a sample a config may ask for (beyond a 64-vehicle platoon's diameter).
MAX_ROUNDS = 64
#: Where the truth comes from (``[plant] source``).
PLANT_SOURCES = ("model", "sumo")
#: SUMO's car-following models a SUMO plant's followers may drive by.
SUMO_FOLLOWER_MODELS = ("CACC", "ACC", "IDM", "Krauss")


@dataclass(frozen=True)
class Key:
    """How one key of a section is read: its type, default, extra check and meaning (for the docs)."""

    kind: type | tuple[type, ...]
    default: Any = _REQUIRED
    check: Callable[[Any], bool] | None = None
    rule: str = ""
    doc: str = ""

    @property
    def required(self) -> bool:
        """Whether the key has no default: a config must give it."""
        return self.default is _REQUIRED


def _positive(value: float) -> bool:
    return value > 0


def _non_negative(value: float) -> bool:
    return value >= 0


def _road_events_key(doc: str) -> Key:
    """``[plant] leave`` or ``enter``: a list of ``{vehicle, step}``."""
    return Key(
        list,
        [],
        lambda v: all(
            isinstance(e, dict)
            and set(e) == {"vehicle", "step"}
            and all(isinstance(x, int) for x in e.values())
            for e in v
        ),
        "must be a list of {vehicle = V, step = K}",
        doc=doc,
    )


def _type_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = {
        int: "an integer",
        float: "a number",
        str: "a string",
        bool: "true or false",
        list: "a list",
        dict: "a table",
    }
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _read_section(source: str, table: dict[str, Any], section: str, keys: dict[str, Key]) -> dict[str, Any]:
    """Check one TOML table against ``keys`` and return its values with defaults filled in."""
    where = f"{source}: [{section}]" if section else f"{source}:"
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table")
    unknown = sorted(set(table) - set(keys))
    if unknown:
        raise ConfigError(f"{where} unknown key(s) {', '.join(unknown)}; known: {', '.join(keys)}")
    values = {}
    for name, key in keys.items():
        if name not in table:
            if key.required:
                raise ConfigError(f"{where} missing required key '{name}'")
            values[name] = key.default
            continue
        value = table[name]
        kinds = key.kind if isinstance(key.kind, tuple) else (key.kind,)
        # TOML integers are fine where a number is asked for; booleans are never numbers.
        numeric = float in kinds and isinstance(value, int) and not isinstance(value, bool)
        if (isinstance(value, bool) and bool not in kinds) or not (isinstance(value, kinds) or numeric):
            raise ConfigError(f"{where} '{name}' must be {_type_name(key.kind)}, got {value!r}")
        if numeric:
            value = float(value)
        if key.check is not None and not key.check(value):
            raise ConfigError(f"{where} '{name}' {key.rule} (got {value!r})")
        values[name] = value
    return values


@dataclass(frozen=True)
class PlatoonSettings:
    """Platoon size and the paper's model constants."""

    vehicles: int
    T: float
    tau: float
    D: float
    h: float


@dataclass(frozen=True)
class InputSettings:
    """Inputs of the vehicles.

    ``nca`` (the paper's): every input is white noise of ``variance``.
    ``cacc``: the leader tracks a speed ``profile`` (``constant``, ``sinusoid`` of
    ``amplitude`` m/s and ``period`` s, or ``braking`` to ``brake_to`` m/s at
    ``brake_at`` s) and every follower holds ``d = h v + D`` with a
    constant-time-headway controller of gains ``kp``, ``kd``; ``variance`` is then
    a white disturbance on every input. The observer treats inputs as unknown either way.
    """

    model: str
    variance: float
    profile: str
    amplitude: float
    period: float
    brake_at: float
    brake_to: float
    kp: float
    kd: float


@dataclass(frozen=True)
class PlantSettings:
    """Where the truth comes from: the model (seeded inputs) or SUMO (:mod:`platoon.core.sumo_plant`).

    With ``sumo``: on ``net`` (a ``.net.xml``; empty: a straight road of ``road_length`` m at
    ``speed_limit``) along ``route`` (edges; empty: the network's first), the leader on
    ``leader_cycle`` (``(time, target speed)`` pairs, linear between; empty: as SUMO drives it)
    and the followers on SUMO's ``follower_model`` with ``follower_parameters``
    (its vType's attributes); ``leave`` removes vehicles from the road at steps, ``enter`` puts
    ones that left back on it (behind the last vehicle, once SUMO finds room).
    """

    source: str = "model"
    net: str = ""
    road_length: float = 20_000.0
    speed_limit: float = 50.0
    route: tuple[str, ...] = ()
    follower_model: str = "CACC"
    follower_parameters: tuple[tuple[str, float], ...] = ()
    leader_cycle: tuple[tuple[float, float], ...] = ()
    leave: tuple[tuple[int, int], ...] = ()  # (vehicle, step)
    enter: tuple[tuple[int, int], ...] = ()  # (vehicle, step)


@dataclass(frozen=True)
class InitialSettings:
    """The planned formation every estimate starts from, and the truth's spread around it."""

    leader_position: float
    speed: float
    std: tuple[float, float, float]


@dataclass(frozen=True)
class DesignSettings:
    """How the gain book is designed.

    ``ccl``: the paper's LMI by cone-complementarity linearisation (``solver``,
    decay-rate target ``alpha``, ``bisect_steps``, ``max_iterations``, ``eps``).
    ``h2``: minimum steady-state error covariance (L-BFGS-B), optionally with
    ``rho <= max_rho`` (0: no bound), optimising the ``consensus`` weights too
    (``per-target``, the default, or ``shared``) or keeping the network's
    ``average`` (the only choice for ``ccl``).
    """

    method: str
    solver: str
    alpha: float
    bisect_steps: int
    max_iterations: int
    eps: float
    max_rho: float
    consensus: str

    @staticmethod
    def default_consensus(method: str) -> str:
        """The consensus weights a method designs unless told otherwise."""
        return "per-target" if method == "h2" else "average"


@dataclass(frozen=True)
class SimulationSettings:
    """Length of a simulation and the start of its steady-state window."""

    steps: int
    steady_from: int


@dataclass(frozen=True)
class ZenohSettings:
    """How processes reach each other: a router endpoint and the session lease.

    Every process is a client of one router (``mode = "client"``) with
    multicast scouting off. Port 0 in ``router`` lets ``platoon up`` pick a
    free loopback port, so parallel runs cannot collide. A platoon spread over
    several hosts says so in ``[hosts]`` (:class:`HostSettings`): a router on
    each, in a mesh; ``router_peers`` connects a one-host run's router to
    routers run by hand elsewhere. With
    ``mode = "peer"`` every process also listens on a loopback port and talks to
    the others directly (one hop instead of two; about 10% more lockstep steps/s
    at 4 vehicles here). Each then keeps a session with every other, so its cost
    grows with the platoon: at 16 vehicles a vehicle takes 2.6 times the CPU of
    a client, and at 32 two cores cannot carry it (an eighth of the neighbour
    messages late; docs/scaling.md).
    """

    router: str
    mode: str
    lease_ms: int
    router_peers: tuple[str, ...]
    config: str  # a Zenoh JSON5 config file the platoon's own keys are laid over ("" for none)


@dataclass(frozen=True)
class SecuritySettings:
    """How closed the bus is (one of :data:`SECURITY_MODES`); see platoon.deploy.security."""

    mode: str


@dataclass(frozen=True)
class DeploymentSettings:
    """Timing of a multiprocess run."""

    step_timeout: float
    deadline: float
    round_deadline: float
    startup_timeout: float
    log_segment_messages: int


@dataclass(frozen=True)
class LinkLoss:
    """Packet loss on one link: Bernoulli ``p``, or Gilbert-Elliott when ``p_bad > 0``.

    Gilbert-Elliott: a good link turns bad with probability ``p`` per message and
    a bad one good again with ``p_bad``; every message sent while bad is lost.
    """

    src: int
    dst: int
    p: float
    p_bad: float = 0.0


@dataclass(frozen=True)
class LinkDelay:
    """One-way delay on one link: ``ms`` plus Gaussian jitter of standard deviation ``jitter_ms``.

    The sender holds each message back that long (never less than 0), so a
    message may overtake the one before it, as on a radio link.
    """

    src: int
    dst: int
    ms: float
    jitter_ms: float = 0.0


@dataclass(frozen=True)
class FaultSettings:
    """Emulated network faults and how they are detected; sensor faults and lies.

    ``sensor`` and ``lies`` are :mod:`platoon.core.misbehaviour`'s.
    """

    silence_steps: int
    loss: tuple[LinkLoss, ...]
    delay: tuple[LinkDelay, ...] = ()
    sensor: tuple[SensorFault, ...] = ()
    lies: tuple[Lie, ...] = ()


@dataclass(frozen=True)
class MonitorSettings:
    """How the vehicles test what they hear (:mod:`platoon.core.monitor`)."""

    enabled: bool = True
    false_alarm_rate: float = 1e-4
    window: int = 10
    confirm: int = 2
    readmit_after: int = 100


@dataclass(frozen=True)
class HostSettings:
    """One computer of a platoon spread over several: its address and the processes it runs.

    It runs a Zenoh router of its own, which its processes reach on
    ``address:port`` and the other hosts' routers on ``address:mesh_port``.
    """

    name: str
    address: str
    roles: tuple[str, ...]
    port: int = 7447
    mesh_port: int = 7448


@dataclass(frozen=True)
class Config:
    """A validated configuration. Build it with :func:`load_config` or :func:`parse_config`."""

    name: str
    seed: int
    noise_variance: float
    platoon: PlatoonSettings
    inputs: InputSettings
    initial: InitialSettings
    links: tuple[tuple[int, int], ...]
    design: DesignSettings
    simulation: SimulationSettings
    zenoh: ZenohSettings
    security: SecuritySettings
    deployment: DeploymentSettings
    faults: FaultSettings
    monitor: MonitorSettings = MonitorSettings()
    plant: PlantSettings = PlantSettings()
    hosts: tuple[HostSettings, ...] = ()  # empty: every process on one machine, one router
    rounds: int | str = 1  # [network] rounds: exchanges a sample, or "all"

    @property
    def model(self) -> VehicleModel:
        """The vehicle model of this platoon."""
        return VehicleModel(T=self.platoon.T, tau=self.platoon.tau)

    @property
    def network(self) -> Network:
        """The nominal communication network."""
        return Network(tuple(range(1, self.platoon.vehicles + 1)), self.links)

    @property
    def exchanges(self) -> int:
        """Exchanges a sample: ``[network] rounds``, ``all`` being the nominal network's diameter."""
        return self.network.diameter() if self.rounds == "all" else int(self.rounds)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON-serialisable), the inverse of :func:`parse_config`."""
        return {
            "name": self.name,
            "seed": self.seed,
            "platoon": asdict(self.platoon),
            "sensing": {"noise_variance": self.noise_variance},
            "inputs": asdict(self.inputs),
            "initial": {**asdict(self.initial), "std": list(self.initial.std)},
            "network": {"links": [list(link) for link in self.links], "rounds": self.rounds},
            "design": asdict(self.design),
            "simulation": asdict(self.simulation),
            "zenoh": {**asdict(self.zenoh), "router_peers": list(self.zenoh.router_peers)},
            "security": asdict(self.security),
            "deployment": asdict(self.deployment),
            "monitor": asdict(self.monitor),
            "plant": {
                **asdict(self.plant),
                "follower_parameters": dict(self.plant.follower_parameters),
                "leader_cycle": [list(point) for point in self.plant.leader_cycle],
                "route": list(self.plant.route),
                **{
                    what: [{"vehicle": v, "step": k} for v, k in getattr(self.plant, what)]
                    for what in ("leave", "enter")
                },
            },
            "faults": {
                "silence_steps": self.faults.silence_steps,
                "loss": [{"link": [l.src, l.dst], "p": l.p, "p_bad": l.p_bad} for l in self.faults.loss],
                "sensor": [fault.to_dict() for fault in self.faults.sensor],
                "lie": [lie.to_dict() for lie in self.faults.lies],
                "delay": [
                    {"link": [d.src, d.dst], "ms": d.ms, "jitter_ms": d.jitter_ms} for d in self.faults.delay
                ],
            },
            **({"hosts": {h.name: _host_dict(h) for h in self.hosts}} if self.hosts else {}),
        }

    def design_fingerprint(self) -> str:
        """Hash of everything a gain book depends on; a stale book is redesigned."""
        data = self.to_dict()
        relevant = {
            key: data[key] for key in ("platoon", "sensing", "inputs", "network", "design", "monitor")
        }
        return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:16]


SCHEMA: dict[str, dict[str, Key]] = {
    "platoon": {
        "vehicles": Key(
            int, check=lambda v: v >= 2, rule="must be at least 2", doc="number of vehicles, ids 1..n"
        ),
        "T": Key(float, check=_positive, rule="must be > 0", doc="sampling interval [s]"),
        "tau": Key(float, check=_positive, rule="must be > 0", doc="driveline time constant [s]"),
        "D": Key(
            float,
            5.0,
            _non_negative,
            "must be >= 0",
            doc="static gap of the spacing policy `d = h v + D` [m]",
        ),
        "h": Key(float, 1.0, _non_negative, "must be >= 0", doc="time headway of the spacing policy [s]"),
    },
    "sensing": {
        "noise_variance": Key(
            float,
            check=_positive,
            rule="must be > 0",
            doc="variance of every vehicle's own-position noise [m^2]",
        ),
    },
    "inputs": {
        "model": Key(
            str,
            "nca",
            lambda v: v in ("nca", "cacc"),
            "must be 'nca' or 'cacc'",
            doc=(
                "`nca`: nearly-constant acceleration (white input); `cacc`: a leader profile and "
                "constant-time-headway followers"
            ),
        ),
        "variance": Key(
            float,
            check=_positive,
            rule="must be > 0",
            doc="variance of the white input (`nca`), and the design's input noise",
        ),
        "profile": Key(
            str,
            "constant",
            lambda v: v in ("constant", "sinusoid", "braking"),
            "must be constant, sinusoid or braking",
            doc="`cacc`: the leader's speed profile",
        ),
        "amplitude": Key(
            float, 2.0, _non_negative, "must be >= 0", doc="`cacc`: amplitude of the sinusoid profile [m/s]"
        ),
        "period": Key(
            float, 10.0, _positive, "must be > 0", doc="`cacc`: period of the sinusoid profile [s]"
        ),
        "brake_at": Key(
            float, 10.0, _non_negative, "must be >= 0", doc="`cacc`: when the braking profile brakes [s]"
        ),
        "brake_to": Key(
            float, 10.0, _non_negative, "must be >= 0", doc="`cacc`: the speed it brakes to [m/s]"
        ),
        "kp": Key(float, 0.45, _positive, "must be > 0", doc="`cacc`: followers' gap gain"),
        "kd": Key(float, 0.25, _positive, "must be > 0", doc="`cacc`: followers' speed-difference gain"),
    },
    "initial": {
        "leader_position": Key(float, 0.0, doc="the leader's planned start position [m]"),
        "speed": Key(
            float,
            20.0,
            _non_negative,
            "must be >= 0",
            doc=(
                "planned start speed of every vehicle [m/s]; followers start at `d = h v + D` "
                "behind their predecessor"
            ),
        ),
        "std": Key(
            list,
            [3.0, 1.0, 1.0],
            lambda v: len(v) == 3 and all(isinstance(s, int | float) and s >= 0 for s in v),
            "must be three numbers >= 0 (position, speed, acceleration)",
            doc=(
                "spread of the true start around that formation, per position, speed, acceleration; "
                "estimates start on the formation"
            ),
        ),
    },
    "network": {
        "links": Key(
            list, doc="directed links `[src, dst]`, 1-based: src sends to dst; must be strongly connected"
        ),
        "rounds": Key(
            (int, str),
            1,
            lambda v: v == "all" or (isinstance(v, int) and 1 <= v <= MAX_ROUNDS),
            f"must be an integer in 1..{MAX_ROUNDS} or 'all'",
            doc=(
                "exchanges a sample: 1, the paper's (estimates, by consensus); more, every vehicle relays"
                " the measurements it hears that many times a sample and filters every vehicle itself;"
                " `all`: as many as the network's diameter, so every sample's news reaches everyone"
            ),
        ),
    },
    "design": {
        "method": Key(
            str,
            "h2",
            lambda v: v in ("ccl", "h2"),
            "must be 'ccl' or 'h2'",
            doc=(
                "`h2`: minimum error covariance (ours); `ccl`: the paper's LMI by "
                "cone-complementarity linearisation"
            ),
        ),
        "solver": Key(
            str,
            "SCS",
            lambda v: v in ("SCS", "CLARABEL"),
            "must be 'SCS' or 'CLARABEL'",
            doc="CCL: the SDP solver",
        ),
        "alpha": Key(
            float,
            1.0,
            lambda v: 0 < v <= 1,
            "must be in (0, 1]",
            doc="CCL: decay-rate target, rho(Ahat) < alpha",
        ),
        "bisect_steps": Key(
            int,
            0,
            _non_negative,
            "must be >= 0",
            doc="CCL: bisection steps that push alpha further down (one full CCL each)",
        ),
        "max_iterations": Key(int, 30, _positive, "must be >= 1", doc="CCL: linearisation iterations"),
        "eps": Key(float, 1e-3, _positive, "must be > 0", doc="CCL: stop when tr(XY) - N falls below this"),
        "max_rho": Key(
            float,
            0.0,
            lambda v: 0 <= v < 1,
            "must be in [0, 1) (0: no bound)",
            doc="h2: also keep rho(Ahat) <= max_rho (0: no bound)",
        ),
        "consensus": Key(
            str,
            "",
            lambda v: v in CONSENSUS,
            "must be " + ", ".join(f"'{c}'" for c in CONSENSUS) + " (default: per-target for h2)",
            doc="h2: the consensus weights designed with the gains (CCL always averages)",
        ),
    },
    "simulation": {
        "steps": Key(int, 300, _positive, "must be >= 1", doc="samples of a run"),
        "steady_from": Key(
            int,
            100,
            _non_negative,
            "must be >= 0",
            doc="first sample of the steady-state window the MSE is taken over",
        ),
    },
    "zenoh": {
        "router": Key(
            str,
            "tcp/127.0.0.1:0",
            lambda v: _ENDPOINT.fullmatch(v) is not None,
            "must be a Zenoh endpoint like 'tcp/127.0.0.1:7447'",
            doc="the router's endpoint (port 0: `platoon up` picks a free one)",
        ),
        "mode": Key(
            str,
            "client",
            lambda v: v in ("client", "peer"),
            "must be 'client' or 'peer'",
            doc=(
                "`client`: every message through the router; `peer`: the router only introduces the"
                " processes (for small platoons: each keeps a session with every other)"
            ),
        ),
        "lease_ms": Key(
            int,
            500,
            lambda v: v >= 100,
            "must be >= 100",
            doc="session lease [ms]: how soon a hung process counts as dead",
        ),
        "router_peers": Key(
            list,
            [],
            lambda v: all(isinstance(e, str) and _ENDPOINT.fullmatch(e) for e in v),
            "must be a list of Zenoh endpoints like 'tcp/10.0.0.2:7447'",
            doc="other hosts' routers this run's router connects to",
        ),
        "config": Key(
            str,
            "",
            doc=(
                "a Zenoh JSON5 config file every process starts from (`--zenoh-config` or `ZENOH_CONFIG`"
                " take precedence); mode, endpoints, scouting and lease are the platoon's"
            ),
        ),
    },
    "security": {
        "mode": Key(
            str,
            "auth",
            lambda v: v in SECURITY_MODES,
            "must be 'open', 'auth' or 'tls'",
            doc=(
                "`auth`: a password per role and per-key access control at the router; `tls`: the same"
                " over mutual TLS; `open`: anyone who reaches the router takes part"
            ),
        ),
    },
    "deployment": {
        "step_timeout": Key(
            float,
            2.0,
            _positive,
            "must be > 0",
            doc="lockstep: how long a step waits for a silent (dead) vehicle [s]",
        ),
        "deadline": Key(
            float,
            0.05,
            _positive,
            "must be > 0",
            doc="real time: how long a vehicle waits for its in-neighbours after its measurement [s]",
        ),
        "round_deadline": Key(
            float,
            0.008,
            _positive,
            "must be > 0",
            doc=(
                "real time, rounds > 1: what each round after the first adds to the step's deadline [s]:"
                " round t waits until `deadline` + (t - 1) of these after the measurement, under `T`"
            ),
        ),
        "startup_timeout": Key(
            float,
            30.0,
            _positive,
            "must be > 0",
            doc="how long a process waits for the router and the others at start [s]",
        ),
        # The MCAP writer keeps an entry for every channel of every chunk until it finishes a
        # file: about one entry, 70 bytes, a message. One file for a whole run grew the logger
        # by 5.6 MB a minute at 32 vehicles; a segment of 500,000 messages holds some 35 MB of
        # it, and is 6.5 minutes at 32 vehicles, 46 minutes of the paper's platoon in real time
        # (18 messages a step).
        "log_segment_messages": Key(
            int,
            500_000,
            lambda v: v >= 1000,
            "must be >= 1000",
            doc="messages the logger writes into one MCAP file before it begins the next segment",
        ),
    },
    "faults": {
        "silence_steps": Key(
            int,
            10,
            _positive,
            "must be >= 1",
            doc="misses in a row before a link counts as down (and steps heard before it is up again)",
        ),
        "loss": Key(
            list,
            [],
            lambda v: all(_is_loss_entry(entry) for entry in v),
            "must be a list of {link = [src, dst], p = P} (and optionally p_bad), probabilities in [0, 1]",
            doc="emulated packet loss per link: Bernoulli `p`, or Gilbert-Elliott with `p_bad`",
        ),
        "delay": Key(
            list,
            [],
            lambda v: all(_is_delay_entry(entry) for entry in v),
            "must be a list of {link = [src, dst], ms = D} (and optionally jitter_ms), delays >= 0",
            doc="emulated one-way delay per link [ms], with Gaussian jitter (standard deviation `jitter_ms`)",
        ),
        "sensor": Key(
            list,
            [],
            doc=(
                "sensor faults: {vehicle = V, kind = bias | drift | stuck | spikes | noise, from = STEP,"
                " size = S} (and steps, probability): bias S m, drift S m/s, spikes of S m with"
                " probability, noise variance times S"
            ),
        ),
        "lie": Key(
            list,
            [],
            doc=(
                "lying vehicles: {vehicle = V, what = measurement | estimate, from = STEP, offset = M} (and"
                " growth [m/s], of = VEHICLE, 0 for all): what it sends, its position moved"
            ),
        ),
    },
    "plant": {
        "source": Key(
            str,
            "model",
            lambda v: v in PLANT_SOURCES,
            "must be 'model' or 'sumo'",
            doc="the truth: `model`, the seeded inputs of [inputs]; `sumo`, SUMO's traffic (extra `sumo`)",
        ),
        "net": Key(str, "", doc="sumo: a .net.xml to drive on (empty: a straight road of `road_length`)"),
        "road_length": Key(
            float, 20_000.0, _positive, "must be > 0", doc="sumo: the straight road's length [m]"
        ),
        "speed_limit": Key(
            float, 50.0, _positive, "must be > 0", doc="sumo: the straight road's speed limit [m/s]"
        ),
        "route": Key(
            list,
            [],
            lambda v: all(isinstance(edge, str) and edge for edge in v),
            "must be a list of edge ids",
            doc="sumo: edges the platoon drives through, in order, SUMO's shortest way between each"
            " two (empty: the network's first edge)",
        ),
        "follower_model": Key(
            str,
            "CACC",
            lambda v: v in SUMO_FOLLOWER_MODELS,
            "must be one of " + ", ".join(SUMO_FOLLOWER_MODELS),
            doc="sumo: the followers' car-following model",
        ),
        "follower_parameters": Key(
            dict,
            {},
            lambda v: all(isinstance(x, int | float) and not isinstance(x, bool) for x in v.values()),
            "must be a table of numbers, like {tau = 1.0, accel = 2.6}",
            doc="sumo: attributes of the followers' vType (tau, accel, decel, minGap...)",
        ),
        "leader_cycle": Key(
            list,
            [],
            lambda v: (
                all(
                    isinstance(p, list)
                    and len(p) == 2
                    and all(isinstance(x, int | float) and x >= 0 for x in p)
                    for p in v
                )
                and [p[0] for p in v] == sorted(p[0] for p in v)
            ),
            "must be a list of [time s, speed m/s], times ascending",
            doc="sumo: the leader's target speed over time, linear between (empty: SUMO drives it)",
        ),
        "leave": _road_events_key(
            "sumo: vehicles removed from the road at a step (a node failure for the platoon)"
        ),
        "enter": _road_events_key(
            "sumo: vehicles that left put back on the road at a step, behind the last (a rejoin)"
        ),
    },
    "monitor": {
        "enabled": Key(
            bool, True, doc="every vehicle tests what its in-neighbours send it (alarms, isolation)"
        ),
        "false_alarm_rate": Key(
            float,
            1e-4,
            lambda v: 0 < v < 1,
            "must be in (0, 1)",
            doc="share of honest vehicle-steps allowed an alarm: the tests' thresholds follow from it",
        ),
        "window": Key(int, 10, lambda v: v >= 2, "must be >= 2", doc="samples of the onset and spread tests"),
        "confirm": Key(
            int,
            2,
            _positive,
            "must be >= 1",
            doc="distinct vehicles whose alarms about a suspect isolate it (within `window` samples)",
        ),
        "readmit_after": Key(
            int,
            100,
            _non_negative,
            "must be >= 0",
            doc=(
                "samples an isolated vehicle stays out, then it is let back in and tested again (0: until"
                " `platoon fault clear`)"
            ),
        ),
    },
}

#: The keys of one ``[hosts.<name>]`` table (a platoon spread over several computers).
HOST_KEYS = {
    "address": Key(
        str,
        doc="the host's IPv4 address (or DNS name): its router listens there, the others dial it",
    ),
    "roles": Key(
        list,
        check=lambda v: all(isinstance(role, str) for role in v),
        rule="must be a list of role names like 'plant', 'logger', 'vehicle-2'",
        doc="the processes it runs: every `plant`, `logger` and `vehicle-<i>` on exactly one host",
    ),
    "port": Key(
        int,
        7447,
        lambda v: 1 <= v <= 65535,
        "must be a TCP port, 1..65535",
        doc="the port of its router for the host's own processes",
    ),
    "mesh_port": Key(
        int,
        7448,
        lambda v: 1 <= v <= 65535,
        "must be a TCP port, 1..65535",
        doc="the port of its router for the other hosts' routers (mutual TLS when the bus is closed)",
    ),
}
#: A host's name: it names containers, network devices and roles (``sensors-<name>``).
_HOST_NAME = re.compile(r"[a-z][a-z0-9]{0,9}")


def _host_dict(host: HostSettings) -> dict[str, Any]:
    return {
        "address": host.address,
        "roles": list(host.roles),
        "port": host.port,
        "mesh_port": host.mesh_port,
    }


def _read_hosts(source: str, raw: Any, vehicles: int) -> tuple[HostSettings, ...]:
    """Check ``[hosts]``: every process of the run placed on exactly one host, addresses distinct."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: [hosts] must hold one table per host, like [hosts.a]")
    wanted = ["plant", "logger", *(f"vehicle-{v}" for v in range(1, vehicles + 1))]
    hosts, placed, endpoints = [], {}, set()
    for name, table in raw.items():
        if not _HOST_NAME.fullmatch(name):
            raise ConfigError(
                f"{source}: [hosts.{name}] a host's name is a lower-case letter, then up to 9 letters or"
                " digits"
            )
        values = _read_section(source, table, f"hosts.{name}", HOST_KEYS)
        for role in values["roles"]:
            if role not in wanted:
                raise ConfigError(
                    f"{source}: [hosts.{name}] unknown role {role!r}; the roles are {', '.join(wanted)}"
                )
            if role in placed:
                raise ConfigError(f"{source}: [hosts] {role} is on two hosts, {placed[role]} and {name}")
            placed[role] = name
        ports = {(values["address"], values["port"]), (values["address"], values["mesh_port"])}
        if len(ports) < 2 or ports & endpoints:
            raise ConfigError(
                f"{source}: [hosts.{name}] 'port' and 'mesh_port' must differ, and from every other"
                f" router's at {values['address']}"
            )
        endpoints |= ports
        hosts.append(
            HostSettings(name, values["address"], tuple(values["roles"]), values["port"], values["mesh_port"])
        )
    missing = [role for role in wanted if role not in placed]
    if hosts and missing:
        raise ConfigError(f"{source}: [hosts] no host runs {', '.join(missing)}")
    return tuple(hosts)


def _is_probability(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value <= 1


def _is_link(value: Any) -> bool:
    return (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    )


def _is_delay_entry(entry: Any) -> bool:
    def milliseconds(value: Any) -> bool:
        return isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value <= 60_000

    return (
        isinstance(entry, dict)
        and set(entry) <= {"link", "ms", "jitter_ms"}
        and _is_link(entry.get("link"))
        and milliseconds(entry.get("ms"))
        and milliseconds(entry.get("jitter_ms", 0.0))
    )


def _is_loss_entry(entry: Any) -> bool:
    return (
        isinstance(entry, dict)
        and set(entry) <= {"link", "p", "p_bad"}
        and _is_link(entry.get("link"))
        and _is_probability(entry.get("p"))
        and _is_probability(entry.get("p_bad", 0.0))
    )


TOP_LEVEL = {
    "name": Key(str, "platoon", doc="run name: directory names and the key prefix `platoon/<name>/`"),
    "seed": Key(
        int,
        0,
        _non_negative,
        "must be >= 0",
        doc="seed of the plant's noise and inputs (and of the emulated packet loss)",
    ),
}


def _read_links(source: str, raw: list[Any], vehicles: int) -> tuple[tuple[int, int], ...]:
    links = []
    for entry in raw:
        if not (
            isinstance(entry, list)
            and len(entry) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in entry)
        ):
            raise ConfigError(f"{source}: [network] each link must be [src, dst] of two ids, got {entry!r}")
        src, dst = entry
        for vehicle in entry:
            if not 1 <= vehicle <= vehicles:
                raise ConfigError(
                    f"{source}: [network] link {src} -> {dst}: vehicle id {vehicle} is out of "
                    f"range 1..{vehicles}"
                )
        if src == dst:
            raise ConfigError(f"{source}: [network] link {src} -> {dst} is a self loop (they are implicit)")
        if (src, dst) in links:
            raise ConfigError(f"{source}: [network] duplicate link {src} -> {dst}")
        links.append((src, dst))
    return tuple(links)


def parse_config(data: dict[str, Any], source: str = "<config>") -> Config:
    """Validate the parsed TOML ``data`` and build a :class:`Config`.

    Raises
    ------
    ConfigError
        Unknown keys, wrong types, values out of range, links naming unknown
        vehicles, duplicate links, or a network that is not strongly connected.
    """
    sections_given = {*SCHEMA, "hosts"}
    top = _read_section(source, {k: v for k, v in data.items() if k not in sections_given}, "", TOP_LEVEL)
    sections = {name: _read_section(source, data.get(name, {}), name, keys) for name, keys in SCHEMA.items()}
    platoon = PlatoonSettings(**sections["platoon"])
    links = _read_links(source, sections["network"]["links"], platoon.vehicles)
    simulation = SimulationSettings(**sections["simulation"])
    if simulation.steady_from >= simulation.steps:
        raise ConfigError(
            f"{source}: [simulation] 'steady_from' ({simulation.steady_from}) must be below "
            f"'steps' ({simulation.steps})"
        )
    initial = sections["initial"]
    config = Config(
        name=top["name"],
        seed=top["seed"],
        noise_variance=sections["sensing"]["noise_variance"],
        platoon=platoon,
        inputs=InputSettings(**sections["inputs"]),
        initial=InitialSettings(**{**initial, "std": tuple(float(s) for s in initial["std"])}),
        links=links,
        design=_design_settings(source, sections["design"]),
        simulation=simulation,
        zenoh=ZenohSettings(
            **{**sections["zenoh"], "router_peers": tuple(sections["zenoh"]["router_peers"])}
        ),
        security=SecuritySettings(**sections["security"]),
        deployment=DeploymentSettings(**sections["deployment"]),
        faults=FaultSettings(
            silence_steps=sections["faults"]["silence_steps"],
            loss=tuple(
                LinkLoss(
                    entry["link"][0], entry["link"][1], float(entry["p"]), float(entry.get("p_bad", 0.0))
                )
                for entry in sections["faults"]["loss"]
            ),
            delay=tuple(
                LinkDelay(
                    entry["link"][0], entry["link"][1], float(entry["ms"]), float(entry.get("jitter_ms", 0))
                )
                for entry in sections["faults"]["delay"]
            ),
            sensor=_misbehaviour(
                source, "sensor", SensorFault, sections["faults"]["sensor"], platoon.vehicles
            ),
            lies=_misbehaviour(source, "lie", Lie, sections["faults"]["lie"], platoon.vehicles),
        ),
        monitor=MonitorSettings(**sections["monitor"]),
        plant=_plant_settings(source, sections["plant"], platoon.vehicles),
        hosts=_read_hosts(source, data.get("hosts", {}), platoon.vehicles),
        rounds=sections["network"]["rounds"],
    )
    if config.security.mode != "open" and config.zenoh.mode == "peer":
        raise ConfigError(
            f"{source}: [security] mode '{config.security.mode}' needs [zenoh] mode 'client': peers talk"
            " to each other directly, past the router's access control"
        )
    for fault in (*config.faults.loss, *config.faults.delay):
        if (fault.src, fault.dst) not in links:
            what = "loss" if isinstance(fault, LinkLoss) else "delay"
            raise ConfigError(f"{source}: [faults] {what} on {fault.src} -> {fault.dst}, which is not a link")
    try:
        config.network.require_strongly_connected()
    except NetworkError as error:
        raise ConfigError(f"{source}: [network] {error}") from None
    budget = config.deployment.deadline + (config.exchanges - 1) * config.deployment.round_deadline
    if budget >= platoon.T:
        raise ConfigError(
            f"{source}: [deployment] {config.exchanges} rounds do not fit a sample: 'deadline' plus"
            f" {config.exchanges - 1} x 'round_deadline' is {budget:g} s, not under T = {platoon.T:g} s"
        )
    return config


def _misbehaviour(source: str, key: str, kind, entries: list, vehicles: int) -> tuple:
    """The ``[faults] sensor`` or ``lie`` entries, each checked."""
    found = []
    for entry in entries:
        try:
            item = kind.from_dict(entry, f"[faults] {key}")
        except (MisbehaviourError, TypeError, ValueError) as error:
            raise ConfigError(f"{source}: {error}") from None
        if not 1 <= item.vehicle <= vehicles or (isinstance(item, Lie) and not 0 <= item.of <= vehicles):
            raise ConfigError(f"{source}: [faults] {key} names a vehicle out of range 1..{vehicles}")
        found.append(item)
    return tuple(found)


def _plant_settings(source: str, values: dict[str, Any], vehicles: int) -> PlantSettings:
    events = {
        what: tuple((entry["vehicle"], entry["step"]) for entry in values[what])
        for what in ("leave", "enter")
    }
    for what, entries in events.items():
        if entries and values["source"] != "sumo":
            raise ConfigError(f"{source}: [plant] {what} needs source = 'sumo' (the model's vehicles stay)")
        for vehicle, step in entries:
            if not 1 <= vehicle <= vehicles or step < 1:
                raise ConfigError(
                    f"{source}: [plant] {what}: vehicle {vehicle} at step {step}: "
                    f"the vehicle must be one of 1..{vehicles}, the step 1 or later"
                )
    # Per vehicle, by step: it leaves, enters, leaves again...: each event changes where it is.
    for vehicle in sorted({v for entries in events.values() for v, _ in entries}):
        timeline = sorted((k, what) for what, entries in events.items() for v, k in entries if v == vehicle)
        for (k, what), expected in zip(timeline, itertools.cycle(("leave", "enter")), strict=False):
            if what != expected:
                raise ConfigError(
                    f"{source}: [plant] vehicle {vehicle} cannot {what} at step {k}: by step, a vehicle"
                    " leaves the road, then enters it again, then may leave again"
                )
    return PlantSettings(
        **{
            **values,
            "follower_parameters": tuple(
                sorted((k, float(v)) for k, v in values["follower_parameters"].items())
            ),
            "leader_cycle": tuple((float(t), float(v)) for t, v in values["leader_cycle"]),
            "route": tuple(values["route"]),
            **events,
        }
    )


def _design_settings(source: str, values: dict[str, Any]) -> DesignSettings:
    consensus = values["consensus"] or DesignSettings.default_consensus(values["method"])
    if values["method"] == "ccl" and consensus != "average":
        raise ConfigError(
            f"{source}: [design] consensus '{consensus}' needs method 'h2' (ccl keeps the network's average)"
        )
    return DesignSettings(**{**values, "consensus": consensus})


def load_config(path: str | Path) -> Config:
    """Read and validate the TOML file at ``path``.

    Raises
    ------
    ConfigError
        The file is missing or unreadable, is not valid TOML, or fails validation.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read the file ({error})") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML ({error})") from None
    return parse_config(data, str(path))


def dump_toml(data: dict[str, Any]) -> str:
    """TOML text of plain config data (top-level keys, then one table per section).

    Enough for configs: strings, booleans, numbers and lists of them.
    """
    lines = [f"{key} = {_toml_value(value)}" for key, value in data.items() if not isinstance(value, dict)]
    for section, table in data.items():
        if isinstance(table, dict):
            lines.append(f"\n[{section}]")
            lines.extend(f"{key} = {_toml_value(value)}" for key, value in table.items())
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    return repr(value)
