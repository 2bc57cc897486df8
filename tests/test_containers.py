"""The paper platoon in containers, as a user runs it: built, brought up with compose, a container killed,
started again and stopped.

Through scripts/compose-local.sh (podman behind Debian's docker-compose, a local base image); the
logger's MCAP is read back from the host's bind mount. Everything the test brings up is brought
down again (containers, network, volumes), also when it fails; the images stay, as a build cache.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from platoon.deploy.launcher import free_loopback_port
from platoon.deploy.security import credentials_path
from platoon.deploy.transport import SessionFiles, TransportError, open_session, zenoh_config
from platoon.deploy.wire import Keys
from platoon_logger.mcap_log import read_run_records
from platoon_logger.traffic import RunTraffic
from tests.conftest import PAPER, REPO
from tests.launch import PlantStep, assert_rrd_verifies
from tests.system import needs_containers

pytestmark = [pytest.mark.processes, pytest.mark.slow, needs_containers]

COMPOSE_LOCAL = REPO / "scripts" / "compose-local.sh"
#: Real time at 10 Hz, 50 s: vehicle 3 killed (SIGKILL) 12 s in, started again 20 s in, stopped
#: (SIGTERM: a clean leave) 30 s in, each through the compose command line.
STEPS = 500
EVENTS = ((120, "kill"), (200, "start"), (300, "stop"))


def _compose_local(environment: dict, *arguments: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", str(COMPOSE_LOCAL), *arguments],
        env=environment,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def test_compose_runs_the_paper_platoon_and_a_killed_or_stopped_container_is_a_node_failure(tmp_path):
    project = tmp_path / f"platoon{os.getpid()}"  # compose names the project after the directory
    project.mkdir()
    compose_file = project / "docker-compose.yml"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "platoon.cli",
            "compose",
            "configs/paper.toml",
            "--pace",
            "realtime",
            "--steps",
            str(STEPS),
            "--out",
            str(compose_file),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    port = free_loopback_port()
    environment = {**os.environ, "PLATOON_COMPOSE_FILE": str(compose_file), "PLATOON_PORT": str(port)}
    built = _compose_local(environment, "build", timeout=1800)
    assert built.returncode == 0, built.stderr
    up = subprocess.Popen(
        ["bash", str(COMPOSE_LOCAL), "up"],
        env=environment,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # Follow the run from the host, through the router's port on loopback, as the operator.
        keys = Keys("paper")
        deadline = time.monotonic() + 300
        while not (project / "secrets" / "operator.json5").is_file():
            assert up.poll() is None and time.monotonic() < deadline, up.communicate()
            time.sleep(0.2)
        files = SessionFiles(credentials=credentials_path(project / "secrets", "operator"))
        endpoint = f"tcp/127.0.0.1:{port}"
        config = zenoh_config("client", 500, connect=[endpoint], connect_timeout_ms=120_000, files=files)
        try:
            session = open_session(config, [endpoint])
        except TransportError as error:  # compose up says why (a container that would not start)
            ended = up.poll() is not None
            pytest.fail(f"{error}; compose up: {up.communicate()[1] if ended else 'still running'}")
        with session:
            plant = PlantStep(session, keys)
            for due, action in EVENTS:
                while plant.k < due:
                    assert up.poll() is None and time.monotonic() < deadline, up.communicate()
                    time.sleep(0.05)
                done = _compose_local(environment, action, "vehicle-3", timeout=120)
                assert done.returncode == 0, (action, done.stderr)
            plant.undeclare()
        _, stderr = up.communicate(timeout=600)
        assert up.returncode == 0, stderr
    finally:
        if up.poll() is None:
            up.terminate()
            up.wait(timeout=60)
        _compose_local(environment, "down", "--volumes", timeout=300)
    out = project / "runs" / "paper" / "compose"
    records, _, _ = read_run_records(out / "traffic.mcap")
    traffic = RunTraffic.from_records(keys, (1, 2, 3, 4), records)  # the paper's platoon
    kill_at = EVENTS[0][0]
    for vehicle in (1, 2, 3, 4):  # everyone estimated until the kill
        assert all(k in traffic.estimates[vehicle] for k in range(1, kill_at)), vehicle
    # Killed, back, gone again: each survivor switched to node-3, to nominal, to node-3.
    for vehicle in (1, 2, 4):
        switches = [e for e in traffic.events if e.is_switch and e.vehicle == vehicle]
        assert [e.scenario for e in switches] == ["node-3", "nominal", "node-3"], (vehicle, switches)
        assert switches[0].k >= kill_at
    assert traffic.stats["vehicle-3"].get("rejoined") == 1  # the started one left cleanly: its counters
    summary = json.loads((out / "report" / "summary.json").read_text())
    node_3 = summary["scenarios"][0]["phases"][-1]
    assert node_3["scenario"] == "node-3" and node_3["vehicles"] == [1, 2, 4]
    # Beside the in-process simulation of node-3 with the image's own gain book.
    gains = tmp_path / "gains"
    copied = subprocess.run(
        [
            "podman",
            "run",
            "--rm",
            "--volume",
            f"{tmp_path}:/out",
            "--user",
            "0",
            "localhost/platoon-observer",
            "cp",
            "-r",
            "build/paper/gains",
            "/out/gains",
        ],
        env={**environment, "CONTAINERS_CONF": "/var/cache/platoon-compose/containers.conf"},
        capture_output=True,
        text=True,
        check=False,
    )
    assert copied.returncode == 0, copied.stderr
    simulated = subprocess.run(
        [
            sys.executable,
            "-m",
            "platoon.cli",
            "-q",
            "simulate",
            str(PAPER),
            "--scenario",
            "node-3",
            "--gains",
            str(gains),
            "--steps",
            str(STEPS),
            "--out",
            str(tmp_path / "sim"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    assert simulated.returncode == 0, simulated.stderr
    offline = json.loads((tmp_path / "sim" / "summary.json").read_text())["scenarios"][0]["mse"]
    for vehicle in ("1", "2", "4"):
        assert node_3["mse"][vehicle]["p"] < 2 * offline[vehicle]["p"], (vehicle, node_3["mse"], offline)
    # And a replay of the container run's log makes a recording Rerun accepts.
    replayed = subprocess.run(
        [
            sys.executable,
            "-m",
            "platoon.cli",
            "replay",
            str(out / "traffic.mcap"),
            "--save",
            str(tmp_path / "r.rrd"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert replayed.returncode == 0, replayed.stderr
    assert_rrd_verifies(tmp_path / "r.rrd")
