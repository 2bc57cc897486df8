"""The in-process simulation against theory: Lyapunov and Riccati predictions, determinism."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from platoon.core.config import parse_config
from platoon.core.estimation import CentralizedKalman
from platoon.core.gainbook import load_vehicle_gains
from platoon.core.plant import Plant
from platoon.core.simulation import predicted_mse, simulate
from tests.conftest import paper_data


def _nominal(config, book):
    return {v: load_vehicle_gains(book, v, config.model)["nominal"] for v in config.network.vehicles}


def test_steady_state_mse_matches_the_lyapunov_prediction(fast_config, fast_gain_book):
    observers = _nominal(fast_config, fast_gain_book)
    result = simulate(fast_config, observers, steps=6000, seed=11, runs=4)
    simulated = result.mse()[500:].mean(axis=0)  # (n, 4)
    predicted = predicted_mse(fast_config, observers)
    np.testing.assert_allclose(simulated.mean(axis=0), predicted.mean(axis=0), rtol=0.1)
    np.testing.assert_allclose(simulated[:, 0], predicted[:, 0], rtol=0.15)  # each vehicle's position


def test_centralized_filter_matches_its_riccati_covariance(fast_config, fast_gain_book):
    result = simulate(fast_config, _nominal(fast_config, fast_gain_book), steps=6000, seed=5, runs=2)
    kalman = CentralizedKalman.design(
        fast_config.model, 4, fast_config.inputs.variance, fast_config.noise_variance
    )
    np.testing.assert_allclose(result.kalman_mse()[500:].mean(axis=0), kalman.steady_state_mse(), rtol=0.1)
    # The distributed estimate cannot beat the centralized one (vehicle 3, which hears everyone,
    # can match it: allow for the sampling noise of 2 x 5500 samples).
    assert np.all(result.mse()[500:].mean(axis=0)[:, 0] > 0.9 * kalman.steady_state_mse()[0])


def test_simulation_is_reproducible_from_its_seed(fast_config, fast_gain_book):
    observers = _nominal(fast_config, fast_gain_book)
    first = simulate(fast_config, observers, steps=50, seed=3)
    again = simulate(fast_config, observers, steps=50, seed=3)
    other = simulate(fast_config, observers, steps=50, seed=4)
    np.testing.assert_array_equal(first.estimates, again.estimates)
    assert not np.allclose(first.truth, other.truth)


def test_platoon_starts_in_formation(fast_config, fast_gain_book):
    result = simulate(fast_config, _nominal(fast_config, fast_gain_book), steps=1, seed=0)
    prior = result.estimates[0, 0, 0].reshape(4, 3)
    gaps = -np.diff(prior[:, 0])
    np.testing.assert_allclose(gaps, fast_config.platoon.h * prior[:-1, 1] + fast_config.platoon.D)


def _simulate(*arguments: object) -> subprocess.CompletedProcess:
    """``platoon simulate`` with ``arguments`` as its own process, its output captured."""
    command = [sys.executable, "-m", "platoon.cli", "simulate", *map(str, arguments)]
    return subprocess.run(command, capture_output=True, text=True, check=False)


def test_simulate_all_writes_the_three_experiments(fast_config_path, fast_gain_book, tmp_path):
    done = _simulate(
        fast_config_path, "--scenario", "all", "--gains", fast_gain_book, "--out", tmp_path, "--steps", "200"
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    by_id = {entry["scenario"]: entry for entry in summary["scenarios"]}
    assert list(by_id) == ["nominal", "link-1-3", "node-3"]
    assert [by_id[s]["paper_rho"] for s in by_id] == [0.76, 0.81, 0.79]
    assert set(by_id["node-3"]["mse"]) == {"1", "2", "4"}
    for entry in by_id.values():
        assert entry["rho"] < 1
        for ratio in entry["ratio"].values():
            # Near the centralized filter: vehicle 3 hears everyone and matches it, up to the
            # sampling noise of 100 steps (the long-run bound is tested above).
            assert 0.7 < ratio["p"] < 3.0
    assert (tmp_path / "mse.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "link-1-3" in done.stdout


def test_unknown_scenario_is_a_clear_error(fast_config_path, fast_gain_book, tmp_path):
    done = _simulate(fast_config_path, "--scenario", "node-9", "--gains", fast_gain_book, "--out", tmp_path)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "scenario 'node-9' is not in the gain book" in done.stderr


@pytest.mark.parametrize("steps", ["0", "-3", "many"])
def test_bad_step_counts_are_refused(fast_config_path, steps):
    done = _simulate(fast_config_path, "--steps", steps)
    assert done.returncode == 2 and "Traceback" not in done.stderr


@pytest.mark.parametrize(("profile", "final_speed"), [("constant", 20.0), ("braking", 10.0)])
def test_cacc_plant_holds_the_spacing_while_the_leader_follows_its_profile(profile, final_speed):
    config = parse_config(
        paper_data(inputs={"model": "cacc", "variance": 1e-4, "profile": profile, "brake_at": 5.0})
    )
    plant = Plant(config, seed=2)
    for _ in range(600):
        plant.step()
    p, v, _ = plant.x.reshape(4, 3).T
    np.testing.assert_allclose(v, final_speed, atol=0.3)
    np.testing.assert_allclose(p[:-1] - p[1:], config.platoon.h * v[1:] + config.platoon.D, atol=0.5)


def test_the_observer_tracks_a_cacc_platoon_it_does_not_model(fast_config, fast_gain_book):
    config = replace(fast_config, inputs=replace(fast_config.inputs, model="cacc", profile="braking"))
    result = simulate(config, _nominal(config, fast_gain_book), steps=300, seed=1)
    assert result.mse()[100:, :, 0].mean() < 10 * config.noise_variance
