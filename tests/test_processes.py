"""The processes on their own: user mistakes, a missing router, a killed logger, a stopped launcher."""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import weakref
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from platoon.deploy.launcher import LOWEST_FREE_PORT, free_loopback_port
from platoon.deploy.run_files import segment_path, segments
from platoon.deploy.security import credentials_path, write_secrets
from platoon.deploy.transport import (
    CLIENT_RUNTIME,
    COUNTER_ATTEMPTS,
    Node,
    confirm_recorded,
    zenoh_config,
)
from platoon.deploy.wire import Keys, Measurement
from platoon_logger.mcap_log import (
    LogGap,
    McapLog,
    Record,
    RunLog,
    RunLogWriter,
    read_metadata,
    read_records,
)
from tests.conftest import write_toml
from tests.launch import (
    client_session,
    platoon_up,
    router_process,
    sigterm_on_a_zenoh_thread,
    wait_for_file,
    zenoh_threads,
)

pytestmark = pytest.mark.processes


def _run(*arguments: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *arguments], capture_output=True, text=True, timeout=timeout, check=False
    )


@pytest.mark.parametrize("command", [["-m", "platoon"], ["-m", "platoon.cli"]])
def test_the_command_line_says_its_version_and_what_it_runs_on(command):
    done = _run(*command, "--version")
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(
        f"platoon platoon-observer {importlib.metadata.version('platoon-observer')}"
    )
    assert f"eclipse-zenoh {importlib.metadata.version('eclipse-zenoh')}" in done.stdout


def test_the_command_line_loads_no_design_plotting_or_viewer_library_before_a_command_needs_it():
    """``platoon fault`` is timed against a running platoon: it must start in a fraction of a second."""
    heavy = ("cvxpy", "scipy", "matplotlib", "rerun", "networkx", "tqdm")
    probe = f"import sys, platoon.cli; print(*sorted(set({heavy!r}) & set(sys.modules)))"
    done = _run("-c", probe)
    assert done.returncode == 0 and done.stdout.split() == [], done.stdout + done.stderr


@pytest.mark.skipif(sys.platform != "linux", reason="reads the launcher's memory map from /proc")
def test_platoon_up_starts_the_platoon_before_it_loads_the_report_s_plotting_and_viewer(
    fast_config_path, fast_gain_book, tmp_path
):
    """matplotlib and Rerun are for the report at the end; loaded first, they were 2 s of the start."""
    with platoon_up(fast_config_path, tmp_path, "--steps", "100000", "--gains", str(fast_gain_book)) as up:
        wait_for_file(tmp_path / "processes.json", up, timeout=60)
        libraries = Path(f"/proc/{up.pid}/maps").read_text()
    assert re.search(r"/(matplotlib|rerun|rerun_bindings)/", libraries) is None


@pytest.mark.parametrize("module", ["plant_sim", "vehicle_agent", "platoon_logger"])
def test_a_bad_config_is_one_line_and_status_2(module, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[platoon]\nvehicles = 'four'\n")
    extra = {
        "vehicle_agent": ["--id", "1", "--gains", str(tmp_path)],
        "platoon_logger": ["--mcap", str(tmp_path / "x")],
    }
    done = _run("-m", module, "--config", str(bad), "--run", "r", *extra.get(module, []))
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and "'vehicles' must be an integer" in done.stderr


def test_a_missing_gain_file_and_an_unreachable_router_are_clear_errors(
    fast_config, fast_config_path, fast_gain_book, tmp_path
):
    secrets = write_secrets(tmp_path / "secrets", fast_config, "r", tls=False)
    credentials = ("--credentials", str(credentials_path(secrets, "vehicle-2")))
    done = _run(
        "-m",
        "vehicle_agent",
        "--config",
        str(fast_config_path),
        "--run",
        "r",
        "--id",
        "2",
        "--gains",
        str(tmp_path),
        *credentials,
    )
    assert (
        done.returncode == 1
        and "no gain file for vehicle 2" in done.stderr
        and "Traceback" not in done.stderr
    )
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    config = tmp_path / "short.toml"
    config.write_text(
        fast_config_path.read_text().replace(
            "[simulation]", "[deployment]\nstartup_timeout = 0.5\n\n[simulation]"
        )
    )
    done = _run(
        "-m",
        "vehicle_agent",
        "--config",
        str(config),
        "--run",
        "r",
        "--id",
        "2",
        "--gains",
        str(fast_gain_book),
        "--connect",
        endpoint,
        *credentials,
    )
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert f"cannot open a session with the router at {endpoint}: it is not there" in done.stderr


def test_a_killed_writer_leaves_a_recoverable_mcap(tmp_path):
    """It loses the chunk it had open: at most 20 ms of messages, here 1 ms apart. Killed in
    its third segment, whose head still says it continues the second: no gap there."""
    first = tmp_path / "traffic.mcap"
    script = (
        "import os, signal\n"
        "from platoon_logger.mcap_log import Record, RunLogWriter\n"
        f"log = RunLogWriter({str(first)!r}, {{'config': {{'toml': 'x'}}}}, segment_messages=8000)\n"
        "for i in range(20000):\n"
        "    log.write(Record(f'platoon/r/est/{i % 4 + 1}', i * 1_000_000, bytes(100 + i % 7)))\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    assert _run("-c", script).returncode == -signal.SIGKILL
    *finished, torn = segments(first)
    assert len(finished) == 2 and not any(read_records(path)[1] for path in finished)
    records, recovered = read_records(torn)
    assert recovered and 4000 - 21 <= len(records) < 4000
    assert read_metadata(torn)["config"] == {"toml": "x"}  # read from the torn file's head
    run_log = RunLog(first)
    logged = list(run_log)
    assert run_log.recovered and run_log.gaps == [] and len(run_log) == len(logged)
    assert [r.log_time for r in logged] == [i * 1_000_000 for i in range(len(logged))]  # a prefix


def test_a_log_cut_anywhere_reads_back_the_chunks_before_the_cut(tmp_path):
    """A torn file is walked record by record, by the lengths in their heads: wherever it ends
    (within a record's head, a chunk, a message index, the summary), what is read back is
    every message of the chunks whole before the cut, in order, and nothing else."""
    whole = tmp_path / "whole.mcap"
    log = McapLog(whole, {"config": {"toml": "x"}})
    written = [
        Record(f"platoon/r/est/{i % 3 + 1}", i * 5_000_000, bytes([i]) * (i % 5), publish_time=i)
        for i in range(30)
    ]
    for record in written:
        log.write(record)  # a chunk ends once its messages span 20 ms
    log.close()
    with open(whole, "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    assert len(chunks) > 5
    data, cut = whole.read_bytes(), tmp_path / "cut.mcap"
    for size in [*range(0, len(data), 7), len(data)]:
        cut.write_bytes(data[:size])
        records, _ = read_records(cut)
        ends = [c.message_end_time for c in chunks if c.chunk_start_offset + c.chunk_length <= size]
        assert records == [r for r in written if r.log_time <= max(ends, default=-1)], size


def test_a_writer_killed_after_it_ended_its_chunk_loses_nothing(tmp_path):
    """The real-time logger ends its chunk after each step's batch: a kill then loses none of it."""
    first = tmp_path / "traffic.mcap"
    script = (
        "import os, signal\n"
        "from platoon_logger.mcap_log import Record, RunLogWriter\n"
        f"log = RunLogWriter({str(first)!r}, {{}}, segment_messages=8000)\n"
        "for i in range(500):\n"
        "    log.write(Record(f'platoon/r/est/{i % 4 + 1}', i * 10_000, bytes(100 + i % 7)))\n"
        "log.end_chunk()\n"
        "log.end_chunk()\n"  # nothing open: nothing to end
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    assert _run("-c", script).returncode == -signal.SIGKILL
    records, recovered = read_records(first)
    assert recovered and [r.log_time for r in records] == [i * 10_000 for i in range(500)]


@pytest.mark.parametrize("size", [0, 30])
def test_a_segment_killed_before_its_first_chunk_is_read_as_an_empty_one(size, tmp_path):
    """A logger killed within its first 20 ms can leave its segment's head unwritten (still in
    its file's buffer) or torn: a segment with nothing in it, not a crash of every reader."""
    first = tmp_path / "traffic.mcap"
    log = McapLog(first, {"config": {"toml": "x"}})
    written = [Record("platoon/r/plant/truth", i, b"\x80", i) for i in range(10)]
    for record in written:
        log.write(record)
    log.close()
    segment_path(first, 2).write_bytes(first.read_bytes()[:size])
    run_log = RunLog(first)
    assert list(run_log) == written and len(run_log) == 10 and run_log.recovered and run_log.gaps == []
    assert read_metadata(segment_path(first, 2)) == {}


def test_a_long_run_is_logged_in_segments_read_back_as_one(tmp_path):
    """One file for a whole run grew its logger all run (the MCAP writer's index): a logger
    begins a new segment every so many messages, which a reader must not take for a restart."""
    first = tmp_path / "traffic.mcap"

    def logged(start: int, count: int) -> list[Record]:
        """``count`` records 1 ms apart from ``start`` ms; publish time as read back."""
        times = [(start + i) * 1_000_000 for i in range(count)]
        return [Record(f"platoon/r/est/{t % 4 + 1}", t, bytes(t % 7), t) for t in times]

    def log_by_one_logger(records: list[Record]) -> None:
        log = RunLogWriter(first, {"config": {"toml": "x"}}, segment_messages=1_000)
        for record in records:
            log.write(record)
        log.close()

    written = logged(0, 3_500)
    log_by_one_logger(written)
    assert [path.name for path in segments(first)] == [f"traffic{s}.mcap" for s in ("", "-2", "-3", "-4")]
    assert all(read_metadata(path)["config"] == {"toml": "x"} for path in segments(first))
    run_log = RunLog(first)
    assert list(run_log) == written and run_log.gaps == [] and len(run_log) == 3_500
    restarted = logged(8_500, 1_500)  # a second logger, 5 s after the first stopped
    log_by_one_logger(restarted)
    assert len(segments(first)) == 6
    run_log = RunLog(first)
    assert list(run_log) == written + restarted
    assert run_log.gaps == [LogGap(3_499_000_000, 8_500_000_000)]  # between the loggers only


def test_a_recording_writer_killed_midway_leaves_no_torn_recording(fast_config_path, tmp_path):
    """A recording's writer stopped midway (compose's logger, an interrupted ``platoon up``) must
    leave no torn ``.rrd`` (it did, without its footer) where a reader takes it for whole."""
    path = tmp_path / "traffic.rrd"
    script = (
        "import os, signal\n"
        "import numpy as np\n"
        "from platoon.core.config import load_config\n"
        "from platoon_logger import rerun_view\n"
        "from platoon_logger.traffic import RunTraffic\n"
        "traffic = RunTraffic((1, 2, 3, 4))\n"
        "for k in range(1, 301):\n"
        "    traffic.truth[k] = np.zeros(12)\n"
        "    for v in (1, 2, 3, 4):\n"
        "        traffic.estimates.put(v, k, (1, 2, 3, 4), np.ones(12))\n"
        "# killed once every series is out, before the blueprint and the footer\n"
        "rerun_view._blueprint = lambda vehicles: os.kill(os.getpid(), signal.SIGKILL)\n"
        f"rerun_view.write_recording({str(path)!r}, 'r', load_config({str(fast_config_path)!r}), traffic)\n"
    )
    assert _run("-c", script).returncode == -signal.SIGKILL
    assert not path.exists()
    assert path.with_name("traffic.rrd.partial").stat().st_size > 0  # it was killed while writing


def test_a_finished_mcap_reads_back_unrecovered(tmp_path):
    log = McapLog(tmp_path / "ok.mcap", {})
    for i in range(10):
        log.write(Record("platoon/r/plant/truth", i, b"\x80"))
    log.close()
    records, recovered = read_records(tmp_path / "ok.mcap")
    assert not recovered and len(records) == 10


@pytest.mark.parametrize("torn", [False, True])
def test_chunks_that_overlap_in_time_read_back_in_log_time_order(torn, tmp_path):
    """A message may be written after later ones (times of several threads): chunks then
    overlap in time, and a chunk may hold an earlier message than the one before it. Read back,
    finished or torn, the messages come in log-time order, ties in the order they were written."""
    rng = np.random.default_rng(7)
    times = np.sort(rng.integers(10**9, 3 * 10**9, 3_000))
    times[rng.random(3_000) < 0.1] -= 45_000_000  # 10% sent after two more chunks' worth
    times[::97] = times[1::97][: len(times[::97])]  # ties, of which the one written first goes first
    written = [
        Record(f"platoon/r/est/{i % 4 + 1}", int(t), i.to_bytes(2, "big"), int(t))
        for i, t in enumerate(times)
    ]
    path = tmp_path / "traffic.mcap"
    log = McapLog(path, {})
    for record in written:
        log.write(record)
    log.close()
    if torn:
        path.write_bytes(path.read_bytes()[:-2_000])  # its summary and last chunk gone
    records, recovered = read_records(path)
    assert recovered == torn
    expected = sorted(written, key=lambda record: record.log_time)  # stable: ties as written
    assert records == expected[: len(records)] if torn else records == expected
    assert len(records) > 2_500


def test_a_message_on_a_channel_never_declared_ends_the_read_there(tmp_path):
    """A finished file damaged within: what came before the damaged chunk is all there is, and
    the reader says it recovered the file; no crash of the report or replay that reads it."""
    path = tmp_path / "damaged.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start()
        channel = writer.register_channel("platoon/r/est/1", "msgpack", schema_id=0)
        for i in range(5):
            writer.add_message(channel, i, b"x", i)
        writer.flush()  # the chunk ends here
        writer.add_message(channel + 1, 10, b"y", 10)
        writer.finish()
    records, recovered = read_records(path)
    assert recovered and [record.log_time for record in records] == [0, 1, 2, 3, 4]


def test_a_record_that_runs_past_its_chunk_ends_the_read_there(tmp_path):
    """A chunk's records are cut out by the lengths their heads give: one whose length was
    damaged must not be read as a shorter message, nor crash the reader."""
    path = tmp_path / "damaged.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.NONE)
        writer.start()
        channel = writer.register_channel("platoon/r/est/1", "msgpack", schema_id=0)
        for i in range(10):
            writer.add_message(channel, i, f"payload-{i}".encode(), i)
            if i == 4:
                writer.flush()  # the first chunk ends here
        writer.finish()
    data = bytearray(path.read_bytes())
    length_at = data.index(b"payload-7") - 22 - 8  # the message's length, before its 22-byte head
    data[length_at : length_at + 8] = (10**6).to_bytes(8, "little")
    path.write_bytes(data)
    records, recovered = read_records(path)
    assert recovered and [record.data for record in records] == [f"payload-{i}".encode() for i in range(5)]


def test_a_finished_log_is_handed_over_as_it_is_read_not_held(tmp_path):
    """The logger and the launcher decode a run's whole log at its end: holding its records
    first was some 700 MB after 10 minutes at 32 vehicles. Two segments of 10,000 records
    each: at no time may more than a few of those handed over still be alive."""
    first = tmp_path / "traffic.mcap"
    for index, start in ((1, 0), (2, 15_000)):  # a logger restarted: 5 s nobody recorded
        log = McapLog(segment_path(first, index), {})
        for i in range(start, start + 10_000):
            log.write(Record(f"platoon/r/est/{i % 4 + 1}", i * 1_000_000, bytes(100)))
        log.close()
    run_log = RunLog(first)
    assert len(run_log) == 20_000 and not run_log.recovered
    with pytest.raises(RuntimeError, match="known once it has been read through"):
        _ = run_log.gaps
    handed: list[weakref.ref] = []
    most_alive = 0
    for record in run_log:
        handed.append(weakref.ref(record))
        if len(handed) % 500 == 0:
            most_alive = max(most_alive, sum(ref() is not None for ref in handed))
    assert len(handed) == 20_000 and most_alive <= 5
    assert run_log.gaps == [LogGap(9_999_000_000, 15_000_000_000)]


def _wait_until_logged(out: Path, up: subprocess.Popen, size: int, timeout: float = 60) -> None:
    """Wait until the run's MCAP file holds ``size`` bytes (while its launcher still runs)."""
    deadline = time.monotonic() + timeout
    mcap = out / "traffic.mcap"
    while not mcap.is_file() or mcap.stat().st_size < size:
        assert time.monotonic() < deadline and up.poll() is None
        time.sleep(0.05)


def test_sigterm_to_the_launcher_stops_every_process(fast_config_path, fast_gain_book, tmp_path):
    with platoon_up(fast_config_path, tmp_path, "--steps", "100000", "--gains", str(fast_gain_book)) as up:
        pids = wait_for_file(tmp_path / "processes.json", up, timeout=60)
        wait_for_file(tmp_path / "run.json", up, timeout=60)
        _wait_until_logged(tmp_path, up, 100_000)  # running, and logged
        up.send_signal(signal.SIGTERM)
        _, stderr = up.communicate(timeout=60)
    assert up.returncode == 0, stderr
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["scenarios"][0]["steps"] > 10  # it ran, and the summary covers what ran


@pytest.mark.skipif(sys.platform != "linux", reason="follows the plant's process in /proc")
def test_a_signal_to_the_launcher_ends_its_wait_for_a_logger_that_does_not_finish(
    fast_config_path, fast_gain_book, tmp_path
):
    """After the plant, the launcher waits for the logger's recording: 15 s and 0.5 s a MB of its
    log. A signal then must cut the wait short; it was taken only once the wait ran out."""
    arguments = ("--steps", "30", "--pace", "realtime", "--gains", str(fast_gain_book))
    with platoon_up(fast_config_path, tmp_path, *arguments) as up:
        pids = wait_for_file(tmp_path / "processes.json", up, timeout=60)
        _wait_until_logged(tmp_path, up, 5_000)
        os.kill(pids["logger"], signal.SIGSTOP)  # it will not finish by itself
        deadline = time.monotonic() + 60
        while Path(f"/proc/{pids['plant']}").exists():  # until the launcher has seen the plant end
            assert time.monotonic() < deadline and up.poll() is None
            time.sleep(0.05)
        time.sleep(1.0)  # the launcher is waiting for the rest
        signalled = time.monotonic()
        up.send_signal(signal.SIGTERM)
        _, stderr = up.communicate(timeout=60)
        took = time.monotonic() - signalled
    assert "logger did not finish: stopping it" in stderr
    assert took < 12, f"{took:.1f} s after the signal"
    assert up.returncode == 0, stderr


@pytest.mark.skipif(sys.platform != "linux", reason="reads thread names from /proc")
@pytest.mark.parametrize(
    ("environment", "client_runtimes"),
    [({}, {"rx"}), ({"ZENOH_RUNTIME": "(rx: (worker_threads: 2))"}, {"rx", "tx", "app", "net"})],
    ids=["platoon's", "the user's"],
)
def test_the_clients_run_zenoh_on_one_thread_unless_told_otherwise(
    environment, client_runtimes, fast_config_path, fast_gain_book, tmp_path, monkeypatch
):
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    for name, value in environment.items():
        monkeypatch.setenv(name, value)
    with platoon_up(fast_config_path, tmp_path, "--steps", "100000", "--gains", str(fast_gain_book)) as up:
        pids = wait_for_file(tmp_path / "processes.json", up, timeout=60)
        _wait_until_logged(tmp_path, up, 20_000)  # every session open, and working
        runtimes = {role: set(zenoh_threads(pid).values()) for role, pid in pids.items()}
    router = runtimes.pop("router")
    assert runtimes == {role: client_runtimes for role in runtimes}
    assert {"rx", "tx"} <= router  # the router keeps Zenoh's own pools


@pytest.mark.skipif(sys.platform != "linux", reason="reads thread names from /proc")
@pytest.mark.parametrize(
    ("arguments", "environment", "receive_threads"),
    [
        ((), {}, 2),  # Zenoh's default
        (("--mesh-links", "3"), {}, 5),
        (("--mesh-links", "3"), {"ZENOH_RUNTIME": "(rx: (worker_threads: 1))"}, 1),
    ],
    ids=["alone", "in a mesh", "the user's"],
)
def test_a_router_has_a_receive_thread_for_every_link_to_another_router_beyond_zenohs_two(
    arguments, environment, receive_threads
):
    """A mesh link closing after a cut holds its receive thread while it lingers (platoon.deploy.router)."""
    env = {name: value for name, value in os.environ.items() if name != "ZENOH_RUNTIME"} | environment
    # Zenoh starts its receive pool with the first link it receives on: a client's.
    with router_process(arguments=arguments, env=env) as (endpoint, router), client_session(endpoint):
        deadline = time.monotonic() + 10
        while not Counter(zenoh_threads(router.pid).values())["rx"] and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)  # Tokio starts a pool's threads together: a moment for any straggler
        assert Counter(zenoh_threads(router.pid).values())["rx"] == receive_threads


def test_a_router_that_will_not_exit_is_killed_and_shows_where_its_threads_were(monkeypatch):
    """The test's router helper leaves no router behind, and a hung one says where it hung."""
    monkeypatch.setattr("tests.launch.ROUTER_EXIT_TIMEOUT", 1.0)
    hung = pytest.raises(AssertionError, match=r"(?s)did not exit within 1.0 s.*most recent call first")
    with hung, router_process() as (_, router):
        os.kill(router.pid, signal.SIGSTOP)  # deaf to SIGTERM until SIGCONT
    assert router.poll() is not None


def test_a_router_ends_on_a_sigterm_that_one_of_zenohs_threads_takes():
    """The kernel may hand a process's SIGTERM to any of its threads; a router must end anyway.

    It used to wait for its stop without a timeout, and nothing woke it to run
    Python's handler: it hung until killed (seen once in a fresh-clone run).
    """
    with router_process() as (_, router):
        sigterm_on_a_zenoh_thread(router.pid)
        assert router.wait(timeout=5) == 0


def test_free_loopback_ports_are_below_the_ephemeral_ones_and_not_handed_out_twice():
    """A port an outgoing connection can take is no port to give a router that binds it a second later."""
    first_ephemeral = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    ports = [free_loopback_port() for _ in range(20)]  # none bound meanwhile, as for a run's routers
    assert len(set(ports)) == 20 and all(LOWEST_FREE_PORT <= port < first_ephemeral for port in ports)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", ports[-1] + 1))  # the next the search would probe
        assert free_loopback_port() == ports[-1] + 2


def test_a_router_that_cannot_listen_says_why_and_the_launcher_passes_it_on(
    fast_config_path, fast_gain_book, tmp_path
):
    # Another process listens on the router's port: a probe of the port would take it for the router.
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        data = tomllib.loads(fast_config_path.read_text())
        data.setdefault("zenoh", {})["router"] = f"tcp/127.0.0.1:{port}"
        config = write_toml(tmp_path / "taken.toml", data)
        command = [sys.executable, "-m", "platoon.cli", "up", str(config), "--gains", str(fast_gain_book)]
        done = subprocess.run(
            [*command, "--out", str(tmp_path / "out")],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert f"cannot listen on tcp/127.0.0.1:{port}" in done.stderr and "Address already in use" in done.stderr


def test_routers_on_two_hosts_relay_between_their_clients():
    """What a platoon split over two machines relies on: a router per host, connected to each other."""
    a, b = (f"tcp/127.0.0.1:{free_loopback_port()}" for _ in range(2))
    routers = [
        subprocess.Popen([sys.executable, "-m", "platoon.deploy.router", "--listen", a]),
        subprocess.Popen([sys.executable, "-m", "platoon.deploy.router", "--listen", b, "--connect", a]),
    ]
    try:
        with (
            zenoh.open(zenoh_config("client", 500, connect=[a], connect_timeout_ms=10000)) as left,
            zenoh.open(zenoh_config("client", 500, connect=[b], connect_timeout_ms=10000)) as right,
        ):
            subscriber = left.declare_subscriber("platoon/two/hello")
            publisher = right.declare_publisher("platoon/two/hello")
            deadline = time.monotonic() + 20
            received = None
            while received is None and time.monotonic() < deadline:
                publisher.put(b"across")
                received = subscriber.try_recv()
                time.sleep(0.05)
            assert received is not None and received.payload.to_bytes() == b"across"
            subscriber.undeclare()
            publisher.undeclare()
    finally:
        for router in routers:
            router.send_signal(signal.SIGTERM)
            router.wait(timeout=10)


def test_a_crashed_vehicle_makes_the_launcher_fail(fast_config_path, fast_gain_book, tmp_path):
    gains = tmp_path / "gains"
    shutil.copytree(fast_gain_book, gains)
    (gains / "vehicle-2.msgpack").write_bytes(b"\xc1 corrupt")
    config = tmp_path / "quick.toml"
    config.write_text(
        fast_config_path.read_text().replace(
            "[simulation]", "[deployment]\nstartup_timeout = 3.0\n\n[simulation]"
        )
    )
    with platoon_up(config, tmp_path / "run", "--steps", "50", "--gains", str(gains)) as up:
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 1
    assert "vehicle-2" in stderr and "exited with 1" in stderr and "Traceback" not in stderr
    assert "unreadable gain file" in (tmp_path / "run" / "logs" / "vehicle-2.log").read_text()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["processes"]["vehicle-2"]["returncode"] == 1
    assert summary["scenarios"][0]["steps"] == 50  # the others ran the platoon without it


#: The logger's receive path in a process of its own, on the logger's Zenoh runtime, whose reader
#: then keeps the interpreter lock to itself for 2.5 s (five leases) before it takes anything.
_STALLED_READER = """
import sys, time
from platoon.deploy.transport import Recorder, open_session, zenoh_config
endpoint = sys.argv[1]
with open_session(zenoh_config("client", 500, connect=[endpoint]), [endpoint]) as session:
    recorder = Recorder(session, "stall/**")
    print("ready", flush=True)
    sys.stdin.readline()
    sys.setswitchinterval(10.0)  # no other Python thread of this process runs meanwhile
    end = time.monotonic() + 2.5
    while time.monotonic() < end:
        pass
    sys.setswitchinterval(0.005)
    sys.stdin.readline()
    print(*(int.from_bytes(payload[:4], "big") for _, _, payload, _ in recorder.drain()), flush=True)
"""


def test_a_recorder_whose_reader_holds_the_interpreter_past_the_lease_loses_nothing():
    """On a Python subscriber callback, 700 of these 1500 messages were lost, and nobody said so.

    The callback's queue filled, Zenoh's network thread waited on it and sent
    no keep-alives, and the router closed the session after its lease.
    """
    sent = 1500
    with router_process() as (endpoint, _):
        env = {**os.environ, "ZENOH_RUNTIME": CLIENT_RUNTIME}
        command = [sys.executable, "-c", _STALLED_READER, endpoint]
        reader = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        try:
            assert reader.stdout.readline() == "ready\n"
            with client_session(endpoint) as session:
                publisher = session.declare_publisher(
                    "stall/data", congestion_control=zenoh.CongestionControl.BLOCK
                )
                while not publisher.matching_status.matching:
                    time.sleep(0.01)
                reader.stdin.write("stall\n")
                reader.stdin.flush()
                for n in range(sent):  # 3 s, past the stall
                    publisher.put(n.to_bytes(4, "big") + bytes(996))
                    time.sleep(0.002)
                reader.stdin.write("drain\n")
                reader.stdin.flush()
                received = [int(n) for n in reader.stdout.readline().split()]
            assert received == list(range(sent))
        finally:
            reader.kill()
            reader.wait()


@pytest.mark.parametrize("logger_has_them", [True, False])
def test_a_closing_process_sends_its_counters_until_the_logger_confirms_them(logger_has_them):
    # A router and two clients of it on loopback: a logger (recording, answering) and a plant.
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    keys = Keys("confirm")
    received = []

    def has_counters(role: str) -> bool:
        return logger_has_them and keys.stats(role) in received

    with zenoh.open(zenoh_config("router", 500, listen=[endpoint])):
        with zenoh.open(zenoh_config("client", 500, connect=[endpoint])) as logger_session:
            logger = Node(logger_session, keys, "logger")
            logger.subscribe(keys.everything, lambda key, payload: received.append(key))
            logger.serve_recorded(has_counters)
            with zenoh.open(zenoh_config("client", 500, connect=[endpoint])) as session:
                plant = Node(session, keys, "plant")
                for k in range(200):
                    plant.put(keys.meas(1), Measurement(k, 0.1 * k, 1.0))
                plant.close()  # its counters until confirmed, then the undeclares; the session closes
            logger.close()
        # Confirmed at once; or each 'no' brings the counters once more, up to COUNTER_ATTEMPTS sends.
        assert received.count(keys.stats("plant")) == (1 if logger_has_them else COUNTER_ATTEMPTS)
        assert received.count(keys.meas(1)) == 200
        with zenoh.open(zenoh_config("client", 500, connect=[endpoint])) as session:
            began = time.monotonic()
            assert confirm_recorded(session, keys, "plant", timeout=5.0) is None  # no logger: no wait
            assert time.monotonic() - began < 2.0
