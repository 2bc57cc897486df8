"""Failures of a running platoon: real SIGKILL/SIGSTOP, cut links, packet loss and a rejoin.

After a switch the deployed error dynamics are those of the offline simulation of the same
scenario, driven by the same noise (same plant seed), so the deployed estimates converge to the
offline ones: the tests check that convergence, not just "it keeps running".
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import zenoh

from platoon.core.config import dump_toml, load_config
from platoon.core.gainbook import load_vehicle_gains, read_design
from platoon.core.plant import planned_formation
from platoon.core.simulation import simulate
from platoon.deploy.launcher import free_loopback_port
from platoon.deploy.scenario import load_scenario
from platoon.deploy.transport import LivelinessWatch
from platoon.deploy.wire import Fault, Keys, LinkMessage, Measurement, Stop, decode, encode
from platoon_logger.mcap_log import read_records
from platoon_logger.report import traffic_result
from tests.checks import recorded_traffic, unlogged
from tests.conftest import REPO, paper_data, simulated_reference, write_toml
from tests.launch import (
    client_session,
    ctrl_c_once_opening,
    loopback_router,
    platoon_up,
    run_platoon,
    sigterm_on_a_zenoh_thread,
    started,
    wait_for_file,
    wait_for_line,
    wait_for_more_steps,
    wait_for_plant_step,
)
from vehicle_agent.agent import STEP_WINDOW
from vehicle_agent.gain_selection import design_local_observer
from vehicle_agent.link_health import SWITCH_DELAY

pytestmark = pytest.mark.processes

ALL = (1, 2, 3, 4)  # the vehicles of the fast config


def _run(config_path, gains, out, steps, *arguments):
    run_platoon(config_path, out, "--steps", str(steps), "--gains", str(gains), "--run", "f", *arguments)
    return _recorded(out)


def _recorded(out):
    """Run ``f``'s traffic, read back from its MCAP file, and its summary."""
    records, recovered = read_records(out / "traffic.mcap")
    assert not recovered
    summary = json.loads((out / "summary.json").read_text())
    return recorded_traffic(out, Keys("f"), records), summary


def _offline(config, gains, scenario, steps):
    vehicles = None
    observers = {}
    for v in config.network.vehicles:
        book = load_vehicle_gains(gains, v, config.model)
        if scenario in book:
            observers[v] = book[scenario]
            vehicles = book[scenario].vehicles
    return vehicles, simulate(config, observers, steps, config.seed)


def _final_gap(traffic, vehicle, vehicles, offline, last):
    """Largest difference between the deployed and offline estimates over the last steps."""
    slot = vehicles.index(vehicle)
    gaps = []
    for k in range(last - 20, last + 1):
        estimated, xhat = traffic.estimates[vehicle][k]
        assert estimated == vehicles, (k, estimated)
        gaps.append(np.abs(xhat - offline.estimates[0, k, slot]).max())
    return max(gaps)


def _scenario(tmp_path, *events: dict):
    lines = []
    for event in events:
        lines.append("[[event]]")
        lines.extend(dump_toml(event).strip().splitlines())
    path = tmp_path / "scenario.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _unlogged(traffic, vehicle) -> int:
    """How many of the messages vehicle ``vehicle`` says it sent the log lacks."""
    return unlogged(Keys("f"), traffic.stats, traffic.topics)[f"vehicle-{vehicle}"]


def _survivors_logged_everything(traffic, survivors):
    for v in survivors:
        assert _unlogged(traffic, v) == 0, v


@pytest.mark.parametrize("kill_at", [51, 68, 121])  # early, mid-transient, steady state
def test_killing_vehicle_3_at_three_steps(kill_at, fast_config_path, fast_gain_book, tmp_path):
    steps = 500
    scenario = _scenario(tmp_path, {"step": kill_at, "action": "kill", "vehicle": 3})
    traffic, summary = _run(
        fast_config_path, fast_gain_book, tmp_path / "run", steps, "--scenario", str(scenario)
    )
    outcomes = summary["processes"]
    assert outcomes["vehicle-3"]["returncode"] == -9
    assert all(o["returncode"] == 0 for role, o in outcomes.items() if role != "vehicle-3")
    assert summary["scenarios"][0]["deployment"]["counters_missing"] == ["vehicle-3"]  # killed: none sent
    # The summary is per topology run: nominal until the survivors switch, node-3 after it.
    entry = summary["scenarios"][0]
    nominal, node_3 = entry["phases"]
    assert entry["scenario"] == "nominal -> node-3" and entry["rho"] is None and entry["paper_rho"] is None
    assert (nominal["scenario"], nominal["first_step"], nominal["vehicles"]) == ("nominal", 1, [1, 2, 3, 4])
    assert (node_3["scenario"], node_3["last_step"], node_3["vehicles"]) == ("node-3", steps, [1, 2, 4])
    assert nominal["last_step"] + 1 == node_3["first_step"] > kill_at and node_3["paper_rho"] == 0.79
    design = {r["id"]: r["rho"] for r in read_design(fast_gain_book)["scenarios"]}
    assert (nominal["rho"], node_3["rho"]) == (design["nominal"], design["node-3"])
    assert set(node_3["ratio"]) == {"1", "2", "4"} and all(r["p"] < 2.0 for r in node_3["ratio"].values())
    switches = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    assert sorted(e["vehicle"] for e in switches) == [1, 2, 4]
    assert {e["scenario"] for e in switches} == {"node-3"}
    # Each survivor sees the token vanish on its own: a kill mid-step may split them by one sample.
    assert max(e["k"] for e in switches) - min(e["k"] for e in switches) <= 1
    assert switches[0]["k"] >= kill_at
    config = load_config(fast_config_path)
    vehicles, offline = _offline(config, fast_gain_book, "node-3", steps)
    assert vehicles == (1, 2, 4)
    for v in vehicles:
        assert _final_gap(traffic, v, vehicles, offline, steps) < 0.05
    _survivors_logged_everything(traffic, vehicles)


def test_a_cut_link_is_noticed_and_everyone_switches(fast_config_path, fast_gain_book, tmp_path):
    steps = 500
    scenario = _scenario(tmp_path, {"step": 50, "action": "link-down", "link": [1, 3]})
    traffic, summary = _run(
        fast_config_path, fast_gain_book, tmp_path / "run", steps, "--scenario", str(scenario)
    )
    silence = load_config(fast_config_path).faults.silence_steps
    switches = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    assert sorted(e["vehicle"] for e in switches) == [1, 2, 3, 4]
    assert {(e["k"], e["scenario"]) for e in switches} == {(50 + silence + 1, "link-1-3")}
    config = load_config(fast_config_path)
    vehicles, offline = _offline(config, fast_gain_book, "link-1-3", steps)
    for v in vehicles:
        assert _final_gap(traffic, v, vehicles, offline, steps) < 0.05
    link = summary["scenarios"][0]["deployment"]["links"]["1->3"]
    assert link["delivered"] == 49 and link["dropped"] == steps - 49


def test_a_restored_link_brings_back_the_nominal_gains(fast_config_path, fast_gain_book, tmp_path):
    scenario = _scenario(
        tmp_path,
        {"step": 50, "action": "link-down", "link": [2, 3]},
        {"step": 150, "action": "link-up", "link": [2, 3]},
    )
    _, summary = _run(fast_config_path, fast_gain_book, tmp_path / "run", 300, "--scenario", str(scenario))
    switches = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    assert [e["scenario"] for e in switches if e["vehicle"] == 1] == ["link-2-3", "nominal"]
    # The receiver no longer waits for a link it declared down, so the restored link's first
    # messages may come after their step: they must still count, or recovery drags on (or never
    # comes) on a loaded machine. The link is back after messages of `silence` consecutive steps
    # from step 150, the last possibly a step late; one more step of slack.
    silence = load_config(fast_config_path).faults.silence_steps
    back = max(e["k"] for e in switches if e["scenario"] == "nominal")
    assert back <= 150 + silence + SWITCH_DELAY + 3


def test_every_link_late_for_two_seconds_then_on_time_again(fast_config_path, fast_gain_book, tmp_path):
    """A radio fade in real time: every link 150 ms late (the deadline is 50 ms) for 20 steps.

    Every receiver declares its in-links down, the platoon splits into vehicles alone on their
    stopgaps, and once the messages are on time again every in-link comes back and every vehicle
    returns to the nominal gains, and tracks as designed again. A receiver judges lateness by its
    own clock: one that runs late on a loaded machine may take its links for down, or back, a
    step after the others, so the platoon can pass through a scenario in between, never one with
    a link that was not late.
    """
    config = load_config(fast_config_path)
    fade = [
        {"step": step, "action": "delay", "link": list(link), "ms": ms}
        for step, ms in ((100, 150), (120, 0))
        for link in config.links
    ]
    steps = 400
    traffic, summary = _run(
        fast_config_path, fast_gain_book, tmp_path / "run", steps,
        "--pace", "realtime", "--scenario", str(_scenario(tmp_path, *fade)),
    )  # fmt: skip
    deployment = summary["scenarios"][0]["deployment"]
    switches = [e for e in deployment["events"] if e["reason"] != "announce"]
    everything = {tuple(link) for link in config.links}
    alone = set()
    for v in ALL:
        mine = [e for e in switches if e["vehicle"] == v]
        downs = [{tuple(link) for link in e["down"]} for e in mine]
        assert not any(e["dead"] for e in mine)
        # Links fail one receiver at a time up to all of them, then come back to none.
        worst = downs.index(everything)
        assert all(a < b for a, b in pairwise(downs[: worst + 1])), downs
        assert all(a > b for a, b in pairwise(downs[worst:])) and downs[-1] == set(), downs
        alone.add((v, mine[worst]["reason"]))
    assert alone == {(v, "old gains over the survivors, no gain exists") for v in ALL}
    back = [e for e in switches if e["scenario"] == "nominal"]
    assert sorted(e["vehicle"] for e in back) == list(ALL)
    silence = config.faults.silence_steps
    assert max(e["k"] for e in back) <= 120 + silence + SWITCH_DELAY + 3
    last = summary["scenarios"][0]["phases"][-1]
    assert last["scenario"] == "nominal"
    predicted = {r["id"]: r["mse_ratio"]["p"] for r in read_design(fast_gain_book)["scenarios"]}["nominal"]
    assert all(ratio["p"] < 1.5 * predicted for ratio in last["ratio"].values())
    _survivors_logged_everything(traffic, ALL)


def test_every_vehicle_frozen_past_the_lease_comes_back(fast_config_path, fast_gain_book, tmp_path):
    """A host's vehicles all hang for 1.5 s in real time (SIGSTOP), three times the session lease.

    The router closes their sessions, so on SIGCONT each takes the others for dead and then sees
    them back; the platoon must return to the nominal gains and track as designed, and the log
    must hold every message the plant sent meanwhile and all the vehicles sent but what died
    with their sessions.
    """
    frozen, thawed, steps = 100, 115, 400
    events = [
        {"step": step, "action": action, "vehicle": v}
        for step, action in ((frozen, "stop"), (thawed, "cont"))
        for v in ALL
    ]
    traffic, summary = _run(
        fast_config_path, fast_gain_book, tmp_path / "run", steps,
        "--pace", "realtime", "--scenario", str(_scenario(tmp_path, *events)),
    )  # fmt: skip
    keys = Keys("f")
    assert traffic.topics[keys.truth] == steps + 1
    assert all(traffic.topics[keys.meas(v)] == steps for v in ALL)
    # The router closes a frozen vehicle's session after the lease, and until the thawed vehicle
    # has noticed, what it puts dies with that session: at most the steps whose inputs reached it
    # before the router gave up, a lease's worth, each an estimate and a message per out-link
    # (a loaded CI machine lost 5 of vehicle 2's, one step's worth and more). The rest is logged.
    config = load_config(fast_config_path)
    lease_steps = math.ceil(config.zenoh.lease_ms / 1000 / config.platoon.T)
    for v in ALL:
        assert 0 <= _unlogged(traffic, v) <= lease_steps * (1 + len(config.network.out_neighbors(v))), v
        assert traffic.stats[f"vehicle-{v}"]["sessions lost"] == 1  # and its log says so
    assert summary["scenarios"][0]["phases"][-1]["scenario"] == "nominal"
    # Long after the thaw the estimates are as good as those of a run that never froze.
    _, reference = simulated_reference(fast_config_path, fast_gain_book, steps)  # the plant's seed
    deployed = traffic_result(config, traffic)
    after = slice(thawed + 100, steps + 1)
    assert deployed.mse()[after, :, 0].mean() < 1.5 * reference.mse()[after, :, 0].mean()


def test_twenty_percent_loss_on_every_link(fast_config_path, fast_gain_book, tmp_path):
    steps = 400
    config = load_config(fast_config_path)
    losses = [argument for s, d in config.links for argument in ("--loss", f"{s}:{d}:0.2")]
    _, summary = _run(fast_config_path, fast_gain_book, tmp_path / "lossy", steps, *losses)
    links = summary["scenarios"][0]["deployment"]["links"]
    dropped = sum(link["dropped"] for link in links.values())
    total = sum(link["dropped"] + link["delivered"] for link in links.values())
    assert total == steps * len(config.links)
    assert 0.17 < dropped / total < 0.23
    for link in links.values():
        assert link["missed_by_receiver"] == link["dropped"]
    assert not [e for e in summary["scenarios"][0]["deployment"]["events"]]  # loss is not a cut
    _, reference = _offline(config, fast_gain_book, "nominal", steps)
    lossy = np.mean([m["p"] for m in summary["scenarios"][0]["mse"].values()])
    clean = reference.mse()[100:, :, 0].mean()
    assert clean < lossy < 2.0 * clean  # degraded, and still tracking


def test_a_hung_vehicle_is_dropped_after_the_lease(fast_config_path, fast_gain_book, tmp_path):
    steps = 500
    scenario = _scenario(tmp_path, {"step": 60, "action": "stop", "vehicle": 2})
    traffic, summary = _run(
        fast_config_path, fast_gain_book, tmp_path / "run", steps, "--scenario", str(scenario)
    )
    switches = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    assert sorted(e["vehicle"] for e in switches) == [1, 3, 4]
    assert {e["scenario"] for e in switches} == {"node-2"}
    assert summary["scenarios"][0]["steps"] == steps  # the platoon went on to the end
    vehicles, offline = _offline(load_config(fast_config_path), fast_gain_book, "node-2", steps)
    for v in vehicles:
        assert _final_gap(traffic, v, vehicles, offline, steps) < 0.05
    _survivors_logged_everything(traffic, vehicles)


@pytest.mark.slow
def test_a_restarted_vehicle_rejoins(fast_config_path, fast_gain_book, tmp_path):
    scenario = _scenario(
        tmp_path,
        {"step": 50, "action": "kill", "vehicle": 3},
        {"step": 100, "action": "restart", "vehicle": 3},
    )
    out = tmp_path / "run"
    arguments = ("--steps", "1000000", "--run", "f", "--scenario", str(scenario))
    with platoon_up(fast_config_path, out, *arguments, "--gains", str(fast_gain_book)) as up:
        # However long the new process takes to start: the test follows its rejoin, then 500 steps.
        log = out / "logs" / "vehicle-3.log"
        wait_for_line(log, "joined at step", up, timeout=300)
        rejoined_at = int(re.search(r"joined at step (\d+)", log.read_text()).group(1))
        last = rejoined_at + 500
        wait_for_plant_step(out, last + 1, up, timeout=300)  # in lockstep: every estimate of `last` made
        up.send_signal(signal.SIGINT)
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 0, stderr
    traffic, summary = _recorded(out)
    assert summary["processes"]["vehicle-3#1"]["returncode"] == -9
    assert summary["processes"]["vehicle-3"]["returncode"] == 0
    assert traffic.stats["vehicle-3"].get("rejoined") == 1
    assert summary["scenarios"][0]["deployment"]["counters_missing"] == []  # the new vehicle-3 sent its own
    by_vehicle = {}
    for e in summary["scenarios"][0]["deployment"]["events"]:
        by_vehicle.setdefault(e["vehicle"], []).append(e["scenario"])
    assert by_vehicle[1] == ["node-3", "nominal"]
    config = load_config(fast_config_path)
    vehicles, offline = _offline(config, fast_gain_book, "nominal", last)
    for v in vehicles:
        assert _final_gap(traffic, v, vehicles, offline, last) < 0.05


def _open_config(tmp_path: Path) -> Path:
    """The fast config, open (no credentials), with a step timeout longer than any test waits."""
    data = paper_data(
        design={"method": "h2"}, name="fast", security={"mode": "open"}, deployment={"step_timeout": 600.0}
    )
    return write_toml(tmp_path / "open.toml", data)


def _once_heard(received: list, timeout: float = 10) -> list:
    """``received``, which a subscriber's callback fills, once it holds something or after ``timeout`` s."""
    ends = time.monotonic() + timeout
    while not received and time.monotonic() < ends:
        time.sleep(0.01)
    return received


class LoneVehicle:
    """Vehicle 3's real process on a real router, with the test as its plant and its neighbours.

    The run is open (no credentials) and its step timeout is longer than any test waits, so
    a step that waits for what will not come shows as a test that times out.
    """

    vehicle = 3

    def __init__(self, gains: Path, tmp_path: Path, run: str) -> None:
        self.config_path = _open_config(tmp_path)
        self.config, self.keys, self.gains = load_config(self.config_path), Keys(run), gains
        self.prior = planned_formation(self.config)
        self.heard: dict[str, list] = defaultdict(list)  # key -> the messages the vehicle sent on it

    @contextmanager
    def running(
        self, roles: tuple[str, ...] = ("plant", "vehicle-1", "vehicle-2", "vehicle-4")
    ) -> Iterator[LoneVehicle]:
        """The vehicle's process, and the test's tokens of ``roles`` (the plant's first)."""
        keys = self.keys
        with loopback_router() as endpoint, client_session(endpoint) as self.session:
            everything = self.session.declare_subscriber(keys.everything, self._on_sample)
            self._tokens = [self.session.liveliness().declare_token(keys.alive(role)) for role in roles]
            with started(self.command(endpoint)) as self.process:
                assert LivelinessWatch(self.session, keys).wait_for({f"vehicle-{self.vehicle}"}, timeout=60)
                yield self
            everything.undeclare()

    def command(self, endpoint: str) -> list[str]:
        """The vehicle's command line, its router at ``endpoint``, logging its start's phases (DEBUG)."""
        vehicle = ("--id", str(self.vehicle), "--gains", str(self.gains), "--log-level", "DEBUG")
        run = ("--config", str(self.config_path), "--run", self.keys.run, "--connect", endpoint)
        return [sys.executable, "-m", "vehicle_agent", *run, *vehicle]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        self.heard[key].append(decode(self.keys, key, sample.payload.to_bytes()))

    def _position(self, v: int) -> float:
        return float(self.prior[3 * self.config.network.vehicles.index(v)])

    def measure(self, k: int) -> None:
        """The plant's measurement of step ``k``."""
        y = self._position(self.vehicle)
        self.session.put(self.keys.meas(self.vehicle), encode(Measurement(k, k * self.config.platoon.T, y)))

    def neighbours_send(self, k: int, only: tuple[int, ...] | None = None) -> None:
        """Every in-neighbour's message of step ``k`` (or those of ``only``)."""
        for j in self.config.network.in_neighbors(self.vehicle):
            if j != self.vehicle and (only is None or j in only):
                message = LinkMessage(k, j, self._position(j), self.prior, self.config.network.vehicles)
                self.session.put(self.keys.link(j, self.vehicle), encode(message))

    @property
    def estimated(self) -> list[int]:
        """The steps of the estimates it published."""
        return [e.k for e in self.heard[self.keys.est(self.vehicle)]]

    def wait_for_estimates(self, count: int, timeout: float = 60) -> None:
        ends = time.monotonic() + timeout
        while len(self.estimated) < count:
            assert self.process.poll() is None, f"vehicle {self.vehicle} ended at {count} estimates"
            assert time.monotonic() < ends, (
                f"{len(self.estimated)} estimates, not {count}, within {timeout} s"
            )
            time.sleep(0.01)

    def stop(self, k: int) -> dict[str, int]:
        """The plant's stop after step ``k``; its counters once it has ended."""
        self.session.put(self.keys.stop, encode(Stop(k)))
        self._tokens[0].undeclare()  # the plant has gone: the vehicle ends
        _, self.stderr = self.process.communicate(timeout=60)
        assert self.process.returncode == 0, self.stderr
        # Its last message, which this session's callback may take after the process has ended.
        (stats,) = _once_heard(self.heard[self.keys.stats(f"vehicle-{self.vehicle}")])
        return stats.counts


def test_a_vehicle_is_ready_once_it_has_seen_every_vehicle_alive(fast_gain_book, tmp_path):
    """Its readiness token, which the plant starts on (next test), waits for the whole fleet."""
    lone = LoneVehicle(fast_gain_book, tmp_path, "ready")
    with lone.running(roles=("plant", "vehicle-1", "vehicle-2")):  # vehicle 4 not seen yet
        ready = LivelinessWatch(lone.session, lone.keys, lone.keys.all_ready)
        assert not ready.wait_for({"vehicle-3"}, timeout=2.0)
        vehicle_4 = lone.session.liveliness().declare_token(lone.keys.alive("vehicle-4"))
        assert ready.wait_for({"vehicle-3"}, timeout=30)
        ready.undeclare()
        lone.stop(0)
        vehicle_4.undeclare()
    # Where a start's time went, for `platoon -v up`: each phase once, in order.
    phases = ["session open in", "the plant is alive", "alive, after", "ready"]
    said = [phase for line in lone.stderr.splitlines() for phase in phases if f"DEBUG {phase}" in line]
    assert said == phases, lone.stderr


def test_a_vehicle_waiting_for_the_plant_ends_on_a_sigterm_that_one_of_zenohs_threads_takes(
    fast_gain_book, tmp_path
):
    """It waits up to ``startup_timeout`` (30 s) for the plant; a signal must end that wait.

    The kernel may hand the signal to one of Zenoh's threads, and then only the
    main thread's own wake-up runs Python's handler: it used to be acted on once
    the wait was over, 30 s on.
    """
    lone = LoneVehicle(fast_gain_book, tmp_path, "early")
    assert lone.config.deployment.startup_timeout >= 30
    with loopback_router() as endpoint, started(lone.command(endpoint)) as vehicle:  # and no plant
        sigterm_on_a_zenoh_thread(vehicle.pid)
        _, stderr = vehicle.communicate(timeout=10)
    assert vehicle.returncode == 0, stderr


@pytest.mark.parametrize("process", ["vehicle", "plant", "logger"])
def test_a_process_whose_router_is_not_there_ends_at_once_on_a_sigterm(process, fast_gain_book, tmp_path):
    """It retries its router up to ``startup_timeout`` (30 s), inside ``zenoh.open``, which holds up
    Python's signal handler: a stop (``podman compose down``, Ctrl-C) used to wait that out."""
    lone = LoneVehicle(fast_gain_book, tmp_path, "unrouted")
    assert lone.config.deployment.startup_timeout >= 30
    nobody = f"tcp/127.0.0.1:{free_loopback_port()}"
    run = ("--config", str(lone.config_path), "--run", lone.keys.run, "--connect", nobody)
    mcap = tmp_path / "traffic.mcap"
    commands = {
        "vehicle": lone.command(nobody),
        "plant": [sys.executable, "-m", "plant_sim", *run],
        "logger": [sys.executable, "-m", "platoon_logger", *run, "--mcap", str(mcap)],
    }
    with started(commands[process]) as stopped:
        sigterm_on_a_zenoh_thread(stopped.pid)  # it has them once it is opening its session
        _, stderr = stopped.communicate(timeout=10)
    assert stopped.returncode == 0, stderr
    assert f"stopped before a session with the router at {nobody} opened" in stderr
    assert not mcap.exists()  # nor did the logger begin a log


def _as_at_a_terminal() -> None:
    """SIGINT as a terminal's foreground process has it: a shell's background job (CI's, say)
    ignores it, and then Python installs no handler that turns it into ``KeyboardInterrupt``."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_ends_a_session_open_whose_router_is_not_there_at_once():
    """``platoon fault`` and ``replay --zenoh`` have no stop of their own: Ctrl-C waited out the
    connect timeout inside ``zenoh.open``. An open that would retry for 30 s ends at once, and
    the command line says so in one line, with status 130."""
    nobody = f"tcp/127.0.0.1:{free_loopback_port()}"
    script = (
        "import sys\n"
        "from platoon.deploy.process_args import exit_before_open\n"
        "from platoon.deploy.transport import StoppedBeforeOpen, open_session, zenoh_config\n"
        f"config = zenoh_config('client', 500, connect=[{nobody!r}], connect_timeout_ms=30_000)\n"
        "try:\n"
        f"    open_session(config, [{nobody!r}])\n"
        "except StoppedBeforeOpen as stopped:\n"
        "    print(stopped, file=sys.stderr)\n"
        "    exit_before_open(3)\n"
    )
    with started([sys.executable, "-c", script], preexec_fn=_as_at_a_terminal) as opening:
        ctrl_c_once_opening(opening.pid)
        _, stderr = opening.communicate(timeout=10)
    assert opening.returncode == 3, stderr
    assert f"interrupted before a session with the router at {nobody} opened" in stderr
    fault = [sys.executable, "-m", "platoon.cli", "fault", "link-down", "1", "3", "--run", "x"]
    with started([*fault, "--connect", nobody], preexec_fn=_as_at_a_terminal) as command:
        ctrl_c_once_opening(command.pid)
        _, stderr = command.communicate(timeout=10)
    assert command.returncode == 130 and stderr.strip() == "platoon: interrupted"


def test_the_plant_starts_once_every_vehicle_is_ready_not_only_alive(tmp_path):
    """The start-up race of a run over several hosts: the plant saw every vehicle's token, but
    vehicle 1 had not yet seen vehicle 3's, ran step 1 as if vehicle 3 had failed, and vehicle 3
    refused its messages. The test plays the logger and the vehicles around a real plant."""
    config_path, keys = _open_config(tmp_path), Keys("start")
    fleet = [f"vehicle-{v}" for v in ALL]
    with loopback_router() as endpoint, client_session(endpoint) as session:
        measured = []
        subscriber = session.declare_subscriber(keys.meas(1), measured.append)
        tokens = [session.liveliness().declare_token(keys.alive(role)) for role in ("logger", *fleet)]
        tokens += [session.liveliness().declare_token(keys.ready(role)) for role in fleet[:-1]]
        command = [sys.executable, "-m", "plant_sim", "--config", str(config_path), "--run", keys.run]
        command += ["--connect", endpoint, "--pace", "realtime", "--steps", "3"]
        with started(command) as plant:
            time.sleep(3.0)  # it sees every token in a fraction of that
            assert measured == [] and plant.poll() is None  # vehicle 4 is alive, not ready
            tokens.append(session.liveliness().declare_token(keys.ready(fleet[-1])))
            _, stderr = plant.communicate(timeout=60)
        assert plant.returncode == 0, stderr
        assert [decode(keys, str(s.key_expr), s.payload.to_bytes()).k for s in measured] == [1, 2, 3]
        assert "starting without" not in stderr
        for token in tokens:
            token.undeclare()
        subscriber.undeclare()


def test_a_vehicle_the_others_do_not_know_yet_neither_waits_behind_nor_judges_links(fast_gain_book, tmp_path):
    """A rejoining vehicle whose first measurements come before the others have seen its token.

    Under load a restarted vehicle's subscriptions can be in force steps before its token reaches
    the others: the plant, not knowing it, races on in lockstep, and its neighbours send it
    nothing. Here the test plays the plant and vehicles 1, 2 and 4: it sends vehicle 3's
    measurements of steps ``first..join`` at once and the neighbours' messages only for
    ``join``. Vehicle 3 must not wait on the steps left behind, nor take the silence for links
    down (it did both: the platoon stood still for 20 s, then split).
    """
    lone = LoneVehicle(fast_gain_book, tmp_path, "join")
    first = 287
    join = first + 3 * lone.config.faults.silence_steps  # silent long enough to take three links down
    with lone.running():
        for k in range(first, join + 1):  # the plant that does not know vehicle 3 yet
            lone.measure(k)
        lone.wait_for_estimates(join - first)
        lone.neighbours_send(join)  # neighbours that saw its token at step `join`
        lone.wait_for_estimates(join - first + 1)
        counts = lone.stop(join)
    assert lone.estimated == list(range(first, join + 1))
    assert lone.heard[lone.keys.announcement(lone.vehicle)] == []  # no link announced down
    assert lone.heard[lone.keys.topology(lone.vehicle)] == []  # no switch
    assert counts["rejoined"] == 1 and counts["missed"] == 3 * (join - first)


def test_a_burst_of_held_back_steps_waits_only_for_the_neighbours_that_will_send_and_judges_no_link(
    fast_gain_book, tmp_path
):
    """The heal of a partition: the steps held back on the cut host come at once. Vehicle 3's
    neighbour across the cut (1 and 4) went past them counting it dead; its neighbour on its own
    host (2) catches up beside it. Vehicle 3 must wait for 2 on each held-back step but not for
    1 and 4, whose later message is in (it waited out their step timeout on each step), and must
    not take their silence about steps long gone for links down (it took 1 -> 3 and 4 -> 3 down
    for a second, and the run's phases had a spurious link failure)."""
    lone = LoneVehicle(fast_gain_book, tmp_path, "burst")
    silence = lone.config.faults.silence_steps
    heal = 4 + 3 * silence  # the held-back steps are 4 .. heal - 1
    with lone.running():
        for k in (1, 2, 3):
            lone.neighbours_send(k)
            lone.measure(k)
            lone.wait_for_estimates(k)
        lone.neighbours_send(heal, only=(1, 4))  # across the healed cut, at the platoon's step
        for k in range(4, heal + 1):
            lone.measure(k)
        for k in range(4, heal + 1):
            lone.neighbours_send(k, only=(2,))  # on its host, catching up too
        lone.wait_for_estimates(heal)
        counts = lone.stop(heal)
    assert lone.estimated == list(range(1, heal + 1))
    assert lone.heard[lone.keys.announcement(lone.vehicle)] == []  # no link announced down
    assert lone.heard[lone.keys.topology(lone.vehicle)] == []  # no switch
    assert counts["missed:1"] == counts["missed:4"] == heal - 4 and "missed:2" not in counts


def test_a_vehicle_left_far_behind_rejoins_where_its_measurements_are(fast_gain_book, tmp_path):
    """A vehicle whose measurements resume more than STEP_WINDOW steps on (a cut held them back and
    they were lost) rejoins there, as a restarted one would; before, it refused every one of them
    as too far ahead, for the rest of the run. A lone far-ahead one is still refused."""
    lone = LoneVehicle(fast_gain_book, tmp_path, "behind")
    silence = lone.config.faults.silence_steps
    ahead = 3 + STEP_WINDOW + 100
    with lone.running():
        for k in (1, 2, 3):  # running with its neighbours
            lone.neighbours_send(k)
            lone.measure(k)
            lone.wait_for_estimates(k)
        lone.measure(ahead + 50)  # one message far ahead: refused, no jump
        for k in range(ahead, ahead + silence):
            lone.measure(k)
        rejoin = ahead + silence - 1  # the step the run of far-ahead measurements made it take
        lone.measure(rejoin + 1)  # unknown to the others, it goes on without them to the next step
        lone.wait_for_estimates(4)
        lone.neighbours_send(rejoin + 1)  # (sent earlier, they could beat the measurements: refused)
        lone.wait_for_estimates(5)
        counts = lone.stop(rejoin + 1)
    assert lone.estimated == [1, 2, 3, rejoin, rejoin + 1]
    assert counts["left behind"] == 1 and counts["rejoined"] == 1
    assert counts["rejected:ahead"] == 1 + silence - 1  # the lone one, and all of the run but its last


def test_a_double_failure_is_designed_on_demand(fast_config_path, fast_gain_book, tmp_path):
    """Vehicles 1 and 2 killed: the survivors design the gains the book lacks, and run them.

    The run goes on until the design is in force and 200 steps past it (the deployment must
    converge to an offline run of the designed gains), however long the design takes on a busy
    machine; then it is stopped as a user would, with Ctrl-C.
    """
    scenario = _scenario(
        tmp_path, {"step": 40, "action": "kill", "vehicle": 1}, {"step": 80, "action": "kill", "vehicle": 2}
    )
    out, keys = tmp_path / "run", Keys("f")
    arguments = [
        "--steps",
        "1000000",
        "--gains",
        str(fast_gain_book),
        "--run",
        "f",
        "--scenario",
        str(scenario),
    ]
    with platoon_up(fast_config_path, out, *arguments) as up:
        for v in (3, 4):
            wait_for_line(out / "logs" / f"vehicle-{v}.log", "(designed on demand)", up, timeout=600)
        wait_for_more_steps(out, 200, up, timeout=300)
        up.send_signal(signal.SIGINT)
        _, stderr = up.communicate(timeout=120)
    records, recovered = read_records(out / "traffic.mcap")
    assert not recovered, stderr
    traffic, summary = recorded_traffic(out, keys, records), json.loads((out / "summary.json").read_text())
    assert {
        role: o["returncode"]
        for role, o in summary["processes"].items()
        if role not in ("vehicle-1", "vehicle-2")
    } == {role: 0 for role in ("router", "logger", "plant", "vehicle-3", "vehicle-4")}
    switches = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["vehicle"] == 3]
    assert [e["scenario"] for e in switches][:1] == ["node-1"]
    final = switches[-1]
    assert final["scenario"] == "node-1+node-2" and final["reason"] == "designed on demand"
    # Every survivor designed the same gains: the deployment converges to an offline run of them.
    steps = traffic.last_step
    config = load_config(fast_config_path)
    observers = {v: design_local_observer(config, v, frozenset({1, 2}), frozenset()) for v in (3, 4)}
    offline = simulate(config, observers, steps, config.seed)
    for v in (3, 4):
        assert _final_gap(traffic, v, (3, 4), offline, steps) < 0.05


def test_the_shipped_scenarios_load():
    # The paper's platoon on three hosts: the same vehicles and links, and hosts for host events.
    config = load_config(REPO / "configs" / "paper-3-hosts.toml")
    long_platoon = load_config(REPO / "configs" / "platoon-32.toml")  # the one scenario of 32 vehicles
    paths = sorted((REPO / "configs" / "scenarios").glob("*.toml"))
    shipped = {"paper-link-1-3", "paper-node-3", "loss-20", "partition-host-c", "kill-7"}
    assert {p.stem for p in paths} >= shipped
    for path in paths:
        assert load_scenario(path, long_platoon if path.stem == "kill-7" else config)


@pytest.mark.slow
def test_platoon_fault_cuts_a_link_of_a_running_platoon(fast_config_path, fast_gain_book, tmp_path):
    out = tmp_path / "run"
    with platoon_up(
        fast_config_path, out, "--steps", "3000", "--gains", str(fast_gain_book), "--run", "f"
    ) as up:
        wait_for_file(out / "run.json", up, timeout=60)
        command = [sys.executable, "-m", "platoon.cli", "fault", "link-down", "1", "3", "--run-dir", str(out)]
        done = subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)
        assert done.returncode == 0, done.stderr
        assert "link-down 1 -> 3 sent to run 'f'" in done.stdout
        _, stderr = up.communicate(timeout=300)
    assert up.returncode == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    switches = [e for e in summary["scenarios"][0]["deployment"]["events"] if e["reason"] != "announce"]
    assert sorted(e["vehicle"] for e in switches) == [1, 2, 3, 4]
    assert {e["scenario"] for e in switches} == {"link-1-3"} and len({e["k"] for e in switches}) == 1


def test_platoon_fault_waits_for_the_links_sender_and_the_logger(tmp_path):
    """A fault put before its sender subscribed reaches nobody (nothing keeps it), yet was "sent".

    Right after ``platoon up`` wrote run.json, the vehicles were still starting: the test plays
    them, and is the fault's subscriber before its tokens, as a vehicle is.
    """
    keys = Keys("wait")
    command = [sys.executable, "-m", "platoon.cli", "fault", "link-down", "1", "3", "--run", keys.run]
    with loopback_router() as endpoint, client_session(endpoint) as session:
        faults = []
        subscriber = session.declare_subscriber(keys.fault, faults.append)
        with started([*command, "--connect", endpoint], stdout=subprocess.PIPE, stderr=None) as fault:
            time.sleep(2.0)  # it is connected in a fraction of that
            assert fault.poll() is None and faults == []
            tokens = [
                session.liveliness().declare_token(keys.alive(role)) for role in ("vehicle-1", "logger")
            ]
            stdout, _ = fault.communicate(timeout=60)
        assert fault.returncode == 0 and "link-down 1 -> 3 sent to run 'wait'" in stdout
        assert [decode(keys, str(s.key_expr), s.payload.to_bytes()) for s in _once_heard(faults)] == [
            Fault("link-down", 1, 3)
        ]
        given_up = subprocess.run(
            [*command[:-1], "nobody", "--connect", endpoint, "--timeout", "1"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert given_up.returncode == 2 and "Traceback" not in given_up.stderr
        assert (
            "logger and vehicle-1 of run 'nobody' not running after 1 s: the fault was not sent"
            in given_up.stderr
        )
        for token in tokens:
            token.undeclare()
        subscriber.undeclare()


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["link-down", "1", "3"], "say which run"),
        (["link-down", "1", "3", "--run", "x", "--connect", "tcp/127.0.0.1:1"], "cannot open a session"),
        (["loss", "1", "3", "--run", "x", "--connect", "tcp/127.0.0.1:1", "--p", "2"], "must lie in"),
        (["host-down", "b", "--run", "x", "--connect", "tcp/127.0.0.1:1"], "needs the run's directory"),
        (["host-up", "b", "--run-dir", "/nonexistent"], "no run.json of a running platoon"),
        (["link-down", "1", "3", "--run", "x", "--connect", "tcp/127.0.0.1:1", "--timeout", "0"], "positive"),
    ],
)
def test_platoon_fault_mistakes_are_one_line(arguments, message):
    done = subprocess.run(
        [sys.executable, "-m", "platoon.cli", "fault", *arguments],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode in (1, 2) and "Traceback" not in done.stderr and message in done.stderr


def _ended_pid() -> int:
    process = subprocess.Popen(["true"])
    process.wait()
    return process.pid


@pytest.mark.parametrize(
    ("run", "target", "message"),
    [
        ({}, "a", "this run does not emulate its hosts"),
        ({"network_namespace": "ended"}, "a", r"the run's launcher \(pid \d+\) is gone"),
        ({"network_namespace": "mine"}, "z", "no host 'z' in the run; its hosts are a, b"),
    ],
)
def test_a_host_fault_that_cannot_be_done_says_why(tmp_path, run, target, message):
    pids = {"ended": _ended_pid(), "mine": os.getpid()}
    run = {"run": "x", "endpoint": "tcp/127.0.0.1:1", "hosts": ["a", "b"]} | {
        key: pids[value] for key, value in run.items()
    }
    (tmp_path / "run.json").write_text(json.dumps(run))
    done = subprocess.run(
        [sys.executable, "-m", "platoon.cli", "fault", "host-down", target, "--run-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert re.search(message, done.stderr), done.stderr


def test_a_split_platoon_says_so_and_each_vehicle_keeps_tracking_itself(
    fast_config_path, fast_gain_book, tmp_path
):
    """Losing vehicles 1 and 3 leaves 2 and 4 unable to hear each other: no gain can fix that."""
    steps = 1500
    scenario = _scenario(
        tmp_path, {"step": 40, "action": "kill", "vehicle": 1}, {"step": 80, "action": "kill", "vehicle": 3}
    )
    traffic, summary = _run(
        fast_config_path, fast_gain_book, tmp_path / "run", steps, "--scenario", str(scenario)
    )
    assert all(
        o["returncode"] == 0 for r, o in summary["processes"].items() if r in ("vehicle-2", "vehicle-4")
    )
    log = (tmp_path / "run" / "logs" / "vehicle-2.log").read_text()
    assert "switching to node-1+node-3 (old gains over the survivors, no gain exists)" in log
    assert "the survivors are split" in log and "no gains for" not in log  # no design was tried
    for v in (2, 4):
        vehicles, xhat = traffic.estimates[v][steps]
        assert vehicles == (2, 4)
        slot = vehicles.index(v)
        assert abs(xhat[3 * slot] - traffic.truth[steps][3 * (v - 1)]) < 1.0  # its own position


@pytest.mark.parametrize("first", ["neighbour", "measurement"])
def test_a_vehicle_left_behind_rejoins_at_once_when_a_neighbour_is_as_far_ahead(
    first, fast_gain_book, tmp_path
):
    """Its measurement and a neighbour's message, two senders, agree that the platoon is far on:
    it rejoins at the first of its measurements, not ten steps later (meanwhile its neighbours
    had taken its silence for links down)."""
    lone = LoneVehicle(fast_gain_book, tmp_path, "witness")
    ahead = 3 + STEP_WINDOW + 100
    with lone.running():
        for k in (1, 2, 3):
            lone.neighbours_send(k)
            lone.measure(k)
            lone.wait_for_estimates(k)
        # The two come on subscriptions with callback threads of their own, in either order:
        # the first is refused as too far ahead but noted, the second makes it rejoin. (The
        # pause makes the order likely; either order must give the same.)
        witness, own = lambda: lone.neighbours_send(ahead, only=(2,)), lambda: lone.measure(ahead)
        for send in (witness, own) if first == "neighbour" else (own, witness):
            send()
            time.sleep(0.3)
        lone.measure(ahead + 1)  # unknown to the others, it goes on without them to the next step
        lone.wait_for_estimates(4)
        lone.neighbours_send(ahead + 1)
        lone.wait_for_estimates(5)
        counts = lone.stop(ahead + 1)
    assert lone.estimated == [1, 2, 3, ahead, ahead + 1]
    assert counts["left behind"] == 1 and counts["rejoined"] == 1
    assert counts["rejected:ahead"] == 1  # the first of the two
