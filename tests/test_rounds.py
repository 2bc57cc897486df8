"""Rounds within the sample over processes: lockstep equals the simulation, failures, a forged relay."""

from __future__ import annotations

import json
import re
import signal
import threading
import time

import numpy as np
import pytest

from platoon.core.config import load_config
from platoon.core.estimation import information_limit_mse, per_vehicle_filter
from platoon.core.graph import surviving_network
from platoon.core.netdesign import design_network
from platoon.core.simulation import simulate_rounds
from platoon.deploy.security import credentials_path
from platoon.deploy.wire import Keys, NewsItem, RoundMessage, decode, encode
from platoon_logger.mcap_log import read_records
from platoon_logger.report import traffic_result
from tests.checks import recorded_traffic, unlogged
from tests.conftest import FAST_DESIGN, paper_data, write_toml
from tests.launch import (
    client_session,
    platoon_up,
    run_platoon,
    wait_for_file,
    wait_for_plant_step,
    wait_until,
)
from vehicle_agent.step_clock import STEP_WINDOW

pytestmark = pytest.mark.processes


def _config(tmp_path, name: str, rounds, **sections):
    data = paper_data(design=FAST_DESIGN, name=name, **sections)
    data.setdefault("network", {})["rounds"] = rounds
    return write_toml(tmp_path / f"{name}.toml", data)


def _recorded(out, run: str):
    records, recovered = read_records(out / "traffic.mcap")
    assert not recovered
    return recorded_traffic(out, Keys(run), records)


def _assert_equals_the_simulation(config_path, traffic, steps: int) -> None:
    config = load_config(config_path)
    deployed = traffic_result(config, traffic)
    reference = simulate_rounds(config, config.network, steps, config.seed, config.exchanges)
    assert not np.isnan(deployed.estimates).any()
    np.testing.assert_allclose(deployed.estimates, reference.estimates, rtol=0, atol=1e-9)


def _worst_over_centralized(result, vehicles, start: int, end: int | None = None) -> float:
    """The worst of ``vehicles``' position MSE about them over steps ``start`` to ``end`` (by
    default the last), over the centralized filter's."""
    slots = [v - 1 for v in vehicles]
    positions = [3 * s for s in slots]
    steps = slice(start, end)
    squared = (result.truth[0, steps, None, :] - result.estimates[0, steps]) ** 2
    centralized = ((result.truth[0, steps] - result.kalman[0, steps]) ** 2)[:, positions].mean()
    return float(squared[:, slots][:, :, positions].mean(axis=(0, 2)).max() / centralized)


def _round_limit(config, network, rounds: int) -> float:
    """The worst vehicle's ``rounds``-round information limit on ``network``, over the centralized
    filter's."""
    q, r = config.inputs.variance, config.noise_variance
    limit = information_limit_mse(config.model, network, q, r, rounds)[:, 0].max()
    return float(limit / per_vehicle_filter(config.model, q, r).P[0, 0])


@pytest.mark.parametrize(("vehicles", "rounds"), [(4, 2), pytest.param(8, "all", marks=pytest.mark.slow)])
def test_a_lockstep_run_with_rounds_equals_the_simulation(vehicles, rounds, tmp_path):
    sections = {}
    if vehicles != 4:
        links = design_network(vehicles, 2, evaluations=2000).network.links
        sections = {"platoon": {"vehicles": vehicles}, "network": {"links": [list(link) for link in links]}}
    config_path = _config(tmp_path, "rounds", rounds, **sections)
    out, steps = tmp_path / "up", 120
    run_platoon(config_path, out, "--steps", str(steps), "--gains", str(tmp_path / "gains"))
    traffic = _recorded(out, "rounds")
    _assert_equals_the_simulation(config_path, traffic, steps)
    exchanges = load_config(config_path).exchanges
    # Every link carried one message a round, every one of them in the log.
    assert set(traffic.links.values()) == {steps * exchanges}
    assert not any(unlogged(Keys("rounds"), traffic.stats, traffic.topics).values())


@pytest.mark.slow
def test_three_rounds_survive_a_killed_vehicle_and_a_cut_link(tmp_path):
    vehicles, killed, steps = 8, 5, 400
    network = design_network(vehicles, 2, evaluations=2000).network
    cut = next(link for link in network.links if killed not in link)
    links = [list(link) for link in network.links]
    config_path = _config(tmp_path, "fail3", 3, platoon={"vehicles": vehicles}, network={"links": links})
    scenario = tmp_path / "events.toml"
    scenario.write_text(
        f'[[event]]\nstep = 60\naction = "kill"\nvehicle = {killed}\n'
        f'[[event]]\nstep = 120\naction = "link-down"\nlink = {list(cut)}\n'
    )
    out = tmp_path / "up"
    run_platoon(
        config_path,
        out,
        "--steps",
        str(steps),
        "--gains",
        str(tmp_path / "gains"),
        "--scenario",
        str(scenario),
    )
    summary = json.loads((out / "summary.json").read_text())
    outcomes = {role: o["returncode"] for role, o in summary["processes"].items()}
    assert outcomes.pop(f"vehicle-{killed}") == -9 and set(outcomes.values()) == {0}
    # Every survivor went over to the survivors, then to the survivors without the cut link.
    wanted = f"node-{killed}+link-{cut[0]}-{cut[1]}"
    events = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    survivors = [v for v in range(1, vehicles + 1) if v != killed]
    for v in survivors:
        mine = [e["scenario"] for e in events if e["vehicle"] == v]
        assert mine == [f"node-{killed}", wanted], (v, mine)
    assert {e["reason"] for e in events} == {"relayed news over the survivors"}
    # Still tracking: each survivor near the three-round limit of what is left of the network.
    config = load_config(config_path)
    traffic = _recorded(out, "fail3")
    result = traffic_result(config, traffic)
    left = surviving_network(network, {killed}, {cut})
    assert _worst_over_centralized(result, survivors, 200) < 1.5 * _round_limit(config, left, 3)
    assert not any(unlogged(Keys("fail3"), traffic.stats, traffic.topics).values())


def test_a_relay_of_another_vehicles_news_that_is_bent_is_refused(tmp_path):
    """With vehicle 3's credentials, a second process relays vehicle 1's news with its position
    moved (its signature kept) and news of vehicle 1 made up: the receivers refuse both, and
    the lockstep run's estimates stay those of the simulation."""
    config_path = _config(tmp_path, "forge", 2)
    out, steps, keys = tmp_path / "up", 150, Keys("forge")
    forged = []
    lock = threading.Lock()

    def bend(sample) -> None:
        message = decode(keys, str(sample.key_expr), sample.payload.to_bytes())
        theirs = [item for item in getattr(message, "news", ()) if item.vehicle == 1]
        if theirs:
            moved = NewsItem(1, theirs[0].k, theirs[0].y + 3.0, theirs[0].signature)
            made_up = NewsItem(1, message.k, 0.0, bytes(64))
            with lock:
                forged.append(RoundMessage(message.k, message.round, 3, (moved, made_up)))

    arguments = ["--steps", str(steps), "--gains", str(tmp_path / "gains"), "--run", "forge"]
    with platoon_up(config_path, out, *arguments) as up:
        started = wait_for_file(out / "run.json", up, timeout=120)
        rogue = credentials_path(started["secrets"], "vehicle-3")
        with client_session(started["endpoint"], rogue) as session:
            subscriber = session.declare_subscriber(keys.links_to(3), bend)
            sent = 0
            while up.poll() is None:
                with lock:
                    batch, forged[:] = list(forged), []
                for message in batch:
                    for dst in (2, 4):  # vehicle 3's out-neighbours
                        session.put(keys.link(3, dst), encode(message))
                sent += len(batch)
                time.sleep(0.005)  # the next batch of what the subscriber bent
            subscriber.undeclare()
        _, stderr = up.communicate(timeout=60)
    assert up.returncode == 0, stderr
    assert sent > 50
    traffic = _recorded(out, "forge")
    for receiver in (2, 4):
        assert traffic.stats[f"vehicle-{receiver}"].get("rejected:forged", 0) > 0
    _assert_equals_the_simulation(config_path, traffic, steps)


@pytest.mark.slow
def test_rounds_track_through_lost_and_delayed_packets(tmp_path):
    """Two rounds on the paper's platoon, link 1 -> 2 losing 20% and 3 -> 4 delayed 30 ms (in
    lockstep: every round waits for its messages or their gaps): the run ends, every dropped
    message is counted and its gap logged, and each vehicle tracks near the two-round limit."""
    faults = {
        "loss": [{"link": [1, 2], "p": 0.2}],
        "delay": [{"link": [3, 4], "ms": 30.0}],
    }
    config_path = _config(tmp_path, "lossy", 2, faults=faults)
    out, steps = tmp_path / "up", 400
    run_platoon(config_path, out, "--steps", str(steps), "--gains", str(tmp_path / "gains"))
    traffic = _recorded(out, "lossy")
    summary = json.loads((out / "summary.json").read_text())
    deployment = summary["scenarios"][0]["deployment"]
    dropped = deployment["links"]["1->2"]["dropped"]
    assert 0.1 * 2 * steps < dropped < 0.3 * 2 * steps  # of its 2 messages a step
    assert {o["returncode"] for o in summary["processes"].values()} == {0}
    config = load_config(config_path)
    result = traffic_result(config, traffic)
    assert _worst_over_centralized(result, config.network.vehicles, 100) < 1.5 * _round_limit(
        config, config.network, 2
    )
    assert not any(unlogged(Keys("lossy"), traffic.stats, traffic.topics).values())


def _run_to_a_rejoin(tmp_path, name: str, events, rejoined: str, after: int, *arguments: str):
    """Run ``name`` (two rounds) with ``events`` (step, action) on vehicle 3 until its log matches
    ``rejoined`` (its group: the step), then ``after`` steps more, and stop it with Ctrl-C.
    Returns ``(config_path, step, summary, traffic)``."""
    config_path = _config(tmp_path, name, 2)
    scenario = tmp_path / "events.toml"
    scenario.write_text(
        "".join(f'[[event]]\nstep = {step}\naction = "{action}"\nvehicle = 3\n' for step, action in events)
    )
    out, log = tmp_path / "up", tmp_path / "up" / "logs" / "vehicle-3.log"
    arguments = (
        "--steps",
        "1000000",
        "--gains",
        str(tmp_path / "gains"),
        "--scenario",
        str(scenario),
        *arguments,
    )
    with platoon_up(config_path, out, *arguments) as up:

        def found() -> re.Match | None:
            return re.search(rejoined, log.read_text()) if log.is_file() else None

        wait_until(found, up, 300, f"vehicle 3 logging {rejoined!r}")
        step = int(found().group(1))
        wait_for_plant_step(out, step + after, up, timeout=300)
        up.send_signal(signal.SIGINT)
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 0, stderr
    return config_path, step, json.loads((out / "summary.json").read_text()), _recorded(out, name)


def _all_back_near_the_limit(config_path, summary, traffic, start: int, end: int) -> None:
    """Vehicles 1, 2 and 4 ended on the whole platoon, and over ``start..end`` every vehicle is
    near the two-round limit."""
    events = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    for v in (1, 2, 4):
        assert [e["scenario"] for e in events if e["vehicle"] == v][-1] == "nominal", (v, events)
    config = load_config(config_path)
    worst = _worst_over_centralized(traffic_result(config, traffic), config.network.vehicles, start, end)
    assert worst < 1.5 * _round_limit(config, config.network, 2)


@pytest.mark.slow
def test_with_two_rounds_a_restarted_vehicle_rejoins_and_tracks(tmp_path):
    """Rounds = 2 on the paper's platoon: vehicle 3 is killed and started again; the new process
    rejoins from what it hears, everyone goes back to the whole platoon, and 600 steps after the
    rejoin every vehicle is near the two-round limit (the centralized filter, on this network)."""
    events = ((50, "kill"), (100, "restart"))
    config_path, rejoined_at, summary, traffic = _run_to_a_rejoin(
        tmp_path, "rejoin2", events, r"joined at step (\d+)", 600
    )
    assert summary["processes"]["vehicle-3#1"]["returncode"] == -9
    assert traffic.stats["vehicle-3"].get("rejoined") == 1
    _all_back_near_the_limit(config_path, summary, traffic, rejoined_at + 100, rejoined_at + 600)
    # Everything sent is in the log; vehicle 3's first process sent more than its counters say
    # (they are the second's).
    unrecorded = unlogged(Keys("rejoin2"), traffic.stats, traffic.topics)
    assert unrecorded.pop("vehicle-3") < 0 and not any(unrecorded.values()), unrecorded


@pytest.mark.slow
def test_with_two_rounds_a_vehicle_left_behind_rejoins_where_its_measurements_are(tmp_path):
    """Rounds = 2 in real time: vehicle 3 hangs (SIGSTOP) for 10 s, longer than the step window,
    and the router closes its session meanwhile. Thawed, it hears measurements far ahead of its
    last step: it rejoins there knowing nothing (its relay filters start again), the others take
    it back, and 300 steps on every vehicle is near the two-round limit."""
    events = ((100, "stop"), (200, "cont"))
    config_path, rejoined_at, summary, traffic = _run_to_a_rejoin(
        tmp_path, "behind2", events, r"left behind, its measurements at (\d+)", 300, "--pace", "realtime"
    )
    assert rejoined_at > 100 + STEP_WINDOW
    assert traffic.stats["vehicle-3"]["left behind"] == 1
    _all_back_near_the_limit(config_path, summary, traffic, rejoined_at + 100, rejoined_at + 300)
