"""The paper's three experiments, by design: rho, the worst vehicle's MSE ratio, and the book's cost.

    python benchmarks/paper.py [--runs 20] [--out FILE]

On ``configs/paper.toml`` (4 vehicles, the paper's parameters, our network), for each design —
the paper's CCL as the config sets it (``alpha = 0.9``), h2 (per-target weights) and h2 with
``rho <= 0.76`` (the paper's nominal rho) — the gain book is designed afresh on 2 workers (wall
time, scenarios solved), and each of the paper's experiments (nominal, link 1 -> 3 failed,
vehicle 3 failed) is simulated ``--runs`` times from the config's seed on: rho of the error
dynamics and the worst vehicle's position MSE over the centralized Kalman filter's, from the
config's steady-state window (samples 100-300).

Prints a table and writes JSON (``benchmarks/results/paper.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.machine import describe  # noqa: E402
from platoon.core.config import load_config, parse_config  # noqa: E402
from platoon.core.gainbook import write_gain_book  # noqa: E402
from platoon.core.gainfile import load_vehicle_gains, read_design  # noqa: E402
from platoon.core.simulation import PAPER_RHO, simulate, summarize  # noqa: E402

BOOKS = REPO / "build" / "benchmarks" / "paper"
EXPERIMENTS = ("nominal", "link-1-3", "node-3")
#: Design name -> what it changes in the paper's config.
DESIGNS = {
    "ccl": {},
    "h2": {"method": "h2", "consensus": "per-target"},
    "h2-rho0.76": {"method": "h2", "consensus": "per-target", "max_rho": 0.76},
}


def measure(design: str, runs: int) -> dict:
    data = load_config(REPO / "configs" / "paper.toml").to_dict()
    data["design"].update(DESIGNS[design])
    config = parse_config(data, f"paper-{design}")
    gains = BOOKS / design
    started = time.perf_counter()
    write_gain_book(config, gains, workers=2)
    seconds = time.perf_counter() - started
    records = {record["id"]: record for record in read_design(gains)["scenarios"]}
    row = {
        "design": design,
        "book_seconds": seconds,
        "book_scenarios": len(records),
        "book_solved": sum("renamed_from" not in record for record in records.values()),
        "experiments": {},
    }
    for experiment in EXPERIMENTS:
        record = records[experiment]
        observers = {v: load_vehicle_gains(gains, v, config.model)[experiment] for v in record["vehicles"]}
        result = simulate(config, observers, config.simulation.steps, config.seed, runs)
        entry = summarize(result, experiment, record["rho"], config.simulation.steady_from)
        row["experiments"][experiment] = {
            "rho": record["rho"],
            "paper_rho": PAPER_RHO[experiment],
            "worst_ratio_p": max(ratio["p"] for ratio in entry["ratio"].values()),
        }
    return row


def main(runs: int, out: Path) -> dict:
    results = {"machine": describe(REPO), "runs": runs, "rows": [measure(design, runs) for design in DESIGNS]}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    for row in results["rows"]:
        cells = "  ".join(
            f"{name} rho {e['rho']:.3f} MSE {e['worst_ratio_p']:.2f}"
            for name, e in row["experiments"].items()
        )
        print(f"{row['design']:<11} book {row['book_seconds']:5.1f} s ({row['book_solved']} solved)  {cells}")
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="seeded runs per experiment")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "paper.json")
    arguments = parser.parse_args()
    main(arguments.runs, arguments.out)
