"""A platoon over several hosts: the layout, the routers' mesh, delayed links, a host cut off.

The hosts are network namespaces on a bridge inside the launcher's private namespace
(as root), or routers on loopback ports; either way every router, process and message is
real. The first host runs the plant, the logger and vehicle 1; the second vehicles 2 and 3;
the third vehicle 4, as in the issue that asked for them.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import pytest
import zenoh

from platoon.core.config import ConfigError, load_config, parse_config
from platoon.core.simulation import simulate_rounds
from platoon.deploy.compose import render_compose
from platoon.deploy.launcher import free_loopback_port
from platoon.deploy.layout import host_plans, measured_vehicles, sensor_roles
from platoon.deploy.scenario import load_scenario
from platoon.deploy.security import access_control, credentials_path, grants, write_secrets
from platoon.deploy.transport import SessionFiles, zenoh_config
from platoon.deploy.wire import Fault, Keys, Measurement, decode, encode
from platoon_logger.mcap_log import read_records
from platoon_logger.report import traffic_result
from platoon_logger.traffic import RunTraffic
from tests.checks import expected_counts, misses_that_explain, recorded_traffic
from tests.conftest import FAST_DESIGN, paper_data, simulated_reference, write_toml
from tests.launch import (
    PlantStep,
    platoon_up,
    run_platoon,
    wait_for_file,
    wait_for_line,
    wait_for_more_steps,
    wait_for_plant_step,
    wait_until,
)
from tests.system import needs_docker_compose, needs_network_namespaces

THREE_HOSTS = {
    "a": {"address": "10.77.0.1", "roles": ["plant", "logger", "vehicle-1"]},
    "b": {"address": "10.77.0.2", "roles": ["vehicle-2", "vehicle-3"]},
    "c": {"address": "10.77.0.3", "roles": ["vehicle-4"]},
}
TWO_HOSTS = {
    "a": {"address": "10.77.0.1", "roles": ["plant", "logger", "vehicle-1", "vehicle-2"]},
    "b": {"address": "10.77.0.2", "roles": ["vehicle-3", "vehicle-4"]},
}


def _hosts_data(hosts=THREE_HOSTS, **overrides) -> dict:
    return paper_data(design=FAST_DESIGN, name="fast", hosts=hosts, **overrides)


# -- the layout: config, plans, secrets, compose ----------------------------------------------


def test_a_layout_places_every_process_and_adds_sensors_where_the_plant_is_not():
    config = parse_config(_hosts_data(), "hosts.toml")
    assert [h.name for h in config.hosts] == ["a", "b", "c"]
    assert (config.hosts[2].port, config.hosts[2].mesh_port) == (7447, 7448)
    assert sensor_roles(config) == {"sensors-b": (2, 3), "sensors-c": (4,)}
    assert measured_vehicles(config) == (1,)
    assert parse_config(config.to_dict()) == config  # [hosts] survives the effective config file

    def endpoints(host):
        return (
            (f"tcp/{host.address}:1", f"tls/{host.address}:2"),
            f"tcp/{host.address}:1",
            f"tls/{host.address}:2",
        )

    plans = host_plans(config, endpoints, ("unused", "unused"))
    assert [p.router for p in plans] == ["router-a", "router-b", "router-c"]
    # A full mesh, one link per pair: each router dials those of the hosts before it.
    assert [p.dial for p in plans] == [(), ("tls/10.77.0.1:2",), ("tls/10.77.0.1:2", "tls/10.77.0.2:2")]
    assert [p.mesh_links for p in plans] == [2, 2, 2]  # dialled or dialling
    assert plans[1].roles == ("vehicle-2", "vehicle-3", "sensors-b")


def _placed(*roles_per_host, **extra):
    return {
        name: {"address": f"10.0.0.{i + 1}", "roles": list(roles), **extra}
        for i, (name, roles) in enumerate(zip("abc", roles_per_host, strict=False))
    }


EVERYONE = ["plant", "logger", "vehicle-1", "vehicle-2", "vehicle-3", "vehicle-4"]


@pytest.mark.parametrize(
    ("hosts", "message"),
    [
        (_placed(EVERYONE, ["vehicle-5"]), r"unknown role 'vehicle-5'"),
        (_placed(EVERYONE, ["vehicle-2"]), r"vehicle-2 is on two hosts, a and b"),
        (_placed(EVERYONE[:-1]), r"no host runs vehicle-4"),
        ({"A": {"address": "10.0.0.1", "roles": EVERYONE}}, r"\[hosts.A\] a host's name is a lower-case"),
        (_placed(EVERYONE, port=7000, mesh_port=7000), r"'port' and 'mesh_port' must differ"),
        (
            {"a": {"address": "10.0.0.1", "roles": EVERYONE}, "b": {"address": "10.0.0.1", "roles": []}},
            r"\[hosts.b\] 'port' and 'mesh_port' must differ, and from every other router's",
        ),
        ({"a": {"roles": EVERYONE}}, r"\[hosts.a\] missing required key 'address'"),
        ({"a": ["plant"]}, r"\[hosts.a\] must be a table"),
    ],
)
def test_each_bad_layout_names_its_mistake(hosts, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(paper_data(hosts=hosts), "hosts.toml")


@pytest.mark.parametrize(
    ("event", "hosts", "message"),
    [
        (
            {"step": 5, "action": "host-down", "host": "c"},
            None,
            r"a host of the config's \[hosts\], which has none",
        ),
        ({"step": 5, "action": "host-up", "host": "d"}, THREE_HOSTS, r"'host' must be one of a, b, c"),
        ({"step": 5, "action": "host-down", "link": [1, 2]}, THREE_HOSTS, r"unknown key\(s\) link"),
        (
            {"step": 5, "action": "delay", "link": [1, 2], "ms": -1},
            None,
            r"'ms' must be a number in \[0, 60000\]",
        ),
    ],
)
def test_bad_host_and_delay_events_are_refused(event, hosts, message, tmp_path):
    config = parse_config(paper_data(**({"hosts": hosts} if hosts else {})), "c.toml")
    path = tmp_path / "scenario.toml"
    path.write_text("[[event]]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in event.items()) + "\n")
    with pytest.raises(ConfigError, match=message):
        load_scenario(path, config)


def test_the_routers_know_each_other_by_certificate_and_the_sensors_publish_only_their_vehicles(tmp_path):
    config = parse_config(_hosts_data(security={"mode": "auth"}), "hosts.toml")
    keys = Keys("fast")
    role_grants = grants(keys, config.network.vehicles, sensor_roles(config), routers=True)
    assert role_grants["sensors-c"].publish == (keys.meas(4), keys.stats("sensors-c"))
    assert role_grants["sensors-b"].receive == (keys.truth, keys.stop)
    subjects = {s["id"]: s for s in access_control(role_grants, tls=False)["subjects"]}
    assert subjects["router"] == {"id": "router", "cert_common_names": ["router"]}
    assert subjects["vehicle-4"] == {"id": "vehicle-4", "usernames": ["vehicle-4"]}
    directory = write_secrets(tmp_path / "secrets", config, "fast", tls=False)
    router = json.loads((directory / "router.json5").read_text())["transport"]["link"]["tls"]
    assert (
        router["enable_mtls"] and router["connect_certificate_base64"] == router["listen_certificate_base64"]
    )
    assert (directory / "ca.pem").is_file()  # the mesh's CA, even in auth mode
    vehicle = json.loads((directory / "vehicle-4.json5").read_text())["transport"]
    assert "link" not in vehicle  # auth mode: the processes need no certificate
    assert json.loads((directory / "secrets.json").read_text())["roles"][-4:] == [
        "sensors-b",
        "sensors-c",
        "operator",
        "replay",
    ]


def test_one_hosts_compose_file_runs_its_processes_and_publishes_its_mesh_port():
    config = parse_config(_hosts_data(), "configs/hosts.toml")
    text = render_compose(config, "configs/hosts.toml", 300, host="b")
    services = re.findall(r"^  ([a-z0-9-]+):\n    build: ", text, flags=re.M)
    assert services == ["router", "vehicle-2", "vehicle-3", "sensors-b"]
    assert (
        '      - "10.77.0.2:7448:7448"' in text and '      - "127.0.0.1:${PLATOON_PORT:-7447}:7447"' in text
    )
    router = next(line for line in text.splitlines() if "platoon.deploy.router" in line)
    assert json.loads(router.split("command: ", 1)[1])[2:] == [
        "platoon.deploy.router",
        "--listen",
        "tcp/0.0.0.0:7447",
        "--listen",
        "tls/0.0.0.0:7448",
        "--lease-ms",
        "500",
        "--connect",
        "tls/10.77.0.1:7448",
        "--mesh-links",
        "2",  # to a, and from c
        "--credentials",
        "/run/secrets/router.json5",
    ]
    assert '"--connect", "tcp/router:7447"' in text and "--host" in text
    with pytest.raises(ConfigError, match=r"write each host's compose file with --host NAME, one of a, b, c"):
        render_compose(config, "configs/hosts.toml", 300)


@needs_docker_compose
def test_docker_compose_validates_each_hosts_file(tmp_path):
    config = parse_config(_hosts_data(), "hosts.toml")
    write_secrets(tmp_path / "secrets", config, "fast", tls=False)
    for host in ("a", "b", "c"):
        (tmp_path / f"{host}.yml").write_text(render_compose(config, "hosts.toml", 300, host=host))
        done = subprocess.run(
            ["docker-compose", "-f", f"{host}.yml", "config", "-q"],
            capture_output=True,
            text=True,
            check=False,
            cwd=tmp_path,
        )
        assert done.returncode == 0, (host, done.stderr)


# -- runs ------------------------------------------------------------------------------------


def _lockstep_equals_simulate(config_path, gains, out, steps, *arguments) -> tuple[dict, str]:
    """Run in lockstep; check estimates and log against the simulation; the summary and stderr."""
    command = ("--steps", str(steps), "--gains", str(gains), "--run", "fast", *arguments)
    with platoon_up(config_path, out, *command) as up:
        _, stderr = up.communicate(timeout=300)
    assert up.returncode == 0, stderr
    config, reference = simulated_reference(config_path, gains, steps)
    records, recovered = read_records(out / "traffic.mcap")
    assert not recovered
    traffic = RunTraffic.from_records(Keys("fast"), config.network.vehicles, records)
    deployed = traffic_result(config, traffic).estimates
    np.testing.assert_allclose(deployed, reference.estimates, rtol=0, atol=1e-9)
    # Every message crossed the mesh to the logger: the sensors' measurements like the plant's.
    real = Counter(r.topic for r in records if "/stats/" not in r.topic)
    assert real == expected_counts(config, steps, Keys("fast"))
    roles = {"plant", *sensor_roles(config), *(f"vehicle-{v}" for v in config.network.vehicles)}
    assert roles <= set(traffic.stats)
    return json.loads((out / "summary.json").read_text()), stderr


@pytest.mark.processes
@pytest.mark.parametrize("mode", ["open", "auth"])
def test_three_hosts_on_loopback_in_lockstep_equal_the_simulation(mode, fast_gain_book, tmp_path):
    config_path = write_toml(tmp_path / "hosts.toml", _hosts_data())
    arguments = ("--loopback", "--security", mode)
    summary, stderr = _lockstep_equals_simulate(
        config_path, fast_gain_book, tmp_path / "out", 150, *arguments
    )
    assert "not emulating the 3 hosts (--loopback): each host's router on loopback" in stderr
    assert set(summary["processes"]) >= {"router-a", "router-b", "router-c", "sensors-b", "sensors-c"}


@pytest.mark.processes
@needs_network_namespaces
def test_three_emulated_hosts_in_lockstep_equal_the_simulation_over_tls(fast_gain_book, tmp_path):
    config_path = write_toml(tmp_path / "hosts.toml", _hosts_data())
    out = tmp_path / "out"
    _, stderr = _lockstep_equals_simulate(config_path, fast_gain_book, out, 200, "--security", "tls")
    assert "emulating 3 hosts, each its own network namespace" in stderr
    run = json.loads((out / "run.json").read_text())
    assert run["hosts"]["c"] == {"processes": "tls/10.77.0.3:7447", "routers": "tls/10.77.0.3:7448"}


def _scenario(path, *events: dict):
    path.write_text(
        "".join("[[event]]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in e.items()) for e in events)
    )
    return path


def _record(out, run="fast"):
    records, recovered = read_records(out / "traffic.mcap")
    assert not recovered
    return records, recorded_traffic(out, Keys(run), records)


@pytest.mark.processes
@pytest.mark.slow
@needs_network_namespaces
def _partitioned(tmp_path, data: dict, gains, hosts=("c",)) -> tuple:
    """A real-time run of ``data`` on three hosts in which ``hosts`` (by default c, vehicle 4)
    are each cut off at step ``cut`` and healed at ``heal``: ``(config_path, out, summary,
    steps, cut, heal)``."""
    steps, cut, heal = 450, 120, 260
    config_path = write_toml(tmp_path / "hosts.toml", data)
    scenario = _scenario(
        tmp_path / "partition.toml",
        *(
            {"step": step, "action": action, "host": host}
            for step, action in ((cut, "host-down"), (heal, "host-up"))
            for host in hosts
        ),
    )
    out = tmp_path / "out"
    arguments = ("--steps", str(steps), "--pace", "realtime", "--scenario", str(scenario), "--run", "fast")
    run_platoon(config_path, out, *arguments, "--gains", str(gains), timeout=300)
    return config_path, out, json.loads((out / "summary.json").read_text()), steps, cut, heal


def test_a_partitioned_host_keeps_tracking_and_everyone_rejoins_when_it_heals(fast_gain_book, tmp_path):
    config_path, out, summary, steps, cut, heal = _partitioned(tmp_path, _hosts_data(), fast_gain_book)
    entry = summary["scenarios"][0]
    _, traffic = _record(out)
    # The logger's side marked the partition, from about the cut to about the heal (a lease on).
    (outage,) = entry["deployment"]["partitions"]
    assert outage["host"] == "c" and cut <= outage["after_step"] <= cut + 15
    assert heal <= outage["until_step"] <= heal + 20
    # The other side noticed and switched to node-4; after the heal everyone is nominal again.
    phases = entry["phases"]
    assert [p["scenario"] for p in phases] == ["nominal", "node-4", "nominal"], phases
    assert phases[1]["vehicles"] == [1, 2, 3] and outage["after_step"] <= phases[1]["first_step"] <= cut + 20
    assert phases[2]["first_step"] >= outage["until_step"]
    for v in (1, 2, 3):  # they kept tracking throughout: an estimate of every step
        assert set(traffic.estimates[v]) == set(range(1, steps + 1)), v
    # Vehicle 4, alone, estimated every step from its own sensor (which coasted on its own
    # clock while the plant was unheard); its counters came back with the heal.
    vehicle_4, sensors_c = traffic.stats["vehicle-4"], traffic.stats["sensors-c"]
    assert vehicle_4["estimated"] >= steps - 5, vehicle_4
    assert sensors_c["coasted"] >= 0.8 * (outage["until_step"] - outage["after_step"]), sensors_c
    log_4 = (out / "logs" / "vehicle-4.log").read_text()
    assert "switching to node-1+node-2+node-3" in log_4 and log_4.count("switching to nominal") == 1
    missing_4 = set(range(1, steps + 1)) - set(traffic.estimates[4])
    # Its estimates are missing from about the cut (the one in flight then may be lost too) and
    # heard again after the heal.
    assert min(missing_4) >= cut and max(missing_4) < outage["until_step"] + 5
    # After the heal every vehicle's accuracy is within 2x of the simulation's, over the same steps.
    config, reference = simulated_reference(config_path, fast_gain_book, steps)
    window = slice(phases[2]["steady_from"], steps + 1)
    simulated = reference.mse()[window, :, 0].mean(axis=0)
    for slot, v in enumerate(config.network.vehicles):
        assert phases[2]["mse"][str(v)]["p"] < 2 * simulated[slot], (v, phases[2]["mse"], simulated)
    assert not entry["deployment"]["counters_missing"]


@pytest.mark.processes
@pytest.mark.slow
@needs_network_namespaces
def test_with_two_rounds_a_partitioned_host_keeps_tracking_and_everyone_rejoins(tmp_path):
    """Rounds = 2 (relayed news) across three hosts: host c (vehicle 4) is cut off and healed.
    The rest switch to node-4 and back; after the heal every vehicle tracks within 2x of the
    two-round simulation over the same steps."""
    data = _hosts_data()
    data.setdefault("network", {})["rounds"] = 2
    config_path, out, summary, steps, cut, heal = _partitioned(tmp_path, data, tmp_path / "gains")
    entry = summary["scenarios"][0]
    assert {o["returncode"] for o in summary["processes"].values()} == {0}, summary["processes"]
    (outage,) = entry["deployment"]["partitions"]
    assert outage["host"] == "c" and cut <= outage["after_step"] <= cut + 15
    assert heal <= outage["until_step"] <= heal + 20
    phases = entry["phases"]
    assert [p["scenario"] for p in phases] == ["nominal", "node-4", "nominal"], phases
    _, traffic = _record(out)
    for v in (1, 2, 3):  # they kept tracking throughout: an estimate of every step
        assert set(traffic.estimates[v]) == set(range(1, steps + 1)), v
    config = load_config(config_path)
    reference = simulate_rounds(config, config.network, steps, config.seed, config.exchanges)
    window = slice(phases[2]["steady_from"], steps + 1)
    simulated = reference.mse()[window, :, 0].mean(axis=0)
    for slot, v in enumerate(config.network.vehicles):
        assert phases[2]["mse"][str(v)]["p"] < 2 * simulated[slot], (v, phases[2]["mse"], simulated)
    assert not entry["deployment"]["counters_missing"]


@pytest.mark.processes
@pytest.mark.slow
@needs_network_namespaces
def test_with_two_rounds_two_hosts_cut_off_at_once_track_alone_and_everyone_rejoins(tmp_path):
    """Rounds = 2, hosts b (vehicles 2 and 3) and c (vehicle 4) both cut off: three islands, each
    relaying what it has. Every vehicle keeps estimating from its own host's sensors; after the
    heal every vehicle is back on the whole platoon, within 2x of the two-round simulation."""
    data = _hosts_data()
    data.setdefault("network", {})["rounds"] = 2
    config_path, out, summary, steps, cut, heal = _partitioned(
        tmp_path, data, tmp_path / "gains", hosts=("b", "c")
    )
    entry = summary["scenarios"][0]
    assert {o["returncode"] for o in summary["processes"].values()} == {0}, summary["processes"]
    outages = {outage["host"]: outage for outage in entry["deployment"]["partitions"]}
    assert set(outages) == {"b", "c"}, outages
    for outage in outages.values():
        assert cut <= outage["after_step"] <= cut + 15 and heal <= outage["until_step"] <= heal + 20
    healed = max(outage["until_step"] for outage in outages.values())
    phases = entry["phases"]
    assert phases[0]["scenario"] == phases[-1]["scenario"] == "nominal", phases
    assert len(phases) >= 3 and phases[-1]["first_step"] >= healed, phases
    _, traffic = _record(out)
    assert set(traffic.estimates[1]) == set(range(1, steps + 1))  # the logger's own host, throughout
    for v in (2, 3, 4):  # alone, from their hosts' sensors: their counters came back with the heal
        assert traffic.stats[f"vehicle-{v}"]["estimated"] >= steps - 5, v
    for v in (1, 2, 3, 4):  # each switched away at the cut and back at the heal (its own log:
        # what a cut-off vehicle published meanwhile never reached the logger)
        switches = re.findall(r"switching to (\S+)", (out / "logs" / f"vehicle-{v}.log").read_text())
        assert len(switches) >= 2 and switches[-1] == "nominal", (v, switches)
    config = load_config(config_path)
    reference = simulate_rounds(config, config.network, steps, config.seed, config.exchanges)
    window = slice(phases[-1]["steady_from"], steps + 1)
    simulated = reference.mse()[window, :, 0].mean(axis=0)
    for slot, v in enumerate(config.network.vehicles):
        assert phases[-1]["mse"][str(v)]["p"] < 2 * simulated[slot], (v, phases[-1]["mse"], simulated)
    assert not entry["deployment"]["counters_missing"]


@pytest.mark.processes
@needs_network_namespaces
def test_platoon_fault_cuts_a_host_off_and_sets_a_links_delay_from_outside_the_namespace(
    fast_gain_book, tmp_path
):
    config_path = write_toml(tmp_path / "hosts.toml", _hosts_data())
    out = tmp_path / "out"
    arguments = ("--steps", "250", "--pace", "realtime", "--gains", str(fast_gain_book), "--run", "fast")

    def fault(*words: str) -> str:
        command = [sys.executable, "-m", "platoon.cli", "fault", *words, "--run-dir", str(out)]
        done = subprocess.run(command, capture_output=True, text=True, timeout=30, check=False)
        assert done.returncode == 0, done.stderr
        return done.stdout

    with platoon_up(config_path, out, *arguments) as up:
        wait_for_plant_step(out, 60, up, timeout=120)
        assert fault("host-down", "b") == "host-down b: done in run 'fast'\n"
        # Host b's routers are cut off: the plant is heard on host a, where the wait is made.
        wait_for_plant_step(out, 100, up, timeout=120)
        fault("host-up", "b")
        # The delay comes once the platoon is whole again, however long the routers took to
        # find each other: else 1 -> 4 would fail while b is still cut off.
        wait_for_line(out / "logs" / "vehicle-4.log", "switching to nominal", up, timeout=60)
        assert "sent to run 'fast'" in fault("delay", "1", "4", "--ms", "80")
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 0, stderr
    records, traffic = _record(out)
    summary = json.loads((out / "summary.json").read_text())
    (outage,) = summary["scenarios"][0]["deployment"]["partitions"]
    assert outage["host"] == "b" and outage["until_step"] is not None
    # At the heal the other hosts' tokens come back one router link at a time: a vehicle that
    # steps in between (host b's catch up on the held-back steps in a burst) runs a mix of them,
    # node-1 say, for a step. A spurious link failure lasts at least `silence_steps`.
    phases = summary["scenarios"][0]["phases"]
    scenarios = [p["scenario"] for p in phases if p["last_step"] > p["first_step"]]
    # An 80 ms delay is past the 50 ms deadline: every message on 1 -> 4 is late, and the link
    # counts as down for good (late messages bring back a down link only within the deadline).
    assert scenarios == ["nominal", "node-2+node-3", "nominal", "link-1-4"], scenarios
    faults = [decode(Keys("fast"), r.topic, r.data) for r in records if r.topic == Keys("fast").fault]
    assert faults == [Fault("delay", 1, 4, ms=80.0)]
    assert traffic.stats["vehicle-4"]["late:1"] > 10
    # Cut off, host b went on: its sensors measured, its router routed, its vehicles estimated
    # every step (the count includes the steps no logger heard). Its router used to stall for
    # the whole cut, both of Zenoh's receive threads closing the links to a and c (lingering).
    assert {v: traffic.stats[f"vehicle-{v}"]["estimated"] for v in (2, 3)} == {2: 250, 3: 250}


def _delayed_config(tmp_path, deadline: float):
    data = _hosts_data(
        hosts={},
        faults={"delay": [{"link": [1, 2], "ms": 20, "jitter_ms": 5}]},
        deployment={"deadline": deadline},
    )
    del data["hosts"]
    return write_toml(tmp_path / "delayed.toml", data)


@pytest.mark.processes
def test_delayed_links_change_nothing_in_lockstep(fast_gain_book, tmp_path):
    config_path = _delayed_config(tmp_path, deadline=0.05)
    scenario = _scenario(
        tmp_path / "delay.toml", {"step": 30, "action": "delay", "link": [3, 4], "ms": 20, "jitter_ms": 5}
    )
    out = tmp_path / "out"
    run_platoon(
        config_path,
        out,
        "--steps",
        "120",
        "--gains",
        str(fast_gain_book),
        "--run",
        "fast",
        "--scenario",
        str(scenario),
    )
    config, reference = simulated_reference(config_path, fast_gain_book, 120)
    _, traffic = _record(out)
    np.testing.assert_allclose(
        traffic_result(config, traffic).estimates, reference.estimates, rtol=0, atol=1e-9
    )
    assert not any(
        count for stats in traffic.stats.values() for name, count in stats.items() if "late" in name
    )


@pytest.mark.processes
def test_delayed_links_in_real_time_are_counted_late_per_link_and_the_error_stays_bounded(
    fast_gain_book, tmp_path
):
    # A 25 ms deadline: about a fifth of the messages delayed 20 +- 5 ms come after it.
    steps = 200
    config_path = _delayed_config(tmp_path, deadline=0.025)
    scenario = _scenario(
        tmp_path / "delay.toml", {"step": 30, "action": "delay", "link": [3, 4], "ms": 20, "jitter_ms": 5}
    )
    out = tmp_path / "out"
    arguments = ("--steps", str(steps), "--pace", "realtime", "--scenario", str(scenario))
    run_platoon(config_path, out, *arguments, "--gains", str(fast_gain_book), "--run", "fast")
    config, reference = simulated_reference(config_path, fast_gain_book, steps)
    _, traffic = _record(out)
    links = json.loads((out / "summary.json").read_text())["scenarios"][0]["deployment"]["links"]
    for link in ("1->2", "3->4"):
        counts = links[link]
        assert 0.05 * steps < counts["late_at_receiver"] <= counts["missed_by_receiver"], (link, counts)
        # Every miss on a delayed link is a late message, but the last step's, whose message may
        # come after its receiver finished.
        assert counts["missed_by_receiver"] <= counts["late_at_receiver"] + 1, (link, counts)
        assert counts["delivered"] == steps, (link, counts)  # late, not lost
    on_time = [counts["late_at_receiver"] for link, counts in links.items() if link not in ("1->2", "3->4")]
    assert sum(on_time) <= 0.02 * steps * len(on_time), links
    # Each recorded estimate is the observer's step over exactly the messages that made it.
    for v in config.network.vehicles:
        assert misses_that_explain(config, fast_gain_book, traffic, v, steps) == traffic.stats[
            f"vehicle-{v}"
        ].get("missed", 0), v
    deployed = traffic_result(config, traffic).mse()[10:, :, 0].mean()
    assert deployed < 1.5 * reference.mse()[10:, :, 0].mean()


#: What the impostor's Zenoh logs (``RUST_LOG`` below) each time the mesh turns down its
#: certificate (its TLS handshake ends in the mesh router's fatal alert).
REFUSED_DIAL = "Unable to connect to configured peer {endpoint}! "
#: Refusals the impostor's flood outlasts: each one a TLS handshake with the mesh's router.
REFUSALS = 3
#: Forged measurements a router let into the mesh sends (enough to be recorded, few enough
#: that the steps they stall end soon).
FORGED = 40


def _impostor(
    router_file, secrets, endpoint: str, flood_at: str, keys: Keys, launcher, let_in: bool
) -> Counter:
    """A router at ``endpoint`` with ``router_file``'s certificate, the run's router password and
    the run's CA (so it trusts the mesh: whoever refuses, the mesh does), dialing ``flood_at``;
    a client of it floods plant/meas/1 with next-step measurements. Let in, it sends
    :data:`FORGED` of them once the run's subscribers are reachable through it; else until the
    impostor's log shows the mesh refused its certificate :data:`REFUSALS` times during the flood,
    its publisher having met no subscriber. Returns what it sent, per key."""
    credentials = json.loads(router_file.read_text())
    runs = json.loads((secrets / "router.json5").read_text())
    credentials["transport"]["auth"] = runs["transport"]["auth"]
    ca = "root_ca_certificate_base64"
    credentials["transport"]["link"]["tls"][ca] = runs["transport"]["link"]["tls"][ca]
    credentials["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(secrets / "users.txt")
    del credentials["access_control"]
    impostor_file = router_file.with_name("impostor.json5")
    impostor_file.write_text(json.dumps(credentials))
    command = [sys.executable, "-m", "platoon.deploy.router", "--listen", endpoint, "--connect", flood_at]
    command += ["--credentials", str(impostor_file)]
    log_path = router_file.with_name("impostor.log")  # its own side of the story
    environment = {**os.environ, "RUST_LOG": "zenoh::net::runtime::orchestrator=debug"}
    with open(log_path, "w") as log:
        router = subprocess.Popen(command, stdout=log, stderr=log, env=environment)  # (Zenoh logs on stdout)

    def refusals() -> int:
        refused = REFUSED_DIAL.format(endpoint=flood_at)
        return sum(refused in line and "fatal alert" in line for line in log_path.read_text().splitlines())

    sent: Counter = Counter()
    try:
        # Its client gets in with the run's operator password (the impostor checks the run's users).
        files = SessionFiles(credentials=credentials_path(secrets, "operator"))
        config = zenoh_config("client", 500, connect=[endpoint], connect_timeout_ms=10_000, files=files)
        with zenoh.open(config) as session:
            plant = PlantStep(session, keys)
            publisher = session.declare_publisher(keys.meas(1))
            if let_in:  # a publisher drops what it sends before it knows of a subscriber
                wait_until(lambda: publisher.matching_status.matching, launcher, 120, "the impostor let in")
            # Refusals while it floods: those before its client was in may all be over already.
            deadline, refused_before = time.monotonic() + 120, refusals()
            while (sent[keys.meas(1)] < FORGED) if let_in else (refusals() < refused_before + REFUSALS):
                assert launcher.poll() is None, f"the run ended under the flood: {launcher.communicate()}"
                assert time.monotonic() < deadline, (
                    f"{refusals() - refused_before} refusals in 120 s of flood"
                )
                for k in (plant.k + 1, plant.k + 2):
                    publisher.put(encode(Measurement(k, 0.1 * k, 99.0)))
                    sent[keys.meas(1)] += 1
                time.sleep(0.002)
            assert let_in or not publisher.matching_status.matching, "the impostor reached a subscriber"
            publisher.undeclare()
            plant.undeclare()
    finally:
        router.terminate()
        router.wait(timeout=10)
    return sent


@pytest.mark.processes
@pytest.mark.parametrize("certificate", ["another CA's", "the run's"])
def test_a_router_without_the_runs_certificate_is_refused_by_the_mesh(certificate, fast_gain_book, tmp_path):
    """With the router password alone (another CA's certificate) nothing gets into the mesh; with
    the run's certificate too, the same flood does (so the test can tell)."""
    config_path = write_toml(tmp_path / "hosts.toml", _hosts_data())
    config = parse_config(_hosts_data(), "hosts.toml")
    secrets, out = tmp_path / "secrets", tmp_path / "out"
    write_secrets(secrets, config, "fast", tls=False)
    other = write_secrets(tmp_path / "other", config, "fast", tls=False)
    let_in = certificate == "the run's"
    router_file = (secrets if let_in else other) / "router.json5"
    arguments = ("--steps", "1000000", "--gains", str(fast_gain_book), "--run", "fast", "--loopback")
    with platoon_up(config_path, out, *arguments, "--secrets", str(secrets)) as up:
        run = wait_for_file(out / "run.json", up, timeout=60)
        endpoint, mesh_a = f"tcp/127.0.0.1:{free_loopback_port()}", run["hosts"]["a"]["routers"]
        sent = _impostor(router_file, secrets, endpoint, mesh_a, Keys("fast"), up, let_in)
        # 100 steps more (in lockstep every estimate of the last made), then a user's Ctrl-C.
        last = wait_for_more_steps(out, 101, up, timeout=300) - 1
        up.send_signal(signal.SIGINT)
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 0, stderr
    assert sum(sent.values()) >= FORGED, sent
    records, _ = read_records(out / "traffic.mcap")
    forged = [
        r
        for r in records
        if r.topic == Keys("fast").meas(1) and decode(Keys("fast"), r.topic, r.data).y == 99.0
    ]
    if let_in:
        assert forged  # a real router's certificate and password: the mesh carries its messages
        return
    assert not forged
    config, reference = simulated_reference(config_path, fast_gain_book, last)
    traffic = RunTraffic.from_records(Keys("fast"), config.network.vehicles, records)
    np.testing.assert_allclose(
        traffic_result(config, traffic).estimates[:, : last + 1], reference.estimates, rtol=0, atol=1e-9
    )


@pytest.mark.processes
def test_a_host_whose_processes_are_all_killed_is_marked_gone(fast_gain_book, tmp_path):
    config_path = write_toml(tmp_path / "hosts.toml", _hosts_data())
    out = tmp_path / "out"
    arguments = ("--steps", "150", "--pace", "realtime", "--gains", str(fast_gain_book), "--run", "fast")
    with platoon_up(config_path, out, *arguments, "--loopback") as up:
        wait_for_plant_step(out, 40, up, timeout=120)
        pids = json.loads((out / "processes.json").read_text())
        for role in ("vehicle-4", "sensors-c"):  # host c dies: all its processes at once
            os.kill(pids[role], signal.SIGKILL)
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 0, stderr
    entry = json.loads((out / "summary.json").read_text())["scenarios"][0]
    (outage,) = entry["deployment"]["partitions"]
    assert outage["host"] == "c" and outage["until_step"] is None
    assert [p["scenario"] for p in entry["phases"]] == ["nominal", "node-4"]
    assert outage["after_step"] <= entry["phases"][1]["first_step"] <= outage["after_step"] + 2
    assert entry["deployment"]["counters_missing"] == ["sensors-c", "vehicle-4"]
