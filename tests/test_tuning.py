"""A model fitted to what was recorded: `platoon tune` and the innovation likelihood under it."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from platoon.core.config import load_config, parse_config
from platoon.core.plant import make_plant
from platoon.core.tuning import fit_variances, innovation_log_likelihood
from tests.conftest import FAST_DESIGN, paper_data, write_toml
from tests.launch import run_platoon

Q = 0.3  # the input variance the plant draws with; the configs below say the paper's 0.1


def _recorded(steps: int, seed: int, q: float = Q):
    config = parse_config(paper_data(inputs={"variance": q}), "plant.toml")
    plant = make_plant(config, seed)
    y, p = [], []
    for _ in range(steps):
        y.append(plant.step())
        p.append(plant.x[0::3].copy())
    return config.model, np.array(y), np.array(p)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_fit_and_its_interval_hold_the_variances_the_plant_drew_with(seed):
    model, y, p = _recorded(800, seed)
    with_truth, alone = fit_variances(model, y, p), fit_variances(model, y)
    for fit in (with_truth, alone):
        assert fit.input_interval[0] < Q < fit.input_interval[1], fit
        assert fit.noise_interval[0] < 0.04 < fit.noise_interval[1], fit
    assert with_truth.noise_from_truth and not alone.noise_from_truth
    # Told the truth, only q is fitted: the two fits agree on it.
    assert abs(with_truth.input_variance - alone.input_variance) < 0.05 * Q


def test_the_likelihood_is_highest_near_the_variances_the_plant_drew_with():
    model, y, _ = _recorded(600, seed=4)
    at = {q: innovation_log_likelihood(model, y, q, 0.04) for q in (0.03, 0.1, Q, 1.0, 3.0)}
    assert max(at, key=at.get) == Q


def test_a_vehicle_not_measured_throughout_is_left_out_of_the_fit():
    model, y, p = _recorded(600, seed=5)
    gapped = y.copy()
    gapped[300:, 2] = np.nan  # vehicle 3 left the road
    fit, whole = fit_variances(model, gapped, p), fit_variances(model, y, p)
    assert fit.samples == 600 * 3 and whole.samples == 600 * 4
    assert np.isfinite(fit.input_variance)


def _tune(*arguments: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "platoon.cli", "tune", *arguments], capture_output=True, text=True, timeout=600
    )


@pytest.mark.processes
@pytest.mark.slow
def test_platoon_tune_recovers_the_input_variance_of_a_recorded_run(tmp_path):
    """A run of the model's own plant with q = 0.3: fitted to its MCAP (starting from 0.1), within 10%."""
    config_path = write_toml(
        tmp_path / "drawn.toml", paper_data(design=FAST_DESIGN, name="drawn", inputs={"variance": Q})
    )
    out = tmp_path / "up"
    run_platoon(config_path, out, "--steps", "3000", "--gains", str(tmp_path / "gains"), timeout=900)
    tuned = _tune(str(out), "--out", str(tmp_path / "tuned.toml"))
    assert tuned.returncode == 0, tuned.stderr
    q = float(re.search(r"input variance q = ([0-9.e-]+)", tuned.stdout).group(1))
    assert abs(q - Q) < 0.1 * Q, tuned.stdout
    written, recorded = load_config(tmp_path / "tuned.toml"), load_config(config_path)
    assert written.inputs.variance == pytest.approx(q, rel=1e-3)
    assert written.name == "drawn-tuned" and written.network == recorded.network
    assert written.noise_variance == pytest.approx(0.04, rel=0.1)  # from the recorded truth
    # From the measurements alone, the noise variance too.
    alone = _tune(str(out / "traffic.mcap"), "--without-truth", "--out", str(tmp_path / "alone.toml"))
    assert alone.returncode == 0, alone.stderr
    r = float(re.search(r"noise variance r = ([0-9.e-]+)", alone.stdout).group(1))
    assert abs(r - 0.04) < 0.1 * 0.04 and "from the measurements alone" in alone.stdout


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda tmp: tmp / "nowhere", "no such"),
        (lambda tmp: (tmp / "empty").mkdir() or tmp / "empty", "no such"),
    ],
)
def test_platoon_tune_says_what_is_wrong_with_what_it_was_given(make, message, tmp_path):
    tuned = _tune(str(make(tmp_path)))
    assert tuned.returncode != 0 and "Traceback" not in tuned.stderr
    assert message in tuned.stderr.lower(), tuned.stderr
