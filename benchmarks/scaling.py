"""Scaling with the platoon's size: the gain book, accuracy beside the peer, the deployed platoon.

    python benchmarks/scaling.py [--sizes 4 8 16 32] [--minutes 10] [--kill-steps 600]
                                 [--lockstep-steps 1000] [--book full|quick] [--ccl-limit 32]
                                 [--ccl-timeout 600] [--cores 1 2] [--out FILE]

Every size ``n`` runs on the network ``platoon network design --vehicles n --kappa 2`` makes
(2-node and 2-link connected, two in-links a vehicle, chosen for the least worst information
limit) with the default design (h2, per-target weights), every vehicle its own process, over an
authenticated bus on loopback. A row reports:

- **book**: wall time and peak resident memory (the largest process) of designing the gain book
  on 2 workers: ``full``, every single failure; ``quick``, the nominal network and vehicle 1 lost;
  ``solved``, how many of its scenarios were designed (the rest are others with the vehicles
  renamed by the symmetries the designed network keeps).
  A book designed before for the same config is reused, with the time it took then.
- **accuracy**: position MSE over the centralized Kalman filter's, of h2 (the book's nominal
  design, from its Lyapunov solution), of the ICF (``platoon.core.icf``, one consensus round, its
  rate tuned on 3000 simulated samples) and of CCL (the paper's LMI, per target, up to
  ``--ccl-limit`` vehicles and ``--ccl-timeout`` seconds), beside the information limit.
- **lockstep**: steps per second, and a step's duration in raw router round trips (``RT``: a
  Zenoh ping-pong through a router, median of three, measured just before): what carries over
  between machines.
- **real time** at 10 Hz for ``--minutes``: missed deadlines (neighbour messages a step went
  ahead without) and, ``past``, the steps whose last estimate came more than the deadline after
  their first measurement (the only ones a message can miss it in; in the JSON with their times,
  to tell a slow platoon from a machine that stopped), p50/p99 from a step's first measurement
  to its last estimate (as the router stamped them) and, ``own``, from a vehicle's measurement
  to its own estimate (over every vehicle and step), CPU per step by role (from ``/proc``,
  between the first and the last step) and a vehicle's by its threads (``zenoh``: Zenoh's
  runtime; ``python``: zenoh-python's callback threads, where a vehicle decodes, steps and
  publishes; ``main``: its loop; :func:`thread_kind`, over the first four vehicles), ``work``, its
  own work, its messages handed to it, with the CPU's caches warm and, ``cold``, emptied before
  every step (:func:`vehicle_work`), peak resident memory per vehicle
  process, the logger's resident memory at the last step (it keeps none of
  the messages it writes), start-up (from ``platoon up`` to the first measurement in the log),
  messages the logger lost (what every process says it sent, against the log) and the gaps
  it marked itself (``gaps``: its router closed its session, or it was restarted); and the
  run's **end**: the seconds from its last estimate until ``platoon up`` returns, and the peak
  resident memory of the logger and of ``platoon up``, which reads the whole log back once for
  the summary, the plot and the Rerun recording.
- **cores**: the real-time run again with the whole platoon confined to the first ``c`` CPUs the
  benchmark may use, for each ``c`` of ``--cores`` (by default only all of them, the run above):
  p50, p99, missed deadlines, the CPU of a step over all processes and that CPU spread over the
  ``c`` cores (``floor``), the least a step can take when all its work falls between its first
  measurement and its last estimate. p50 over ``floor`` near 1 says the latency is the CPU over the
  cores; the p99 at one core count over another's is what more cores buy, measured in one run.
- **a kill** in real time: ``--kill-steps`` at 10 Hz with vehicle 1's process SIGKILLed half way
  (as ``configs/scenarios/kill-7.toml`` does to a 32-vehicle platoon): the worst latency of the
  ten steps after it, how many of them missed the deadline, the switches (one a survivor is
  right: to the book's ``node-1``) and the in-links the vehicles declared down (none is right),
  and the messages the processes that lived say they sent that the log lacks (``lost``).

Prints a table and writes JSON (``benchmarks/results/scaling.json``). Linux only (``/proc``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import threading
import time
from bisect import bisect_left
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from benchmarks.deployment import step_times, up_command, zenoh_ping_pong  # noqa: E402
from benchmarks.machine import describe  # noqa: E402
from benchmarks.spawned import call_in_process  # noqa: E402
from platoon.core.config import Config, load_config, parse_config  # noqa: E402
from platoon.core.gainbook import is_current, write_gain_book  # noqa: E402
from platoon.core.gainfile import load_vehicle_gains  # noqa: E402
from platoon.core.netdesign import design_network  # noqa: E402
from platoon.core.plant import planned_formation  # noqa: E402
from platoon.deploy.transport import LivelinessWatch, Node, zenoh_config  # noqa: E402
from platoon.deploy.wire import Keys, LinkMessage, Measurement, encode  # noqa: E402
from tests.checks import unlogged  # noqa: E402
from tests.conftest import write_toml  # noqa: E402
from vehicle_agent.agent import VehicleAgent  # noqa: E402

#: Where books are kept between runs of the benchmark (the 32-vehicle one takes minutes).
BOOKS = REPO / "build" / "benchmarks" / "scaling"
#: Samples the ICF's consensus rate is tuned on, and the first one counted.
ICF_STEPS, ICF_STEADY = 3000, 500
#: The vehicle the kill run kills (the quick book has its gains too), and the steps watched after.
KILLED, AFTER_KILL = 1, 10
_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def make_config(n: int, book: str) -> Path:
    """The paper's platoon of ``n`` vehicles on the designed kappa = 2 network, h2 per target."""
    data = load_config(REPO / "configs" / "paper.toml").to_dict()
    data["name"] = f"scale{n}"
    data["platoon"]["vehicles"] = n
    data["network"]["links"] = [list(link) for link in design_network(n, 2).network.links]
    data["design"].update(method="h2", consensus="per-target")
    BOOKS.mkdir(parents=True, exist_ok=True)
    return write_toml(BOOKS / f"scale{n}-{book}.toml", data)


def _design_book(config: Config, gains: Path, book: str) -> dict:
    start = time.perf_counter()
    write_gain_book(config, gains, workers=2, only=None if book == "full" else ["nominal", "node-1"])
    seconds = time.perf_counter() - start
    peak = max(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return {"seconds": seconds, "peak_mb": peak / 1024}


def gain_book(config_path: Path, book: str) -> tuple[Path, dict]:
    """The book of ``config_path`` (designed in a process of its own, or reused) and its cost."""
    config = load_config(config_path)
    gains = config_path.with_suffix("")
    cost_file = gains / "cost.json"
    if is_current(config, gains) and cost_file.exists():
        return gains, {**json.loads(cost_file.read_text()), "reused": True}
    cost = call_in_process(_design_book, config, gains, book)
    design = json.loads((gains / "design.json").read_text())
    cost["scenarios"] = len(design["scenarios"])
    cost["solved"] = sum("renamed_from" not in s for s in design["scenarios"])
    cost["worst_limit_ratio_p"] = max(s["limit_ratio"]["p"] for s in design["scenarios"])
    cost_file.write_text(json.dumps(cost) + "\n")
    return gains, {**cost, "reused": False}


def _ccl(config: Config) -> dict:
    from platoon.core.gainbook import design_scenario
    from platoon.core.graph import Scenario

    data = config.to_dict()
    data["design"].update(method="ccl", consensus="average", alpha=1.0, max_iterations=5)
    designed = design_scenario(parse_config(data, "ccl"), Scenario("nominal", config.network))
    return {"seconds": designed.record["seconds"], "ratio_p": designed.record["mse_ratio"]["p"]}


def accuracy(config: Config, gains: Path, ccl_limit: int, ccl_timeout: float) -> dict:
    """Position MSE over the centralized filter's: h2, ICF, CCL and the information limit."""
    from platoon.core.icf import tune_consensus_rate

    nominal = next(
        s for s in json.loads((gains / "design.json").read_text())["scenarios"] if s["id"] == "nominal"
    )
    h2 = nominal["mse_ratio"]["p"]
    row = {"h2": h2, "limit": h2 / nominal["limit_ratio"]["p"]}
    epsilon, row["icf"] = tune_consensus_rate(config, config.network, ICF_STEPS, config.seed, ICF_STEADY)
    row["icf_epsilon"] = epsilon
    if config.network.n <= ccl_limit:
        try:
            ccl = call_in_process(_ccl, config, timeout=ccl_timeout)
            row["ccl"], row["ccl_seconds"] = ccl["ratio_p"], ccl["seconds"]
        except TimeoutError:
            row["ccl_unfinished_after_s"] = ccl_timeout
    return row


def vehicle_work(config: Config, gains: Path, steps: int = 2000, repeats: int = 3) -> dict[str, float]:
    """Microseconds of CPU a step of a vehicle's own work, its messages handed to it: ``hot``, step
    after step, and ``cold``, the CPU's caches emptied before each step (medians of ``repeats``).

    The leader's loop as a run has it (:class:`~vehicle_agent.agent.VehicleAgent` on
    a :class:`~platoon.deploy.transport.Node`, every process of the platoon alive) is handed each
    step's measurement and in-neighbour messages in this thread: it decodes them, runs the step,
    and encodes and publishes its own, on a Zenoh session that reaches nobody. Beside a vehicle's
    CPU a step in the run, the rest is what receiving its messages costs, and waking the threads
    that take them. In a run a vehicle's step finds little of its own in the caches (35 processes
    take turns on two cores between two of its steps): ``cold`` writes over twice the last-level
    cache before each step, the most a step can lose to that.
    """
    fleet, keys = config.network.vehicles, Keys("work")
    vehicle = fleet[0]
    book = load_vehicle_gains(gains, vehicle, config.model)
    prior = planned_formation(config)
    senders = [j for j in config.network.in_neighbors(vehicle) if j != vehicle]
    inputs = [
        [(keys.meas(vehicle), encode(Measurement(k, k * config.platoon.T, 0.0)))]
        + [(keys.link(j, vehicle), encode(LinkMessage(k, j, 0.0, prior, fleet))) for j in senders]
        for k in range(1, steps + 1)
    ]
    roles = {"plant", "logger", *(f"vehicle-{v}" for v in fleet)}
    sweep = np.zeros(2 * _last_level_cache_bytes() // 8)
    per_step: dict[str, list[float]] = {"hot": [], "cold": []}
    with zenoh.open(zenoh_config("peer", config.zenoh.lease_ms)) as session:
        tokens = [session.liveliness().declare_token(keys.alive(role)) for role in roles]
        watch = LivelinessWatch(session, keys)
        if not watch.wait_for(roles, 5.0):
            raise RuntimeError("the session did not see its own liveliness tokens")
        for cache in [*per_step] * repeats:  # alternated, so the machine's slow spells fall on both
            node = Node(session, keys, f"vehicle-{vehicle}")
            agent = VehicleAgent(node, config, book, prior, watch, config.deployment.deadline, gaps=False)
            spent = 0.0
            for messages in inputs:
                if cache == "cold":
                    sweep += 1.0
                start = time.thread_time()
                for key, payload in messages:
                    agent.on_message(key, payload)
                spent += time.thread_time() - start
            per_step[cache].append(1e6 * spent / steps)
            agent.close()
            if node.counts["estimated"] != steps or node.counts["missed"]:
                raise RuntimeError(f"vehicle {vehicle} did not run its {steps} steps on every input")
        watch.undeclare()
        for token in tokens:
            token.undeclare()
    return {cache: statistics.median(us) for cache, us in per_step.items()}


def _last_level_cache_bytes() -> int:
    """The largest CPU cache of CPU 0 (Linux's sysfs), 32 MiB if it says nothing."""
    sizes = [
        int(size.read_text().strip().removesuffix("K")) * 1024
        for size in Path("/sys/devices/system/cpu/cpu0/cache").glob("index*/size")
    ]
    return max(sizes, default=32 << 20)


class RunTooShortError(Exception):
    """A run whose steps fall between two samples of :class:`ProcessSampler`: its CPU is unknown."""


class ProcessSampler(threading.Thread):
    """Samples the CPU time and memory of a run's processes (``processes.json``) every
    :data:`INTERVAL` seconds, and the peak memory of the launcher (``platoon up``, process
    ``launcher``); every :data:`THREADS_EVERY` samples, the CPU time of the threads of the first
    :data:`THREAD_VEHICLES` vehicles, by :func:`thread_kind` (a thread's ``/proc`` file costs
    about 70 us to read here, all 32 vehicles' 25 ms, too much to read every time)."""

    INTERVAL = 0.2
    THREAD_VEHICLES, THREADS_EVERY = 4, 5

    def __init__(self, out: Path, launcher: int) -> None:
        super().__init__(daemon=True)
        self.out, self.launcher, self.done = out, launcher, threading.Event()
        # (ns since the epoch, role -> CPU s, role -> resident kB)
        self.samples: list[tuple[int, dict[str, float], dict[str, int]]] = []
        # (ns since the epoch, "<role>/<thread kind>" -> CPU s)
        self.thread_samples: list[tuple[int, dict[str, float]]] = []
        self.peak_kb: dict[str, int] = {}

    def run(self) -> None:
        listing = self.out / "processes.json"
        while not self.done.wait(self.INTERVAL):
            self._note_peak("launcher", self.launcher)
            try:
                pids = json.loads(listing.read_text())
            except (OSError, ValueError):  # not written yet, or being written
                continue
            cpu, resident = {}, {}
            for role, pid in pids.items():
                try:
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                except OSError:  # it has ended
                    continue
                cpu[role] = (int(fields[11]) + int(fields[12])) / _TICK  # utime + stime
                if (rss := self._note_peak(role, pid)) is not None:
                    resident[role] = rss
            self.samples.append((time.time_ns(), cpu, resident))
            if len(self.samples) % self.THREADS_EVERY == 0:
                vehicles = sorted((role for role in pids if role.startswith("vehicle-")), key=_role_number)
                threads = {}
                for role in vehicles[: self.THREAD_VEHICLES]:
                    for kind, seconds in _thread_cpu(pids[role]).items():
                        threads[f"{role}/{kind}"] = seconds
                self.thread_samples.append((time.time_ns(), threads))

    def _note_peak(self, role: str, pid: int) -> int | None:
        """Note ``role``'s peak resident memory so far; its resident memory now [kB], if any."""
        try:
            status = Path(f"/proc/{pid}/status").read_text()
        except OSError:  # it has ended
            return None
        resident = None
        for line in status.splitlines():  # a process that has just ended has no memory left
            if line.startswith("VmHWM"):
                self.peak_kb[role] = max(self.peak_kb.get(role, 0), int(line.split()[1]))
            elif line.startswith("VmRSS"):
                resident = int(line.split()[1])
        return resident

    def cpu_per_step(self, step_starts: list[int]) -> dict[str, float]:
        """Milliseconds of CPU a step of each role (:func:`_per_step`); ``step_starts``: the steps'
        first measurements, ascending, ns since the epoch.

        Raises
        ------
        RunTooShortError
            If fewer than two samples fall within the steps: samples outside would count
            start-up or the end, not the steps.
        """
        return _per_step([(t, cpu) for t, cpu, _ in self.samples], step_starts, self.INTERVAL)

    def threads_per_step(self, step_starts: list[int]) -> dict[str, float]:
        """Milliseconds of CPU a step of each sampled vehicle's threads of each kind
        (``"<role>/<kind>"``); raises :class:`RunTooShortError` as :meth:`cpu_per_step` does."""
        return _per_step(self.thread_samples, step_starts, self.INTERVAL * self.THREADS_EVERY)

    def resident_mb_at(self, role: str, end_ns: int) -> float:
        """``role``'s resident memory [MB] at the last sample up to ``end_ns``."""
        return next(kb for t, _, kb in reversed(self.samples) if t <= end_ns and role in kb)[role] / 1024


def _per_step(
    samples: list[tuple[int, dict[str, float]]], step_starts: list[int], interval: float
) -> dict[str, float]:
    """Milliseconds a step each counter of ``samples`` (CPU seconds, taken every ``interval`` s)
    grew by, between the first and the last sample within the steps that began at
    ``step_starts``, over the steps that began between those two samples (not over all of them:
    a 30 s run sampled every second spans 28 to 30 s of samples, and its threads' CPU came out
    up to 7% low); :class:`RunTooShortError` if fewer than two samples are within."""
    inside = [(t, counters) for t, counters in samples if step_starts[0] <= t <= step_starts[-1]]
    if len(inside) >= 2:
        (begun, first), (ended, last) = inside[0], inside[-1]
        steps = bisect_left(step_starts, ended) - bisect_left(step_starts, begun)
        if steps:
            return {name: 1000 * (last[name] - first[name]) / steps for name in last if name in first}
    raise RunTooShortError(
        f"the steps took {(step_starts[-1] - step_starts[0]) / 1e9:.2f} s, too short for what is "
        f"sampled every {interval} s: give the run more steps (at least {2 * interval} s of them)"
    )


def _role_number(role: str) -> int:
    return int(role.rsplit("-", 1)[1])


#: Zenoh's own threads are named after their runtime (``rx-0``, ``tx-0``, ...).
_ZENOH_THREAD = re.compile(r"^(rx|tx|app|acc|net)-\d+$")


def thread_kind(pid: int, tid: int, name: str) -> str:
    """``main``, the process's first thread (a vehicle's loop); ``zenoh``, Zenoh's runtime (taking
    messages off the socket and putting them on); ``python``, every other thread: zenoh-python's
    callback threads, one a subscription (decoding, the step, publishing), and ours."""
    if tid == pid:
        return "main"
    return "zenoh" if _ZENOH_THREAD.match(name) else "python"


def _thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds of a process's threads, summed by :func:`thread_kind` (nothing if it has ended)."""
    spent: dict[str, float] = {}
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return spent
    for task in tasks:
        try:
            stat = (task / "stat").read_text()
        except OSError:  # it has ended
            continue
        head, tail = stat.rsplit(")", 1)
        fields = tail.split()
        kind = thread_kind(pid, int(task.name), head.split("(", 1)[1])
        spent[kind] = spent.get(kind, 0.0) + (int(fields[11]) + int(fields[12])) / _TICK
    return spent


@contextmanager
def confined_to(cores: int | None) -> Iterator[None]:
    """Processes started inside run on the first ``cores`` CPUs this one may use (None: all of them).

    Affinity is inherited: this process holds it only while it starts the platoon.
    """
    if cores is None:
        yield
        return
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, sorted(allowed)[:cores])
    try:
        yield
    finally:
        os.sched_setaffinity(0, allowed)


def run_platoon(
    config_path: Path,
    gains: Path,
    steps: int,
    pace: str,
    kill_at: int | None = None,
    cores: int | None = None,
) -> dict:
    """One ``platoon up``: speed, latency, CPU and memory by role, start-up, and what the log lost.

    With ``kill_at``, vehicle :data:`KILLED` is killed at that step, and the row has a ``kill``
    entry: what the survivors went through in the :data:`AFTER_KILL` steps after it. With
    ``cores``, the whole platoon runs on that many CPUs (:func:`confined_to`).
    """
    config = load_config(config_path)
    confined = "" if cores is None else f"-{cores}-cores"
    out = BOOKS / f"{config_path.stem}-{pace}{'' if kill_at is None else '-kill'}{confined}"
    command = up_command(config_path, gains, out, steps, pace)
    if kill_at is not None:
        scenario = write_toml(
            BOOKS / f"kill-{KILLED}-at-{kill_at}.toml",
            {"event": [{"step": kill_at, "action": "kill", "vehicle": KILLED}]},
        )
        command += ["--scenario", str(scenario)]
    if (out / "processes.json").exists():
        (out / "processes.json").unlink()  # the last run's
    launched = time.time_ns()
    with confined_to(cores):
        up = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
    with up:
        sampler = ProcessSampler(out, up.pid)
        sampler.start()
        try:
            stdout, stderr = up.communicate()
        finally:
            sampler.done.set()
            sampler.join()
    returned = time.time_ns()
    if up.returncode != 0:
        raise subprocess.CalledProcessError(up.returncode, command, stdout, stderr)
    first_measurement, last_estimate, own = step_times(out / "traffic.mcap")
    done = sorted(k for k in last_estimate if k in first_measurement)
    took = {k: last_estimate[k] - first_measurement[k] for k in done}  # ns, by the router's stamps
    latency = sorted(ns / 1e6 for ns in took.values())
    own.sort()
    start_ns, end_ns = first_measurement[done[0]], last_estimate[done[-1]]
    step_starts = [first_measurement[k] for k in done]
    cpu = sampler.cpu_per_step(step_starts)
    vehicles = [role for role in cpu if role.startswith("vehicle-")]
    per_step = {role: cpu[role] for role in ("router", "logger", "plant") if role in cpu}
    per_step["vehicle"] = statistics.mean(cpu[role] for role in vehicles)
    per_step["all"] = sum(cpu.values())
    summary = json.loads((out / "summary.json").read_text())
    deployment = summary["scenarios"][0]["deployment"]
    row = {
        "steps": len(done),
        "steps_per_s": (len(done) - 1) / ((first_measurement[done[-1]] - start_ns) / 1e9),
        "latency_p50_ms": _percentile(latency, 0.5),
        "latency_p99_ms": _percentile(latency, 0.99),
        "own_latency_p50_ms": _percentile(own, 0.5),
        "own_latency_p99_ms": _percentile(own, 0.99),
        "missed": sum(stats.get("missed", 0) for stats in deployment["stats"].values()),
        "cpu_ms_per_step": per_step,
        "vehicle_peak_mb": max(sampler.peak_kb[role] for role in vehicles) / 1024,
        "logger_mb_at_end": sampler.resident_mb_at("logger", end_ns),  # before it reads its log back
        "startup_s": (first_measurement[done[0]] - launched) / 1e9,
        "logger_lost": _logger_lost(config, deployment),
        "logger_gaps": summary["logger_gaps"],  # where the logger knows it lost them
        "end_s": (returned - end_ns) / 1e9,
        "logger_peak_mb": sampler.peak_kb["logger"] / 1024,
        "launcher_peak_mb": sampler.peak_kb["launcher"] / 1024,
    }
    if pace == "realtime":
        # (lockstep runs can be shorter than two of the threads' samples)
        threads = sampler.threads_per_step(step_starts)
        sampled = {name.split("/")[0] for name in threads}
        row["vehicle_threads_ms_per_step"] = {
            kind: statistics.mean(threads.get(f"{role}/{kind}", 0.0) for role in sampled)
            for kind in ("zenoh", "python", "main")
        }
        # The only steps in which a message can miss its deadline: a vehicle waits at most the
        # deadline after its own measurement, which comes after the step's first.
        row["past_deadline"] = [
            {"k": k, "ms": took[k] / 1e6, "at_s": first_measurement[k] / 1e9}
            for k in done
            if took[k] > 1e9 * config.deployment.deadline
        ]
    if kill_at is None:
        return row
    after = [took[k] / 1e6 for k in done if kill_at < k <= kill_at + AFTER_KILL]
    row["kill"] = {
        "vehicle": KILLED,
        "step": kill_at,
        "worst_ms_after": max(after),
        "late_steps_after": sum(ms > 1000 * config.deployment.deadline for ms in after),
        "switches": sum(event["reason"] != "announce" for event in deployment["events"]),
        "links_down": len({tuple(link) for event in deployment["events"] for link in event["down"]}),
        "logger_lost": _logger_lost(config, deployment),
    }
    return row


def _logger_lost(config, deployment: dict) -> int:
    """What every process that lived to the end says it sent that the log lacks. (A count
    against the config would charge a killed vehicle's silence, and the messages a vehicle
    withholds from one it isolated.)"""
    missing = unlogged(Keys(config.name), deployment["stats"], deployment["messages"])
    return sum(max(n, 0) for n in missing.values())


def _percentile(ordered: list[float], q: float) -> float:
    """The ``q`` quantile of ascending ``ordered``: the value at that share of them, no interpolation."""
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def measure(
    n: int,
    book: str,
    lockstep_steps: int,
    minutes: float,
    kill_steps: int,
    ccl_limit: int,
    ccl_timeout: float,
    cores: list[int],
) -> dict:
    config_path = make_config(n, book)
    config = load_config(config_path)
    gains, cost = gain_book(config_path, book)
    row = {"n": n, "links": len(config.links), "book": {"kind": book, **cost}}
    row["accuracy"] = accuracy(config, gains, ccl_limit, ccl_timeout)
    # The raw round trip beside the lockstep run (median of three): what its steps are measured in.
    row["round_trip_us"] = statistics.median(zenoh_ping_pong("client")["p50_us"] for _ in range(3))
    row["lockstep"] = run_platoon(config_path, gains, lockstep_steps, "lockstep")
    realtime_steps = max(int(minutes * 60 / config.platoon.T), 2)
    row["realtime"] = run_platoon(config_path, gains, realtime_steps, "realtime")
    row["vehicle_work_us"] = vehicle_work(config, gains)
    available = len(os.sched_getaffinity(0))
    row["cores"] = [
        _by_cores(
            count,
            row["realtime"]
            if count == available
            else run_platoon(config_path, gains, realtime_steps, "realtime", cores=count),
        )
        for count in sorted(set(cores) | {available})
    ]
    row["kill"] = run_platoon(config_path, gains, kill_steps, "realtime", kill_at=kill_steps // 2)["kill"]
    return row


def _by_cores(cores: int, realtime: dict) -> dict:
    """What a real-time run on ``cores`` CPUs shows of the latency against the CPU of a step."""
    cpu = realtime["cpu_ms_per_step"]["all"]
    return {
        "cores": cores,
        "latency_p50_ms": realtime["latency_p50_ms"],
        "latency_p99_ms": realtime["latency_p99_ms"],
        "missed": realtime["missed"],
        "cpu_ms_per_step": cpu,
        "floor_ms": cpu / cores,  # the step's work spread over the cores
    }


def _print(rows: list[dict]) -> None:
    print(
        f"{'n':>3} {'book':>8} {'solved':>6} {'MB':>5} | {'h2':>6} {'ICF':>6} {'CCL':>6} {'limit':>6} | "
        f"{'lock/s':>6} {'RT us':>5} {'trips':>5} | "
        f"{'missed':>6} {'past':>4} {'p50':>6} {'p99':>6} {'own50':>6} {'own99':>6} "
        f"{'start':>5} {'lost':>4} {'gaps':>4} "
        "| CPU ms/step: vehicle (zenoh python main; work, cold) plant router logger all | MB: vehicle logger "
        "| end: s logger-MB up-MB | kill: worst late switches down lost"
    )
    for row in rows:
        book, acc, lock, real, kill = (
            row["book"],
            row["accuracy"],
            row["lockstep"],
            row["realtime"],
            row["kill"],
        )
        ccl = f"{acc['ccl']:6.2f}" if "ccl" in acc else "     -"
        trips = 1e6 / lock["steps_per_s"] / row["round_trip_us"]
        cpu, threads, work = (
            real["cpu_ms_per_step"],
            real["vehicle_threads_ms_per_step"],
            row["vehicle_work_us"],
        )
        print(
            f"{row['n']:3d} {book['seconds']:7.0f}s {book.get('solved', '-'):>6} {book['peak_mb']:5.0f} | "
            f"{acc['h2']:6.2f} {acc['icf']:6.2f} {ccl} {acc['limit']:6.2f} | "
            f"{lock['steps_per_s']:6.0f} {row['round_trip_us']:5.0f} {trips:5.1f} | {real['missed']:6d} "
            f"{len(real['past_deadline']):4d} {real['latency_p50_ms']:6.1f} {real['latency_p99_ms']:6.1f} "
            f"{real['own_latency_p50_ms']:6.1f} {real['own_latency_p99_ms']:6.1f} {real['startup_s']:5.1f} "
            f"{real['logger_lost']:4d} {len(real['logger_gaps']):4d} | "
            f"{cpu['vehicle']:7.2f} ({threads['zenoh']:4.2f} {threads['python']:4.2f} "
            f"{threads['main']:4.2f}; "
            f"{work['hot'] / 1000:4.2f} {work['cold'] / 1000:4.2f}) {cpu.get('plant', 0):5.2f} "
            f"{cpu.get('router', 0):6.2f} {cpu.get('logger', 0):6.2f} {cpu['all']:5.1f} | "
            f"{real['vehicle_peak_mb']:5.0f} {real['logger_mb_at_end']:5.0f} | "
            f"{real['end_s']:4.0f} {real['logger_peak_mb']:9.0f} {real['launcher_peak_mb']:5.0f} | "
            f"{kill['worst_ms_after']:5.0f} {kill['late_steps_after']:4d} "
            f"{kill['switches']:8d} {kill['links_down']:4d} {kill['logger_lost']:4d}"
        )
    print(
        f"\n{'n':>3} {'cores':>5} | {'p50':>6} {'p99':>6} {'missed':>6} | CPU ms/step: all, floor | p50/floor"
    )
    for row in rows:
        for run in row["cores"]:
            p50, p99 = run["latency_p50_ms"], run["latency_p99_ms"]
            print(
                f"{row['n']:3d} {run['cores']:5d} | {p50:6.1f} {p99:6.1f} {run['missed']:6d} | "
                f"{run['cpu_ms_per_step']:16.1f} {run['floor_ms']:6.1f} | {p50 / run['floor_ms']:9.2f}"
            )


def main(sizes, book, lockstep_steps, minutes, kill_steps, ccl_limit, ccl_timeout, cores, out: Path) -> dict:
    results = {
        "machine": describe(REPO),
        "sizes": sizes,
        "minutes": minutes,
        "kill_steps": kill_steps,
        "rows": [],
    }
    for n in sizes:
        results["rows"].append(
            measure(n, book, lockstep_steps, minutes, kill_steps, ccl_limit, ccl_timeout, cores)
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=2) + "\n")  # after every size: a long one may be cut short
        _print(results["rows"][-1:])
    print()
    _print(results["rows"])
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32])
    parser.add_argument("--book", choices=("full", "quick"), default="full")
    parser.add_argument("--lockstep-steps", type=int, default=1000)
    parser.add_argument("--minutes", type=float, default=10.0, help="of the real-time run of every size")
    parser.add_argument("--kill-steps", type=int, default=600, help="of the real-time run with a kill")
    parser.add_argument("--ccl-limit", type=int, default=32, help="largest n CCL is designed at")
    parser.add_argument("--ccl-timeout", type=float, default=600.0, help="seconds a CCL design may take")
    parser.add_argument(
        "--cores",
        type=int,
        nargs="+",
        default=[],
        help="also run real time on only this many CPUs (each of them); all of them always",
    )
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "scaling.json")
    arguments = parser.parse_args()
    usable = len(os.sched_getaffinity(0))
    if any(not 1 <= count <= usable for count in arguments.cores):
        parser.error(f"--cores: each between 1 and the {usable} CPUs this process may use")
    try:
        main(
            arguments.sizes,
            arguments.book,
            arguments.lockstep_steps,
            arguments.minutes,
            arguments.kill_steps,
            arguments.ccl_limit,
            arguments.ccl_timeout,
            arguments.cores,
            arguments.out,
        )
    except RunTooShortError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
