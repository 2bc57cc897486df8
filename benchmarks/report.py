"""The README's and the docs' tables, written from the committed benchmark results.

    python benchmarks/report.py [--check] [FILE ...]

Every table of ``README.md`` (and of the docs that hold generated tables) stands between
``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``, and :data:`TABLES` writes it from the
newest JSON of ``benchmarks/results/``: a number that no committed run measured cannot reach
them, and one a new run changes changes with it. Each table ends with the machine it was
measured on (its commit is in the JSON). ``--check`` only says whether the files are current
(exit status 1 if not); ``tests/test_readme.py`` holds the committed files to it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks import monitor, networks, rounds, traffic  # noqa: E402
from platoon.deploy.reference import fill_tables  # noqa: E402

__all__ = ["FILES", "TABLES", "render"]

RESULTS = REPO / "benchmarks" / "results"
#: The files that hold generated tables.
FILES = tuple(
    REPO / name for name in ("README.md", "docs/design.md", "docs/gains.md", "docs/misbehaviour.md")
)
_EXPERIMENTS = {"nominal": "nominal", "link-1-3": "link 1 -> 3 fails", "node-3": "vehicle 3 fails"}


@cache
def _results(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text())


def _machine(name: str) -> str:
    machine = _results(name).get("machine")
    if machine is None:
        return f"Measured by `benchmarks/{name}.py` (`benchmarks/results/{name}.json`)."
    return (
        f"Measured by `benchmarks/{name}.py` on {machine['cpus']} cores of an {machine['cpu_model']}, "
        f"{machine['python']} (`benchmarks/results/{name}.json` has the commit and the packages)."
    )


def paper_table() -> str:
    """The paper's three experiments: its rho, then rho and the worst MSE ratio per design."""
    rows = {row["design"]: row["experiments"] for row in _results("paper")["rows"]}
    lines = [
        "| scenario | paper's rho | CCL (alpha 0.9): rho, MSE ratio | h2: rho, MSE ratio "
        "| h2 with max-rho 0.76: rho, MSE ratio |",
        "|----------|------------:|--------------------------------:|-------------------:"
        "|-------------------------------------:|",
    ]
    for experiment, name in _EXPERIMENTS.items():
        cells = [
            f"{rows[d][experiment]['rho']:.3f}, {rows[d][experiment]['worst_ratio_p']:.2f}" for d in rows
        ]
        lines.append(f"| {name} | {rows['ccl'][experiment]['paper_rho']:.2f} | " + " | ".join(cells) + " |")
    runs = _results("paper")["runs"]
    return "\n".join(lines) + f"\n\n{runs} seeded runs of each. " + _machine("paper")


def books_table() -> str:
    """What the gain books cost: the paper's CCL book and the 32-vehicle h2 book."""
    ccl = next(row for row in _results("paper")["rows"] if row["design"] == "ccl")
    at_32 = next(row for row in _results("scaling")["rows"] if row["n"] == 32)["book"]
    return "\n".join(
        [
            "| gain book (2 workers) | scenarios | designed (the rest renamed) | time |",
            "|------|------:|------:|------:|",
            f"| the paper's CCL (`configs/paper.toml`) | {ccl['book_scenarios']} | {ccl['book_solved']} "
            f"| {ccl['book_seconds']:.0f} s |",
            f"| h2, 32 vehicles (`configs/platoon-32.toml`) | {at_32['scenarios']} | {at_32['solved']} "
            f"| {at_32['seconds']:.0f} s |",
            "",
            _machine("paper") + " " + _machine("scaling"),
        ]
    )


def accuracy_table() -> str:
    """The worst vehicle's MSE by size: ring, designed network, rounds, centralized; with the price."""
    by = {(row["n"], str(row["rounds"])): row for row in _results("rounds")["rows"]}
    ring = {row["n"]: row["ring"] for row in _results("networks")["rows"] if row["reach"] is None}
    sizes = sorted({n for n, _ in by})
    lines = [
        "| vehicles | ring, one exchange | designed network, one exchange | 2 rounds | 3 rounds "
        "| all rounds | centralized | bytes a vehicle a sample: 1 / 2 / 3 / all rounds |",
        "|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    for n in sizes:
        cells = [f"{by[(n, r)]['ours']['worst']:.2f}" for r in ("1", "2", "3")]
        every = by[(n, "all")]
        cells.append(f"{every['ours']['worst']:.2f} ({every['exchanges']})")
        price = " / ".join(f"{by[(n, r)]['ours']['bytes']:.0f}" for r in ("1", "2", "3", "all"))
        ring_cell = f"{ring[n]:.2f}" if n in ring else "-"
        lines.append(f"| {n} | {ring_cell} | " + " | ".join(cells) + f" | 1.00 | {price} |")
    return "\n".join(lines) + "\n\n" + _machine("rounds")


def scale_table() -> str:
    """The deployed platoon from 4 to 32 vehicles, ten minutes of real time a size."""
    results = _results("scaling")
    lines = [
        "| vehicles | h2 book | h2 / ICF / CCL / limit (position MSE over the centralized filter's) "
        "| lockstep | real time 10 Hz: p50, p99 | late of all neighbour messages | start-up | logger lost "
        "| a kill: worst step after it |",
        "|--:|------:|------:|------:|------:|------:|------:|------:|------:|",
    ]
    for row in results["rows"]:
        n, accuracy, realtime = row["n"], row["accuracy"], row["realtime"]
        ccl = f"{accuracy['ccl']:.3g}" if accuracy.get("ccl") is not None else "-"
        messages = realtime["steps"] * row["links"]
        errors = f"{accuracy['h2']:.3g} / {accuracy['icf']:.3g} / {ccl} / {accuracy['limit']:.3g}"
        latency = f"{realtime['latency_p50_ms']:.1f} ms, {realtime['latency_p99_ms']:.1f} ms"
        lockstep = f"{row['lockstep']['steps_per_s']:.0f} steps/s"
        lines.append(
            f"| {n} | {row['book']['seconds']:.1f} s | {errors} | {lockstep} "
            f"| {latency} | {realtime['missed']} of {messages:,} | {realtime['startup_s']:.1f} s "
            f"| {realtime['logger_lost']} | {row['kill']['worst_ms_after']:.0f} ms |"
        )
    minutes = results["minutes"]
    return "\n".join(lines) + f"\n\n{minutes:g} minutes of real time a size. " + _machine("scaling")


def networks_table() -> str:
    return networks.markdown(_results("networks")["rows"]) + "\n\n" + _machine("networks")


def rounds_table() -> str:
    results = _results("rounds")
    long = "\n\n" + rounds.long_markdown(results["long"]) if "long" in results else ""
    return rounds.markdown(results["rows"]) + long + "\n\n" + _machine("rounds")


def monitor_table() -> str:
    return monitor.markdown(_results("monitor")) + "\n\n" + _machine("monitor")


def traffic_table() -> str:
    runs = _results("traffic")["runs"]
    return (
        traffic.markdown(_results("traffic")["rows"]) + f"\n\n{runs} noise draws each. " + _machine("traffic")
    )


#: Name of each generated table -> what writes it.
TABLES: dict[str, Callable[[], str]] = {
    "paper": paper_table,
    "books": books_table,
    "accuracy": accuracy_table,
    "scale": scale_table,
    "networks": networks_table,
    "rounds": rounds_table,
    "monitor": monitor_table,
    "traffic": traffic_table,
}


def render(text: str) -> str:
    """``text`` with each of its generated tables written anew from the results."""
    return fill_tables(text, TABLES, every=False)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", type=Path, nargs="*", default=list(FILES))
    parser.add_argument("--check", action="store_true", help="only check that the tables are current")
    args = parser.parse_args()
    stale = []
    for path in args.files:
        current = path.read_text()
        try:
            fresh = render(current)
        except (ValueError, OSError, KeyError) as error:
            parser.error(f"{path}: {error}")
        if fresh != current:
            stale.append(path)
            if not args.check:
                path.write_text(fresh)
    if args.check and stale:
        print("stale: " + ", ".join(str(path) for path in stale), file=sys.stderr)
        sys.exit(1)
