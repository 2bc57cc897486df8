"""The SUMO plant, over real SUMO (libsumo): reproducible, equal over processes, a vehicle leaving."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from platoon.core.config import ConfigError, load_config, parse_config
from platoon.core.plant import make_plant
from platoon.core.sumo_plant import leader_target, sumo_available
from platoon.deploy.wire import Keys
from platoon_logger.mcap_log import read_records
from platoon_logger.report import traffic_result
from tests.checks import recorded_traffic
from tests.conftest import FAST_DESIGN, paper_data, simulated_reference, write_toml
from tests.launch import run_platoon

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


@pytest.mark.parametrize(
    ("plant", "match"),
    [
        ({"source": "traci"}, r"\[plant\] 'source' must be 'model' or 'sumo'"),
        ({"follower_model": "Wiedemann"}, r"follower_model.*must be one of CACC, ACC, IDM, Krauss"),
        ({"leader_cycle": [[5, 20], [1, 8]]}, r"leader_cycle.*times ascending"),
        ({"follower_parameters": {"tau": "fast"}}, r"follower_parameters.*a table of numbers"),
        ({"leave": [{"vehicle": 9, "step": 10}]}, r"leave.*vehicle 9"),
    ],
)
def test_a_bad_plant_section_is_refused(plant, match):
    with pytest.raises(ConfigError, match=match):
        parse_config(_sumo_data("bad", **plant), "bad.toml")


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
    assert {o["returncode"] for o in summary["processes"].values()} == {0}  # vehicle 3 ended its run
    assert "vehicle 3 left the road" in (out / "logs" / "plant.log").read_text()
    events = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    for vehicle in (1, 2, 4):
        assert [e["scenario"] for e in events if e["vehicle"] == vehicle] == ["node-3"], events
    # The survivors track on: their estimates of one another after the switch are finite and close.
    records, _ = read_records(out / "traffic.mcap")
    config = load_config(config_path)
    result = traffic_result(config, recorded_traffic(out, Keys("leave"), records))
    survivors = [0, 1, 3]
    positions = [3 * slot for slot in survivors]
    after = result.estimates[0, 120:][:, survivors][:, :, positions]  # (steps, survivor, position)
    assert np.isfinite(after).all()
    errors = after - result.truth[0, 120:][:, None, positions]
    assert np.sqrt((errors**2).mean()) < 1.0
    assert "off the road: its run ends" in (out / "logs" / "vehicle-3.log").read_text()
