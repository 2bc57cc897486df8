"""docker-compose.yml runs exactly what `platoon up` runs (no Docker engine is needed to check it)."""

import json
import re
import subprocess
import sys
from dataclasses import replace

import pytest

from platoon import cli
from platoon.core.config import load_config
from platoon.core.threads import SINGLE_THREAD, child_environment
from platoon.deploy.compose import compose_plan, render_compose
from platoon.deploy.launcher import process_commands
from tests.conftest import PAPER, REPO
from tests.system import needs_docker_compose


def test_committed_compose_file_is_what_platoon_compose_generates():
    config = load_config(PAPER)
    expected = render_compose(config, "configs/paper.toml", config.simulation.steps)
    assert (REPO / "docker-compose.yml").read_text() == expected, (
        "regenerate: platoon compose configs/paper.toml"
    )


def _commands(text: str) -> dict[str, list[str]]:
    services = re.findall(r"^  ([a-z0-9-]+):\n(?:    .*\n)*?    command: (\[.*\])$", text, flags=re.M)
    return {name: json.loads(command) for name, command in services}


def test_services_run_the_launchers_commands():
    config = load_config(PAPER)
    compose = _commands((REPO / "docker-compose.yml").read_text())
    plan = compose_plan(config, "configs/paper.toml", config.simulation.steps)
    loopback = "tcp/127.0.0.1:7447"
    native = replace(plan, hosts=(replace(plan.hosts[0], listen=(loopback,), local=loopback),))
    launcher = process_commands(native)
    assert (
        list(compose)
        == list(launcher)
        == ["router", "logger", "vehicle-1", "vehicle-2", "vehicle-3", "vehicle-4", "plant"]
    )
    for role, arguments in launcher.items():
        native_text = " ".join(arguments).replace("tcp/127.0.0.1:7447", "ENDPOINT")
        compose_text = " ".join(compose[role][1:]).replace("tcp/0.0.0.0:7447", "ENDPOINT")
        assert compose[role][0] == "python"
        assert compose_text.replace("tcp/router:7447", "ENDPOINT") == native_text, role


def _platoon_compose(config: str) -> subprocess.CompletedProcess:
    """``platoon compose CONFIG`` from the repository's root."""
    command = [sys.executable, "-m", "platoon.cli", "compose", config]
    return subprocess.run(command, capture_output=True, text=True, check=False, cwd=REPO)


def test_platoon_compose_prints_the_file():
    done = _platoon_compose("configs/paper.toml")
    assert done.returncode == 0, done.stderr
    assert done.stdout == (REPO / "docker-compose.yml").read_text()


@needs_docker_compose
def test_docker_compose_validates_the_file():
    done = subprocess.run(
        ["docker-compose", "-f", "docker-compose.yml", "config", "-q"],
        capture_output=True,
        text=True,
        check=False,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr


def test_services_run_single_threaded_like_the_launchers_processes():
    text = (REPO / "docker-compose.yml").read_text()
    section = text.split("services:\n", 1)[1].split("\nsecrets:\n", 1)[0]  # the secrets come after
    services = re.split(r"^  (?=[a-z0-9-]+:$)", section, flags=re.M)[1:]
    assert len(services) == 7
    for service in services:
        for key, value in SINGLE_THREAD.items():
            assert f'      {key}: "{value}"' in service, service.splitlines()[0]
    assert child_environment().items() >= SINGLE_THREAD.items()


@pytest.mark.parametrize(
    ("flags", "level"), [([], None), (["-v"], "DEBUG"), (["-q"], "WARNING"), (["-qqq"], "ERROR")]
)
def test_the_command_lines_log_level_reaches_every_platoon_process(flags, level, tmp_path):
    # platoon -v/-q: the plant, the vehicles and the logger get --log-level; the default adds nothing.
    plan = compose_plan(load_config(PAPER), "configs/paper.toml", 10)
    args = cli._parser().parse_args([*flags, "up", "configs/paper.toml"])
    commands = process_commands(replace(plan, log_level=cli.log_level(args)))
    for role, arguments in commands.items():
        given = arguments[arguments.index("--log-level") + 1] if "--log-level" in arguments else None
        assert given == (None if role == "router" else level), role


def test_each_service_is_given_its_own_credentials_only():
    text = (REPO / "docker-compose.yml").read_text()
    section = text.split("services:\n", 1)[1].split("\nsecrets:\n", 1)[0]
    for service in re.split(r"^  (?=[a-z0-9-]+:$)", section, flags=re.M)[1:]:
        role = service.split(":", 1)[0]
        mounted = re.findall(r"^      - source: (\S+)$", service, flags=re.M)
        assert mounted == ([role, "router-users"] if role == "router" else [role]), role
        assert f'"--credentials", "/run/secrets/{role}.json5"' in service, role
    declared = re.findall(
        r"^  (\S+):\n    file: \./secrets/(\S+)$", text.split("\nsecrets:\n", 1)[1], flags=re.M
    )
    assert ("vehicle-3", "vehicle-3.json5") in declared and ("router-users", "users.txt") in declared


def test_platoon_compose_refuses_a_sumo_plant_the_image_cannot_run():
    done = _platoon_compose("configs/sumo-cacc.toml")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "[plant] source 'sumo' runs natively only (platoon up)" in done.stderr
