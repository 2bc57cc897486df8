"""The minimum-covariance design: exact gradient, the covariance it minimises, the rho bound."""

import json
import subprocess
import sys

import numpy as np
import pytest

from platoon.estimation import CentralizedKalman, ErrorModel, information_limit_mse
from platoon.graph import Network
from platoon.h2 import design_h2, h2_cost, local_kalman_gains
from platoon.model import VehicleModel
from tests.conftest import PAPER

MODEL = VehicleModel(T=0.1, tau=0.5)
NETWORK = Network((1, 2, 3, 4), ((1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3), (4, 1), (1, 4), (1, 3)))
Q, R = 0.1, 0.04


@pytest.mark.parametrize("max_rho", [None, 0.95])
def test_gradient_matches_finite_differences(max_rho):
    error_model = ErrorModel(MODEL, NETWORK)
    G = local_kalman_gains(error_model, Q, R)
    _, gradient = h2_cost(error_model, G, Q, R, max_rho)
    rng = np.random.default_rng(3)
    for _ in range(3):
        direction = [rng.normal(size=g.shape) for g in G]
        h = 1e-6
        plus, _ = h2_cost(error_model, [g + h * d for g, d in zip(G, direction, strict=True)], Q, R, max_rho)
        minus, _ = h2_cost(error_model, [g - h * d for g, d in zip(G, direction, strict=True)], Q, R, max_rho)
        analytic = sum(float((g * d).sum()) for g, d in zip(gradient, direction, strict=True))
        assert (plus - minus) / (2 * h) == pytest.approx(analytic, rel=1e-5)


def test_h2_gains_come_close_to_the_centralized_filter():
    error_model = ErrorModel(MODEL, NETWORK)
    result = design_h2(error_model, Q, R)
    gains = error_model.full_gains(result.reduced_gains)
    mse = error_model.steady_state_mse(gains, Q, R)
    centralized = CentralizedKalman.design(MODEL, 4, Q, R).steady_state_mse()
    assert result.rho < 1
    assert mse[:, 0].mean() / centralized[0] <= 1.15  # CCL is at 2-3.5x here
    assert result.objective == pytest.approx(h2_cost(error_model, result.reduced_gains, Q, R)[0])
    assert result.objective < h2_cost(error_model, local_kalman_gains(error_model, Q, R), Q, R)[0]
    # The objective weighs each entry by the centralized filter's variance: the ratios' sum.
    P = np.diag(error_model.steady_state_covariance(gains, Q, R))
    assert result.objective == pytest.approx(
        np.sum(P / np.tile(np.diag(CentralizedKalman.design(MODEL, 4, Q, R).P), 4))
    )


def test_the_rho_bound_is_kept():
    error_model = ErrorModel(MODEL, NETWORK)
    bounded = design_h2(error_model, Q, R, max_rho=0.76)
    assert bounded.rho <= 0.76
    mse = error_model.steady_state_mse(error_model.full_gains(bounded.reduced_gains), Q, R)
    centralized = CentralizedKalman.design(MODEL, 4, Q, R).steady_state_mse()
    assert mse[:, 0].mean() / centralized[0] <= 1.5


def test_platoon_design_h2_with_a_rho_bound_for_every_scenario(tmp_path):
    command = [
        sys.executable,
        "-m",
        "platoon.cli",
        "design",
        str(PAPER),
        "--method",
        "h2",
        "--max-rho",
        "0.8",
        "--out",
        str(tmp_path),
    ]
    done = subprocess.run(command, capture_output=True, text=True, check=False, timeout=600)
    assert done.returncode == 0, done.stderr
    design = json.loads((tmp_path / "design.json").read_text())
    assert len(design["scenarios"]) == 14
    for record in design["scenarios"]:
        assert record["method"] == "h2" and record["max_rho"] == 0.8
        assert record["rho"] <= 0.8, record["id"]
        assert 1.0 < record["mse_ratio"]["p"] < 5.0  # a tight bound costs accuracy on weak links


def test_information_limit_lies_between_the_centralized_filter_and_every_distributed_gain():
    centralized = CentralizedKalman.design(MODEL, 4, Q, R).steady_state_mse()
    limit = information_limit_mse(MODEL, NETWORK, Q, R)
    assert limit[:, 0].mean() / centralized[0] == pytest.approx(1.12, abs=0.01)
    np.testing.assert_allclose(limit[2], centralized, rtol=1e-6)  # vehicle 3 hears everyone directly
    complete = Network((1, 2, 3), ((1, 2), (2, 1), (2, 3), (3, 2), (1, 3), (3, 1)))
    np.testing.assert_allclose(
        information_limit_mse(MODEL, complete, Q, R),
        np.tile(CentralizedKalman.design(MODEL, 3, Q, R).steady_state_mse(), (3, 1)),
        rtol=1e-6,
    )
    error_model = ErrorModel(MODEL, NETWORK)
    h2 = error_model.steady_state_mse(
        error_model.full_gains(design_h2(error_model, Q, R).reduced_gains), Q, R
    )
    assert np.all(h2[:, :3] >= limit[:, :3] * (1 - 1e-9))  # a lower bound, as it must be
