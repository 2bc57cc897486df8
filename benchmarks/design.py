"""Gain design: time, peak memory and accuracy per method and platoon size.

    python benchmarks/design.py [--sizes 4 6 8 12 16 24 32] [--network ring-with-chords|circulant|designed]
                                [--limit ccl=6 h2-shared=16 ...] [--steps 3000] [--out FILE] [--plot PNG]

Methods: ``ccl`` (the paper's LMI, stability only), and ``h2`` with the network's averaged
consensus weights, one optimised ``W`` shared by all targets, or per-target weights (the
default). Each design is the production one (``platoon.core.gainbook.design_scenario`` on the
nominal network) and runs in its own process, so its peak resident memory can be read. It
designs every target: the networks are symmetric under rotations, where the book designs one
target of each orbit and renames the others (``symmetric``), and what is measured here is the
cost on a network without symmetries. Beside
them, ``icf``: the information consensus filter (Kamal et al., one consensus round per sample,
``platoon.core.icf``), its consensus rate tuned on the simulated samples; its time is the tuning's.

Accuracy, per row: rho, and the steady-state MSE of p, v, a (means over vehicles) as ratios to
the centralized Kalman filter's and to the information limit of one exchange per sample, from
the Lyapunov solution; the position ratio is confirmed by simulating ``--steps`` samples of the
designed observers (the in-process reference simulation, the same observer step the agents run).

Networks: ``ring-with-chords`` (bidirectional ring plus a chord to the vehicle two ahead; 3 links
per vehicle, diameter about n/4), ``circulant`` (links to the vehicles 1, 2, 4, ... ahead and
behind; diameter about log2 n) or ``designed`` (``platoon network design --vehicles n --kappa 2``:
two in-links a vehicle, chosen for the least worst information limit).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.machine import describe  # noqa: E402
from benchmarks.spawned import call_in_process  # noqa: E402
from platoon.core.survivable import circulant, ring_with_chords  # noqa: E402

METHODS = ("ccl", "h2-average", "h2-shared", "h2-per-target", "icf")
#: Largest n each method is run at unless --limit says otherwise (CCL takes 64 s a solve at n = 8).
LIMITS = {"ccl": 6, "h2-average": 16, "h2-shared": 16, "h2-per-target": 32, "icf": 32}


def designed(n: int) -> list[list[int]]:
    """The links ``platoon network design --vehicles n --kappa 2`` chooses."""
    from platoon.core.netdesign import design_network

    return [list(link) for link in design_network(n, 2).network.links]


NETWORKS = {"ring-with-chords": ring_with_chords, "circulant": circulant, "designed": designed}


def _config(method: str, n: int, network: str):
    from platoon.core.config import load_config, parse_config

    data = load_config(REPO / "configs" / "paper.toml").to_dict()
    data["name"] = f"bench-{method}-{n}"
    data["platoon"]["vehicles"] = n
    data["network"]["links"] = NETWORKS[network](n)
    if method == "ccl":
        data["design"].update(method="ccl", consensus="average", alpha=1.0, max_iterations=5)
    else:
        data["design"].update(method="h2", consensus=method.removeprefix("h2-"))
    return parse_config(data, f"{method}-{n}")


def _icf(n: int, network: str, steps: int) -> dict:
    import time

    from platoon.core.estimation import CentralizedKalman, information_limit_mse
    from platoon.core.icf import tune_consensus_rate

    config = _config("h2-per-target", n, network)
    start = time.perf_counter()
    epsilon, ratio = tune_consensus_rate(config, config.network, steps, config.seed, min(500, steps // 2))
    q, r = config.inputs.variance, config.noise_variance
    limit = information_limit_mse(config.model, config.network, q, r)[:, 0].mean()
    limit_ratio = limit / CentralizedKalman.design(config.model, n, q, r).steady_state_mse()[0]
    return {
        "method": "icf",
        "n": n,
        "network": network,
        "links": len(config.links),
        "seconds": time.perf_counter() - start,
        "peak_mb": _peak_mb(),
        "epsilon": epsilon,
        "simulated_ratio_p": ratio,
        "simulated_steps": steps,
        "limit_ratio": {"p": ratio / limit_ratio},
    }


def _design(method: str, n: int, network: str, steps: int) -> dict:
    import numpy as np

    from platoon.core.gainbook import design_scenario
    from platoon.core.graph import Scenario
    from platoon.core.simulation import simulate

    config = _config(method, n, network)
    row = {"method": method, "n": n, "network": network, "links": len(config.links)}
    try:
        designed = design_scenario(config, Scenario("nominal", config.network), symmetric=False)
    except ValueError as error:  # no stabilising start, fixed modes
        return {**row, "error": str(error), "peak_mb": _peak_mb()}
    record = designed.record
    observers = {v: designed.local_observer(config.model, v) for v in config.network.vehicles}
    run = simulate(config, observers, steps, seed=config.seed)
    steady = min(500, steps // 2)
    simulated = np.nanmean(run.mse()[steady:, :, 0]) / run.kalman_mse()[steady:, 0].mean()
    return {
        **row,
        "seconds": record["seconds"],
        "iterations": record["iterations"],
        "peak_mb": _peak_mb(),
        "rho": record["rho"],
        "ratio": record["mse_ratio"],
        "limit_ratio": record["limit_ratio"],
        "simulated_ratio_p": float(simulated),
        "simulated_steps": steps,
    }


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _line(row: dict) -> str:
    head = f"{row['method']:<14} n={row['n']:<3}"
    if "error" in row:
        return f"{head} failed: {row['error']}"
    if row["method"] == "icf":
        return (
            f"{head} {row['seconds']:8.1f} s {row['peak_mb']:6.0f} MB  epsilon {row['epsilon']:.3f}"
            f"{'':27}(simulated p {row['simulated_ratio_p']:5.2f})  "
            f"over the limit p {row['limit_ratio']['p']:5.3f}"
        )
    return (
        f"{head} {row['seconds']:8.1f} s {row['peak_mb']:6.0f} MB  rho {row['rho']:.3f}  "
        f"MSE/KF p {row['ratio']['p']:5.2f} v {row['ratio']['v']:5.2f} a {row['ratio']['a']:5.2f}  "
        f"(simulated p {row['simulated_ratio_p']:5.2f})  over the limit p {row['limit_ratio']['p']:5.3f}"
    )


def main(sizes: list[int], network: str, limits: dict[str, int], steps: int, out: Path) -> list[dict]:
    rows: list[dict] = []
    results = {"machine": describe(REPO), "network": network, "steps": steps, "rows": rows}
    print(f"network: {network}; MSE ratios from the Lyapunov solution, 'simulated' over {steps} steps")
    for n in sizes:
        for method in METHODS:
            if n > limits[method]:
                continue
            if method == "icf":
                row = call_in_process(_icf, n, network, steps)
            else:
                row = call_in_process(_design, method, n, network, steps)
            rows.append(row)
            out.parent.mkdir(parents=True, exist_ok=True)
            # After every row: a long size may be cut short.
            out.write_text(json.dumps(results, indent=2) + "\n")
            print(_line(row), flush=True)
    print(markdown(rows))
    print(f"wrote {out}")
    return rows


def markdown(rows: list[dict]) -> str:
    """The rows as the table of docs/design.md."""
    lines = [
        "| n | method | time | peak memory | rho | p | v | a | p, simulated | p over the limit |",
        "|--:|--------|-----:|------------:|----:|--:|--:|--:|-------------:|-----------------:|",
    ]
    for row in rows:
        head = f"| {row['n']} | {row['method']} |"
        if "error" in row:
            lines.append(f"{head} failed: {row['error']} |||||||")
            continue
        cost = f" {row['seconds']:.1f} s | {row['peak_mb']:.0f} MB |"
        limit = f" {row['simulated_ratio_p']:.2f} | {row['limit_ratio']['p']:.3f} |"
        if row["method"] == "icf":
            lines.append(f"{head}{cost} - | - | - | - |{limit}")
        else:
            ratio = row["ratio"]
            accuracy = f" {row['rho']:.3f} | {ratio['p']:.2f} | {ratio['v']:.2f} | {ratio['a']:.2f} |"
            lines.append(f"{head}{cost}{accuracy}{limit}")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    """Position MSE over the centralized filter's, and design time, against n per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [row for row in rows if "error" not in row]
    figure, (accuracy, speed) = plt.subplots(1, 2, figsize=(11, 4.2))
    for method in METHODS:
        mine = sorted((row for row in done if row["method"] == method), key=lambda row: row["n"])
        if mine:
            sizes = [row["n"] for row in mine]
            ratios = [row["ratio"]["p"] if "ratio" in row else row["simulated_ratio_p"] for row in mine]
            accuracy.plot(sizes, ratios, "o-", label=method)
            speed.plot(sizes, [row["seconds"] for row in mine], "o-", label=method)
    designed = (row for row in done if "ratio" in row)
    limit = sorted({(row["n"], row["ratio"]["p"] / row["limit_ratio"]["p"]) for row in designed})
    accuracy.plot(*zip(*limit, strict=True), "k--", label="information limit")
    accuracy.set(xlabel="vehicles n", ylabel="position MSE / centralized KF", yscale="log")
    speed.set(xlabel="vehicles n", ylabel="design time [s]", yscale="log")
    for axes in (accuracy, speed):
        axes.grid(True, which="both", alpha=0.3)
        axes.legend(fontsize=8)
    figure.suptitle(f"Gain design on the {done[0]['network']} network")
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def _limit(text: str) -> tuple[str, int]:
    method, _, size = text.partition("=")
    if method not in METHODS or not size.isdigit():
        raise argparse.ArgumentTypeError(f"expected METHOD=N with METHOD one of {', '.join(METHODS)}")
    return method, int(size)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8, 12, 16, 24, 32])
    parser.add_argument("--network", choices=tuple(NETWORKS), default="ring-with-chords")
    parser.add_argument("--limit", type=_limit, nargs="*", default=[], help="largest n per method, METHOD=N")
    parser.add_argument("--steps", type=int, default=3000, help="simulated samples per design")
    parser.add_argument("--out", type=Path, help="default benchmarks/results/design-<network>.json")
    parser.add_argument("--plot", type=Path, help="also draw accuracy and time against n into this PNG")
    arguments = parser.parse_args()
    out = arguments.out or REPO / "benchmarks" / "results" / f"design-{arguments.network}.json"
    rows = main(arguments.sizes, arguments.network, {**LIMITS, **dict(arguments.limit)}, arguments.steps, out)
    if arguments.plot:
        plot(rows, arguments.plot)
        print(f"wrote {arguments.plot}")
