"""Figures in the style of the paper's Figs. 3-5: MSE per vehicle over time."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on our machines

import matplotlib.pyplot as plt
import numpy as np

__all__ = [
    "LABEL_FAILURES",
    "LEGEND_VEHICLES",
    "MsePanel",
    "legend_below",
    "plot_mse",
    "running_mean",
    "scenario_label",
    "vehicle_colour",
]

_ROWS = ((0, "position MSE [m²]"), (3, "MSE, all states"))
#: Seconds of the running mean drawn over each MSE curve: one run's squared error is too noisy to read.
SMOOTHING = 2.0


#: Up to this many vehicles each has its own legend entry and its unsmoothed curve.
LEGEND_VEHICLES = 10
#: Failures a plot names in a scenario's label; of more, it names the first and counts them all
#: (a radio fade takes the 64 links of a 32-vehicle platoon down: its id ran over the figure).
LABEL_FAILURES = 3


def scenario_label(scenario: str) -> str:
    """A scenario id short enough for a plot: itself, or ``link-1-2+... (64 failures)``."""
    failures = scenario.split("+")
    if len(failures) <= LABEL_FAILURES:
        return scenario
    return f"{failures[0]}+... ({len(failures)} failures)"


def _curve_label(vehicles: Sequence[int], slot: int, many: bool) -> str:
    if not many:
        return f"vehicle {vehicles[slot]}"
    return f"vehicles {vehicles[0]}-{vehicles[-1]}, one curve each" if slot == 0 else "_nolegend_"


def vehicle_colour(vehicle: int) -> str:
    """The colour of vehicle ``vehicle`` (1-based) in every figure: matplotlib's tab10 cycle."""
    return f"C{(vehicle - 1) % 10}"


def running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Centred mean over ``window`` samples (fewer at the ends), NaN samples left out.

    Centred, so a fast decay at the start is not dragged along for a window.

    Parameters
    ----------
    values : (steps,) array
    window : int
        Samples per mean, at least 1 (an even one is widened by one).

    Returns
    -------
    (steps,) array
        ``mean(values[max(0, k - h) : k + h + 1])`` with ``h = window // 2`` at every ``k``
        that has a sample; NaN where ``values`` is.
    """
    h = window // 2
    present = ~np.isnan(values)
    # Cumulative sums with a leading 0: the sum over [a, b) is total[b] - total[a].
    total = np.concatenate([[0.0], np.cumsum(np.where(present, values, 0.0))])
    count = np.concatenate([[0], np.cumsum(present)])
    k = np.arange(len(values))
    low, high = np.maximum(k - h, 0), np.minimum(k + h + 1, len(values))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(present, (total[high] - total[low]) / (count[high] - count[low]), np.nan)


def legend_below(figure: plt.Figure, axis: plt.Axes) -> None:
    """One legend for the figure, below the plots, so it covers no data (3 entries a row per 5 inches)."""
    handles, labels = axis.get_legend_handles_labels()
    columns = max(1, min(len(labels), round(3 * figure.get_figwidth() / 5)))
    rows = -(-len(labels) // columns)
    figure.legend(handles, labels, loc="lower center", ncol=columns, fontsize="small", frameon=False)
    figure.tight_layout(rect=(0, (0.25 + 0.22 * rows) / figure.get_figheight(), 1, 1))


@dataclass(frozen=True)
class MsePanel:
    """One column of the figure: a scenario's per-vehicle MSE and the centralized baseline.

    Parameters
    ----------
    title : str
        Column title (scenario and rho).
    T : float
        Sampling interval, for the time axis.
    vehicles : sequence of int
        Vehicle ids, one curve each.
    mse : (steps + 1, n, 4) array
        MSE of each vehicle's whole-platoon estimate: p, v, a, all.
    kalman : (steps + 1, 4) array
        The same for the centralized Kalman filter.
    events : sequence of (step, label)
        Topology changes to mark with a vertical line.
    spans : sequence of (first step, last step, label)
        Stretches to shade (a host cut off, say).
    """

    title: str
    T: float
    vehicles: Sequence[int]
    mse: np.ndarray
    kalman: np.ndarray
    events: Sequence[tuple[int, str]] = ()
    spans: Sequence[tuple[int, int, str]] = ()


def plot_mse(panels: Sequence[MsePanel], path: str | Path) -> Path:
    """Write the panels side by side to a PNG at ``path`` (log-scale MSE, time in seconds).

    Each curve is drawn faint as it is and, over it, as a running mean over
    ``SMOOTHING`` seconds (centred); the legend sits below the plots.
    """
    figure, axes = plt.subplots(
        len(_ROWS), len(panels), figsize=(5 * len(panels), 6.4), squeeze=False, sharex="col"
    )
    for column, panel in enumerate(panels):
        t = panel.T * np.arange(panel.mse.shape[0])
        for row, (kind, label) in enumerate(_ROWS):
            axis = axes[row, column]
            window = max(1, round(SMOOTHING / panel.T))
            many = len(panel.vehicles) > LEGEND_VEHICLES  # then one legend entry for them all
            curves = [
                (panel.mse[:, slot, kind], vehicle_colour(v), _curve_label(panel.vehicles, slot, many))
                for slot, v in enumerate(panel.vehicles)
            ]
            for values, colour, name in [*curves, (panel.kalman[:, kind], "black", "centralized KF")]:
                if not many or colour == "black":  # 32 noisy curves would hide each other
                    axis.semilogy(t, values, color=colour, alpha=0.25, linewidth=0.6)
                width = 0.8 if many and colour != "black" else 1.6
                axis.semilogy(t, running_mean(values, window), color=colour, linewidth=width, label=name)
            for first, last, text in panel.spans:
                axis.axvspan(first * panel.T, last * panel.T, color="tab:red", alpha=0.08, label=text)
            for step, text in panel.events:
                axis.axvline(step * panel.T, color="grey", linestyle=":")
                if row == 0:
                    axis.annotate(
                        text,
                        (step * panel.T, 1),
                        xycoords=("data", "axes fraction"),
                        fontsize="small",
                        rotation=90,
                        va="top",
                        ha="right",
                    )
            axis.set_ylabel(label)
            axis.grid(True, which="both", alpha=0.3)
        axes[0, column].set_title("\n".join(textwrap.wrap(panel.title, 60)), fontsize="medium")
        axes[-1, column].set_xlabel("time [s]")
    legend_below(figure, axes[0, 0])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
