"""The SUMO plant, over real SUMO (libsumo): reproducible, equal over processes, a vehicle leaving
and entering the road again."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

from platoon.core.config import ConfigError, load_config, parse_config
from platoon.core.plant import make_plant
from platoon.core.sumo_plant import SumoError, leader_target, sumo_available
from platoon.deploy.wire import Keys
from platoon_logger.mcap_log import read_records
from platoon_logger.report import traffic_result
from tests.checks import recorded_traffic
from tests.conftest import FAST_DESIGN, paper_data, simulated_reference, write_toml
from tests.launch import platoon_up, run_platoon, wait_for_line, wait_for_plant_step

pytestmark = pytest.mark.skipif(
    not sumo_available(), reason="libsumo is not installed (the sumo extra: pip install '.[sumo]')"
)

CYCLE = [[0, 20], [5, 20], [7, 8], [12, 8], [18, 20]]  # a 6 m/s^2 brake to 8 m/s and back


def _sumo_data(name: str, **plant) -> dict:
    # An input variance above what `platoon tune` fits to this traffic (about 0.2): with the
    # paper's 0.1 the monitor (its thresholds the model's) rightly finds the leader's brake out of it.
    return paper_data(
        design=FAST_DESIGN,
        name=name,
        inputs={"variance": 0.3},
        plant={"source": "sumo", "follower_model": "CACC", "leader_cycle": CYCLE, **plant},
    )


def _states(config, steps: int, seed: int) -> np.ndarray:
    plant = make_plant(config, seed)
    states = [plant.x.copy()]
    for _ in range(steps):
        plant.step()
        states.append(plant.x.copy())
    return np.array(states)


def test_sumo_drives_the_leader_on_its_cycle_the_same_every_time():
    config = parse_config(_sumo_data("sumo"), "sumo.toml")
    first, second = _states(config, 200, seed=3), _states(config, 200, seed=3)
    np.testing.assert_array_equal(first, second)
    leader_speed = first[:, 1]
    times = np.arange(201) * config.platoon.T
    # The leader follows its cycle (SUMO keeps it within its 6 m/s^2 brake), the followers follow it.
    target = [leader_target(tuple(map(tuple, CYCLE)), 20.0, t) for t in times]
    assert np.abs(leader_speed - target).max() < 0.05
    assert first[:, 1::3].min() < 9 and np.all(np.diff(first[-1, 0::3]) < 0)  # all braked, in order
    # Not the model's traffic: the followers' accelerations are SUMO's CACC, not white noise.
    assert np.abs(first[:, 5]).max() > 2


def test_the_measurements_are_the_truth_plus_the_seeded_noise():
    config = parse_config(_sumo_data("sumo"), "sumo.toml")
    plant = make_plant(config, 5)
    residuals = []
    for _ in range(300):
        y = plant.step()
        residuals.append(y - plant.x[0::3])
    residuals = np.array(residuals)
    assert abs(residuals.var() - config.noise_variance) < 0.1 * config.noise_variance
    other = make_plant(config, 6)
    assert not np.array_equal(other.step(), make_plant(config, 5).step())  # another seed, other noise


#: A user's network: a 1 km edge, a junction, a 2 km edge (as netconvert writes one, without
#: internal lanes).
TWO_EDGES = """<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50">
    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,3000.00,0.00"
              origBoundary="0.00,0.00,3000.00,0.00" projParameter="!"/>
    <edge id="first" from="start" to="mid" priority="-1">
        <lane id="first_0" index="0" speed="30.00" length="1000.00" shape="0.00,-1.60 1000.00,-1.60"/>
    </edge>
    <edge id="second" from="mid" to="end" priority="-1">
        <lane id="second_0" index="0" speed="30.00" length="2000.00" shape="1000.00,-1.60 3000.00,-1.60"/>
    </edge>
    <junction id="start" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes=""
              shape="0.00,0.00 0.00,-3.20"/>
    <junction id="mid" type="priority" x="1000.00" y="0.00" incLanes="first_0" intLanes=""
              shape="1000.00,0.00 1000.00,-3.20">
        <request index="0" response="0" foes="0" cont="0"/>
    </junction>
    <junction id="end" type="dead_end" x="3000.00" y="0.00" incLanes="second_0" intLanes=""
              shape="3000.00,-3.20 3000.00,0.00"/>
    <connection from="first" to="second" fromLane="0" toLane="0" dir="s" state="M"/>
</net>
"""


def test_on_a_users_network_sumo_drives_the_leader_along_the_route_across_edges(tmp_path):
    net = tmp_path / "two.net.xml"
    net.write_text(TWO_EDGES)
    data = _sumo_data("net", net=str(net), route=["first", "second"], leader_cycle=[])
    config = parse_config(data, "net.toml")
    steps = 500  # 50 s: the leader passes the junction at 1 km
    states = _states(config, steps, seed=3)
    p, v = states[:, 0::3], states[:, 1::3]
    assert p[-1, 0] - p[0, 0] > 1000  # on the second edge by now
    # A position is how far along the route: no jump at the junction.
    assert np.abs(np.diff(p, axis=0) - config.platoon.T * v[:-1]).max() < 0.1
    assert abs(v[-1, 0] - 30.0) < 0.5  # SUMO drove the leader, up to the network's speed limit


def test_a_route_the_network_cannot_drive_is_refused(tmp_path):
    net = tmp_path / "two.net.xml"
    net.write_text(TWO_EDGES)
    config = parse_config(_sumo_data("net", net=str(net), route=["second", "first"]), "net.toml")
    with pytest.raises(SumoError, match="no way from edge 'second' to 'first'"):
        make_plant(config, 3)


@pytest.mark.parametrize(
    ("plant", "match"),
    [
        ({"source": "traci"}, r"\[plant\] 'source' must be 'model' or 'sumo'"),
        ({"follower_model": "Wiedemann"}, r"follower_model.*must be one of CACC, ACC, IDM, Krauss"),
        ({"leader_cycle": [[5, 20], [1, 8]]}, r"leader_cycle.*times ascending"),
        ({"follower_parameters": {"tau": "fast"}}, r"follower_parameters.*a table of numbers"),
        ({"leave": [{"vehicle": 9, "step": 10}]}, r"leave.*vehicle 9"),
        ({"enter": [{"vehicle": 3, "step": 10}]}, r"vehicle 3 cannot enter at step 10"),
        (
            {"leave": [{"vehicle": 3, "step": 10}, {"vehicle": 3, "step": 20}]},
            r"vehicle 3 cannot leave at step 20",
        ),
        ({"source": "model", "leave": [{"vehicle": 3, "step": 10}]}, r"leave needs source = 'sumo'"),
    ],
)
def test_a_bad_plant_section_is_refused(plant, match):
    with pytest.raises(ConfigError, match=match):
        parse_config(_sumo_data("bad", **plant), "bad.toml")


def test_a_vehicle_that_left_enters_the_road_again_behind_the_last():
    leave, enter = 20, 60
    config = parse_config(
        _sumo_data("enter", leave=[{"vehicle": 3, "step": leave}], enter=[{"vehicle": 3, "step": enter}]),
        "enter.toml",
    )
    plant = make_plant(config, 5)
    gone, measured = [], []
    for _ in range(enter + 20):
        y = plant.step()
        gone.append(3 in plant.gone)
        measured.append(np.isfinite(y[2]))
    k = np.arange(1, enter + 21)
    np.testing.assert_array_equal(gone, (k >= leave) & (k < enter))
    np.testing.assert_array_equal(measured, ~np.array(gone))
    positions = plant.x[0::3]
    assert positions[2] < positions[3]  # at the tail, behind vehicle 4, which closed up meanwhile


def test_simulate_refuses_a_vehicle_leaving_and_says_where_it_plays(tmp_path):
    config_path = write_toml(tmp_path / "leave.toml", _sumo_data("leave", leave=[{"vehicle": 3, "step": 50}]))
    run = subprocess.run(
        [sys.executable, "-m", "platoon.cli", "simulate", str(config_path), "--out", str(tmp_path / "sim")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode != 0 and "Traceback" not in run.stderr
    assert "[plant] leave is played over processes (platoon up)" in run.stderr


@pytest.mark.processes
def test_a_lockstep_run_on_sumo_equals_the_simulation(tmp_path):
    config_path = write_toml(tmp_path / "sumo.toml", _sumo_data("sumo"))
    out, steps, gains = tmp_path / "up", 150, tmp_path / "gains"
    run_platoon(config_path, out, "--steps", str(steps), "--gains", str(gains), "--run", "sumo")
    records, recovered = read_records(out / "traffic.mcap")
    assert not recovered
    traffic = recorded_traffic(out, Keys("sumo"), records)
    config, reference = simulated_reference(config_path, gains, steps, seed=7)
    deployed = traffic_result(config, traffic)
    np.testing.assert_array_equal(deployed.truth, reference.truth)  # SUMO's, the same to the bit
    assert not np.isnan(deployed.estimates).any()
    np.testing.assert_allclose(deployed.estimates, reference.estimates, rtol=0, atol=1e-9)
    assert reference.truth[0, :, 1].min() < 9  # the leader braked within the run


@pytest.mark.processes
def test_a_vehicle_leaving_the_road_is_a_node_failure_for_the_others(tmp_path):
    config_path = write_toml(tmp_path / "leave.toml", _sumo_data("leave", leave=[{"vehicle": 3, "step": 60}]))
    out, steps = tmp_path / "up", 200
    run_platoon(config_path, out, "--steps", str(steps), "--gains", str(tmp_path / "gains"), "--run", "leave")
    summary = json.loads((out / "summary.json").read_text())
    assert {o["returncode"] for o in summary["processes"].values()} == {0}
    assert "vehicle 3 left the road" in (out / "logs" / "plant.log").read_text()
    assert "off the road at step 60" in (out / "logs" / "vehicle-3.log").read_text()
    _switches_are(summary, {vehicle: ["node-3"] for vehicle in (1, 2, 4)})
    # The survivors track on: their estimates of one another after the switch are finite and close.
    records, _ = read_records(out / "traffic.mcap")
    result = traffic_result(load_config(config_path), recorded_traffic(out, Keys("leave"), records))
    assert _position_rms(result, (1, 2, 4), slice(120, None)) < 1.0


@pytest.mark.processes
def test_a_vehicle_entering_the_road_again_rejoins(tmp_path):
    """Vehicle 3 leaves, and enters again within a step window (its process's clock would take the
    measurement as the next step's): the others take it back, and it rejoins from their estimates."""
    plant = {"leave": [{"vehicle": 3, "step": 60}], "enter": [{"vehicle": 3, "step": 110}]}
    config_path = write_toml(tmp_path / "enter.toml", _sumo_data("enter", **plant))
    out, log = tmp_path / "up", tmp_path / "up" / "logs" / "vehicle-3.log"
    arguments = ("--steps", "1000000", "--gains", str(tmp_path / "gains"), "--run", "enter")
    with platoon_up(config_path, out, *arguments) as up:
        wait_for_line(log, "joined at step", up, timeout=600)  # (the gain book is designed first)
        joined = int(re.search(r"joined at step (\d+)", log.read_text()).group(1))
        wait_for_plant_step(out, joined + 201, up, timeout=300)
        up.send_signal(signal.SIGINT)
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 0, stderr
    assert "step 110: vehicle 3 entered the road" in (out / "logs" / "plant.log").read_text()
    assert "back on the road at step 110" in log.read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert {o["returncode"] for o in summary["processes"].values()} == {0}
    _switches_are(summary, {vehicle: ["node-3", "nominal"] for vehicle in (1, 2, 4)})
    records, _ = read_records(out / "traffic.mcap")
    traffic = recorded_traffic(out, Keys("enter"), records)
    assert traffic.stats["vehicle-3"]["entered"] == traffic.stats["vehicle-3"]["rejoined"] == 1
    # Everyone, vehicle 3 too, tracks the whole platoon again, vehicle 3 at the tail now.
    result = traffic_result(load_config(config_path), traffic)
    assert _position_rms(result, (1, 2, 3, 4), slice(joined + 100, joined + 201)) < 1.0


def _switches_are(summary: dict, expected: dict[int, list[str]]) -> None:
    """Each vehicle of ``expected`` switched to those scenarios, in that order (announcements aside)."""
    events = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    for vehicle, scenarios in expected.items():
        assert [e["scenario"] for e in events if e["vehicle"] == vehicle] == scenarios, events


def _position_rms(result, vehicles: tuple[int, ...], steps: slice) -> float:
    """RMS over ``steps`` of every one of ``vehicles``' estimates of their positions (finite)."""
    slots = [vehicle - 1 for vehicle in vehicles]
    positions = [3 * slot for slot in slots]
    estimated = result.estimates[0, steps][:, slots][:, :, positions]  # (steps, estimator, position)
    assert np.isfinite(estimated).all()
    errors = estimated - result.truth[0, steps][:, None, positions]
    return float(np.sqrt((errors**2).mean()))
