"""Networks for the estimate: the ring, the best circulant and the designed network, by platoon size.

    python benchmarks/networks.py [--sizes 8 16 24 32] [--reaches 0 8] [--steps 3000] [--out FILE]

Every row is one size ``n`` with two in-links a vehicle and 2-node and 2-link connectivity, and a
reach (``0``: none; ``R``: a link spans at most ``R`` places of the platoon). Beside each other,
the worst vehicle's information limit of one exchange a sample (position MSE over the centralized
Kalman filter's, ``platoon.core.netdesign.information_limits``) of

- **ring**: the bidirectional ring 1 - 2 - ... - n - 1 (under a reach, the zigzag ring
  1 -> 3 -> 5 ... -> 4 -> 2 -> 1 both ways, every link spanning at most 2 places);
- **circulant**: the best directed circulant ``i -> i + s`` of two offsets (none under a reach:
  it wraps around);
- **designed**: what ``platoon network design --vehicles n --kappa 2 [--reach R]`` chooses, the
  time the search took and the symmetry it kept;

then the h2 design (per-target weights) on the designed network: its full gain book's wall time
on 2 workers and how many scenarios it solved (the rest renamed by the network's symmetries),
the nominal design's position MSE over the centralized filter's from its Lyapunov solution and
from ``--steps`` simulated samples (the reference simulation, seeded), worst vehicle and mean,
beside the limit's.

Prints a table and writes JSON (``benchmarks/results/networks.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks.machine import describe  # noqa: E402
from platoon.core.config import load_config, parse_config  # noqa: E402
from platoon.core.gainbook import write_gain_book  # noqa: E402
from platoon.core.gainfile import load_vehicle_gains, read_design  # noqa: E402
from platoon.core.netdesign import (  # noqa: E402
    best_circulant,
    design_network,
    information_limits,
    ring,
    zigzag_ring,
)
from platoon.core.simulation import simulate  # noqa: E402

BOOKS = REPO / "build" / "benchmarks" / "networks"
#: Samples of the simulation's steady-state window start here.
STEADY_FROM = 500


def measure(n: int, reach: int | None, steps: int) -> dict:
    """One row: the three networks' limits, the designed network's search and its h2 book."""
    base = load_config(REPO / "configs" / "paper.toml")
    noise = (base.model, base.inputs.variance, base.noise_variance)
    started = time.perf_counter()
    designed = design_network(
        n, 2, reach=reach, model=noise[0], input_variance=noise[1], noise_variance=noise[2]
    )
    search_seconds = time.perf_counter() - started
    plain = ring(n) if reach is None else zigzag_ring(n)
    circulant = None if reach is not None else best_circulant(n, 2, 2, *noise)

    data = base.to_dict()
    data["name"] = f"net{n}" + ("" if reach is None else f"-reach{reach}")
    data["platoon"]["vehicles"] = n
    data["network"]["links"] = [list(link) for link in designed.network.links]
    data["design"].update(method="h2", consensus="per-target")
    config = parse_config(data, data["name"])
    gains = BOOKS / data["name"]
    started = time.perf_counter()
    write_gain_book(config, gains, workers=2)
    book_seconds = time.perf_counter() - started
    records = read_design(gains)["scenarios"]
    nominal = next(record for record in records if record["id"] == "nominal")

    observers = {v: load_vehicle_gains(gains, v, config.model)["nominal"] for v in config.network.vehicles}
    run = simulate(config, observers, steps, seed=config.seed)
    simulated = np.nanmean(run.mse()[STEADY_FROM:, :, 0], axis=0) / run.kalman_mse()[STEADY_FROM:, 0].mean()
    predicted = nominal["mse_ratio"]["p"]
    return {
        "n": n,
        "reach": reach,
        "ring": float(information_limits(plain, *noise).max()),
        "ring_kind": "ring" if reach is None else "zigzag ring",
        "circulant": None if circulant is None else circulant[1],
        "circulant_offsets": None
        if circulant is None
        else [dst - 1 for dst in circulant[0].out_neighbors(1)],
        "designed": designed.worst,
        "designed_mean": float(designed.limits.mean()),
        "symmetry": designed.symmetry,
        "search_seconds": search_seconds,
        "links": [list(link) for link in designed.network.links],
        "book_seconds": book_seconds,
        "book_scenarios": len(records),
        "book_solved": sum("renamed_from" not in record for record in records),
        "h2_predicted_mean": predicted,
        "h2_simulated_worst": float(simulated.max()),
        "h2_simulated_mean": float(simulated.mean()),
        "simulated_steps": steps,
    }


def markdown(rows: list[dict]) -> str:
    """The rows as the table of docs/design.md and the README."""
    lines = [
        "| n | reach | ring | best circulant | designed (search) | h2 on it: worst, mean (simulated) | "
        "limit: worst, mean | h2 book (solved) |",
        "|--:|------:|-----:|---------------:|------------------:|----------------------------------:|"
        "-------------------:|-----------------:|",
    ]
    for row in rows:
        circulant = "-" if row["circulant"] is None else f"{row['circulant']:.2f}"
        lines.append(
            f"| {row['n']} | {row['reach'] or '-'} | {row['ring']:.2f} | {circulant} | "
            f"{row['designed']:.2f} ({row['search_seconds']:.1f} s) | "
            f"{row['h2_simulated_worst']:.2f}, {row['h2_simulated_mean']:.2f} | "
            f"{row['designed']:.2f}, {row['designed_mean']:.2f} | "
            f"{row['book_seconds']:.1f} s ({row['book_solved']} of {row['book_scenarios']}) |"
        )
    return "\n".join(lines)


def main(sizes: list[int], reaches: list[int], steps: int, out: Path) -> list[dict]:
    rows: list[dict] = []
    results = {"machine": describe(REPO), "steps": steps, "rows": rows}
    for reach in reaches:
        for n in sizes:
            rows.append(measure(n, reach or None, steps))
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=2) + "\n")  # after every row: a run may be cut short
            row = rows[-1]
            print(
                f"n={n:<3} reach {reach or '-':<3} ring {row['ring']:6.2f}  circulant "
                f"{row['circulant'] or float('nan'):5.2f}  designed {row['designed']:5.2f} "
                f"({row['search_seconds']:.1f} s, {row['symmetry']})  h2 simulated worst "
                f"{row['h2_simulated_worst']:5.2f} mean {row['h2_simulated_mean']:5.2f} (limit mean "
                f"{row['designed_mean']:5.2f})  book {row['book_seconds']:.1f} s",
                flush=True,
            )
    print(markdown(rows))
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 24, 32])
    parser.add_argument("--reaches", type=int, nargs="+", default=[0, 8], help="0: no reach limit")
    parser.add_argument("--steps", type=int, default=3000, help="simulated samples per design")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "networks.json")
    arguments = parser.parse_args()
    main(arguments.sizes, arguments.reaches, arguments.steps, arguments.out)
