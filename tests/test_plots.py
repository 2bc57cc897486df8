"""Figures that can be read: running means over noisy curves, one colour per vehicle everywhere."""

from __future__ import annotations

import numpy as np
import pytest

from platoon.core.plots import (
    LABEL_FAILURES,
    MsePanel,
    plot_mse,
    running_mean,
    scenario_label,
    vehicle_colour,
)
from platoon_logger.estimates import EstimateStore
from platoon_logger.rerun_view import series_style, truth_series, vehicle_series


@pytest.mark.parametrize(
    ("values", "window", "expected"),
    [
        ([0, 1, 2, 3, 4, 5], 3, [0.5, 1, 2, 3, 4, 4.5]),  # centred; fewer samples at the ends
        ([1, 2], 5, [1.5, 1.5]),  # a window longer than the curve
        ([0, 1, np.nan, 3, 4], 3, [0.5, 0.5, np.nan, 3.5, 3.5]),  # a missing sample: left out, not drawn
        ([2, 4, 6], 1, [2, 4, 6]),
    ],
)
def test_running_mean_is_the_centred_mean_over_what_is_there(values, window, expected):
    np.testing.assert_allclose(running_mean(np.array(values, dtype=float), window), expected)


def test_each_vehicle_keeps_its_colour_in_every_figure():
    assert vehicle_colour(1) == "C0" and vehicle_colour(4) == "C3" and vehicle_colour(11) == "C0"


def test_in_rerun_an_estimate_and_its_truth_share_the_colour_of_the_vehicle_they_are_about():
    def colour(entity):
        return tuple(series_style(entity).colors.as_arrow_array().to_pylist()[0].to_bytes(4, "big")[:3])

    estimate, truth = colour("vehicle/1/position/3"), colour("truth/position/3")
    assert estimate == colour("vehicle/2/position/3") == colour("vehicle/4/error/3")
    assert truth != estimate and all(t >= e for t, e in zip(truth, estimate, strict=True))  # lighter
    assert colour("mse/vehicle/3") == estimate and colour("vehicle/1/position/2") != estimate
    assert series_style("network") is None


def test_in_rerun_a_vehicle_s_series_follow_its_estimate_through_a_failure_and_back():
    """Vehicle 1 of 3 loses vehicle 3 at step 2, and has it back at 4 (a heal): each series holds
    the steps of the vehicles it is about, in order; a step with no true state is left out."""
    truth = {k: np.arange(9.0) + 10 * k for k in range(1, 6)}
    full, without_3 = (1, 2, 3), (1, 2)
    estimates = EstimateStore(full)
    for k in (1, 4, 5):
        estimates.put(1, k, full, truth[k] + 0.5)
    for k in (2, 3):
        estimates.put(1, k, without_3, truth[k][:6] - 1.0)
    estimates.put(1, 6, full, np.zeros(9))  # a step with no true state
    placed = truth[5] + 0.5
    placed[6] = np.nan  # vehicle 3 only placed in formation: not an estimate
    estimates.put(1, 5, full, placed)
    series = vehicle_series(1, estimates, truth)
    steps, values = series["vehicle/1/position/3"]
    np.testing.assert_array_equal(steps, [1, 4, 5])
    np.testing.assert_array_equal(values, [truth[1][6] + 0.5, truth[4][6] + 0.5, np.nan])
    steps, values = series["vehicle/1/error/2"]
    np.testing.assert_array_equal(steps, [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(values, [0.5, -1.0, -1.0, 0.5, 0.5])
    steps, values = series["mse/vehicle/1"]
    np.testing.assert_array_equal(steps, [1, 2, 3, 4, 5])
    np.testing.assert_allclose(values[:4], np.log10([0.25, 1.0, 1.0, 0.25]))
    assert np.isnan(values[4])


def test_in_rerun_the_truth_is_one_series_a_vehicle_not_one_per_vehicle_that_estimates_it():
    """Each vehicle's panel shows every true position beside its estimates: logged with each of
    them, the truth was a third of a recording (1,024 series at 32 vehicles, not 32)."""
    truth = {k: np.arange(9.0) + 10 * k for k in (1, 2, 4)}  # step 3's true state lost
    estimates = EstimateStore((1, 2, 3))
    for k in (1, 2, 4):
        estimates.put(2, k, (1, 2, 3), truth[k] + 1.0)
    series = truth_series((1, 2, 3), truth)
    assert sorted(series) == ["truth/position/1", "truth/position/2", "truth/position/3"]
    steps, values = series["truth/position/2"]
    np.testing.assert_array_equal(steps, [1, 2, 4])
    np.testing.assert_array_equal(values, [truth[k][3] for k in (1, 2, 4)])
    assert not any("truth" in entity for entity in vehicle_series(2, estimates, truth))


def test_an_mse_figure_of_two_panels_with_a_switch_is_written(tmp_path):
    rng = np.random.default_rng(3)
    mse = rng.exponential(0.02, size=(301, 4, 4))
    panel = MsePanel("nominal", 0.1, (1, 2, 3, 4), mse, mse.mean(axis=1), events=[(150, "node-3")])
    path = plot_mse([panel, panel], tmp_path / "mse.png")
    assert path.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    ("scenario", "label"),
    [
        ("nominal", "nominal"),
        ("node-7+link-1-3+link-2-4", "node-7+link-1-3+link-2-4"),
        (
            "+".join(f"link-{v}-{v + 1}" for v in range(1, 65)),
            "link-1-2+... (64 failures)",
        ),
    ],
    ids=["nominal", f"{LABEL_FAILURES} failures", "a fade of 64 links"],
)
def test_a_scenario_is_named_in_a_plot_by_its_first_failures_and_their_count(scenario, label):
    assert scenario_label(scenario) == label
