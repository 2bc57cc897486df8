"""Checks of a run's recorded estimates that several test modules share."""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Mapping

import numpy as np

from platoon.core.config import load_config
from platoon.core.gainbook import load_vehicle_gains
from platoon.core.observer import observer_step
from platoon.core.plant import planned_formation
from platoon.deploy.wire import Keys, WireError, parse_key
from platoon_logger.traffic import RunTraffic


def recorded_traffic(out, keys, records, gaps=()) -> RunTraffic:
    """The decoded ``records`` of the run in ``out``, for the platoon of the config it ran."""
    return RunTraffic.from_records(
        keys, load_config(out / "config.toml").network.vehicles, records, gaps=gaps
    )


def misses_that_explain(config, gains, traffic, vehicle, steps) -> int:
    """How many in-neighbour messages vehicle ``vehicle`` must have missed for its recorded estimates.

    Each step's estimate is recomputed from the recorded inputs, trying the fewest missing
    neighbours first; a step that no set of arrivals explains fails the test.
    """
    local = load_vehicle_gains(gains, vehicle, config.model)["nominal"]
    prior = planned_formation(config)
    others = [j for j in local.in_neighbors if j != vehicle]
    missed = 0
    for k in range(1, steps + 1):
        rows = np.array([traffic.estimates[j][k - 1][1] if k > 1 else prior for j in local.in_neighbors])
        ys = np.array([traffic.measurements[j][k] for j in local.in_neighbors])
        recorded = traffic.estimates[vehicle][k][1]
        for count in range(len(others) + 1):
            explained = any(
                np.allclose(
                    observer_step(local, rows, ys, np.array([j not in lost for j in local.in_neighbors])),
                    recorded,
                    rtol=0,
                    atol=1e-9,
                )
                for lost in itertools.combinations(others, count)
            )
            if explained:
                missed += count
                break
        else:
            raise AssertionError(f"vehicle {vehicle}'s estimate of step {k} matches no set of arrivals")
    return missed


def expected_counts(config, steps: int, keys: Keys) -> Counter:
    """Messages a nominal lockstep run of ``steps`` sends, per key (counters aside)."""
    counts = Counter({keys.truth: steps + 1, keys.stop: 1})
    for v in config.network.vehicles:
        counts[keys.meas(v)] = counts[keys.est(v)] = steps
    for src, dst in config.links:
        counts[keys.link(src, dst)] = steps * config.exchanges  # a message a round
    return counts


def publisher(topic: str, keys: Keys) -> str | None:
    """The process that publishes on ``topic``: the plant, or the vehicle its key names (the
    sender of a link); None for counters, which no process counts as sent, or a key of no kind.

    On one host, that is: over several, a host's ``sensors-<host>`` process publishes the
    measurements of its vehicles (the tests of those runs count every key instead).
    """
    try:
        kind, parts = parse_key(keys, topic)
    except WireError:
        return None
    if kind in ("meas", "truth", "stop", "fault"):
        return "plant"
    if kind == "link":
        return f"vehicle-{parts['src']}"
    return f"vehicle-{parts['i']}" if kind in ("est", "topology", "announce", "alarm") else None


def unlogged(keys: Keys, stats: Mapping[str, Mapping[str, int]], topics: Mapping[str, int]) -> Counter:
    """Per process, how many of the messages it says it sent (``stats``: its counters) the log
    lacks (``topics``: the log's messages per key); the logger's own counters aside."""
    logged: Counter = Counter()
    for topic, n in topics.items():
        logged[publisher(topic, keys)] += n
    sent = {role: counts["sent"] for role, counts in stats.items() if role != "logger"}
    return Counter({role: n - logged[role] for role, n in sent.items()})
