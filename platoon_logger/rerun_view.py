"""The Rerun recording of a run: one layout for the live logger and for replays.

Entities (timelines ``step`` and ``sim_time``):

- ``vehicle/<i>/position/<m>/estimate`` and ``.../truth``: vehicle i's estimate of
  vehicle m's position beside the true one;
- ``mse/vehicle/<i>``: squared error of vehicle i's whole-platoon estimate, mean
  over its entries;
- ``network``: the communication graph (static).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from platoon.config import Config
from platoon.model import state_indices
from platoon_logger.traffic import RunTraffic

__all__ = ["write_recording"]


def _columns(steps: np.ndarray, T: float) -> list:
    return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=steps * T)]


def write_recording(path: str | Path, run: str, config: Config, traffic: RunTraffic) -> Path:
    """Write ``traffic`` as a Rerun recording (``.rrd``) at ``path``."""
    path = Path(path)
    recording = rr.RecordingStream("platoon", recording_id=run)
    recording.save(path)
    T = config.platoon.T
    network = config.network
    recording.log(
        "network",
        rr.GraphNodes(
            node_ids=[str(v) for v in network.vehicles], labels=[f"vehicle {v}" for v in network.vehicles]
        ),
        rr.GraphEdges(edges=[(str(s), str(d)) for s, d in network.links], graph_type="directed"),
        static=True,
    )
    truth_steps = np.array(sorted(traffic.truth), dtype=np.int64)
    truth = np.array([traffic.truth[k] for k in truth_steps]) if truth_steps.size else np.empty((0, 0))
    for vehicle, by_step in sorted(traffic.estimates.items()):
        steps = np.array(sorted(by_step), dtype=np.int64)
        if not steps.size:
            continue
        vehicles = by_step[steps[0]][0]
        xhat = np.array([by_step[k][1] for k in steps])
        known = np.isin(steps, truth_steps)
        states = state_indices(vehicles)
        x = truth[np.searchsorted(truth_steps, steps[known])][:, states]
        for slot, other in enumerate(vehicles):
            entity = f"vehicle/{vehicle}/position/{other}"
            recording.send_columns(
                f"{entity}/estimate",
                indexes=_columns(steps, T),
                columns=rr.Scalars.columns(scalars=xhat[:, 3 * slot]),
            )
            recording.send_columns(
                f"{entity}/truth",
                indexes=_columns(steps[known], T),
                columns=rr.Scalars.columns(scalars=x[:, 3 * slot]),
            )
        mse = ((x - xhat[known]) ** 2).mean(axis=1)
        recording.send_columns(
            f"mse/vehicle/{vehicle}",
            indexes=_columns(steps[known], T),
            columns=rr.Scalars.columns(scalars=mse),
        )
    recording.flush()
    recording.disconnect()
    return path
