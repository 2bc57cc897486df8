"""Gain design: time, peak memory and accuracy per method and platoon size.

    python benchmarks/design.py [--sizes 4 6 8 12 16] [--ccl-up-to 6] [--out benchmarks/results/design.json]

Networks are bidirectional rings with a chord from every vehicle to the one two ahead
(`benchmarks.deployment.ring_with_chords`). Each design runs in its own process so its peak
resident memory can be read. Accuracy is from the Lyapunov solution: rho and the steady-state
MSE of p, v, a (means over vehicles) as ratios to the centralized Kalman filter's.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.deployment import ring_with_chords  # noqa: E402

Q, R = 0.1, 0.04


def _design(method: str, n: int, results) -> None:
    import time

    from platoon.ccl import design_ccl
    from platoon.estimation import CentralizedKalman, ErrorModel, information_limit_mse
    from platoon.graph import Network
    from platoon.h2 import design_h2
    from platoon.model import VehicleModel

    model = VehicleModel(0.1, 0.5)
    network = Network(tuple(range(1, n + 1)), tuple(tuple(link) for link in ring_with_chords(n)))
    error_model = ErrorModel(model, network)
    start = time.perf_counter()
    if method == "h2":
        reduced = design_h2(error_model, Q, R).reduced_gains
    else:
        reduced = design_ccl(error_model, alpha=1.0, max_iterations=5).reduced_gains
    seconds = time.perf_counter() - start
    gains = error_model.full_gains(reduced)
    mse = error_model.steady_state_mse(gains, Q, R).mean(axis=0)
    centralized = CentralizedKalman.design(model, n, Q, R).steady_state_mse()
    limit = information_limit_mse(model, network, Q, R).mean(axis=0)
    results.put(
        {
            "method": method,
            "n": n,
            "seconds": seconds,
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rho": error_model.rho(gains),
            "ratio": {kind: float(mse[i] / centralized[i]) for i, kind in enumerate("pva")},
            "limit_ratio": {kind: float(mse[i] / limit[i]) for i, kind in enumerate("pva")},
        }
    )


def main(sizes: list[int], ccl_up_to: int, out: Path) -> list[dict]:
    context = multiprocessing.get_context("spawn")
    rows = []
    for n in sizes:
        for method in ("h2", "ccl"):
            if method == "ccl" and n > ccl_up_to:
                continue
            results = context.Queue()
            process = context.Process(target=_design, args=(method, n, results))
            process.start()
            row = results.get()
            process.join()
            rows.append(row)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(rows, indent=2) + "\n")  # after every row: a long size may be cut short
            print(
                f"{method:<4} n={n:<3} {row['seconds']:8.1f} s {row['peak_mb']:8.0f} MB  "
                f"rho {row['rho']:.3f}  MSE/KF p {row['ratio']['p']:.2f} "
                f"v {row['ratio']['v']:.2f} a {row['ratio']['a']:.2f}  "
                f"over the limit p {row['limit_ratio']['p']:.2f}",
                flush=True,
            )
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8, 12, 16])
    parser.add_argument("--ccl-up-to", type=int, default=6, help="largest n for CCL (64 s a solve at n = 8)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "design.json")
    arguments = parser.parse_args()
    main(arguments.sizes, arguments.ccl_up_to, arguments.out)
