"""32 vehicles, each its own process, in real time: a kill, the survivors' switch, every message logged.

The network is ``configs/platoon-32.toml``'s, which ``platoon network design --vehicles 32 --kappa 2``
made (two in-links a vehicle), the gains the default h2 design; the book holds the nominal network
and vehicle 7 lost, so the survivors switch from the book.
"""

from __future__ import annotations

import json

import pytest

from platoon.core.config import load_config
from platoon.core.gainbook import read_design, write_gain_book
from platoon.deploy.wire import Keys
from platoon_logger.mcap_log import read_records
from tests.checks import recorded_traffic, unlogged
from tests.conftest import PAPER, REPO, write_toml
from tests.launch import run_platoon

pytestmark = [pytest.mark.processes, pytest.mark.slow]

VEHICLES, KILLED, KILL_AT, STEPS = 32, 7, 100, 300  # 30 s at 10 Hz


@pytest.fixture(scope="module")
def platoon_of_32(tmp_path_factory):
    """(config path, gain book) of the 32-vehicle platoon; the book takes a few minutes on 2 cores."""
    directory = tmp_path_factory.mktemp("scale")
    data = load_config(PAPER).to_dict()
    data["name"] = "s32"
    data["platoon"]["vehicles"] = VEHICLES
    data["network"]["links"] = [
        list(link) for link in load_config(REPO / "configs" / "platoon-32.toml").links
    ]
    data["design"].update(method="h2", consensus="per-target")
    path = write_toml(directory / "s32.toml", data)
    gains = directory / "gains"
    write_gain_book(load_config(path), gains, workers=2, only=["nominal", f"node-{KILLED}"])
    return path, gains


def test_32_vehicles_in_real_time_survive_a_kill_and_the_log_holds_every_message(platoon_of_32, tmp_path):
    config_path, gains = platoon_of_32
    scenario = tmp_path / "kill.toml"
    scenario.write_text(f'[[event]]\nstep = {KILL_AT}\naction = "kill"\nvehicle = {KILLED}\n')
    out = tmp_path / "run"
    run_platoon(
        config_path, out, "--steps", str(STEPS), "--pace", "realtime", "--gains", str(gains),
        "--scenario", str(scenario), timeout=240,
    )  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    outcomes = summary["processes"]
    assert outcomes[f"vehicle-{KILLED}"]["returncode"] == -9
    assert all(o["returncode"] == 0 for role, o in outcomes.items() if role != f"vehicle-{KILLED}")
    deployment = summary["scenarios"][0]["deployment"]
    assert deployment["counters_missing"] == [f"vehicle-{KILLED}"]  # killed: it sent none

    # Every survivor switched to the book's gains without vehicle 7, soon after the kill.
    survivors = [v for v in range(1, VEHICLES + 1) if v != KILLED]
    switches = [e for e in deployment["events"] if e["reason"] != "announce"]
    assert sorted(e["vehicle"] for e in switches) == survivors
    assert {(e["scenario"], e["reason"]) for e in switches} == {(f"node-{KILLED}", "gain book")}
    steps = [e["k"] for e in switches]
    assert min(steps) >= KILL_AT and max(steps) <= KILL_AT + 10
    last = summary["scenarios"][0]["phases"][-1]
    assert (last["scenario"], last["last_step"]) == (f"node-{KILLED}", STEPS)
    # Still tracking as designed: near the error the design predicts (about 3.5x the centralized
    # filter's here: two in-links a vehicle put the others up to 5 samples behind).
    predicted = {r["id"]: r["mse_ratio"]["p"] for r in read_design(gains)["scenarios"]}[f"node-{KILLED}"]
    assert all(ratio["p"] < 1.5 * predicted for ratio in last["ratio"].values())

    # Every message any process that lived to the end says it sent is in the MCAP file.
    records, recovered = read_records(out / "traffic.mcap")
    assert not recovered
    keys = Keys("s32")
    traffic = recorded_traffic(out, keys, records)
    missing = unlogged(keys, traffic.stats, traffic.topics)
    assert len(missing) == VEHICLES and not any(missing.values()), missing  # the plant, 31 survivors
    for v in survivors:
        assert traffic.stats[f"vehicle-{v}"]["estimated"] == STEPS
        assert traffic.topics[keys.est(v)] == STEPS
