"""The platoon as real processes over real Zenoh on loopback, read back from real MCAP files."""

from __future__ import annotations

import importlib.metadata
import json
import os
from pathlib import Path

import numpy as np
import pytest

from platoon.core.config import parse_config
from platoon.core.gainbook import write_gain_book
from platoon.core.netdesign import directed_circulant
from platoon.deploy.run_files import segments
from platoon.deploy.wire import Keys
from platoon_logger.mcap_log import read_metadata, read_run_records
from platoon_logger.report import traffic_result
from tests.checks import misses_that_explain, recorded_traffic
from tests.conftest import FAST_DESIGN, paper_data, simulated_reference, write_toml
from tests.launch import assert_rrd_verifies, platoon_up, run_platoon

pytestmark = pytest.mark.processes


def _traffic(out, run):
    records, recovered, gaps = read_run_records(out / "traffic.mcap")
    assert not recovered and gaps == []  # every segment finished, and no gap between them
    return records, recorded_traffic(out, Keys(run), records)


@pytest.fixture(scope="module")
def lockstep_run(fast_gain_book, tmp_path_factory):
    """120 steps of the paper's platoon, its log in segments of 1000 messages (about 20 a step)."""
    config_path = write_toml(
        tmp_path_factory.mktemp("config") / "segmented.toml",
        paper_data(design=FAST_DESIGN, name="fast", deployment={"log_segment_messages": 1000}),
    )
    out = tmp_path_factory.mktemp("lockstep")
    run_platoon(config_path, out, "--steps", "120", "--gains", str(fast_gain_book), "--run", "lock")
    assert len(segments(out / "traffic.mcap")) >= 2
    return out


def test_lockstep_run_equals_the_in_process_simulation(lockstep_run, fast_config_path, fast_gain_book):
    config, reference = simulated_reference(fast_config_path, fast_gain_book, 120, seed=7)
    _, traffic = _traffic(lockstep_run, "lock")
    deployed = traffic_result(config, traffic)
    assert not np.isnan(deployed.estimates).any()
    np.testing.assert_allclose(deployed.estimates, reference.estimates, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(deployed.truth, reference.truth)


@pytest.mark.slow
def test_sixteen_vehicles_in_lockstep_leave_every_processs_counters_in_the_log(tmp_path):
    # Seventeen processes closing at once on two cores: the logger must wait for all their counters.
    links = [list(link) for link in directed_circulant(16, (1, 2)).links]
    data = paper_data(name="k16", design=FAST_DESIGN, platoon={"vehicles": 16}, network={"links": links})
    config_path = write_toml(tmp_path / "k16.toml", data)
    gains = tmp_path / "gains"
    write_gain_book(parse_config(data, "k16.toml"), gains, only=["nominal"])  # no failure here
    out = tmp_path / "up"
    run_platoon(config_path, out, "--steps", "200", "--gains", str(gains), "--run", "k16")
    records, traffic = _traffic(out, "k16")
    roles = {"plant", *(f"vehicle-{v}" for v in range(1, 17))}
    assert set(traffic.stats) == roles
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenarios"][0]["deployment"]["counters_missing"] == []
    sent = sum(counts["sent"] for counts in traffic.stats.values())
    assert sent == len(records) - len(roles)  # every message sent is in the log
    assert traffic.last_step == 200


def test_seven_separate_processes_ran_and_are_gone(lockstep_run):
    pids = json.loads((lockstep_run / "processes.json").read_text())
    assert sorted(pids) == sorted(
        ["router", "logger", "plant", "vehicle-1", "vehicle-2", "vehicle-3", "vehicle-4"]
    )
    assert len(set(pids.values())) == 7 and os.getpid() not in pids.values()
    for pid in pids.values():  # the launcher has reaped them all
        assert not Path(f"/proc/{pid}").exists()
    summary = json.loads((lockstep_run / "summary.json").read_text())
    assert all(p["returncode"] == 0 for p in summary["processes"].values())


def test_mcap_holds_every_message_and_the_links_are_exactly_the_network(lockstep_run, fast_config):
    records, traffic = _traffic(lockstep_run, "lock")
    keys = Keys("lock")
    link_topics = {t for t in traffic.topics if "/link/" in t}
    assert link_topics == {keys.link(s, d) for s, d in fast_config.links}
    for topic in link_topics:
        assert traffic.topics[topic] == 120
    for v in fast_config.network.vehicles:
        assert traffic.topics[keys.meas(v)] == 120 and traffic.topics[keys.est(v)] == 120
    assert traffic.topics[keys.truth] == 121 and traffic.last_step == 120
    assert not traffic.rejected
    # What every process says it sent is what the log holds (the logger's own counters excepted).
    stats = traffic.stats
    assert set(stats) == {"plant", "vehicle-1", "vehicle-2", "vehicle-3", "vehicle-4"}
    sent = sum(counts["sent"] for counts in stats.values())
    assert sent == len(records) - len(stats)  # stats are sent after their own count
    assert all(counts.get("rejected", 0) == 0 and counts.get("missed", 0) == 0 for counts in stats.values())
    assert all(r.topic.startswith("platoon/lock/") for r in records)
    # Each message carries the time the router stamped it, before the logger had it.
    assert all(0 < r.log_time - r.publish_time < 10**10 for r in records)
    metadata = read_metadata(lockstep_run / "traffic.mcap")
    assert "[network]" in metadata["config"]["toml"]
    # What ran is recorded with the run: the project's version and those of what it runs on.
    assert metadata["versions"]["eclipse-zenoh"] == importlib.metadata.version("eclipse-zenoh")
    assert metadata["versions"]["rerun-sdk"] == importlib.metadata.version("rerun-sdk")
    summary = json.loads((lockstep_run / "summary.json").read_text())
    assert summary["versions"] == metadata["versions"]


def test_run_outputs_exist_and_the_recording_verifies(lockstep_run):
    summary = json.loads((lockstep_run / "summary.json").read_text())
    entry = summary["scenarios"][0]
    assert entry["scenario"] == "nominal" and set(entry["mse"]) == {"1", "2", "3", "4"}
    assert (lockstep_run / "mse.png").read_bytes()[:4] == b"\x89PNG"
    assert_rrd_verifies(lockstep_run / "traffic.rrd")


def test_realtime_pace_tracks_like_the_simulation(fast_config_path, fast_gain_book, tmp_path):
    steps = 40
    with platoon_up(
        fast_config_path,
        tmp_path,
        "--steps",
        str(steps),
        "--pace",
        "realtime",
        "--gains",
        str(fast_gain_book),
        "--run",
        "rt",
    ) as up:
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 0, stderr
    config, reference = simulated_reference(fast_config_path, fast_gain_book, steps, seed=7)
    _, traffic = _traffic(tmp_path, "rt")
    deployed = traffic_result(config, traffic)
    assert not np.isnan(deployed.estimates).any()
    # Every estimate is the observer step over the neighbours that made the deadline: the full set,
    # or (where the vehicle counted misses) a subset. Nothing else may explain a recorded estimate.
    for v in config.network.vehicles:
        assert misses_that_explain(config, fast_gain_book, traffic, v, steps) == traffic.stats[
            f"vehicle-{v}"
        ].get("missed", 0), v
    if not any(c.get("missed", 0) for c in traffic.stats.values()):
        np.testing.assert_allclose(deployed.estimates, reference.estimates, rtol=0, atol=1e-9)
    deployed_mse = deployed.mse()[10:, :, 0].mean()
    reference_mse = reference.mse()[10:, :, 0].mean()
    assert deployed_mse < 1.5 * reference_mse
