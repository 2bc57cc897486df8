"""``platoon up``: the whole platoon as separate OS processes on this machine.

The launcher starts a Zenoh router (one per host of a ``[hosts]`` layout, see
:mod:`platoon.deploy.layout`), the logger, one process per vehicle, the hosts'
sensors and the plant, each as ``python -m ...`` with the arguments
:func:`process_commands` gives (``docker-compose.yml`` is generated from the same
function), each in its emulated host's network namespace when there are some
(:mod:`platoon.deploy.netns`), writes ``processes.json`` (role -> pid) so a user
can kill one, plays a scenario's process and host events, waits for the plant to
finish and shuts the rest down. The run's summary is then made from its MCAP log
(:mod:`platoon_logger.report`).
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from platoon.core.errors import PlatoonError
from platoon.core.threads import child_environment
from platoon.deploy.layout import HostPlan
from platoon.deploy.netns import EmulatedHosts
from platoon.deploy.router import ROUTER_LISTENING
from platoon.deploy.run_files import RECORDING, TRAFFIC_LOG
from platoon.deploy.scenario import HOST_ACTIONS, Event
from platoon.deploy.security import credentials_path
from platoon.deploy.transport import SessionFiles, open_session, zenoh_config
from platoon.deploy.wire import Keys

__all__ = [
    "LOWEST_FREE_PORT",
    "LaunchError",
    "ProcessOutcome",
    "RunPlan",
    "free_loopback_port",
    "listens",
    "process_commands",
    "run_processes",
    "with_free_port",
]

#: How long the other processes may take to finish after the plant has.
_SHUTDOWN_GRACE = 15.0
#: How many times a run's logger that died is started again (each into a new segment of the log).
LOGGER_RESTARTS = 3


class LaunchError(PlatoonError, RuntimeError):
    """The platoon could not be started (the router never came up, say)."""


#: The lowest port :func:`free_loopback_port` hands out.
LOWEST_FREE_PORT = 10000
#: How far the free-port search has gone in this process.
_searched = itertools.count()


def _ephemeral_ports_start() -> int:
    """The first of the kernel's ephemeral ports (Linux's default where that cannot be read)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def _probe(port: int) -> int | None:
    """The port a TCP socket on 127.0.0.1 binds to, asking for ``port`` (0: any); None if taken."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return None
        return probe.getsockname()[1]


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing holds right now, below the kernel's ephemeral ports.

    The port is bound later, by a router that takes a second to start. Any
    outgoing connection on the machine may take an ephemeral port meanwhile
    (a router of the 3-host test on loopback once found its port so taken), a
    port below them only another bind. The search goes on from where the last
    call stopped, from a start that differs by process, so runs side by side
    probe different ports.
    """
    span = _ephemeral_ports_start() - LOWEST_FREE_PORT
    start = os.getpid() * 7919  # a prime: neighbouring pids start far apart
    for _ in range(max(span, 0)):
        if (port := _probe(LOWEST_FREE_PORT + (start + next(_searched)) % span)) is not None:
            return port
    # None free there, or a kernel whose ephemeral ports start low: let it choose.
    port = _probe(0)
    if port is None:
        raise LaunchError("no free TCP port on 127.0.0.1")
    return port


def listens(host: str, port: int, timeout: float = 0.2) -> bool:
    """Whether something accepts TCP connections at ``host:port``."""
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError:
        return False
    return True


@dataclass(frozen=True)
class RunPlan:
    """Everything that decides the processes' command lines."""

    config_path: str
    run: str
    vehicles: tuple[int, ...]
    hosts: tuple[HostPlan, ...]  # where each process runs and the routers' endpoints
    pace: str
    steps: int
    seed: int
    gains: str
    out: str
    lease_ms: int
    losses: tuple[str, ...] = ()  # "SRC:DST:P[:P_BAD]", on top of the config's [faults] loss
    scenario: str | None = None  # timed events; the plant plays the link events at their exact step
    log_level: str = "INFO"  # of the plant, the vehicles and the logger
    secrets: str | None = None  # directory of the roles' credentials (platoon secrets); None: open
    # Whether the logger writes the Rerun recording at its end, read back from its log: in compose,
    # where nothing else is left to. `platoon up` writes it from the decode of its own summary, so
    # that a run's log is decoded once, not by the logger and then again by the launcher.
    logger_writes_recording: bool = False

    def host_of(self, role: str) -> HostPlan:
        """The host that runs ``role`` (a router, or a process)."""
        return next(host for host in self.hosts if role == host.router or role in host.roles)

    @property
    def connect(self) -> str:
        """Where the launcher and an operator dial: the router of the plant's host."""
        return self.host_of("plant").local

    def credentials(self, role: str) -> list[str]:
        """``--credentials FILE`` for ``role``'s command, when the run has secrets (one for all routers)."""
        if self.secrets is None:
            return []
        own = "router" if role.startswith("router") else role
        return ["--credentials", str(credentials_path(self.secrets, own))]

    def session_files(self, role: str) -> SessionFiles:
        """What a session of the launcher itself opens with (as ``role``)."""
        return SessionFiles(
            credentials=None if self.secrets is None else credentials_path(self.secrets, role)
        )


def process_commands(plan: RunPlan) -> dict[str, list[str]]:
    """Role -> module arguments (after ``python``) of every process of a run, in start order.

    The routers first, then the logger, the vehicles, the sensors and the plant,
    each connected to the router of its host.
    """
    commands = {
        host.router: [
            "-m",
            "platoon.deploy.router",
            *[argument for endpoint in host.listen for argument in ("--listen", endpoint)],
            "--lease-ms",
            str(plan.lease_ms),
            *[argument for peer in host.dial for argument in ("--connect", peer)],
            # Its receive threads: by itself a router counts only the routers it dials.
            *(("--mesh-links", str(host.mesh_links)) if host.mesh_links else ()),
            *plan.credentials(host.router),
        ]
        for host in plan.hosts
    }

    def common(role: str) -> list[str]:
        arguments = ["--config", plan.config_path, "--run", plan.run, "--connect", plan.host_of(role).local]
        arguments += ["--pace", plan.pace]
        if plan.log_level != "INFO":  # the processes' default: commands (and compose files) stay short
            arguments += ["--log-level", plan.log_level]
        return arguments + plan.credentials(role)

    commands["logger"] = [
        "-m",
        "platoon_logger",
        *common("logger"),
        "--mcap",
        f"{plan.out}/{TRAFFIC_LOG}",
        *(("--rrd", f"{plan.out}/{RECORDING}") if plan.logger_writes_recording else ()),
    ]
    losses = [argument for loss in plan.losses for argument in ("--loss", loss)]
    for vehicle in plan.vehicles:
        role = f"vehicle-{vehicle}"
        commands[role] = ["-m", "vehicle_agent", *common(role), "--id", str(vehicle), "--gains", plan.gains]
        commands[role] += losses
    run_identity = ["--steps", str(plan.steps), "--seed", str(plan.seed)]
    for host in plan.hosts:
        for role in host.roles:
            if role.startswith("sensors-"):
                commands[role] = [
                    "-m",
                    "plant_sim.sensors",
                    *common(role),
                    "--host",
                    host.name,
                    *run_identity,
                ]
    commands["plant"] = ["-m", "plant_sim", *common("plant"), *run_identity]
    if plan.scenario is not None:
        commands["plant"] += ["--scenario", plan.scenario]
    return commands


@dataclass(frozen=True)
class ProcessOutcome:
    """How one process ended: its exit status (negative: killed by that signal)."""

    role: str
    pid: int
    returncode: int | None

    @property
    def crashed(self) -> bool:
        """Exited with an error of its own (a kill by a signal is a failure, not a crash)."""
        return self.returncode is not None and self.returncode > 0


def _wait_until_listening(router: subprocess.Popen, log: Path, timeout: float) -> None:
    """Until the router says in its log that it listens; one that exits first is reported with its last word.

    Its word, not a probe of its ports: a port that another process took after
    it was found free would answer a probe for a router that could not bind it.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        said = log.read_text(errors="replace") if log.is_file() else ""
        if ROUTER_LISTENING in said:
            return
        if router.poll() is not None:
            last = said.strip().splitlines()[-1:]
            why = f": {last[0]}" if last else ""
            raise LaunchError(f"the router exited with status {router.returncode} before listening{why}")
        time.sleep(0.05)
    raise LaunchError(f"the router did not listen within {timeout:.0f} s (see {log})")


def with_free_port(endpoint: str) -> str:
    """``endpoint`` with a free loopback port in place of port 0 (parallel runs cannot collide).

    An endpoint without a port (a unix socket) is returned as it is.
    """
    head, separator, port = endpoint.rpartition(":")
    if not separator or port != "0":
        return endpoint
    return f"{head}:{free_loopback_port()}"


def _stop(processes: dict[str, subprocess.Popen], roles: Sequence[str], timeout: float) -> None:
    """SIGTERM the given processes, then SIGKILL whatever is left after ``timeout``."""
    for role in roles:
        if processes[role].poll() is None:
            processes[role].send_signal(signal.SIGCONT)  # a stopped process takes no SIGTERM
            processes[role].send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for role in roles:
        try:
            processes[role].wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            processes[role].kill()
            processes[role].wait()


class _EventPlayer:
    """Follows the plant's step; plays a scenario's process and host events.

    It follows the step on the truth key and, once an event is due, signals
    the vehicle's process or cuts (heals) the emulated host: a few steps late
    in a fast lockstep run. (The plant itself plays the link events, at their
    exact step.)
    """

    def __init__(self, plan: RunPlan, events: Sequence[Event], say, hosts: EmulatedHosts | None) -> None:
        self._events = [event for event in events if event.vehicle is not None or event.host is not None]
        self._say, self._hosts = say, hosts
        self._keys = Keys(plan.run)
        config = zenoh_config(
            "client", plan.lease_ms, connect=[plan.connect], files=plan.session_files("operator")
        )
        self._session = open_session(config, [plan.connect])
        self.step = 0
        self._truth = self._session.declare_subscriber(self._keys.truth, self._on_truth)
        self.hung: set[str] = set()  # roles this player stopped and did not continue

    def _on_truth(self, sample: zenoh.Sample) -> None:
        self.step = max(self.step, int(msgpack.unpackb(sample.payload.to_bytes()).get("k", 0)))

    def play_due(self, processes: dict[str, subprocess.Popen], restart) -> None:
        while self._events and self._events[0].step <= self.step:
            event = self._events.pop(0)
            self._say(f"scenario at step {self.step}: {event.describe()}")
            if event.action in HOST_ACTIONS:
                (self._hosts.cut if event.action == "host-down" else self._hosts.heal)(event.host)
                continue
            role = f"vehicle-{event.vehicle}"
            signals = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT}
            if event.action == "restart":
                restart(role)
            elif processes[role].poll() is None:
                processes[role].send_signal(signals[event.action])
            if event.action == "stop":
                self.hung.add(role)
            elif event.action == "cont":
                self.hung.discard(role)

    def close(self) -> None:
        self._truth.undeclare()
        self._session.close()


def run_processes(
    plan: RunPlan,
    out: Path,
    say=print,
    events: Sequence[Event] = (),
    progress: Callable[[int, int], None] | None = None,
    hosts: EmulatedHosts | None = None,
) -> list[ProcessOutcome]:
    """Start every process of ``plan``, wait for the plant, shut down; return how each ended.

    ``events`` (a scenario) are played at their plant steps; ``progress(step,
    steps)`` is told the plant's step as the run goes. With ``hosts`` every
    process runs in its emulated host's network namespace (host events need them). SIGINT or SIGTERM
    to the launcher stops the platoon cleanly (no orphans). A logger that dies
    while the plant runs is started again (``LOGGER_RESTARTS`` times at most),
    and records into the next segment of the log. Each process's stderr goes to
    ``out/logs/<role>.log``; a restarted process's earlier one is reported as
    ``<role>#1``.
    """
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    commands = process_commands(plan)
    processes: dict[str, subprocess.Popen] = {}
    retired: list[ProcessOutcome] = []
    interrupted = []

    if hosts is None and any(event.host is not None for event in events):
        raise LaunchError("host events need the emulated hosts of a [hosts] layout (platoon up as root)")

    def start(role: str, mode: str = "wb") -> None:
        prefix = [] if hosts is None else hosts.prefix(plan.host_of(role).name)
        with open(logs / f"{role}.log", mode) as log_file:  # a restart appends to the role's log
            processes[role] = subprocess.Popen(
                [*prefix, sys.executable, *commands[role]],
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=log_file,
                env=child_environment(),
            )

    def write_pids() -> dict[str, int]:
        pids = {role: process.pid for role, process in processes.items()}
        (out / "processes.json").write_text(json.dumps(pids, indent=2) + "\n")
        return pids

    def restart(role: str) -> None:
        old = processes[role]
        if old.poll() is None:
            say(f"{role} is still running: not restarted")
            return
        retired.append(ProcessOutcome(f"{role}#{len(retired) + 1}", old.pid, old.returncode))
        start(role, "ab")
        write_pids()  # what runs now, for whoever must end it (a test's cleanup, say)

    def on_signal(signum: int, _frame: Any) -> None:
        interrupted.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    player = None
    try:
        routers = {host.router: host for host in plan.hosts}
        for role in commands:
            start(role)
            if role in routers:
                _wait_until_listening(processes[role], logs / f"{role}.log", timeout=15.0)
                if len(processes) == len(routers):  # every router is up
                    player = _EventPlayer(plan, events, say, hosts) if events or progress else None
        pids = write_pids()
        run = {"run": plan.run, "endpoint": plan.connect, "pace": plan.pace, "steps": plan.steps}
        # Per host: where its processes dial its router, and where the other routers do.
        run["hosts"] = {host.name: {"processes": host.local, "routers": host.public} for host in plan.hosts}
        if hosts is not None:  # for `platoon fault host-down`: the namespace the hosts' devices are in
            run["network_namespace"] = os.getpid()
        if plan.secrets is not None:  # for `platoon fault --run-dir`, which speaks as the operator
            run["secrets"] = str(Path(plan.secrets).resolve())
        (out / "run.json").write_text(json.dumps(run, indent=2) + "\n")
        say("processes: " + ", ".join(f"{role}={pid}" for role, pid in pids.items()))
        while processes["plant"].poll() is None and not interrupted:
            logger = processes["logger"]
            if (
                logger.poll() is not None
                and sum(o.role.startswith("logger#") for o in retired) < LOGGER_RESTARTS
            ):
                # The record of the run is what the run is for: a second without one, not the rest.
                say(f"the logger (pid {logger.pid}) exited with {logger.returncode}: starting another")
                restart("logger")
            if player is not None:
                player.play_due(processes, restart)
                if progress is not None:
                    progress(min(player.step, plan.steps), plan.steps)
            time.sleep(0.01)
        if interrupted:
            # Stopping the plant first ends the run as a finished one: it publishes the stop
            # message, the vehicles and the logger finish and the log keeps their counters.
            say("interrupted: stopping the platoon")
            _stop(processes, ["plant"], timeout=5.0)
        if player is not None and player.hung:
            # A vehicle left hung has lost its session: it will not see the stop message, and woken
            # to take a SIGTERM it would act on a platoon that has gone (a fresh-clone run logged
            # its switch). It ends as it hung.
            for role in sorted(player.hung):
                processes[role].kill()
                processes[role].wait()
        deadline = time.monotonic() + _SHUTDOWN_GRACE
        signalled = len(interrupted)  # a signal from here on cuts the wait short
        for role, process in processes.items():
            if role not in routers and process.poll() is None:
                while (
                    process.poll() is None and time.monotonic() < deadline and len(interrupted) == signalled
                ):
                    time.sleep(0.05)
                if process.poll() is None:
                    say(f"{role} did not finish: stopping it")
                    _stop(processes, [role], timeout=5.0)
    finally:
        if player is not None:
            player.close()
        _stop(processes, list(processes), timeout=5.0)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return retired + [ProcessOutcome(role, p.pid, p.returncode) for role, p in processes.items()]
