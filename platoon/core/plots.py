"""Figures in the style of the paper's Figs. 3-5: MSE per vehicle over time."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on our machines

import matplotlib.pyplot as plt
import numpy as np

__all__ = ["MsePanel", "plot_mse"]

_ROWS = ((0, "position MSE [m²]"), (3, "MSE, all states"))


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
    """

    title: str
    T: float
    vehicles: Sequence[int]
    mse: np.ndarray
    kalman: np.ndarray
    events: Sequence[tuple[int, str]] = ()


def plot_mse(panels: Sequence[MsePanel], path: str | Path) -> Path:
    """Write the panels side by side to a PNG at ``path`` (log-scale MSE)."""
    figure, axes = plt.subplots(
        len(_ROWS), len(panels), figsize=(5 * len(panels), 6.4), squeeze=False, sharex="col"
    )
    for column, panel in enumerate(panels):
        t = panel.T * np.arange(panel.mse.shape[0])
        for row, (kind, label) in enumerate(_ROWS):
            axis = axes[row, column]
            for slot, vehicle in enumerate(panel.vehicles):
                axis.semilogy(t, panel.mse[:, slot, kind], label=f"vehicle {vehicle}")
            axis.semilogy(t, panel.kalman[:, kind], "k--", label="centralized KF")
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
        axes[0, column].set_title(panel.title)
        axes[0, column].legend(fontsize="small")
        axes[-1, column].set_xlabel("time [s]")
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
