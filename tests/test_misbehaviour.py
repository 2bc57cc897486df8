"""A failing sensor and a lying vehicle over processes: found, isolated, logged, reported, cleared."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

from platoon.core.config import load_config
from platoon.core.gainbook import read_design
from platoon.deploy.wire import Keys
from platoon_logger.mcap_log import read_records
from platoon_logger.report import traffic_result
from tests.checks import recorded_traffic, unlogged
from tests.conftest import paper_data, write_toml
from tests.launch import platoon_up, run_platoon, wait_for_line, wait_for_plant_step

pytestmark = [pytest.mark.processes, pytest.mark.slow]

FAULTY = 3


def _config(tmp_path, name: str, **faults):
    data = paper_data(
        name=name, design={"method": "h2", "consensus": "per-target"}, monitor={"readmit_after": 0}
    )
    data.setdefault("faults", {}).update(faults)
    return write_toml(tmp_path / f"{name}.toml", data)


def _fault(out, *arguments: str) -> None:
    command = [sys.executable, "-m", "platoon.cli", "fault", *arguments, "--run-dir", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr


def _survivors_track_as_node_3(config_path, out, gains, run: str, steps: slice) -> None:
    """The survivors' position MSE over ``steps`` is near what the book's node-3 design predicts."""
    config = load_config(config_path)
    records, recovered = read_records(out / "traffic.mcap")
    assert not recovered
    traffic = recorded_traffic(out, Keys(run), records)
    result = traffic_result(config, traffic)
    survivors = [v - 1 for v in config.network.vehicles if v != FAULTY]
    positions = [3 * s for s in survivors]
    truth = result.truth[0, steps][:, positions]
    estimated = result.estimates[0, steps][:, survivors][:, :, positions]
    central = ((result.kalman[0, steps][:, positions] - truth) ** 2).mean()
    ratio = np.nanmean((estimated - truth[:, None, :]) ** 2) / central
    predicted = next(s for s in read_design(gains)["scenarios"] if s["id"] == f"node-{FAULTY}")
    assert ratio < 1.5 * predicted["mse_ratio"]["p"], (ratio, predicted["mse_ratio"]["p"])
    # Every message a process says it sent is in the log (with the operator's faults, on keys
    # that count as the plant's, beside them).
    assert max(unlogged(Keys(run), traffic.stats, traffic.topics).values()) <= 0


def test_a_lying_vehicle_is_found_isolated_and_the_others_track_without_it(tmp_path):
    lie = [{"vehicle": FAULTY, "what": "estimate", "of": 1, "from": 150, "offset": 5.0}]
    config_path = _config(tmp_path, "liar", lie=lie)
    out = tmp_path / "up"
    run_platoon(config_path, out, "--steps", "500", "--gains", str(out / "gains"), "--run", "liar")
    summary = json.loads((out / "summary.json").read_text())
    deployment = summary["scenarios"][0]["deployment"]
    assert list(deployment["isolated"]) == [str(FAULTY)]
    isolated_at = deployment["isolated"][str(FAULTY)]
    assert 150 < isolated_at <= 160  # found within a second
    assert _first_suspected(deployment, target=1) == 150
    switches = [e for e in deployment["events"] if e["reason"] != "announce" and e["vehicle"] != FAULTY]
    assert {(e["vehicle"], e["scenario"], e["k"]) for e in switches} == {
        (v, f"node-{FAULTY}", isolated_at) for v in (1, 2, 4)
    }
    assert f"Isolated: vehicle {FAULTY} from step {isolated_at}" in run_report(out)
    _survivors_track_as_node_3(config_path, out, out / "gains", "liar", slice(isolated_at + 50, None))


def test_a_sensor_the_operator_fails_is_found_and_the_operator_lets_its_vehicle_back(tmp_path):
    """Live: ``platoon fault sensor 3 stuck``; vehicle 3 is isolated and the others track as the
    book's node-3 design predicts; ``platoon fault clear 3`` lets it back in; then the run is
    stopped with Ctrl-C and reported."""
    config_path = _config(tmp_path, "stuck")
    out, gains = tmp_path / "up", tmp_path / "gains"
    arguments = ["--steps", "1000000", "--gains", str(gains), "--run", "stuck"]
    with platoon_up(config_path, out, *arguments) as up:
        # Once the tests are in force (past the design's transient): a sensor stuck from the
        # start is a vehicle that stands where it says, which nobody can tell from a stopped one.
        wait_for_plant_step(out, 300, up, timeout=300)
        _fault(out, "sensor", str(FAULTY), "stuck")
        for v in (1, 2, 4):
            wait_for_line(out / "logs" / f"vehicle-{v}.log", f"switching to node-{FAULTY}", up, timeout=300)
        switched = re.search(
            rf"step (\d+): switching to node-{FAULTY}", (out / "logs" / "vehicle-1.log").read_text()
        )
        out_from = int(switched.group(1))
        wait_for_plant_step(out, out_from + 300, up, timeout=300)  # long enough to weigh the survivors
        _fault(out, "clear", str(FAULTY))
        wait_for_line(out / "logs" / "vehicle-1.log", "cleared by the operator", up, timeout=120)
        up.send_signal(signal.SIGINT)
        _, stderr = up.communicate(timeout=120)
    summary = json.loads((out / "summary.json").read_text())
    deployment = summary["scenarios"][0]["deployment"]
    assert set(deployment["isolated"]) == {str(FAULTY)}, stderr
    _first_suspected(deployment, target=FAULTY)
    tests = {a["test"] for a in deployment["alarms"]}
    assert tests & {"measurement", "onset", "spread"}
    report = run_report(out)
    assert f"Isolated: vehicle {FAULTY}" in report
    assert any(f"| {test} |" in report for test in ("measurement", "onset", "spread"))
    # Until the clear lets the still stuck sensor back in: vehicle 1's next switch.
    cleared = min(e["k"] for e in deployment["events"] if e["vehicle"] == 1 and e["k"] > out_from)
    assert cleared > out_from + 300
    _survivors_track_as_node_3(config_path, out, gains, "stuck", slice(out_from + 50, cleared))


def _first_suspected(deployment: dict, target: int) -> int:
    """The step the faulty vehicle was first suspected at: before any other, and the others that
    passed on what it got wrong (before it was out) only of ``target``, the vehicle that was about
    (they are not confirmed: the fault is its)."""
    first = min(a["k"] for a in deployment["alarms"] if a["suspect"] == FAULTY)
    others = [a for a in deployment["alarms"] if a["suspect"] != FAULTY]
    assert all(a["k"] > first and a["target"] == target for a in others), others
    return first


def run_report(out) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "platoon.cli", "report", str(out)], capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr
    return (out / "report" / "report.md").read_text()
