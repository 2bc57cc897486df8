"""A recorded run, analysed: its summary, figures and a one-page report, all from the MCAP.

The MCAP is the single source of truth: ``platoon up`` writes its summary and
``mse.png`` with these functions, and ``platoon report`` makes the same (and
more) from any run's MCAP, a killed logger's included.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from platoon import versions
from platoon.core.config import Config, dump_toml
from platoon.core.estimation import CentralizedKalman, mse_by_state
from platoon.core.graph import SWITCH_DELAY
from platoon.core.model import state_indices
from platoon.core.monitor import Isolation
from platoon.core.plant import planned_formation
from platoon.core.plots import MsePanel, legend_below, plot_mse, scenario_label, vehicle_colour
from platoon.core.simulation import PAPER_RHO, SimulationResult, by_state_kind, summarize
from platoon.deploy.layout import host_plans, sensor_roles
from platoon.deploy.run_files import RECORDING
from platoon.deploy.wire import Keys
from platoon_logger.mcap_log import GAP_CAUSES, RunLog
from platoon_logger.rerun_view import write_recording
from platoon_logger.traffic import RunTraffic

__all__ = [
    "Phase",
    "phase_summary",
    "run_phases",
    "run_summary",
    "step_latencies",
    "switches",
    "traffic_result",
    "write_report",
    "write_run_outputs",
]


def traffic_result(config: Config, traffic: RunTraffic) -> SimulationResult:
    """The run's trajectories as a one-run :class:`SimulationResult`, centralized KF included.

    Sample 0 of every estimate is the planned formation (what each vehicle
    starts from); a step a vehicle never published, and the states of vehicles
    an estimate no longer covers, are NaN. The centralized filter runs on the
    measurements the plant published, for the whole configured platoon.
    """
    vehicles = config.network.vehicles
    n = len(vehicles)
    # The last step with the truth and the measurements (a stopped plant may leave a partial one;
    # a vehicle off the road is measured no more).
    steps = min(traffic.steps, max((max(m, default=0) for m in traffic.measurements.values()), default=0))
    states = state_indices(vehicles)
    truth = np.full((1, steps + 1, 3 * n), np.nan)
    kalman = np.full((1, steps + 1, 3 * n), np.nan)
    for k in range(steps + 1):
        if k in traffic.truth:  # not in a gap of the log (a logger restarted)
            truth[0, k] = traffic.truth[k][states]
    prior = planned_formation(config)[states]
    # The traffic's own array, not a copy: after a failure an estimate covers fewer vehicles, and
    # the rest of its row is NaN.
    estimates = traffic.estimates.array(steps)[None]
    estimates[0, 0, :] = prior
    filter_ = CentralizedKalman.design(config.model, n, config.inputs.variance, config.noise_variance)
    kalman[0, 0] = prior
    for k in range(1, steps + 1):
        # A measurement missing from the log (a logger restarted, a host cut off from the logger's):
        # the centralized filter predicts that vehicle only.
        y = np.array([traffic.measurements.get(v, {}).get(k, np.nan) for v in vehicles])
        kalman[0, k] = filter_.step(kalman[0, k - 1], y)
    return SimulationResult(vehicles, truth, estimates, kalman)


@dataclass(frozen=True)
class Phase:
    """A stretch of a run on one topology: steps ``first..last`` on scenario ``scenario``."""

    scenario: str
    first: int
    last: int
    vehicles: tuple[int, ...]  # the vehicles the estimates cover (the survivors)


def run_phases(config: Config, traffic: RunTraffic) -> list[Phase]:
    """The topologies a run ran, in order: nominal from step 1, then one phase per switch.

    Survivors that noticed a failure one sample apart (a kill mid-step) switch at
    ``k`` and ``k + 1``: the phase starts at the first.
    """
    phases = [Phase("nominal", 1, traffic.steps, config.network.vehicles)]
    for event in sorted((e for e in traffic.events if e.is_switch), key=lambda e: e.k):
        if event.scenario != phases[-1].scenario and 1 <= event.k <= traffic.steps:
            phases[-1] = replace(phases[-1], last=event.k - 1)
            phases.append(Phase(event.scenario, event.k, traffic.steps, tuple(event.vehicles)))
    return [phase for phase in phases if phase.last >= phase.first]


def phase_summary(
    result: SimulationResult, phase: Phase, rho: float | None, steady_from: int
) -> dict[str, Any]:
    """Steady-state accuracy of one phase, over its vehicles' states only.

    The mean is over the phase's samples from ``first + min(steady_from, half
    its length)`` on (after the switch's transient), of the survivors' estimates
    of the survivors; the centralized filter is scored on the same states.
    """
    states = state_indices(phase.vehicles)
    settle = min(steady_from, (phase.last - phase.first + 1) // 2)
    window = slice(phase.first + settle, phase.last + 1)
    slots = [result.vehicles.index(v) for v in phase.vehicles]
    truth = result.truth[0, window][:, states]
    with warnings.catch_warnings():  # a vehicle that published nothing in the window: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        # A vehicle at a time, as SimulationResult.mse: the squared errors of all of them at once,
        # and nanmean's copies of them, were three arrays the size of the run's estimates.
        mse = np.stack(
            [
                mse_by_state(
                    np.nanmean((result.estimates[0, window, slot][:, states] - truth) ** 2, axis=0),
                    len(phase.vehicles),
                )
                for slot in slots
            ]
        )
    kalman = mse_by_state(
        ((result.kalman[0, window][:, states] - truth) ** 2).mean(axis=0), len(phase.vehicles)
    )
    return {
        "scenario": phase.scenario,
        "first_step": phase.first,
        "last_step": phase.last,
        "steady_from": phase.first + settle,
        "vehicles": list(phase.vehicles),
        "rho": rho,
        "paper_rho": PAPER_RHO.get(phase.scenario),
        "mse": {str(v): by_state_kind(mse[i]) for i, v in enumerate(phase.vehicles)},
        "kalman_mse": by_state_kind(kalman),
        "ratio": {str(v): by_state_kind(mse[i] / kalman) for i, v in enumerate(phase.vehicles)},
    }


def run_summary(
    config: Config,
    keys: Keys,
    traffic: RunTraffic,
    result: SimulationResult,
    rhos: dict[str, float],
    pace: str,
    recovered: bool,
) -> dict[str, Any]:
    """The ``summary.json`` of a deployed run (the schema of ``platoon simulate``, plus counters).

    The entry is labelled with the topologies the run ran (``nominal -> node-3``),
    with ``rho`` and ``paper_rho`` only when it ran one; ``phases`` gives each
    topology's steps, rho (``rhos``, the gain book's, by scenario id) and
    steady-state MSE over its survivors. A vehicle's whole-run MSE counts only
    the samples it estimated: a killed vehicle's, only while it lived.

    ``deployment.links`` gives per link the messages delivered, those the
    emulated network dropped (gap markers, lockstep), the receiver's misses,
    the messages that came after their step went ahead without them (late) and
    the messages on it the receiver rejected (malformed, stale, duplicate...);
    ``deployment.events`` every topology switch; ``deployment.partitions`` each
    time the logger's side lost a host (:func:`host_outages`); ``deployment.alarms`` every
    alarm a vehicle raised and ``deployment.isolated`` the vehicles they isolated, from which step;
    ``deployment.counters_missing``
    the processes of the config (plant, vehicles) whose counters the log lacks: a
    killed process's, or those the logger stopped waiting for.
    """
    steady_from = min(config.simulation.steady_from, (result.truth.shape[1] - 1) // 2)
    phases = run_phases(config, traffic)
    label = " -> ".join(phase.scenario for phase in phases)
    entry = summarize(result, label, rhos.get(label), steady_from)
    entry["phases"] = [
        phase_summary(result, phase, rhos.get(phase.scenario), config.simulation.steady_from)
        for phase in phases
    ]
    entry["deployment"] = {
        "pace": pace,
        "messages": dict(sorted(traffic.topics.items())),
        "rejected_in_log": dict(traffic.rejected),
        "stats": traffic.stats,
        "counters_missing": sorted(
            {"plant", *(f"vehicle-{v}" for v in config.network.vehicles), *sensor_roles(config)}
            - set(traffic.stats)
        ),
        "recovered_log": recovered,
        "links": {
            f"{src}->{dst}": {
                "delivered": traffic.links[keys.link(src, dst)],
                "dropped": traffic.gaps[keys.link(src, dst)],
                "missed_by_receiver": traffic.stats.get(f"vehicle-{dst}", {}).get(f"missed:{src}", 0),
                "late_at_receiver": traffic.stats.get(f"vehicle-{dst}", {}).get(f"late:{src}", 0),
                "rejected_by_receiver": traffic.stats.get(f"vehicle-{dst}", {}).get(
                    f"rejected on {keys.link(src, dst)}", 0
                ),
            }
            for src, dst in config.links
        },
        "events": [
            {
                "k": e.k,
                "vehicle": e.vehicle,
                "scenario": e.scenario,
                "vehicles": list(e.vehicles),
                "dead": list(e.dead),
                "down": [list(link) for link in e.down],
                "reason": e.reason,
            }
            for e in traffic.events
        ],
        "partitions": host_outages(traffic),
        "alarms": [asdict(alarm) for alarm in traffic.alarms],
        "isolated": isolations(config, traffic),
    }
    return entry


def isolations(config: Config, traffic: RunTraffic) -> dict[str, int]:
    """Vehicle -> the step it was isolated from, as every vehicle weighed the run's alarms."""
    settings = config.monitor
    isolation = Isolation(settings.confirm, settings.window, SWITCH_DELAY)
    isolation.hear(traffic.alarms)
    isolation.out_at(max((alarm.k for alarm in traffic.alarms), default=0) + SWITCH_DELAY)
    return {str(vehicle): step for vehicle, step in sorted(isolation.isolated.items())}


def host_outages(traffic: RunTraffic) -> list[dict[str, Any]]:
    """Each stretch the logger's side could not reach a host: ``host``, ``after_step``, ``until_step``.

    ``until_step`` is None for a host that never came back.
    """
    outages: list[dict[str, Any]] = []
    for mark in traffic.hosts:
        if not mark.reachable:
            outages.append({"host": mark.host, "after_step": mark.k, "until_step": None})
        else:
            for outage in outages:
                if outage["host"] == mark.host and outage["until_step"] is None:
                    outage["until_step"] = mark.k
    return outages


def switches(traffic: RunTraffic) -> list[tuple[int, str]]:
    """One (step, scenario label) mark per topology switch of a run; vehicles that switch to the
    same scenario at different steps (a step apart, as they notice) make one mark, the first."""
    marks: list[tuple[int, str]] = []
    for k, label in sorted(
        {(event.k, scenario_label(event.scenario)) for event in traffic.events if event.is_switch}
    ):
        if not marks or marks[-1][1] != label:
            marks.append((k, label))
    return marks


def write_run_outputs(
    out: Path,
    keys: Keys,
    config: Config,
    traffic: RunTraffic,
    rhos: dict[str, float],
    pace: str,
    recovered: bool,
    processes: dict[str, Any] | None = None,
    seed: int | None = None,
    recording: bool = False,
) -> tuple[dict[str, Any], SimulationResult]:
    """``summary.json`` and ``mse.png`` of a run into ``out``, and if asked its Rerun recording.

    Returns the summary and the run's trajectories (:func:`traffic_result`).
    """
    out.mkdir(parents=True, exist_ok=True)
    # Once: with the centralized filter over every step, 7 s for 10 minutes of 32 vehicles.
    result = traffic_result(config, traffic)
    entry = run_summary(config, keys, traffic, result, rhos, pace, recovered)
    summary = {
        "format": "platoon-summary/1",
        "config": config.name,
        "seed": config.seed if seed is None else seed,
        "scenarios": [entry],
        "logger_gaps": traffic.logger_gaps,
        "versions": versions(),
    }
    if processes is not None:
        summary["processes"] = processes
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    phases = [
        scenario_label(phase["scenario"]) + (f" (rho {phase['rho']:.3f})" if phase["rho"] is not None else "")
        for phase in entry["phases"]
    ]
    panel = MsePanel(
        f"{keys.run} ({pace}): " + ", ".join(phases),
        config.platoon.T,
        result.vehicles,
        result.mse(),
        result.kalman_mse(),
        switches(traffic),
        [
            (o["after_step"], o["until_step"] or traffic.steps, f"host {o['host']} cut off")
            for o in entry["deployment"]["partitions"]
        ],
    )
    plot_mse([panel], out / "mse.png")
    if recording:
        write_recording(out / RECORDING, keys.run, config, traffic)
    return summary, result


def step_latencies(traffic: RunTraffic) -> np.ndarray:
    """Per step, ms from the true state passing the router to the last estimate passing it (their stamps)."""
    steps = sorted(k for k in traffic.estimates_routed if k in traffic.truth_routed)
    return np.array([(traffic.estimates_routed[k] - traffic.truth_routed[k]) / 1e6 for k in steps])


def _plot_estimates(result: SimulationResult, T: float, path: Path) -> None:
    """Per vehicle, its position error for every vehicle of the platoon over time."""
    n = result.n
    figure, axes = plt.subplots(n, 1, figsize=(8, 2.2 * n), sharex=True, squeeze=False)
    t = T * np.arange(result.truth.shape[1])
    for slot, vehicle in enumerate(result.vehicles):
        axis = axes[slot, 0]
        for other in range(n):
            error = result.estimates[0, :, slot, 3 * other] - result.truth[0, :, 3 * other]
            vehicle_id = result.vehicles[other]
            axis.plot(
                t, error, color=vehicle_colour(vehicle_id), label=f"position of {vehicle_id}", linewidth=0.8
            )
        axis.set_ylabel(f"vehicle {vehicle}\nest - true [m]")
        axis.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    figure.suptitle("each vehicle's estimate of every position, minus the truth")
    legend_below(figure, axes[0, 0])
    figure.savefig(path, dpi=100)
    plt.close(figure)


def _plot_topology(traffic: RunTraffic, config: Config, path: Path) -> None:
    """Which scenario each vehicle ran, over time (seconds, like the other figures)."""
    vehicles = config.network.vehicles
    T = config.platoon.T
    last = traffic.steps
    figure, axis = plt.subplots(figsize=(8, 0.5 + 0.5 * len(vehicles)))
    names: dict[str, int] = {}
    for row, vehicle in enumerate(vehicles):
        steps = sorted(traffic.estimates.get(vehicle, {}))
        if not steps:
            continue
        changes = sorted((e.k, e.scenario) for e in traffic.events if e.vehicle == vehicle and e.is_switch)
        segments, current, start = [], "nominal", steps[0]
        for k, scenario in changes:
            segments.append((start, k, current))
            start, current = k, scenario
        segments.append((start, steps[-1], current))
        for begin, end, scenario in segments:
            colour = names.setdefault(scenario, len(names))
            axis.barh(row, T * max(end - begin, 1), left=T * begin, color=f"C{colour}", label=scenario)
    handles, labels = axis.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    axis.set_yticks(range(len(vehicles)), [f"vehicle {v}" for v in vehicles])
    axis.set_xlim(0, T * max(last, 1))
    axis.set_xlabel("time [s]")
    axis.set_title("topology each vehicle ran (gaps: not running)")
    figure.legend(
        list(unique.values()), list(unique), loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize="small"
    )
    figure.tight_layout()
    figure.savefig(path, dpi=100, bbox_inches="tight")  # the legend stands right of the axes
    plt.close(figure)


def plot_hosts(config: Config, outages: Sequence[dict[str, Any]], path: Path) -> None:
    """The hosts of a ``[hosts]`` layout: their routers, the mesh between them, the processes on each.

    An arrow goes from a router to one it dials; a host the logger's side lost
    is drawn hatched, with the steps it was cut off.
    """
    plans = host_plans(config, lambda host: ((), host.address, host.address), ("", ""))
    figure, axis = plt.subplots(figsize=(2.6 * len(plans) + 0.6, 3.8))
    width, gap, router_y = 2.2, 0.4, 2.4
    boxed = {"boxstyle": "round", "fc": "white"}
    centre = {}
    for index, plan in enumerate(plans):
        left, x = index * (width + gap), index * (width + gap) + width / 2
        lost = [o for o in outages if o["host"] == plan.name]
        fill = matplotlib.colors.to_rgba(f"C{index}", 0.12)
        hatch = {"hatch": "//", "edgecolor": (0.8, 0.1, 0.1, 0.3), "linewidth": 0} if lost else {}
        axis.add_patch(plt.Rectangle((left, 0), width, 2.8, facecolor=fill, **hatch))
        address = next(h.address for h in config.hosts if h.name == plan.name)
        axis.text(left + 0.1, 0.1, f"host {plan.name}  {address}", fontweight="bold")
        centre[plan.public] = (x, router_y)
        axis.text(x, router_y, plan.router, ha="center", va="center", bbox=boxed)
        for row, role in enumerate(plan.roles):
            dashed = {**boxed, "ls": "--" if role.startswith("sensors-") else "-"}
            axis.text(x, 1.9 - 0.32 * row, role, ha="center", va="center", fontsize="small", bbox=dashed)
        for outage in lost:
            until = "" if outage["until_step"] is None else f" to {outage['until_step']}"
            text = f"cut off, steps {outage['after_step']}{until}"
            axis.text(x, 0.5, text, ha="center", color="tab:red", fontsize="small")
    for plan in plans:
        for dialed in plan.dial:
            (x0, y0), (x1, y1) = centre[plan.public], centre[dialed]
            arc = {"arrowstyle": "->", "connectionstyle": "arc3,rad=0.2", "shrinkA": 12, "shrinkB": 12}
            axis.annotate("", (x1, y1), (x0, y0), arrowprops=arc)
    axis.set_xlim(-0.2, len(plans) * (width + gap) - gap + 0.2)
    axis.set_ylim(-0.05, 3.6)
    axis.set_axis_off()
    axis.set_title("a router per host, each dialing the routers of the hosts before it", fontsize="medium")
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def write_report(
    out: Path,
    keys: Keys,
    config: Config,
    log: RunLog,
    rhos: dict[str, float],
    pace: str,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Plots, ``summary.json`` and a one-page ``report.md`` of a recorded run into ``out``.

    ``rhos`` are the gain book's, by scenario id (empty: not known).
    """
    traffic = RunTraffic.from_log(keys, config.network.vehicles, log, progress)
    recovered = log.recovered
    summary, result = write_run_outputs(out, keys, config, traffic, rhos, pace, recovered)
    entry = summary["scenarios"][0]
    _plot_estimates(result, config.platoon.T, out / "estimates.png")
    _plot_topology(traffic, config, out / "topology.png")
    if config.hosts:
        plot_hosts(config, entry["deployment"]["partitions"], out / "hosts.png")
    latency = step_latencies(traffic)
    lines = [
        f"# Run `{keys.run}`",
        "",
        f"{traffic.steps} steps, pace {pace}, {len(log)} messages"
        + (" (recovered from an unfinished MCAP: the logger was killed)" if recovered else "")
        + "".join(
            f"; no logger recorded for {gap['seconds']:.2f} s between steps {gap['last_step_before']}"
            f" and {gap['first_step_after']} ({GAP_CAUSES[gap['cause']]})"
            for gap in traffic.logger_gaps
        )
        + "".join(
            f"; host {outage['host']} was cut off from the logger's side after step {outage['after_step']}"
            + ("" if outage["until_step"] is None else f" until step {outage['until_step']}")
            for outage in entry["deployment"]["partitions"]
        )
        + ".",
        "",
        "![MSE](mse.png)",
        "",
        *(["![hosts](hosts.png)", ""] if config.hosts else []),
        "## Topologies, one phase each",
        "",
        "| phase | steps | rho | paper's rho | vehicles | worst position MSE ratio to the centralized KF |",
        "|---|---|---:|---:|---|---:|",
    ]
    for phase in entry["phases"]:
        rho = "-" if phase["rho"] is None else f"{phase['rho']:.4f}"
        paper = "-" if phase["paper_rho"] is None else f"{phase['paper_rho']:.2f}"
        worst = max(ratio["p"] for ratio in phase["ratio"].values())
        lines.append(
            f"| {phase['scenario']} | {phase['first_step']}-{phase['last_step']} | {rho} | {paper} "
            f"| {', '.join(map(str, phase['vehicles']))} | {worst:.2f} |"
        )
    lines += [
        "",
        "![topology](topology.png)",
        "",
        "## Accuracy per phase (steady state, the survivors' estimates of the survivors)",
        "",
        "| phase | from step | vehicle | position MSE | ratio to centralized KF (p, v, a) |",
        "|---|---:|---|---:|---|",
    ]
    for phase in entry["phases"]:
        for vehicle, ratio in phase["ratio"].items():
            ratios = ", ".join(f"{ratio[kind]:.2f}" for kind in "pva")
            lines.append(
                f"| {phase['scenario']} | {phase['steady_from']} | {vehicle} "
                f"| {phase['mse'][vehicle]['p']:.4f} | {ratios} |"
            )
    lines += [
        "",
        "![estimates](estimates.png)",
        "",
        "## Messages per link",
        "",
        "| link | delivered | dropped (emulated) | missed by receiver | late | rejected by receiver |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for link, counts in entry["deployment"]["links"].items():
        lines.append(
            f"| {link} | {counts['delivered']} | {counts['dropped']} | {counts['missed_by_receiver']} "
            f"| {counts['late_at_receiver']} | {counts['rejected_by_receiver']} |"
        )
    alarms, isolated = entry["deployment"]["alarms"], entry["deployment"]["isolated"]
    lines += ["", "## Alarms", ""]
    if not alarms:
        lines.append("No vehicle raised an alarm about what its neighbours sent.")
    else:
        who = ", ".join(f"vehicle {v} from step {k}" for v, k in isolated.items()) or "nobody"
        lines += [f"Isolated: {who}.", "", "| step | by | about | test | of | statistic | threshold |"]
        lines.append("|--:|--:|--:|---|--:|--:|--:|")
        for alarm in alarms[:50]:
            cells = [alarm[name] for name in ("k", "vehicle", "suspect", "test", "target")]
            cells += [f"{alarm['statistic']:.3g}", f"{alarm['threshold']:.3g}"]
            lines.append("| " + " | ".join(map(str, cells)) + " |")
        if len(alarms) > 50:
            lines.append(f"\n({len(alarms) - 50} more in summary.json)")
    lines += ["", "| process | sent | received | rejected |", "|---|---:|---:|---:|"]
    for role, counts in sorted(entry["deployment"]["stats"].items()):
        sent, received, rejected = (counts.get(name, 0) for name in ("sent", "received", "rejected"))
        lines.append(f"| {role} | {sent} | {received} | {rejected} |")
    if len(latency):
        p50, p95, p99 = np.percentile(latency, [50, 95, 99])
        lines += [
            "",
            f"Step latency (true state to last estimate, at the logger): p50 {p50:.2f} ms, "
            f"p95 {p95:.2f} ms, p99 {p99:.2f} ms, max {latency.max():.2f} ms.",
        ]
    lines += ["", "## Config", "", "```toml", dump_toml(config.to_dict()).strip(), "```", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
