"""Rounds within the sample: accuracy against the r-round limit and HCMCI, bytes, CPU and latency.

    python benchmarks/rounds.py [--sizes 4 8 16 32] [--rounds 1 2 3 all] [--steps 3000]
                                [--minutes 1] [--long N:MINUTES] [--out FILE]

Every size ``n`` runs on the network ``platoon network design --vehicles n --kappa 2`` makes
(two in-links a vehicle). A row is one ``n`` and one number of exchanges a sample, ``r``
(``[network] rounds``; ``all``, the network's diameter):

- **limit**: the worst and the mean vehicle's ``r``-round information limit, position MSE over
  the centralized Kalman filter's (``platoon.core.netdesign.information_limits``);
- **ours**: that ratio simulated (``--steps`` samples, seeded, from sample 500 on), worst vehicle
  and mean: with one round the default design (h2, per-target weights, the paper's observer),
  with more the relay filter (``platoon.core.relay``);
- **HCMCI** (``platoon.core.hcmci``) with ``L = r`` consensus steps a sample, simulated alike;
- **bytes and messages a vehicle a sample**: ours from a real-time run's log (every payload a
  vehicle put on its out-links, over its samples); HCMCI's as it would send them, its blocks and
  vectors in float64 on each out-link, each step;
- **real time at 10 Hz** for ``--minutes``: p50 and p99 from a step's first measurement to its
  last estimate (the router's stamps), the steps whose last estimate came after the sample's
  round budget (``deadline`` plus ``round_deadline`` a further round), neighbour messages a round
  went ahead without (``missed``), and CPU a step by role (``benchmarks.scaling.run_platoon``).

``--long N:MINUTES`` runs ``n = N`` with ``rounds = "all"`` in real time that long and compares
the run's position MSE with what ``simulate`` gives on the same seed and samples.

Prints a table and writes JSON (``benchmarks/results/rounds.json``). Linux only (``/proc``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks.machine import describe  # noqa: E402
from benchmarks.scaling import BOOKS, gain_book, run_platoon  # noqa: E402
from platoon.core.config import load_config  # noqa: E402
from platoon.core.gainfile import load_vehicle_gains  # noqa: E402
from platoon.core.hcmci import hcmci_message_numbers, simulate_hcmci  # noqa: E402
from platoon.core.netdesign import design_network, information_limits  # noqa: E402
from platoon.core.simulation import SimulationResult, simulate, simulate_rounds  # noqa: E402
from platoon.deploy.wire import Keys, parse_key  # noqa: E402
from platoon_logger.mcap_log import LOGGER_MARKS, RunLog  # noqa: E402
from platoon_logger.report import traffic_result  # noqa: E402
from tests.checks import recorded_traffic  # noqa: E402
from tests.conftest import write_toml  # noqa: E402

#: Simulated samples before this one are left out of the MSE (the filters settle).
STEADY_FROM = 500
#: A msgpack map's keys and heads around HCMCI's numbers, per message (as our messages have).
HCMCI_OVERHEAD_BYTES = 40


def make_config(n: int, rounds: int | str) -> Path:
    """The paper's platoon of ``n`` vehicles on the designed network, h2 per target, ``rounds``."""
    data = load_config(REPO / "configs" / "paper.toml").to_dict()
    data["name"] = f"rounds{n}-{rounds}"
    data["platoon"]["vehicles"] = n
    data["network"] = {"links": [list(link) for link in design_network(n, 2).network.links], "rounds": rounds}
    data["design"].update(method="h2", consensus="per-target")
    BOOKS.mkdir(parents=True, exist_ok=True)
    return write_toml(BOOKS / f"rounds{n}-{rounds}.toml", data)


def ratios(run: SimulationResult) -> dict[str, float]:
    """Worst and mean vehicle's position MSE over the centralized filter's, from ``STEADY_FROM`` on."""
    per_vehicle = np.nanmean(run.mse()[STEADY_FROM:, :, 0], axis=0) / run.kalman_mse()[STEADY_FROM:, 0].mean()
    return {"worst": float(per_vehicle.max()), "mean": float(per_vehicle.mean())}


def link_traffic(mcap: Path, keys: Keys, vehicles: tuple[int, ...], samples: int) -> dict[str, float]:
    """Bytes and messages a vehicle put on its out-links a sample, averaged over the vehicles."""
    sent, count = Counter(), Counter()
    for record in RunLog(mcap):
        if record.topic.startswith(LOGGER_MARKS):  # the logger's own mark of a gap in its log
            continue
        kind, parts = parse_key(keys, record.topic)
        if kind == "link":
            sent[parts["src"]] += len(record.data)
            count[parts["src"]] += 1
    return {
        "bytes": sum(sent.values()) / len(vehicles) / samples,
        "messages": sum(count.values()) / len(vehicles) / samples,
    }


def measure(n: int, rounds: int | str, steps: int, minutes: float) -> dict:
    config_path = make_config(n, rounds)
    config = load_config(config_path)
    network, r = config.network, config.exchanges
    noise = (config.model, config.inputs.variance, config.noise_variance)
    limits = information_limits(network, *noise, rounds=r)
    row = {"n": n, "rounds": rounds, "exchanges": r, "diameter": network.diameter()}
    row["limit"] = {"worst": float(limits.max()), "mean": float(limits.mean())}
    gains, _ = gain_book(config_path, "quick")
    started = time.perf_counter()
    if r == 1:
        observers = {v: load_vehicle_gains(gains, v, config.model)["nominal"] for v in network.vehicles}
        ours = simulate(config, observers, steps, config.seed)
    else:
        ours = simulate_rounds(config, network, steps, config.seed, r)
    row["ours"] = {**ratios(ours), "seconds": time.perf_counter() - started}
    started = time.perf_counter()
    row["hcmci"] = {**ratios(simulate_hcmci(config, network, steps, config.seed, r)), "seconds": 0.0}
    row["hcmci"]["seconds"] = time.perf_counter() - started
    out_degree = len(config.links) / n
    row["hcmci"]["bytes"] = (hcmci_message_numbers(n) * 8 + HCMCI_OVERHEAD_BYTES) * r * out_degree
    row["hcmci"]["messages"] = r * out_degree
    realtime_steps = max(int(minutes * 60 / config.platoon.T), 2)
    realtime = run_platoon(config_path, gains, realtime_steps, "realtime")
    out = BOOKS / f"{config_path.stem}-realtime"
    row["ours"] |= link_traffic(out / "traffic.mcap", Keys(config.name), network.vehicles, realtime["steps"])
    budget = config.deployment.deadline + (r - 1) * config.deployment.round_deadline
    row["realtime"] = {
        key: realtime[key]
        for key in ("steps", "latency_p50_ms", "latency_p99_ms", "missed", "cpu_ms_per_step")
    }
    row["realtime"]["over_budget"] = sum(step["ms"] > 1000 * budget for step in realtime["past_deadline"])
    row["realtime"]["budget_ms"] = 1000 * budget
    return row


def long_run(n: int, minutes: float) -> dict:
    """``rounds = "all"`` at ``n`` vehicles in real time: missed messages, and the MSE beside simulate's."""
    config_path = make_config(n, "all")
    config = load_config(config_path)
    gains, _ = gain_book(config_path, "quick")
    realtime = run_platoon(config_path, gains, int(minutes * 60 / config.platoon.T), "realtime")
    out = BOOKS / f"{config_path.stem}-realtime"
    from platoon_logger.mcap_log import read_run_records

    records, _, gaps = read_run_records(out / "traffic.mcap")
    traffic = recorded_traffic(out, Keys(config.name), records, gaps)
    deployed = traffic_result(config, traffic)
    steps = deployed.truth.shape[1] - 1
    reference = simulate_rounds(config, config.network, steps, config.seed, config.exchanges)
    budget = config.deployment.deadline + (config.exchanges - 1) * config.deployment.round_deadline
    return {
        "n": n,
        "minutes": minutes,
        "steps": steps,
        "missed": realtime["missed"],
        "over_budget": sum(step["ms"] > 1000 * budget for step in realtime["past_deadline"]),
        "latency_p50_ms": realtime["latency_p50_ms"],
        "latency_p99_ms": realtime["latency_p99_ms"],
        "cpu_ms_per_step": realtime["cpu_ms_per_step"],
        "budget_ms": 1000 * budget,
        "deployed": ratios(deployed),
        "simulated": ratios(reference),
        "largest_difference_m": float(np.nanmax(np.abs(deployed.estimates - reference.estimates))),
    }


def long_markdown(long: dict) -> str:
    """The long run (``--long``) in a sentence, under the table."""
    return (
        f'The long run: {long["n"]} vehicles, `rounds = "all"`, {long["minutes"]:g} minutes at 10 Hz '
        f"({long['steps']} steps): p50 {long['latency_p50_ms']:.1f} ms, p99 {long['latency_p99_ms']:.1f} ms, "
        f"{long['over_budget']} steps past the {long['budget_ms']:.0f} ms the rounds may take, "
        f"{long['missed']} neighbour messages a round went ahead without, "
        f"CPU {long['cpu_ms_per_step']['all']:.0f} ms a step over all processes; the worst vehicle's "
        f"position MSE {long['deployed']['worst']:.4f}x the centralized filter's "
        f"({long['simulated']['worst']:.4f}x simulated)."
    )


def markdown(rows: list[dict]) -> str:
    """The rows as the table of docs/design.md."""
    lines = [
        "| n | rounds | limit: worst, mean | ours: worst, mean | HCMCI: worst, mean "
        "| bytes, msgs a vehicle a sample: ours / HCMCI | real time: p50, p99 ms, missed "
        "| CPU ms a step: vehicle, router, all |",
        "|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    for row in rows:
        ours, hcmci, realtime = row["ours"], row["hcmci"], row["realtime"]
        cpu = realtime["cpu_ms_per_step"]
        rounds = row["rounds"] if row["rounds"] != "all" else f"all ({row['exchanges']})"
        lines.append(
            f"| {row['n']} | {rounds} | {row['limit']['worst']:.2f}, {row['limit']['mean']:.2f} | "
            f"{ours['worst']:.2f}, {ours['mean']:.2f} | {hcmci['worst']:.2f}, {hcmci['mean']:.2f} | "
            f"{ours['bytes']:.0f}, {ours['messages']:.0f} / {hcmci['bytes']:.0f}, {hcmci['messages']:.0f} | "
            f"{realtime['latency_p50_ms']:.1f}, {realtime['latency_p99_ms']:.1f}, {realtime['missed']} | "
            f"{cpu['vehicle']:.2f}, {cpu.get('router', 0):.1f}, {cpu['all']:.1f} |"
        )
    return "\n".join(lines)


def main(sizes: list[int], every: list[int | str], steps: int, minutes: float, long: tuple | None, out: Path):
    rows: list[dict] = []
    results = {"machine": describe(REPO), "steps": steps, "minutes": minutes, "rows": rows}
    for n in sizes:
        for rounds in every:
            rows.append(measure(n, rounds, steps, minutes))
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=2) + "\n")  # after every row: a run may be cut short
            print(markdown(rows[-1:]).splitlines()[-1], flush=True)
    if long is not None:
        results["long"] = long_run(*long)
        out.write_text(json.dumps(results, indent=2) + "\n")
        print(json.dumps(results["long"], indent=2))
    print(markdown(rows))
    print(f"wrote {out}")
    return results


def _rounds(text: str) -> int | str:
    return text if text == "all" else int(text)


def _long(text: str) -> tuple[int, float]:
    n, _, minutes = text.partition(":")
    return int(n), float(minutes)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32])
    parser.add_argument("--rounds", type=_rounds, nargs="+", default=[1, 2, 3, "all"])
    parser.add_argument("--steps", type=int, default=3000, help="simulated samples per row")
    parser.add_argument("--minutes", type=float, default=1.0, help="real time per row")
    parser.add_argument("--long", type=_long, help="N:MINUTES, rounds = all in real time that long")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "rounds.json")
    arguments = parser.parse_args()
    main(arguments.sizes, arguments.rounds, arguments.steps, arguments.minutes, arguments.long, arguments.out)
