"""Replaying recorded runs: into Rerun, and back onto Zenoh into a live logger (round trip)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import jsonschema
import matplotlib.image
import numpy as np
import pytest
import rerun
from mcap.reader import make_reader

from platoon.deploy.launcher import free_loopback_port, listens
from platoon.deploy.security import credentials_path, write_secrets
from platoon.deploy.wire import Estimate, Keys, Truth, encode
from platoon_logger.foxglove import export_foxglove
from platoon_logger.hosts import HOSTS_TOPIC
from platoon_logger.mcap_log import McapLog, Record, read_metadata, read_records, session_mark
from platoon_logger.replay import republish
from platoon_logger.viewer import grpc_url
from tests.launch import assert_rrd_verifies, client_session, loopback_router, rrd_entities, run_platoon
from tests.system import needs_viewer_window, needs_vulkan

pytestmark = pytest.mark.processes


def _cli(*arguments: str, timeout: float = 120) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "platoon.cli", *arguments]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, check=False)


@pytest.fixture(scope="module")
def recorded(fast_config_path, fast_gain_book, tmp_path_factory) -> Path:
    """An 80-step run in which link 2 -> 3 goes down at step 20 (so every vehicle switches)."""
    out = tmp_path_factory.mktemp("recorded")
    scenario = out / "scenario.toml"
    scenario.write_text('[[event]]\nstep = 20\naction = "link-down"\nlink = [2, 3]\n')
    run_platoon(
        fast_config_path,
        out,
        "--steps",
        "80",
        "--gains",
        str(fast_gain_book),
        "--run",
        "orig",
        "--scenario",
        str(scenario),
    )
    return out / "traffic.mcap"


def _streams(path: Path, run: str) -> dict[str, list[bytes]]:
    records, _ = read_records(path)
    streams = defaultdict(list)
    for record in records:
        streams[record.topic.replace(f"platoon/{run}/", "platoon/RUN/", 1)].append(record.data)
    return dict(streams)


def test_replay_onto_zenoh_and_record_again_gives_the_same_streams(
    recorded, fast_config, fast_config_path, tmp_path
):
    # A closed bus for run "copy": the replay role may put the run's keys, the logger hears them.
    secrets = write_secrets(tmp_path / "secrets", fast_config, "copy", tls=False)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    again = tmp_path / "again.mcap"
    router_credentials = ["--credentials", str(credentials_path(secrets, "router"))]
    router = subprocess.Popen(
        [sys.executable, "-m", "platoon.deploy.router", "--listen", endpoint, *router_credentials]
    )
    logger = None
    try:
        logger = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "platoon_logger",
                "--config",
                str(fast_config_path),
                "--run",
                "copy",
                "--connect",
                endpoint,
                "--mcap",
                str(again),
                "--credentials",
                str(credentials_path(secrets, "logger")),
            ]
        )
        done = _cli(
            "replay",
            str(recorded),
            "--zenoh",
            "--connect",
            endpoint,
            "--run",
            "copy",
            "--speed",
            "0",
            "--wait-for",
            "logger",
            "--credentials",
            str(credentials_path(secrets, "replay")),
        )
        assert done.returncode == 0, done.stderr
        assert logger.wait(timeout=60) == 0  # the replayed stop message ends it
    finally:
        for process in (logger, router):
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGTERM)
                process.wait(timeout=20)
    original, copy = _streams(recorded, "orig"), _streams(again, "copy")
    assert set(copy) == set(original)
    for key, payloads in original.items():
        assert copy[key] == payloads, key  # same messages, same order per key, same bytes


def test_republish_leaves_the_loggers_own_marks_off_the_bus():
    keys = Keys("orig")
    message = Record(keys.truth, 1_000, b"\x80")
    marks = [session_mark(2_000, 3_000), Record(HOSTS_TOPIC, 4_000, b"{}")]
    heard = []
    with loopback_router() as endpoint, client_session(endpoint) as listener:
        subscriber = listener.declare_subscriber("**", lambda sample: heard.append(str(sample.key_expr)))
        with client_session(endpoint) as session:
            assert republish(session, [message, *marks], keys, Keys("copy"), speed=0) == 1
        deadline = time.monotonic() + 10
        while not heard and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # anything else on its way arrives meanwhile
        subscriber.undeclare()
    assert heard == [Keys("copy").truth]


def test_replay_save_writes_a_recording_that_verifies(recorded, tmp_path):
    done = _cli("replay", str(recorded), "--save", str(tmp_path / "replayed.rrd"))
    assert done.returncode == 0, done.stderr
    assert_rrd_verifies(tmp_path / "replayed.rrd")
    entities = rrd_entities(tmp_path / "replayed.rrd")
    for v in (1, 2, 3, 4):  # every vehicle's MSE curve, marked where it switched to link-2-3
        assert {f"/mse/vehicle/{v}", f"/mse/switch/{v}", f"/events/vehicle/{v}"} <= entities, entities
    assert {"/network", "/vehicle/1/position/3", "/truth/position/3", "/vehicle/1/error/3"} <= entities
    assert not any(entity.startswith("/vehicle/") and "truth" in entity for entity in entities)


@contextmanager
def _rerun_receiver(out: Path) -> Iterator[str]:
    """A real ``rerun --save OUT`` listening on a free loopback port; yields its gRPC URL.

    Its process group is ended on exit, also when the test failed.
    """
    port = free_loopback_port()
    command = [
        sys.executable,
        "-m",
        "rerun_cli",
        "--bind",
        "127.0.0.1",
        "--port",
        str(port),
        "--save",
        str(out),
    ]
    receiver = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 30
        while not listens("127.0.0.1", port):
            assert receiver.poll() is None and time.monotonic() < deadline, "the receiver did not listen"
            time.sleep(0.05)
        yield grpc_url(port)
    finally:
        os.killpg(receiver.pid, signal.SIGKILL)
        receiver.wait()


def _settled(path: Path, quiet: float = 1.0, timeout: float = 30) -> None:
    """Wait until ``path`` exists and has not grown for ``quiet`` seconds."""
    deadline, size, since = time.monotonic() + timeout, -1, time.monotonic()
    while time.monotonic() < deadline:
        now = path.stat().st_size if path.exists() else -1
        if now != size:
            size, since = now, time.monotonic()
        elif size > 0 and time.monotonic() - since > quiet:
            return
        time.sleep(0.1)
    raise AssertionError(f"{path} did not settle within {timeout} s")


def _layout(path: Path) -> tuple[set[str], int]:
    """The data entities of a recording, and the number of views of its blueprint."""
    entities = rrd_entities(path)
    views = {e for e in entities if re.fullmatch(r"/view/[0-9a-f-]+", e)}
    data = {e for e in entities if not e.startswith(("/view/", "/container/"))}
    assert len(views) == 2 * 4 + 3 and "/mse/vehicle/1" in data, (views, data)
    return data, len(views)


def test_replay_rerun_streams_to_the_viewer_at_a_url(recorded, tmp_path):
    done = _cli("replay", str(recorded), "--save", str(tmp_path / "saved.rrd"))
    assert done.returncode == 0, done.stderr
    with _rerun_receiver(tmp_path / "received.rrd") as url:
        done = _cli("replay", str(recorded), "--rerun", url)
        assert done.returncode == 0, done.stderr
        assert f"to the Rerun viewer at {url}" in done.stdout
        _settled(tmp_path / "received.rrd")
    # The viewer received the saved recording's entities and as many views (blueprint ids are random).
    assert _layout(tmp_path / "received.rrd") == _layout(tmp_path / "saved.rrd")


@needs_vulkan
def test_replay_rerun_screenshot_spawns_a_headless_viewer_and_ends_it(recorded, tmp_path):
    shot = tmp_path / "replay.png"
    done = _cli("replay", str(recorded), "--rerun", "--screenshot", str(shot), "--window-size", "1200x800")
    assert done.returncode == 0, done.stderr
    assert "steps 0-80 of run 'orig'" in done.stdout
    image = matplotlib.image.imread(shot)
    assert image.shape[:2] == (800, 1200)
    assert image[..., :3].std() > 0.05  # panels with curves, not a blank window
    pid = int(re.search(r"Rerun viewer: pid (\d+)", done.stderr).group(1))
    assert not Path(f"/proc/{pid}").exists(), "the headless viewer outlived the command"


@contextmanager
def _virtual_display() -> Iterator[str]:
    """A real Xvfb X server on a display number it picks itself (no TCP); yields the DISPLAY value."""
    read_end, write_end = os.pipe()
    server = subprocess.Popen(
        ["Xvfb", "-displayfd", str(write_end), "-nolisten", "tcp", "-screen", "0", "1600x1000x24"],
        pass_fds=(write_end,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(write_end)
    try:
        with os.fdopen(read_end) as announced:
            number = announced.readline().strip()
        assert number.isdigit(), "Xvfb did not start"
        yield f":{number}"
    finally:
        server.kill()
        server.wait()


@needs_vulkan
@needs_viewer_window
def test_replay_rerun_spawns_a_viewer_window_that_shows_the_run(recorded, tmp_path):
    with _virtual_display() as display:
        environment = dict(os.environ, DISPLAY=display)
        command = [sys.executable, "-m", "platoon.cli", "replay", str(recorded), "--rerun"]
        done = subprocess.run(command, capture_output=True, text=True, timeout=120, env=environment)
        found = re.search(r"Rerun viewer: pid (\d+), (\S+)", done.stderr)
        try:
            assert done.returncode == 0 and found, done.stderr
            assert "showing run 'orig' in the Rerun viewer" in done.stdout
            assert b"--headless" not in Path(f"/proc/{found.group(1)}/cmdline").read_bytes()  # a window
            # The viewer outlives the command, with the whole run and the default blueprint in it.
            client = rerun.Viewer.connect(found.group(2))
            deadline = time.monotonic() + 60
            while True:
                state = client.get_state()
                steps = [t.end for r in state.recordings for t in r.timelines if t.name == "step"]
                if steps == [80] and len(state.views) == 2 * 4 + 3:
                    break
                assert time.monotonic() < deadline, state
                time.sleep(0.2)
        finally:
            if found:  # its own session: the viewer and the launcher it runs under
                with suppress(ProcessLookupError):
                    os.killpg(int(found.group(1)), signal.SIGKILL)


def test_replay_rerun_screenshot_says_why_a_viewer_that_cannot_render_exited(recorded, tmp_path):
    # With no Vulkan driver to be found, the viewer listens, then panics: the command must say so.
    environment = dict(os.environ, VK_ICD_FILENAMES=str(tmp_path / "no-driver.json"))
    command = [
        sys.executable,
        "-m",
        "platoon.cli",
        "replay",
        str(recorded),
        "--rerun",
        "--screenshot",
        "x.png",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, env=environment, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert "the Rerun viewer exited" in done.stderr and "mesa-vulkan-drivers" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "x.png").exists()
    # It may die before it listens or while it receives the run: either way it is named and gone.
    pid = int(re.search(r"pid (\d+)", done.stderr).group(1))
    assert not Path(f"/proc/{pid}").exists()


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--rerun"], "no display to open the viewer on"),
        (["--rerun", "replay.rrd"], "must look like rerun+http://HOST:PORT/proxy"),
        (["--rerun", "rerun+http://127.0.0.1:PORT/proxy"], "no Rerun viewer answers"),
        (["--save", "x.rrd", "--screenshot", "x.png"], "--screenshot goes with --rerun and no URL"),
        (["--rerun", "--screenshot", "x.png", "--window-size", "big"], "must be WIDTHxHEIGHT"),
    ],
)
def test_replay_rerun_mistakes_get_a_clear_error_before_decoding(recorded, tmp_path, arguments, message):
    arguments = [a.replace("PORT", str(free_loopback_port())) for a in arguments]
    environment = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    command = [sys.executable, "-m", "platoon.cli", "replay", str(recorded), *arguments]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60, env=environment, cwd=tmp_path)
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and "decoding" not in done.stderr


@pytest.mark.parametrize("kept", [0.3, 0.55, 0.7, 0.85, 0.97])
def test_a_killed_loggers_mcap_replays_with_its_own_config(kept, recorded, tmp_path):
    torn = tmp_path / "torn.mcap"
    data = recorded.read_bytes()
    torn.write_bytes(
        data[: int(len(data) * kept)]
    )  # what a SIGKILL mid-run leaves: no summary, a torn record
    records, recovered = read_records(torn)
    assert recovered and (kept - 0.25) * len(read_records(recorded)[0]) < len(records)
    done = _cli("replay", str(torn), "--save", str(tmp_path / "x.rrd"))  # the config at the file's head
    assert done.returncode == 0, done.stderr
    assert f"recovered {len(records)} messages" in done.stderr


@pytest.mark.parametrize("size", [0, 30])
def test_a_log_killed_before_its_first_chunk_is_a_clear_error(size, recorded, tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(recorded.read_bytes()[:size])
    for command in (["replay", str(empty), "--save", str(tmp_path / "x.rrd")], ["report", str(empty)]):
        done = _cli(*command)
        assert done.returncode == 2 and "holds no messages" in done.stderr, done.stderr
        assert "Traceback" not in done.stderr


def test_a_log_without_its_config_replays_with_the_config_given(recorded, fast_config_path, tmp_path):
    bare = tmp_path / "bare.mcap"
    log = McapLog(bare, {})  # a file torn within its head would have no config either
    for record in read_records(recorded)[0]:
        log.write(record)
    log.close()
    done = _cli("replay", str(bare), "--save", str(tmp_path / "x.rrd"))
    assert done.returncode == 2 and "pass --config" in done.stderr and "Traceback" not in done.stderr
    done = _cli("replay", str(bare), "--save", str(tmp_path / "x.rrd"), "--config", str(fast_config_path))
    assert done.returncode == 0, done.stderr


def test_foxglove_export_validates_every_message_against_its_schema(recorded, tmp_path):
    out = tmp_path / "foxglove.mcap"
    done = _cli("export", str(recorded), "--foxglove", str(out))
    assert done.returncode == 0, done.stderr
    with open(out, "rb") as stream:
        messages = list(make_reader(stream).iter_messages())
    assert len(messages) == len(read_records(recorded)[0])
    kinds = set()
    for schema, channel, message in messages:
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        jsonschema.validate(json.loads(message.data), json.loads(schema.data))
        kinds.add(schema.name)
    assert kinds >= {
        "platoon.meas",
        "platoon.truth",
        "platoon.link",
        "platoon.est",
        "platoon.stop",
        "platoon.stats",
    }


def test_export_leaves_out_what_does_not_decode(recorded, tmp_path):
    records, _ = read_records(recorded)
    hostile = [*records, Record("platoon/orig/link/2/1", records[-1].log_time + 1, b"\xc1 garbage")]
    mark = session_mark(records[-1].log_time + 2, records[-1].log_time + 3)
    written, skipped = export_foxglove([*hostile, mark], Keys("orig"), tmp_path / "x.mcap")
    assert (written, skipped) == (len(records) + 1, 1)  # the logger's mark is no hostile message
    with open(tmp_path / "x.mcap", "rb") as stream:
        (exported,) = [m.data for _, c, m in make_reader(stream).iter_messages() if c.topic == mark.topic]
    assert json.loads(exported) == json.loads(mark.data)


def test_report_of_a_run_and_of_a_killed_loggers_mcap(recorded, fast_config_path, tmp_path):
    done = _cli("report", str(recorded.parent), "--out", str(tmp_path / "report"))
    assert done.returncode == 0, done.stderr
    text = (tmp_path / "report" / "report.md").read_text()
    for section in (
        "## Topologies, one phase each",
        "## Accuracy per phase",
        "## Messages per link",
        "Step latency",
        "```toml",
    ):
        assert section in text
    # One phase per topology run, each with its steps and the rho of the run's design.json.
    assert re.search(r"\| nominal \| 1-\d+ \| 0\.\d{4} \| 0\.76 \| 1, 2, 3, 4 \|", text), text
    assert re.search(r"\| link-2-3 \| \d+-80 \| 0\.\d{4} \| - \| 1, 2, 3, 4 \|", text), text
    for picture in ("mse.png", "estimates.png", "topology.png"):
        assert (tmp_path / "report" / picture).read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["scenarios"][0]["steps"] == 80
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(recorded.read_bytes()[: int(recorded.stat().st_size * 0.7)])
    done = _cli("report", str(torn), "--config", str(fast_config_path), "--out", str(tmp_path / "torn"))
    assert done.returncode == 0, done.stderr
    assert "recovered from an unfinished MCAP" in (tmp_path / "torn" / "report.md").read_text()


def test_a_message_of_vehicles_outside_the_platoon_is_counted_and_changes_nothing(recorded, tmp_path):
    """A well-formed estimate or true state of vehicles the platoon does not have (a forgery) made
    the run's end, ``report`` and the recording fail with an IndexError. Now each is a rejection
    in the log, and the report is that of the run without them."""
    records, _ = read_records(recorded)
    keys, last = Keys("orig"), records[-1].log_time
    forged = [
        Record(keys.est(1), last + 1, encode(Estimate(5, 1, (1, 99), np.zeros(6)))),
        Record(keys.est(99), last + 2, encode(Estimate(5, 99, (1, 2, 3, 4), np.zeros(12)))),
        Record(keys.truth, last + 3, encode(Truth(5, 0.5, (1, 2), np.zeros(6)))),
        Record(keys.est(2), last + 4, encode(Estimate(10**12, 2, (1, 2, 3, 4), np.zeros(12)))),
    ]
    reports = {}
    for name, kept in (("clean", records), ("hostile", [*records, *forged])):
        log = McapLog(tmp_path / f"{name}.mcap", read_metadata(recorded))
        for record in kept:
            log.write(record)
        log.close()
        done = _cli("report", str(tmp_path / f"{name}.mcap"), "--out", str(tmp_path / name))
        assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
        done = _cli("replay", str(tmp_path / f"{name}.mcap"), "--save", str(tmp_path / f"{name}.rrd"))
        assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
        reports[name] = json.loads((tmp_path / name / "summary.json").read_text())["scenarios"][0]
    clean, hostile = (reports[name].pop("deployment") for name in ("clean", "hostile"))
    assert reports["hostile"] == reports["clean"]  # every estimate, phase and ratio
    assert hostile["rejected_in_log"] == {keys.est(1): 1, keys.est(99): 1, keys.truth: 1}
    assert clean["rejected_in_log"] == {}
