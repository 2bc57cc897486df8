"""Which network a vehicle runs on after failures, and how its estimate follows the change.

Pure functions: the agent process calls them, the tests call them directly.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from platoon.core.observer import LocalObserver, normalise_weights

__all__ = ["project_estimate", "restrict_observer"]


def project_estimate(
    xhat: np.ndarray, vehicles: tuple[int, ...], target: tuple[int, ...], h: float, D: float
) -> np.ndarray:
    """Carry an estimate over ``vehicles`` to one over ``target`` (state order of each).

    Vehicles in both keep their states. A vehicle new to the estimate (one that
    rejoined) starts in formation behind its nearest known predecessor,
    ``p = p_pred - (id - id_pred)(h v_pred + D)``, ``v = v_pred``, ``a = 0`` (ahead of
    its nearest successor if it has no predecessor), which is where a platoon
    that holds its spacing puts it.
    """
    known = {v: xhat[3 * slot : 3 * slot + 3] for slot, v in enumerate(vehicles)}
    out = np.empty(3 * len(target))
    for slot, vehicle in enumerate(target):
        if vehicle in known:
            out[3 * slot : 3 * slot + 3] = known[vehicle]
            continue
        ahead = [v for v in known if v < vehicle]
        anchor = max(ahead) if ahead else min(known)
        p, v, _ = known[anchor]
        out[3 * slot : 3 * slot + 3] = (p - (vehicle - anchor) * (h * v + D), v, 0.0)
    return out


def restrict_observer(local: LocalObserver, vehicles: tuple[int, ...], heard: Iterable[int]) -> LocalObserver:
    """A stop-gap observer over ``vehicles`` from a larger one, until proper gains exist.

    Keeps the rows and columns of ``K`` for those vehicles and renormalises the
    weights over the in-neighbours still ``heard`` (alive, link up). Not
    designed: it is what a vehicle runs while the gains for a failure set the
    book lacks are computed, or for good when no stabilising gain exists.
    """
    keep = np.concatenate(
        [np.arange(3 * local.vehicles.index(v), 3 * local.vehicles.index(v) + 3) for v in vehicles]
    )
    heard = set(heard) | {local.vehicle}
    in_neighbors = tuple(j for j in local.in_neighbors if j in heard and j in vehicles)
    rows = [local.in_neighbors.index(j) for j in in_neighbors]
    columns = [local.vehicles.index(v) for v in vehicles]
    weights = normalise_weights(local.weights[np.ix_(rows, columns)], in_neighbors.index(local.vehicle))
    return LocalObserver(
        local.vehicle,
        vehicles,
        in_neighbors,
        weights,
        local.A_g[np.ix_(keep, keep)],
        local.K[np.ix_(keep, keep)],
    )
