"""Zenoh sessions for the platoon's processes: configuration and small helpers.

Every process opens its session only after it has started (Zenoh's runtime does
not survive ``fork``), as a client of one router on an explicit endpoint, with
multicast scouting off and a short lease so a hung process is noticed quickly.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import zenoh

from platoon.core.config import Config, ConfigError, ZenohSettings
from platoon.core.errors import PlatoonError
from platoon.deploy.wire import ENCODING, Keys, Message, Stats, WireError, decode, encode

__all__ = [
    "CLIENT_RUNTIME",
    "NO_FILES",
    "SIGNAL_POLL",
    "LivelinessWatch",
    "Node",
    "Recorder",
    "RouterOutages",
    "SessionFiles",
    "StoppedBeforeOpen",
    "ThrottledLog",
    "TransportError",
    "check_endpoints",
    "confirm_recorded",
    "open_node",
    "open_router_session",
    "open_session",
    "process_session_config",
    "stop_on_signals",
    "zenoh_config",
]

log = logging.getLogger("platoon")

#: Seconds a closing process waits for the logger to confirm it recorded its counters...
RECORDED_TIMEOUT = 2.0
#: ... and how many times it sends them while the logger says it lacks them.
COUNTER_ATTEMPTS = 3
#: Seconds the logger gives a process's counters to reach its subscriber before it says they are not in.
COUNTER_PATIENCE = 0.5

#: Samples a :class:`Recorder`'s subscription holds until taken: about 50 s of a 32-vehicle
#: platoon's traffic (some 130 messages a step at 10 Hz, most under 1 KiB each).
RECORDER_CAPACITY = 1 << 16

#: Seconds a process waits, before it says it is alive, for its publishers to meet a subscriber.
PUBLISHER_MATCH_TIMEOUT = 2.0

#: Seconds a process waits at most before it looks whether a signal asked it to stop. The kernel
#: may hand SIGTERM to one of Zenoh's threads; Python's handler then runs only once the main
#: thread wakes by itself, so no wait of a main thread is longer (a router hung so, untimed).
SIGNAL_POLL = 0.2

#: Seconds between two logged rejections on one key (the counters count every one).
REJECTION_LOG_PERIOD = 1.0

#: Zenoh's thread pools (``ZENOH_RUNTIME``, RON) of a client of the router, the plant, a vehicle
#: or the logger: all of its session's tasks on one worker thread. By default each runtime (rx,
#: tx, app, acc, net) has threads of its own, so every message a process sends or receives wakes
#: two or three of them in turn, each wake-up a context switch on cores the seven processes
#: share. Here it cut a lockstep step's context switches from about 145 to 100 (a vehicle's from
#: 16 to 9) and its CPU time by a few percent. A router or a peer, with a link to every other
#: process, keeps Zenoh's default: a router on one thread, flooded with large messages, delayed
#: the other sessions' keep-alives past their lease and closed them.
CLIENT_RUNTIME = (
    "(rx: (worker_threads: 1), tx: (handover: rx), app: (handover: rx), acc: (handover: rx), "
    "net: (handover: rx))"
)


@dataclass(frozen=True)
class SessionFiles:
    """The files a session's Zenoh config is read from, beside the platoon's own keys.

    ``zenoh_config`` is a Zenoh JSON5 config file to start from (tuning,
    buffers, interceptors: anything Zenoh takes); ``credentials`` is a role's
    file from ``platoon secrets`` (JSON), whose keys are laid over it. The
    platoon's own keys (mode, endpoints, scouting, lease) are laid over both.
    """

    zenoh_config: Path | None = None
    credentials: Path | None = None


#: A session configured by the platoon's own keys alone.
NO_FILES = SessionFiles()

#: Keys of a credentials file that name other files: a relative path is taken from the file's
#: directory, so a secrets directory works wherever it is mounted (a container's /run/secrets).
_FILE_KEYS = frozenset(
    {
        "dictionary_file",
        "root_ca_certificate",
        "listen_private_key",
        "listen_certificate",
        "connect_private_key",
        "connect_certificate",
    }
)


def zenoh_config(
    mode: str,
    lease_ms: int,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    connect_timeout_ms: int = 0,
    files: SessionFiles = NO_FILES,
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints, no multicast scouting and the given lease.

    It starts from ``files`` (see :class:`SessionFiles`). ``connect_timeout_ms``
    keeps retrying the connect endpoints that long (a container may start
    before its router listens); 0 tries once.

    Raises
    ------
    ConfigError
        A file that cannot be read or that Zenoh refuses, or an endpoint Zenoh refuses.
    """
    config = _read_zenoh_file(files.zenoh_config) if files.zenoh_config else zenoh.Config()
    if files.credentials is not None:
        credentials = _read_credentials(files.credentials)
        credentials.pop("platoon", None)  # the platoon's own secrets (news keys), not Zenoh's
        _lay_over(config, credentials, files.credentials)
    _insert(config, "mode", mode)
    _insert(config, "listen/endpoints", list(listen))
    _insert(config, "connect/endpoints", list(connect))
    _insert(config, "scouting/multicast/enabled", False)
    _insert(config, "transport/link/tx/lease", lease_ms)
    if connect and connect_timeout_ms:
        _insert(config, "connect/timeout_ms", connect_timeout_ms)
    return config


def check_endpoints(config: Config) -> None:
    """Let Zenoh validate the config's router endpoints (any protocol Zenoh supports).

    Raises
    ------
    ConfigError
        Naming the endpoint and Zenoh's reason.
    """
    for endpoint in (config.zenoh.router, *config.zenoh.router_peers):
        try:
            zenoh.Config().insert_json5("connect/endpoints", json.dumps([endpoint]))
        except zenoh.ZError as error:
            reason = _zenoh_reason(error)
            raise ConfigError(f"[zenoh] {endpoint!r} is not a Zenoh endpoint: {reason}") from None


def _zenoh_reason(error: zenoh.ZError) -> str:
    """Zenoh's message without the Rust source location it appends (nor the bracket of a nested one)."""
    text = str(error)
    if 'msg: "' in text:
        text = text.split('msg: "', 1)[1].split('"', 1)[0]
    return text.split(" at /", 1)[0].replace(": [", ": ").strip()


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as error:
        raise ConfigError(f"Zenoh refuses {key} = {json.dumps(value)[:80]}: {_zenoh_reason(error)}") from None


def _read_zenoh_file(path: Path) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as error:
        raise ConfigError(f"{path}: not a Zenoh config: {_zenoh_reason(error)}") from None


def _read_credentials(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except OSError as error:
        raise ConfigError(f"{path}: cannot read the credentials: {error.strerror}") from None
    except json.JSONDecodeError as error:
        raise ConfigError(
            f"{path}: credentials must be JSON, as `platoon secrets` writes them: {error}"
        ) from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: credentials must be a JSON object")
    return data


def _lay_over(config: zenoh.Config, data: dict, source: Path, prefix: str = "") -> None:
    """Insert every leaf of ``data`` into ``config`` (lists whole), at its path of keys."""
    for key, value in data.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            _lay_over(config, value, source, path + "/")
            continue
        if key in _FILE_KEYS and isinstance(value, str) and not Path(value).is_absolute():
            value = str(source.parent / value)
        try:
            config.insert_json5(path, json.dumps(value))
        except zenoh.ZError as error:
            raise ConfigError(f"{source}: Zenoh refuses {path}: {_zenoh_reason(error)}") from None


def process_session_config(
    mode: str,
    lease_ms: int,
    routers: Sequence[str],
    connect_timeout_ms: int = 0,
    files: SessionFiles = NO_FILES,
) -> zenoh.Config:
    """The session of a platoon process: a client of the router at ``routers``, or a peer.

    A peer listens on a free loopback port too, so the others can reach it
    directly instead of through the router.
    """
    listen = ["tcp/127.0.0.1:0"] if mode == "peer" else []
    return zenoh_config(mode, lease_ms, listen, routers, connect_timeout_ms, files)


def open_router_session(config: zenoh.Config, listen: Sequence[str]) -> zenoh.Session:
    """Open a router's session, or say in one line why it cannot listen on ``listen``.

    Raises
    ------
    TransportError
        Zenoh could not listen there (the port is taken, the address is not this host's); its reason.
    """
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        raise TransportError(f"cannot listen on {', '.join(listen)}: {_zenoh_reason(error)}") from None


class StoppedBeforeOpen(Exception):  # noqa: N818 (a stop asked for, not an error)
    """A signal asked the process to stop while its session was still opening.

    The process opened nothing, so it has nothing to close; but a thread of its
    is still inside ``zenoh.open`` (see :func:`open_session`), so it ends with
    ``os._exit``, not through the interpreter's shutdown
    (:func:`platoon.deploy.process_args.exit_before_open`).
    """


def open_session(
    config: zenoh.Config, routers: Sequence[str], stop: threading.Event | None = None
) -> zenoh.Session:
    """Open a session, or say in one line why the router at ``routers`` would not have it.

    ``zenoh.open`` retries a router that is not there for the config's
    ``connect.timeout_ms`` (a process's ``startup_timeout``, 30 s), in Rust: a
    signal's Python handler runs only once it returns. So it runs on a thread of
    its own while this one waits for it, looking at ``stop`` (if given) every
    :data:`SIGNAL_POLL` seconds: a stop (``podman compose down``) or Ctrl-C
    (``KeyboardInterrupt``, where no handler of a process's own takes SIGINT)
    ends the wait at once.

    Raises
    ------
    TransportError
        No router answered, or the router refused the session (credentials, certificate).
    StoppedBeforeOpen
        ``stop`` was set, or Ctrl-C pressed, before the session opened.
    """
    opened: queue.SimpleQueue[zenoh.Session | TransportError] = queue.SimpleQueue()

    def opening() -> None:
        try:
            opened.put(_open_session(config, routers))
        except TransportError as error:
            opened.put(error)

    threading.Thread(target=opening, name="session-open", daemon=True).start()
    before = f"before a session with the router at {', '.join(routers)} opened"
    try:
        while stop is None or not stop.is_set():
            try:
                session = opened.get(timeout=SIGNAL_POLL)
            except queue.Empty:
                continue
            if isinstance(session, TransportError):
                raise session
            return session
    except KeyboardInterrupt:
        raise StoppedBeforeOpen(f"interrupted {before}") from None
    raise StoppedBeforeOpen(f"stopped {before}")


def _open_session(config: zenoh.Config, routers: Sequence[str]) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError:
        raise TransportError(
            f"cannot open a session with the router at {', '.join(routers)}: it is not there, or it"
            " refused this session's credentials or certificate (see its log)"
        ) from None


class Recorder:
    """Every sample on a key expression, held by Zenoh until taken, as ``(key, received, payload, routed)``.

    The samples wait in a queue of Zenoh's own (a Rust channel of
    :data:`RECORDER_CAPACITY` samples), which Zenoh's network thread fills
    without Python. A Python subscriber callback runs on a thread that needs
    the interpreter lock; while it cannot run (another thread holds the lock,
    the machine is saturated), its queue of 256 samples fills in two steps of
    a 32-vehicle platoon, then the network thread waits on it and sends no
    keep-alives. Past the lease the router closes the session and drops what it
    held for it, and the session reopens without a word: a logger fed that way
    lost 373 messages (three steps of everything) of a 10-minute 32-vehicle run
    on two saturated cores. Here the reader may be seconds late.

    Times are ns since the epoch. The receive time is when :meth:`take` took
    the sample from Zenoh's queue: within a batch of its arrival while the
    reader keeps up. The routed time is the Zenoh timestamp the first router on
    the sample's way gave it (:func:`routed_time_ns`): it does not wait on the
    reader, so it times the platoon even when the reader runs behind.

    Parameters
    ----------
    session : zenoh.Session
    key : str
        Key expression to record.
    on_take : callable, optional
        Called with each sample's key as it is taken, under the recorder's lock.
    capacity : int
        Samples Zenoh holds before its network thread waits for a :meth:`take`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        on_take: Callable[[str], object] = lambda key: None,
        capacity: int = RECORDER_CAPACITY,
    ) -> None:
        self._subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._on_take = on_take
        self._taken: list[tuple[str, int, bytes, int]] = []
        self._taking = threading.Lock()  # the reader's loop and a query's answer both take

    def take(self) -> None:
        """Move every sample Zenoh holds into this recorder; safe from any thread."""
        with self._taking:
            while (sample := self._subscriber.try_recv()) is not None:
                key, payload, received = str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()
                self._taken.append((key, received, payload, routed_time_ns(sample, received)))
                self._on_take(key)

    def drain(self) -> list[tuple[str, int, bytes, int]]:
        """Every sample received since the last call, in arrival order."""
        self.take()
        with self._taking:
            taken, self._taken = self._taken, []
        return taken

    def undeclare(self) -> None:
        self._subscriber.undeclare()


def routed_time_ns(sample: zenoh.Sample, default: int) -> int:
    """When the first router on ``sample``'s way stamped it (ns since the epoch), else ``default``.

    Routers stamp every sample that lacks a timestamp (Zenoh's ``timestamping``,
    on by default in routers), from their hybrid logical clock, to microseconds.
    """
    stamp = sample.timestamp
    if stamp is None:
        return default
    return round(stamp.get_time().timestamp() * 1e6) * 1000


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM, so a loop can end and close its session cleanly."""
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class LivelinessWatch:
    """The roles whose liveliness token is present, kept current by a Zenoh callback.

    A killed process's token vanishes when its socket closes (milliseconds); a
    hung one's when its lease runs out.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, tokens: str | None = None) -> None:
        """Follow the tokens of ``tokens`` (by default ``keys.all_alive``); a role is a token's last chunk."""
        self._roles: frozenset[str] = frozenset()  # replaced, never changed: readers need no lock
        self._changed = threading.Condition()
        self._listeners: list[Callable[[], None]] = []
        self._subscriber = session.liveliness().declare_subscriber(
            tokens or keys.all_alive, self._on_sample, history=True
        )

    def listen(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after each change (on Zenoh's thread, no lock of the watch's held)."""
        self._listeners.append(listener)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._roles = self._roles | {role}
            else:
                self._roles = self._roles - {role}
            self._changed.notify_all()
        for listener in self._listeners:
            listener()

    def roles(self) -> frozenset[str]:
        """The roles alive now; the same object until the next change."""
        return self._roles

    def wait_for(self, roles: set[str], timeout: float, stop: threading.Event | None = None) -> bool:
        """Wait until every role in ``roles`` is alive; False after ``timeout`` seconds or on ``stop``.

        With ``stop`` (a main thread's, from :func:`stop_on_signals`) it looks at
        it every :data:`SIGNAL_POLL` seconds, so a signal ends the wait.
        """
        deadline = time.monotonic() + timeout
        with self._changed:
            while not roles <= self._roles:
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                self._changed.wait(left if stop is None else min(left, SIGNAL_POLL))
            return True

    def undeclare(self) -> None:
        self._subscriber.undeclare()


class RouterOutages:
    """The times a client session lost its router and got one back, from Zenoh's transport events.

    A router that takes a client for dead (nothing heard from it for a lease)
    closes its session and drops what it held for it; the client opens a new
    one by itself and declares its subscriptions again. Nothing in Zenoh's API
    fails meanwhile, so what was sent to the client in between is lost without
    a word, unless it asks here.
    """

    KEPT = 1024  # ended outages held until taken

    def __init__(
        self, session: zenoh.Session, on_back: Callable[[int, int], object] = lambda lost, back: None
    ) -> None:
        """Follow ``session``; ``on_back(lost, back)`` is called as each outage ends."""
        self._lost: int | None = None  # when the router went, while it is gone [ns since the epoch]
        # The logger takes them every batch; a process that never does keeps only the latest.
        self._ended: deque[tuple[int, int]] = deque(maxlen=self.KEPT)
        self._lock = threading.Lock()
        self._on_back = on_back
        self._listener = session.info.declare_transport_events_listener(self._on_event, history=False)

    def _on_event(self, event: zenoh.TransportEvent) -> None:
        if event.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        now, ended = time.time_ns(), None
        with self._lock:
            if event.kind == zenoh.SampleKind.DELETE:
                self._lost = now if self._lost is None else self._lost
            elif self._lost is not None:
                ended, self._lost = (self._lost, now), None
                self._ended.append(ended)
        if ended is not None:
            self._on_back(*ended)

    def take(self) -> list[tuple[int, int]]:
        """Each outage ended since the last call, as ``(lost, back)`` in ns since the epoch.

        One still going on is not among them: with no router there is no run to miss.
        Of more than :attr:`KEPT` since the last call, the latest.
        """
        with self._lock:
            ended = list(self._ended)
            self._ended.clear()
        return ended

    def undeclare(self) -> None:
        self._listener.undeclare()


class ThrottledLog:
    """Warnings about a key, at most one per ``period`` seconds per key, saying how many were held back.

    A flood of bad messages must not fill the disk with one line each. At most
    ``MAX_KEYS`` keys are told apart (a sender chooses the keys); beyond them,
    all share one budget.
    """

    MAX_KEYS = 1024

    def __init__(self, period: float) -> None:
        self.period = period
        self._since: dict[str, tuple[float, int]] = {}  # key -> (when last logged, held back since)

    def warn(self, key: str, message: str) -> None:
        """Log ``message`` unless one about ``key`` was logged less than ``period`` seconds ago."""
        if key not in self._since and len(self._since) >= self.MAX_KEYS:
            key = "(other keys)"
        now = time.monotonic()
        last, held = self._since.get(key, (-math.inf, 0))
        if now - last < self.period:
            self._since[key] = (last, held + 1)
            return
        more = f" (and {held} more on this key in the last {now - last:.1f} s)" if held else ""
        log.warning("%s%s", message, more)
        self._since[key] = (now, 0)

    def flush(self, what: str) -> None:
        """Say, per key, how many ``what`` were held back since its last line (at a process's end)."""
        for key, (_, held) in self._since.items():
            if held:
                log.warning("%d more %s on %s, not logged one by one", held, what, key)
        self._since.clear()


class Node:
    """One process's presence on the platoon network: publishers, subscriptions, counters.

    ``counts`` holds ``sent``, ``received``, ``rejected`` and ``rejected:<why>``
    (and whatever the process adds), ``rejected on <key>`` for the keys named
    in :meth:`count_rejections_on` (a fixed set, so no sender can grow it), and
    ``sessions lost`` (:attr:`outages`, each one logged too); it is published on
    ``stats/<role>`` when the node closes, so the logger records it beside the
    traffic.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, role: str) -> None:
        self.session, self.keys, self.role = session, keys, role
        self.counts: Counter[str] = Counter()
        self._declared: list = []
        self._alive_token: zenoh.LivelinessToken | None = None  # (see announce and withdraw)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._publishing = threading.Lock()  # publishers and the sent counter, for several threads
        self._keys_counted: frozenset[str] = frozenset()
        self._rejections = ThrottledLog(REJECTION_LOG_PERIOD)
        self.outages = RouterOutages(session, self._session_back)
        self._declared.append(self.outages)

    def _session_back(self, lost: int, back: int) -> None:
        self.counts["sessions lost"] += 1
        log.warning(
            "%s: the router closed this process's session (it took it for dead), and a new one opened"
            " %.2f s later: what was sent to it or by it in between is lost",
            self.role,
            (back - lost) / 1e9,
        )

    def count_rejections_on(self, keys: frozenset[str]) -> None:
        """Also count rejections per key for these keys (a vehicle's in-links, say)."""
        self._keys_counted = frozenset(keys)

    def put(self, key: str, message: Message) -> None:
        """Publish ``message`` on ``key`` (msgpack, blocking rather than dropping under congestion)."""
        self.put_on_each((key,), message)

    def put_on_each(self, keys: Sequence[str], message: Message) -> None:
        """Publish the same ``message`` on every key of ``keys``, encoded once."""
        if not keys:
            return
        payload = encode(message)
        for key in keys:
            self.put_payload(key, payload)

    def put_payload(self, key: str, payload: bytes) -> None:
        """Publish an encoded message on ``key``; safe from any thread (a delayed link's, say)."""
        with self._publishing:
            publisher = self._publisher(key)
            self.counts["sent"] += 1
        publisher.put(payload)

    def _publisher(self, key: str) -> zenoh.Publisher:
        """The publisher of ``key``, declared on its first use (with ``_publishing`` held)."""
        if key not in self._publishers:
            self._publishers[key] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding(ENCODING), congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._declared.append(self._publishers[key])
        return self._publishers[key]

    def subscribe(self, key: str, on_message: Callable[[str, bytes], None]) -> None:
        """Call ``on_message(key, payload)`` for every sample on ``key`` (a key expression).

        It runs on one of Zenoh's threads, possibly beside the callbacks of the
        node's other subscriptions. Zenoh queues 256 samples for it, a vehicle's
        inputs of dozens of steps; a reader of everything uses :meth:`record`.
        """

        def deliver(sample: zenoh.Sample) -> None:
            on_message(str(sample.key_expr), sample.payload.to_bytes())

        self._declared.append(self.session.declare_subscriber(key, deliver))

    def record(self, key: str, on_take: Callable[[str], object] = lambda key: None) -> Recorder:
        """A :class:`Recorder` of every sample on ``key``, undeclared when the node closes."""
        recorder = Recorder(self.session, key, on_take)
        self._declared.append(recorder)
        return recorder

    def announce(self, publishes: Iterable[str] = ()) -> None:
        """Declare this role's liveliness token; call it once the subscriptions are in place.

        The publishers of ``publishes`` (the keys the role will put on) are
        declared first, and the token waits until each has met a subscriber
        (the logger's, in a run), at most :data:`PUBLISHER_MATCH_TIMEOUT`: a
        publisher declared on its first message can lose that message: in one
        32-vehicle run on two cores, the plant's first measurements of four
        vehicles reached nobody. The counters' publisher is declared here too.
        """
        with self._publishing:
            publishers = [self._publisher(key) for key in (*publishes, self.keys.stats(self.role))]
        start = time.monotonic()
        deadline = start + PUBLISHER_MATCH_TIMEOUT
        while (
            not (matched := all(p.matching_status.matching for p in publishers))
            and time.monotonic() < deadline
        ):
            time.sleep(0.005)
        self.reappear()
        log.debug(
            "alive, after %.2f s for its publishers to meet a subscriber%s",
            time.monotonic() - start,
            "" if matched else " (not all did)",
        )

    def withdraw(self) -> None:
        """Undeclare this role's liveliness token: to the others it is gone, as if killed (a
        vehicle off the road), while its session stays open."""
        if self._alive_token is not None:
            self._alive_token.undeclare()
            self._alive_token = None

    def reappear(self) -> None:
        """Declare this role's liveliness token (again, after :meth:`withdraw`)."""
        if self._alive_token is None:
            self._alive_token = self.session.liveliness().declare_token(self.keys.alive(self.role))

    def declare_ready(self) -> None:
        """Declare this role's readiness token (:meth:`Keys.ready`); it lives as long as the node."""
        self._declared.append(self.session.liveliness().declare_token(self.keys.ready(self.role)))
        log.debug("ready")

    def decode(self, key: str, payload: bytes) -> Message | None:
        """Decode a received message, or count and log its rejection and return None."""
        self.counts["received"] += 1
        try:
            return decode(self.keys, key, payload)
        except WireError as error:
            self.reject(key, "malformed", str(error))
            return None

    def reject(self, key: str, why: str, detail: str) -> None:
        """Count (under ``why``) and log a message this node will not use."""
        self.counts["rejected"] += 1
        self.counts[f"rejected:{why}"] += 1
        if key in self._keys_counted:
            self.counts[f"rejected on {key}"] += 1
        self._rejections.warn(key, f"{self.role} rejected a message on {key} ({why}): {detail}")

    def serve_recorded(self, has_counters: Callable[[str], bool]) -> None:
        """Answer queries on ``keys.recorded`` (the logger): ``b"1"`` when it has what is asked for.

        A query names a role (``?role=vehicle-2``): is that process's counters in?
        A query without one asks only that everything sent before it has arrived,
        which any reply says.
        """

        def answer(query: zenoh.Query) -> None:
            role = query.parameters.get("role")
            # The counters arrived before the query, but subscriber and queryable callbacks run
            # on threads of their own: give the counters' callback a moment to have run.
            deadline = time.monotonic() + COUNTER_PATIENCE
            while role is not None and not has_counters(role) and time.monotonic() < deadline:
                time.sleep(0.005)
            query.reply(self.keys.recorded, b"1" if role is None or has_counters(role) else b"0")

        self._declared.append(self.session.declare_queryable(self.keys.recorded, answer))

    def close(self) -> None:
        """Publish the counters until the logger confirms it has them, then undeclare everything.

        A closing session can drop what it sent last, and the counters are what
        a process sends last; so they are sent again (at most ``COUNTER_ATTEMPTS``
        times) while the logger answers that it lacks them. With no logger in the
        run nothing is waited for.
        """
        self._rejections.flush(f"messages {self.role} rejected")
        key, stats = self.keys.stats(self.role), Stats(self.role, dict(self.counts))
        self.put(key, stats)
        if self.role != "logger":  # the logger's own counters are its last word: nobody records them
            self._resend_until_recorded(key, stats)
        self.withdraw()
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()

    def _resend_until_recorded(self, key: str, stats: Stats) -> None:
        """Send the counters again while the logger says it lacks them: ``COUNTER_ATTEMPTS`` sends in all."""
        for sent in range(1, COUNTER_ATTEMPTS + 1):
            if confirm_recorded(self.session, self.keys, self.role) is not False:
                return
            if sent == COUNTER_ATTEMPTS:
                log.error(
                    "%s: the logger still lacks this process's counters after %d sends", self.role, sent
                )
                return
            log.warning("%s: the logger lacks this process's counters: sending them again", self.role)
            self.put(key, stats)


def confirm_recorded(
    session: zenoh.Session, keys: Keys, role: str | None = None, timeout: float = RECORDED_TIMEOUT
) -> bool | None:
    """Ask run ``keys``'s logger whether it holds what ``session`` sent: True, False, or None (no logger).

    The query leaves after the session's messages. They reach the logger first,
    but its subscriber callbacks run on threads of their own, so for a role the
    logger waits a moment (``COUNTER_PATIENCE``) for that role's counters
    before it says no; a query without a role is answered yes at once. A logger
    that does not answer within ``timeout`` seconds counts as no.
    """
    selector = keys.recorded if role is None else f"{keys.recorded}?role={role}"
    began = time.monotonic()
    answers = [reply.ok.payload.to_bytes() for reply in session.get(selector, timeout=timeout) if reply.ok]
    if answers:
        return b"1" in answers
    if time.monotonic() - began < timeout:
        return None  # the query ended at once: nobody serves it
    log.warning("%s: the logger did not answer within %.0f s", role or "a session", timeout)
    return False


class TransportError(PlatoonError, RuntimeError):
    """The router could not be reached."""


@contextmanager
def open_node(
    keys: Keys,
    role: str,
    settings: ZenohSettings,
    connect: Sequence[str],
    timeout: float,
    files: SessionFiles = NO_FILES,
    stop: threading.Event | None = None,
) -> Iterator[Node]:
    """Open a session to the router at ``connect`` for ``role``; publish stats and clean up after.

    The session is opened here, inside the running process: Zenoh does not
    survive ``fork``. Connecting is retried for ``timeout`` seconds, or until
    ``stop`` is set (:func:`open_session`).

    In client mode the process's Zenoh runs on :data:`CLIENT_RUNTIME`, unless
    ``ZENOH_RUNTIME`` is set in its environment (Zenoh reads it once, at the
    process's first session).

    Raises
    ------
    TransportError
        No router answered at ``connect`` in time, or it refused the session.
    StoppedBeforeOpen
        ``stop`` was set before the session opened.
    """
    if settings.mode == "client":
        os.environ.setdefault("ZENOH_RUNTIME", CLIENT_RUNTIME)
    config = process_session_config(settings.mode, settings.lease_ms, connect, int(timeout * 1000), files)
    opening = time.monotonic()
    with open_session(config, connect, stop) as session:
        log.debug("session open in %.2f s", time.monotonic() - opening)
        node = Node(session, keys, role)
        try:
            yield node
        finally:
            node.close()
