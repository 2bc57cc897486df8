"""Misbehaviour: how soon each kind of fault is found, whether the right vehicle goes, and after.

    python benchmarks/monitor.py [--runs 10] [--steps 1500] [--honest-steps 1000040] [--out FILE]

On the paper's platoon (``configs/paper.toml``, h2 per target; its monitor as configured, a
false-alarm rate of 1e-4 a vehicle-step), vehicle 3 goes wrong at step 200 in ``--runs`` seeded
runs of each row (``platoon.core.simulation.simulate_monitored``): its sensor (a bias of 0.5, 1
and 2 m, a drift of 0.1 and 0.5 m/s, stuck, spikes of 5 m with probability 0.05 a step, noise
10 times its variance) or its word (its estimate of vehicle 1 off by 1 and 5 m). A row reports
the share of runs in which vehicle 3 was isolated, the mean and worst seconds from the fault to
the alarm that confirmed it (its isolation is in force two steps later), the runs in which another
vehicle was isolated, and the survivors' position MSE over the centralized filter's, from 50 steps
after the isolation on, over what the book's ``node-3`` design predicts. Beside them, honest
runs: the share of vehicle-steps with an alarm over ``--honest-steps`` (isolation off) against
the configured rate, with a 95% interval from how many excursions the alarms are (a vehicle's
statistics are correlated from step to step: one excursion past a threshold alarms on a few
steps in a row, so the alarmed steps are far fewer independent events than they look), and the
isolations in as many steps with it on.

Prints a table and writes JSON (``benchmarks/results/monitor.json``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from scipy.stats import chi2

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.machine import describe  # noqa: E402
from platoon.core.config import load_config, parse_config  # noqa: E402
from platoon.core.gainbook import design_scenario  # noqa: E402
from platoon.core.graph import SWITCH_DELAY, failure_scenarios  # noqa: E402
from platoon.core.simulation import simulate_monitored  # noqa: E402

FAULTY, START = 3, 200
#: Row name -> the [faults] entries of vehicle 3 it plays.
FAULTS = {
    "bias 0.5 m": {"sensor": [{"kind": "bias", "size": 0.5}]},
    "bias 1 m": {"sensor": [{"kind": "bias", "size": 1.0}]},
    "bias 2 m": {"sensor": [{"kind": "bias", "size": 2.0}]},
    "drift 0.1 m/s": {"sensor": [{"kind": "drift", "size": 0.1}]},
    "drift 0.5 m/s": {"sensor": [{"kind": "drift", "size": 0.5}]},
    "stuck": {"sensor": [{"kind": "stuck"}]},
    "spikes of 5 m": {"sensor": [{"kind": "spikes", "size": 5.0, "probability": 0.05}]},
    "noise x10": {"sensor": [{"kind": "noise", "size": 10.0}]},
    "lie: estimate of 1 off 1 m": {"lie": [{"what": "estimate", "of": 1, "offset": 1.0}]},
    "lie: estimate of 1 off 5 m": {"lie": [{"what": "estimate", "of": 1, "offset": 5.0}]},
}


def _config(faults: dict | None = None, **monitor):
    data = load_config(REPO / "configs" / "paper.toml").to_dict()
    data["design"].update(method="h2", consensus="per-target")
    data["monitor"].update(monitor)
    for key, entries in (faults or {}).items():
        data["faults"][key] = [{"vehicle": FAULTY, "from": START, **entry} for entry in entries]
    return parse_config(data, "monitor")


def _survivors_ratio(run, isolated_at: int) -> float:
    """The survivors' position MSE over the centralized filter's, from 50 steps after the isolation."""
    after = isolated_at + 50
    survivors = [v - 1 for v in (1, 2, 3, 4) if v != FAULTY]
    positions = [3 * s for s in survivors]
    truth = run.result.truth[0, after:][:, positions]
    estimated = run.result.estimates[0, after:][:, survivors][:, :, positions]
    central = ((run.result.kalman[0, after:][:, positions] - truth) ** 2).mean()
    return float(((estimated - truth[:, None, :]) ** 2).mean() / central)


def measure(name: str, designs: dict, runs: int, steps: int) -> dict:
    config = _config(FAULTS[name])
    delays, wrong, ratios = [], 0, []
    for seed in range(runs):
        run = simulate_monitored(config, designs, steps, seed)
        wrong += bool(set(run.isolated) - {FAULTY})
        if FAULTY in run.isolated:
            delays.append((run.isolated[FAULTY] - SWITCH_DELAY - START) * config.platoon.T)
            ratios.append(_survivors_ratio(run, run.isolated[FAULTY]))
    predicted = designs[f"node-{FAULTY}"].record["mse_ratio"]["p"]
    return {
        "fault": name,
        "runs": runs,
        "detected": len(delays) / runs,
        "mean_delay_s": statistics.mean(delays) if delays else None,
        "worst_delay_s": max(delays) if delays else None,
        "false_identifications": wrong,
        "survivors_over_prediction": statistics.mean(ratios) / predicted if ratios else None,
    }


def _excursions(alarmed: set[tuple[int, int]], window: int) -> int:
    """How many excursions the alarmed ``(step, vehicle)`` pairs are: a vehicle's alarms less than
    ``window`` steps apart are one (its statistics are correlated from step to step, so one
    excursion of the noise past a threshold raises alarms on a few steps in a row)."""
    count, last = 0, {}
    for k, vehicle in sorted(alarmed):
        count += k - last.get(vehicle, -window) >= window
        last[vehicle] = k
    return count


def honest(designs: dict, steps: int) -> dict:
    """The share of vehicle-steps with a false alarm, with a 95% interval from the excursions'
    count (Poisson, each excursion its mean number of alarmed steps)."""
    tested = _config(confirm=9)  # no isolation: every step tested
    run = simulate_monitored(tested, designs, steps, seed=1000)
    settle = 40
    vehicle_steps = 4 * (steps - settle)
    alarmed = {(a.k, a.vehicle) for a in run.alarms}
    excursions = _excursions(alarmed, tested.monitor.window)
    per_excursion = len(alarmed) / max(excursions, 1)
    low = chi2.ppf(0.025, 2 * excursions) / 2 if excursions else 0.0
    high = chi2.ppf(0.975, 2 * excursions + 2) / 2
    isolating = simulate_monitored(_config(), designs, steps, seed=1001)
    return {
        "vehicle_steps": vehicle_steps,
        "configured_rate": tested.monitor.false_alarm_rate,
        "alarm_rate": len(alarmed) / vehicle_steps,
        "excursions": excursions,
        "alarm_rate_95": [low * per_excursion / vehicle_steps, high * per_excursion / vehicle_steps],
        "isolations": len(isolating.isolated),
    }


def markdown(results: dict) -> str:
    """The rows as the README's table."""
    lines = [
        "| vehicle 3 from step 200 | found (of runs) | delay: mean, worst | another vehicle isolated "
        "| survivors' MSE over the node-3 prediction |",
        "|---|--:|--:|--:|--:|",
    ]
    for row in results["rows"]:
        found = f"{row['detected']:.0%}"
        delay = (
            "-"
            if row["mean_delay_s"] is None
            else f"{row['mean_delay_s']:.1f} s, {row['worst_delay_s']:.1f} s"
        )
        after = "-" if row["survivors_over_prediction"] is None else f"{row['survivors_over_prediction']:.2f}"
        lines.append(f"| {row['fault']} | {found} | {delay} | {row['false_identifications']} | {after} |")
    h = results["honest"]
    low, high = h["alarm_rate_95"]
    rate = (
        f"alarms in {h['alarm_rate']:.1e} of vehicle-steps ({h['excursions']} excursions; 95%: "
        f"{low:.1e} to {high:.1e}) at a configured {h['configured_rate']:.0e}"
    )
    lines.append(
        f"| none (honest, {h['vehicle_steps']:,} vehicle-steps) | {rate} | - | {h['isolations']} | - |"
    )
    return "\n".join(lines)


def main(runs: int, steps: int, honest_steps: int, out: Path) -> dict:
    config = _config()
    kept = (s for s in failure_scenarios(config.network) if s.id == "nominal" or s.id.startswith("node-"))
    designs = {scenario.id: design_scenario(config, scenario) for scenario in kept}
    results = {"machine": describe(REPO), "runs": runs, "steps": steps, "rows": []}
    for name in FAULTS:
        row = measure(name, designs, runs, steps)
        results["rows"].append(row)
        print(f"{name}: found in {row['detected']:.0%} of runs, worst {row['worst_delay_s']} s", flush=True)
    results["honest"] = honest(designs, honest_steps)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(markdown(results))
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="seeded runs a fault")
    parser.add_argument("--steps", type=int, default=1500, help="samples a run")
    parser.add_argument(
        "--honest-steps",
        type=int,
        default=1_000_040,
        help="samples of the honest runs (4 x 10^6 vehicle-steps tested)",
    )
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "monitor.json")
    arguments = parser.parse_args()
    main(arguments.runs, arguments.steps, arguments.honest_steps, arguments.out)
