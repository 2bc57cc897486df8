"""The observer on traffic it was not designed on: the model's own, SUMO's CACC and IDM; as
configured and fitted to a recorded run.

    python benchmarks/traffic.py [--runs 20] [--out FILE]

For the paper's platoon (``configs/sumo-cacc.toml``: the leader on a drive cycle with a 6 m/s^2
brake to 8 m/s and back) and 16 vehicles on ``configs/platoon-16.toml``'s network (the same
cycle), each traffic is driven ``--runs`` times (SUMO's the same each time, the position noise
seeded anew). The observer's model is first the configured one (the paper's ``q = 0.1``,
``r = 0.04``), then the one :func:`platoon.core.tuning.fit_variances` fits to one more run (its
own seed, the truth known). With each model, the centralized Kalman filter and the nominal h2
design: the position MSE (mean over the vehicles' estimates, samples 100-400), and the measured
over what the model predicts (the filter's Riccati covariance, the design's Lyapunov one).

Prints a table and writes JSON (``benchmarks/results/traffic.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.machine import describe  # noqa: E402
from platoon.core.config import Config, load_config, parse_config  # noqa: E402
from platoon.core.estimation import CentralizedKalman, mse_by_state  # noqa: E402
from platoon.core.gainbook import design_scenario  # noqa: E402
from platoon.core.graph import Scenario  # noqa: E402
from platoon.core.plant import make_plant, planned_formation  # noqa: E402
from platoon.core.simulation import simulate  # noqa: E402
from platoon.core.tuning import fit_variances  # noqa: E402

#: Traffic name -> its [plant] section (the leader's cycle is configs/sumo-cacc.toml's).
TRAFFIC = {
    "model": {"source": "model"},
    "SUMO CACC": {"follower_model": "CACC"},
    "SUMO IDM": {"follower_model": "IDM"},
}
SIZES = (4, 16)
FIT_SEED = 1000  # the run the model is fitted to, apart from the runs measured


def _config(n: int, traffic: str, q: float, r: float) -> Config:
    data = load_config(REPO / "configs" / "sumo-cacc.toml").to_dict()
    if n != 4:
        links = load_config(REPO / "configs" / "platoon-16.toml").network.links
        data["platoon"]["vehicles"] = n
        data["network"]["links"] = [list(link) for link in links]
    data["plant"].update(TRAFFIC[traffic])
    if traffic == "SUMO IDM":  # IDM keeps its own gap: its time headway the formation's
        data["plant"]["follower_parameters"] = {"tau": 1.0, "minGap": 2.0, "accel": 2.6, "decel": 9.0}
    data["inputs"]["variance"], data["sensing"]["noise_variance"] = q, r
    data["name"] = f"traffic-{n}"
    return parse_config(data, data["name"])


def _fit(config: Config) -> tuple[float, float]:
    plant = make_plant(config, FIT_SEED)
    y, p = [], []
    for _ in range(config.simulation.steps):
        y.append(plant.step())
        p.append(plant.x[0::3].copy())
    fit = fit_variances(config.model, np.array(y), np.array(p))
    return fit.input_variance, fit.noise_variance


def _measure(model: Config, traffic: Config, runs: int) -> dict:
    """The filter and h2 of ``model``'s variances, on ``runs`` seeded runs of ``traffic``."""
    n, q, r = model.platoon.vehicles, model.inputs.variance, model.noise_variance
    steady = traffic.simulation.steady_from
    kalman = CentralizedKalman.design(model.model, n, q, r)
    design = design_scenario(model, Scenario("nominal", model.network))
    observers = {v: design.local_observer(model.model, v) for v in model.network.vehicles}
    result = simulate(traffic, observers, traffic.simulation.steps, traffic.seed, runs)
    predicted = float(mse_by_state(np.diag(kalman.P), n)[0])
    return {
        "kf": _filter_mse(kalman, traffic, runs),
        "kf_predicted": predicted,
        "h2": float(np.nanmean(result.mse()[steady:, :, 0])),
        "h2_predicted": design.record["mse_ratio"]["p"] * predicted,
    }


def _filter_mse(kalman: CentralizedKalman, traffic: Config, runs: int) -> float:
    """The centralized filter's steady position MSE on the runs :func:`simulate` makes of ``traffic``
    (the same seeds: the same measurements)."""
    steady, steps = traffic.simulation.steady_from, traffic.simulation.steps
    squared = []
    for run in range(runs):
        plant = make_plant(traffic, traffic.seed + run)
        xhat = planned_formation(traffic)
        for k in range(1, steps + 1):
            xhat = kalman.step(xhat, plant.step())
            if k >= steady:
                squared.append((xhat[0::3] - plant.x[0::3]) ** 2)
    return float(np.mean(squared))


def measure(n: int, traffic: str, runs: int) -> dict:
    configured = _config(n, traffic, 0.1, 0.04)
    q, r = _fit(configured)
    fitted = _config(n, traffic, q, r)
    return {
        "n": n,
        "traffic": traffic,
        "fitted": {"q": q, "r": r},
        "configured_model": _measure(configured, configured, runs),
        "fitted_model": _measure(fitted, configured, runs),
    }


def markdown(rows: list[dict]) -> str:
    """The README's table: position MSE [m^2], measured over predicted in brackets."""
    lines = [
        "| vehicles | traffic | fitted q | filter, configured | h2, configured "
        "| filter, fitted | h2, fitted |",
        "|--:|---|--:|--:|--:|--:|--:|",
    ]
    for row in rows:
        cells = []
        for model in ("configured_model", "fitted_model"):
            m = row[model]
            cells += [f"{m[kind]:.4f} ({m[kind] / m[kind + '_predicted']:.2f})" for kind in ("kf", "h2")]
        lines.append(
            f"| {row['n']} | {row['traffic']} | {row['fitted']['q']:.2f} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def main(runs: int, out: Path) -> dict:
    results = {"machine": describe(REPO), "runs": runs, "rows": []}
    for n in SIZES:
        for traffic in TRAFFIC:
            results["rows"].append(measure(n, traffic, runs))
            print(f"{n} vehicles, {traffic}: done", flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(markdown(results["rows"]))
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="seeded noise draws per traffic and model")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "traffic.json")
    arguments = parser.parse_args()
    main(arguments.runs, arguments.out)
