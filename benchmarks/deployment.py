"""Deployment speed: lockstep steps per second and per-step latency, beside a raw Zenoh ping-pong.

    python benchmarks/deployment.py [--steps 1000] [--repeats 3] [--out benchmarks/results/deployment.json]

Every row runs in both Zenoh modes of ``[zenoh] mode``: ``client`` (every
message through the router, the default) and ``peer`` (processes on one host
talk directly, the router only introduces them). Everything runs on loopback in
this one run, so the ratios between the rows are what to read on a shared
machine: medians over ``--repeats`` runs. Those rows run an ``open`` bus; the
4-vehicle client run also runs with ``[security] mode`` ``auth`` (a password
per role, access control at the router) and ``tls`` (the same over mutual
TLS), and the table ends with their steps/s over the open run's: the cost of
security. The ``hosts`` rows spread the 4 vehicles over 2 and 3 hosts (a Zenoh
router each, in a mesh; the issue's layouts): emulated hosts (network
namespaces on a bridge) when run as root, else each host's router on loopback;
the row's name says which. A message between vehicles on two hosts crosses two
routers, so their step lasts more raw (one-router) round trips.
Step latency is, per step, the time from the step's first measurement passing the
router to the last vehicle's estimate of that step passing it (the router's stamps). The raw
round trip runs on Zenoh's default thread pools; the platoon's clients run
theirs on one thread (``platoon.deploy.transport.CLIENT_RUNTIME``). ``stolen`` is the
share of the machine's CPU time the hypervisor gave to others during the runs.
A round trip between two processes over a local socket, pinned to one core and
then to two, shows what waking a thread on another core costs on this machine
(Linux only).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path

import msgpack
import numpy as np
import zenoh

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.machine import describe  # noqa: E402
from platoon.core.config import load_config, parse_config  # noqa: E402
from platoon.core.gainbook import is_current, write_gain_book  # noqa: E402
from platoon.core.survivable import ring_with_chords  # noqa: E402
from platoon.deploy.launcher import free_loopback_port  # noqa: E402
from platoon.deploy.netns import can_emulate_hosts  # noqa: E402
from platoon.deploy.transport import process_session_config, zenoh_config  # noqa: E402
from platoon_logger.mcap_log import RunLog  # noqa: E402
from tests.conftest import write_toml  # noqa: E402

#: The secured modes measured beside ``open``.
SECURED = ("auth", "tls")
#: The layouts of the multi-host rows: host -> the processes it runs (the tests' layouts).
LAYOUTS = {
    2: {
        "a": ["plant", "logger", "vehicle-1", "vehicle-2"],
        "b": ["vehicle-3", "vehicle-4"],
    },
    3: {
        "a": ["plant", "logger", "vehicle-1"],
        "b": ["vehicle-2", "vehicle-3"],
        "c": ["vehicle-4"],
    },
}


def _echo(connection: Connection, core: int, round_trips: int) -> None:
    os.sched_setaffinity(0, {core})
    for _ in range(round_trips):
        connection.send_bytes(connection.recv_bytes())


def wake_round_trip(across_cores: bool, round_trips: int = 5000) -> float | None:
    """Median round trip between two processes over a local socket, us; None without two cores.

    Both processes are pinned to one core, or to two: what waking a thread
    costs on this machine, beneath every Zenoh hop.
    """
    saved = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    if len(saved) < 2:
        return None
    here, other = sorted(saved)[:2]
    context = multiprocessing.get_context("spawn")
    mine, theirs = context.Pipe()
    echo = context.Process(
        target=_echo, args=(theirs, other if across_cores else here, round_trips), daemon=True
    )
    echo.start()
    os.sched_setaffinity(0, {here})
    try:
        times = []
        for _ in range(round_trips):
            start = time.perf_counter()
            mine.send_bytes(b"x")
            mine.recv_bytes()
            times.append((time.perf_counter() - start) * 1e6)
    finally:
        os.sched_setaffinity(0, saved)  # before any Zenoh thread inherits it
        echo.join(timeout=10)
    return statistics.median(times)


def _pong(endpoint: str, mode: str, ready) -> None:
    with zenoh.open(process_session_config(mode, 500, [endpoint])) as session:
        publisher = session.declare_publisher("bench/pong")
        subscriber = session.declare_subscriber("bench/ping", lambda sample: publisher.put(sample.payload))
        ready.set()
        time.sleep(3600)
        subscriber.undeclare()


def zenoh_ping_pong(mode: str, round_trips: int = 2000, payload: int = 505) -> dict:
    """Round trip between two processes, microseconds: through a Python router (client) or direct (peer)."""
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(zenoh_config("router", 500, listen=[endpoint]))
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    pong = context.Process(target=_pong, args=(endpoint, mode, ready), daemon=True)
    pong.start()
    try:
        ready.wait(30)
        with zenoh.open(process_session_config(mode, 500, [endpoint])) as session:
            replies = session.declare_subscriber("bench/pong")
            ping = session.declare_publisher("bench/ping")
            time.sleep(0.5)
            times = []
            data = bytes(payload)
            for _ in range(round_trips):
                start = time.perf_counter()
                ping.put(data)
                replies.recv()
                times.append((time.perf_counter() - start) * 1e6)
            replies.undeclare()
            ping.undeclare()
    finally:
        pong.terminate()
        pong.join()
        router.close()
    return {"p50_us": float(np.percentile(times, 50)), "p99_us": float(np.percentile(times, 99))}


def make_config(
    directory: Path, n: int, mode: str = "client", security: str = "open", hosts: int = 1
) -> Path:
    """The paper's config with ``n`` vehicles, Zenoh ``mode`` (client: via the router), ``security``,
    on ``hosts`` hosts (:data:`LAYOUTS`)."""
    data = load_config(REPO / "configs" / "paper.toml").to_dict()
    if hosts > 1:
        data["hosts"] = {
            name: {"address": f"10.77.0.{i + 1}", "roles": roles}
            for i, (name, roles) in enumerate(LAYOUTS[hosts].items())
        }
    data["name"] = f"bench{n}"
    data["zenoh"]["mode"] = mode
    data["security"]["mode"] = security
    data["platoon"]["vehicles"] = n
    data["network"]["links"] = ring_with_chords(n) if n > 4 else data["network"]["links"]
    data["design"].update(method="h2")  # the default design, fast at any size
    path = write_toml(directory / f"bench{n}-{mode}-{security}-{hosts}.toml", data)
    config, gains = parse_config(data), directory / f"gains{n}"
    if not is_current(config, gains):  # shared by every mode
        write_gain_book(config, gains, only=["nominal"])
    return path


def cpu_times() -> tuple[int, int]:
    """Ticks of all CPUs since boot: (total, stolen by the hypervisor); zeros off Linux."""
    try:
        ticks = [int(field) for field in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except OSError:
        return 0, 0
    return sum(ticks[:8]), ticks[7]  # user nice system idle iowait irq softirq steal


def step_times(mcap: Path) -> tuple[dict[int, int], dict[int, int], list[float]]:
    """When each step's first measurement and last estimate passed the router, and each vehicle's own latency.

    Returns the two per step ``k`` (ns since the epoch), and per vehicle ``i`` and step ``k``
    the milliseconds from ``y^i_k`` to ``xhat^i_k``, its own measurement to its own estimate.
    The router's stamps, not the logger's receive times: those wait on the logger's own
    scheduling, which runs behind the platoon on a busy machine.
    """
    measured, estimated = {}, {}  # (k, vehicle) -> stamp
    for record in RunLog(mcap):  # a message at a time: a 10-minute 32-vehicle log is 700 MB of records
        topic = record.topic
        stamps = measured if "/plant/meas/" in topic else estimated if "/est/" in topic else None
        if stamps is not None:
            stamps[msgpack.unpackb(record.data)["k"], topic.rsplit("/", 1)[1]] = record.sent_time
    first_measurement, last_estimate = {}, {}
    for (k, _), stamp in measured.items():
        first_measurement[k] = min(first_measurement.get(k, stamp), stamp)
    for (k, _), stamp in estimated.items():
        last_estimate[k] = max(last_estimate.get(k, 0), stamp)
    own = [(stamp - measured[step]) / 1e6 for step, stamp in estimated.items() if step in measured]
    return first_measurement, last_estimate, own


def up_command(config: Path, gains: Path, out: Path, steps: int, pace: str) -> list[str]:
    """``platoon up`` of one benchmark run, quiet (no progress: nothing but the platoon follows its steps)."""
    return [
        sys.executable,
        "-m",
        "platoon.cli",
        "-q",
        "up",
        str(config),
        "--gains",
        str(gains),
        "--out",
        str(out),
        "--steps",
        str(steps),
        "--pace",
        pace,
    ]


def run_once(config: Path, gains: Path, out: Path, steps: int, pace: str) -> dict:
    command = up_command(config, gains, out, steps, pace)
    total_before, stolen_before = cpu_times()
    subprocess.run(command, check=True, capture_output=True, cwd=REPO)
    total_after, stolen_after = cpu_times()
    first_measurement, last_estimate, _ = step_times(out / "traffic.mcap")
    steps_done = sorted(k for k in last_estimate if k in first_measurement)
    latency = np.array([(last_estimate[k] - first_measurement[k]) / 1e6 for k in steps_done])
    span = (first_measurement[steps_done[-1]] - first_measurement[steps_done[0]]) / 1e9
    summary = json.loads((out / "summary.json").read_text())["scenarios"][0]
    missed = sum(c.get("missed", 0) for c in summary["deployment"]["stats"].values())
    late = summary["deployment"]["stats"].get("plant", {}).get("late", 0)
    return {
        "steps_per_s": (len(steps_done) - 1) / span,
        "latency_p50_ms": float(np.percentile(latency, 50)),
        "latency_p99_ms": float(np.percentile(latency, 99)),
        "missed": missed,
        "late": late,
        # A busy neighbour on the host takes CPU from this machine: a run with much stolen is slow.
        "stolen_percent": 100 * (stolen_after - stolen_before) / max(total_after - total_before, 1),
    }


def main(steps: int, repeats: int, out: Path) -> dict:
    modes = ("client", "peer")
    results: dict = {
        "machine": describe(REPO),
        "wake_round_trip_us": {"one_core": [], "two_cores": []},
        "zenoh_round_trip": {mode: [] for mode in modes},
        "runs": {},
    }
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        # Row name -> (config, vehicles, Zenoh mode): open rows in both modes, then the secured ones.
        configs = {
            f"lockstep-{n}-{mode}": (make_config(scratch, n, mode), n, mode) for n in (4, 8) for mode in modes
        }
        for security in SECURED:
            configs[f"lockstep-4-client-{security}"] = (
                make_config(scratch, 4, "client", security),
                4,
                "client",
            )
        hosts_kind = "emulated" if can_emulate_hosts() is None else "loopback"
        for hosts in LAYOUTS:
            configs[f"lockstep-4-{hosts}-hosts-{hosts_kind}"] = (
                make_config(scratch, 4, hosts=hosts),
                4,
                "client",
            )
        for _ in range(repeats):
            for cores, across in (("one_core", False), ("two_cores", True)):
                results["wake_round_trip_us"][cores].append(wake_round_trip(across))
            for mode in modes:
                results["zenoh_round_trip"][mode].append(zenoh_ping_pong(mode))
            for name, (config, n, mode) in configs.items():
                run = run_once(config, scratch / f"gains{n}", scratch / f"run{n}", steps, "lockstep")
                results["runs"].setdefault(name, []).append({**run, "zenoh_mode": mode})
            realtime = run_once(
                configs["lockstep-4-client"][0], scratch / "gains4", scratch / "rt4", 100, "realtime"
            )
            results["runs"].setdefault("realtime-4-client", []).append(realtime)
            three_hosts = configs[f"lockstep-4-3-hosts-{hosts_kind}"][0]
            realtime = run_once(three_hosts, scratch / "gains4", scratch / "rt4h", 100, "realtime")
            results["runs"].setdefault(f"realtime-4-3-hosts-{hosts_kind}", []).append(realtime)
    median = {
        name: {key: statistics.median(r[key] for r in runs) for key in runs[0] if key != "zenoh_mode"}
        for name, runs in results["runs"].items()
    }
    ping = {
        mode: {key: statistics.median(r[key] for r in trips) for key in ("p50_us", "p99_us")}
        for mode, trips in results["zenoh_round_trip"].items()
    }
    wake = {
        cores: statistics.median(trips) if None not in trips else None
        for cores, trips in results["wake_round_trip_us"].items()
    }
    results["median"] = median
    results["median_zenoh_round_trip"] = ping
    results["median_wake_round_trip_us"] = wake
    if None not in wake.values():
        print(
            f"socket round trip, two processes: on one core {wake['one_core']:.0f} us, "
            f"across two cores {wake['two_cores']:.0f} us"
        )
    for mode, row in ping.items():
        print(f"raw Zenoh round trip, {mode}: p50 {row['p50_us']:.0f} us, p99 {row['p99_us']:.0f} us")
    print(
        f"{'run':<28} {'steps/s':>8} {'p50 ms':>8} {'p99 ms':>8} {'missed':>7} {'late':>5} {'stolen':>7}"
        "  step / round trip"
    )
    for name, row in median.items():
        # A lockstep step's duration in raw round trips of its mode: what carries over between
        # machines (a realtime step lasts T whatever the machine).
        mode = results["runs"][name][0].get("zenoh_mode", "client")
        ratio = 1e6 / row["steps_per_s"] / ping[mode]["p50_us"]
        print(
            f"{name:<28} {row['steps_per_s']:8.0f} {row['latency_p50_ms']:8.2f} {row['latency_p99_ms']:8.2f} "
            f"{row['missed']:7.0f} {row['late']:5.0f} {row['stolen_percent']:6.1f}%  "
            + (f"{ratio:6.1f}" if name.startswith("lockstep") else "")
        )
    open_rate = median["lockstep-4-client"]["steps_per_s"]
    cost = {
        security: median[f"lockstep-4-client-{security}"]["steps_per_s"] / open_rate for security in SECURED
    }
    results["security_over_open"] = cost
    print(
        "security, 4 vehicles lockstep, steps/s over open: "
        + ", ".join(f"{security} {ratio:.2f}" for security, ratio in cost.items())
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "deployment.json")
    arguments = parser.parse_args()
    main(arguments.steps, arguments.repeats, arguments.out)
