"""The Rerun recording of a run: one layout for the live logger and for replays.

Entities (timelines ``step`` and ``sim_time``):

- ``vehicle/<i>/position/<m>``: vehicle i's estimate of vehicle m's position, and
  ``vehicle/<i>/error/<m>`` its difference from the true one;
- ``truth/position/<m>``: vehicle m's true position, once for the whole run (each vehicle's
  panel shows it beside the estimates: logged with each, it was a third of a recording);
- ``mse/vehicle/<i>``: log10 of the squared error of vehicle i's whole-platoon
  estimate, mean over its entries (Rerun's plots have no log axis, so the values are);
- ``mse/switch/<i>``: a marker on that curve at each of vehicle i's topology switches;
- ``network``: the communication graph over time: dead vehicles red, working links only;
- ``events/vehicle/<i>``: vehicle i's topology switches, as text at their step;
- ``events/alarms/<i>``: vehicle i's alarms about what its neighbours sent;
- ``events/logger``: each gap in the log (a logger died, another took over), at its last step.

A default blueprint lays out one panel per vehicle, then MSE, network and events.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from platoon.core.config import Config
from platoon.core.errors import PlatoonError
from platoon.core.graph import Network, surviving_network
from platoon.core.model import state_indices
from platoon_logger.estimates import EstimateStore
from platoon_logger.mcap_log import GAP_CAUSES
from platoon_logger.traffic import RunTraffic

__all__ = ["series_style", "stream_recording", "truth_series", "vehicle_series", "write_recording"]

#: One colour per vehicle, matplotlib's tab10 (as in the PNG figures), as RGB.
_PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)


def _colour(vehicle: int | str) -> tuple[int, int, int]:
    """Vehicle ``vehicle``'s colour (an id, or an entity path's part naming one)."""
    return _PALETTE[(int(vehicle) - 1) % len(_PALETTE)]


def series_style(entity: str) -> rr.SeriesLines | None:
    """The line style of a time series: the colour of the vehicle it is about.

    A vehicle's estimate of vehicle m and m's truth share m's colour (the truth
    lighter and thinner), and so does the error; an MSE curve has the colour of
    the vehicle whose estimate it scores. None for what is not a line.
    """
    parts = entity.split("/")
    match parts:
        case ["vehicle", _, "position", other]:
            return rr.SeriesLines(colors=[_colour(other)], widths=[2.0], names=f"estimate of {other}")
        case ["truth", "position", other]:
            lighter = tuple(c + (255 - c) // 2 for c in _colour(other))
            return rr.SeriesLines(colors=[lighter], widths=[1.0], names=f"truth of {other}")
        case ["vehicle", _, "error", other]:
            return rr.SeriesLines(colors=[_colour(other)], names=f"error on {other}")
        case ["mse", "vehicle", vehicle]:
            return rr.SeriesLines(colors=[_colour(vehicle)], names=f"vehicle {vehicle}, log10 MSE")
    return None


#: Time series by entity: ``entity -> ((m,) steps, (m,) values)``.
Series = dict[str, tuple[np.ndarray, np.ndarray]]

#: A perfect estimate would have log10 MSE of minus infinity; plot it at this floor instead.
_MSE_FLOOR = 1e-12


def _blueprint(vehicles: tuple[int, ...]) -> rrb.Blueprint:
    """One panel per vehicle (positions, then errors), then MSE, the network and the events."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                *[
                    rrb.TimeSeriesView(
                        origin=f"vehicle/{v}/position",
                        contents=["$origin/**", "/truth/position/**"],
                        name=f"vehicle {v}: positions",
                    )
                    for v in vehicles
                ]
            ),
            rrb.Horizontal(
                *[
                    rrb.TimeSeriesView(origin=f"vehicle/{v}/error", name=f"vehicle {v}: position errors")
                    for v in vehicles
                ]
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="mse", name="log10 MSE per vehicle, switches marked"),
                rrb.GraphView(origin="network", name="network"),
                rrb.TextLogView(origin="events", name="topology switches"),
            ),
        ),
        collapse_panels=True,
    )


def _log_network(
    recording: rr.RecordingStream, nominal: Network, dead: frozenset, down: frozenset, step: int, T: float
) -> None:
    """The network at ``step``: dead vehicles in red, only the links still working."""
    recording.set_time("step", sequence=step)
    recording.set_time("sim_time", duration=step * T)
    working = surviving_network(nominal, dead, down).links
    recording.log(
        "network",
        rr.GraphNodes(
            node_ids=[str(v) for v in nominal.vehicles],
            labels=[f"vehicle {v}" + (" (dead)" if v in dead else "") for v in nominal.vehicles],
            colors=[(220, 50, 50) if v in dead else (60, 180, 90) for v in nominal.vehicles],
        ),
        rr.GraphEdges(edges=[(str(s), str(d)) for s, d in working], graph_type="directed"),
    )


def _columns(steps: np.ndarray, T: float) -> list:
    return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=steps * T)]


def vehicle_series(vehicle: int, estimates: EstimateStore, truth: Mapping[int, np.ndarray]) -> Series:
    """The time series of vehicle ``vehicle``'s estimates, as ``entity -> (steps, values)``.

    For each vehicle ``m`` it estimated: ``vehicle/<i>/position/<m>``
    (``xhat^{i,m}_p``) and ``vehicle/<i>/error/<m>`` (``xhat^{i,m}_p - x^m_p``);
    and ``mse/vehicle/<i>``, ``log10 max(mean((x - xhat)^2), floor)`` over the
    states it estimated. Steps ascend; only steps with a true state count.

    Parameters
    ----------
    vehicle : int
    estimates : EstimateStore
        Every vehicle's estimates (``RunTraffic.estimates``). After a failure an
        estimate covers fewer vehicles: the steps of each set are computed together.
    truth : mapping of step -> (3n,) array
        The true state of the whole configured platoon.
    """
    steps, sets, rows = estimates.track(vehicle)
    known = np.array([k in truth for k in steps.tolist()], dtype=bool)
    steps, sets, rows = steps[known], sets[known], rows[known]
    x_all = np.array([truth[k] for k in steps.tolist()]).reshape(len(steps), rows.shape[1])
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for index in np.unique(sets).tolist():
        vehicles, chosen = estimates.vehicle_sets[index], sets == index
        k = steps[chosen]
        states = state_indices(vehicles)
        xhat, x = rows[chosen][:, states], x_all[chosen][:, states]  # (steps, 3 len(vehicles))
        for slot, other in enumerate(vehicles):
            p_hat, p = xhat[:, 3 * slot], x[:, 3 * slot]
            parts[f"vehicle/{vehicle}/position/{other}"].append((k, p_hat))
            parts[f"vehicle/{vehicle}/error/{other}"].append((k, p_hat - p))
        parts[f"mse/vehicle/{vehicle}"].append(
            (k, np.log10(np.maximum(np.mean((x - xhat) ** 2, axis=1), _MSE_FLOOR)))
        )
    series = {}
    for entity, pieces in parts.items():
        k, values = (np.concatenate(column) for column in zip(*pieces, strict=True))
        order = np.argsort(k, kind="stable")  # a set of vehicles may come back (a heal)
        series[entity] = (k[order], values[order])
    return series


def truth_series(vehicles: tuple[int, ...], truth: Mapping[int, np.ndarray]) -> Series:
    """``truth/position/<m>``: ``x^m_p`` of each of ``vehicles`` (the configured platoon, in state
    order) at every step with a true state, as ``entity -> (steps, values)``, steps ascending."""
    steps = np.array(sorted(truth), dtype=int)
    x = np.array([truth[k] for k in steps.tolist()]).reshape(len(steps), 3 * len(vehicles))
    return {f"truth/position/{m}": (steps, x[:, 3 * slot]) for slot, m in enumerate(vehicles)}


def write_recording(path: str | Path, run: str, config: Config, traffic: RunTraffic) -> Path:
    """Write ``traffic`` as a Rerun recording (``.rrd``) at ``path``.

    It is written beside ``path`` and renamed once complete, so a writer killed
    meanwhile (a logger the launcher stopped) leaves no torn recording there,
    only ``<path>.partial``: the launcher writes the run's recording itself
    when the logger's is missing.
    """
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    _record(run, config, traffic, lambda recording: recording.save(partial))
    partial.replace(path)
    return path


class StreamError(PlatoonError, RuntimeError):
    """The Rerun viewer (or server) a recording was streamed to stopped receiving it."""


def stream_recording(url: str, run: str, config: Config, traffic: RunTraffic) -> int:
    """Send ``traffic`` to the Rerun viewer (or server) at ``url``, ``rerun+http://HOST:PORT/proxy``.

    Returns the last step sent.

    Raises
    ------
    StreamError
        The connection broke (the viewer exited, say).
    """
    try:
        return _record(run, config, traffic, lambda recording: recording.connect_grpc(url))
    except RuntimeError as error:  # what the SDK raises for "gRPC connection severed"
        raise StreamError(
            f"the Rerun viewer at {url} stopped receiving: {str(error).splitlines()[0]}"
        ) from None


def _record(
    run: str, config: Config, traffic: RunTraffic, attach: Callable[[rr.RecordingStream], None]
) -> int:
    """Log ``traffic`` to a recording of run ``run`` whose sink ``attach`` sets; returns its last step."""
    recording = rr.RecordingStream("platoon", recording_id=run)
    attach(recording)
    last_step = _log_run(recording, config, traffic)
    recording.disconnect()
    return last_step


def _log_series(recording: rr.RecordingStream, series: Series, T: float) -> None:
    """Send each ``entity -> (steps, values)`` of ``series``, styled, then flush (Rerun's file
    sink would otherwise queue the whole recording)."""
    for entity, (steps, values) in series.items():
        style = series_style(entity)
        if style is not None:
            recording.log(entity, style, static=True)
        recording.send_columns(entity, indexes=_columns(steps, T), columns=rr.Scalars.columns(scalars=values))
    recording.flush()


def _log_run(recording: rr.RecordingStream, config: Config, traffic: RunTraffic) -> int:
    """Log every entity of ``traffic`` and the default blueprint to ``recording``, then flush it.

    Returns the last step logged (0 for a run without estimates).
    """
    T = config.platoon.T
    network = config.network
    _log_network(recording, network, frozenset(), frozenset(), step=0, T=T)
    _log_series(recording, truth_series(network.vehicles, traffic.truth), T)
    last_step = 0
    for vehicle in traffic.estimates:
        series = vehicle_series(vehicle, traffic.estimates, traffic.truth)
        switches = sorted({e.k for e in traffic.events if e.vehicle == vehicle and e.is_switch})
        mse_steps, mse_values = series.get(f"mse/vehicle/{vehicle}", (np.array([], int), np.array([])))
        mse = dict(zip(mse_steps.tolist(), mse_values.tolist(), strict=True))
        last_step = max([last_step, *mse])
        marked = [k for k in switches if k in mse]
        if marked:
            series[f"mse/switch/{vehicle}"] = (np.array(marked), np.array([mse[k] for k in marked]))
            recording.log(
                f"mse/switch/{vehicle}",
                rr.SeriesPoints(
                    names=f"vehicle {vehicle} switches",
                    markers="cross",
                    marker_sizes=6.0,
                    colors=[_colour(vehicle)],
                ),
                static=True,
            )
        _log_series(recording, series, T)
    for event in traffic.events:
        last_step = max(last_step, event.k)
        if event.is_switch:
            _log_network(recording, network, frozenset(event.dead), frozenset(event.down), event.k, T)
        recording.set_time("step", sequence=event.k)
        recording.set_time("sim_time", duration=event.k * T)
        recording.log(
            f"events/vehicle/{event.vehicle}",
            rr.TextLog(
                f"vehicle {event.vehicle} -> {event.scenario} ({event.reason})", level=rr.TextLogLevel.WARN
            ),
        )
    for alarm in traffic.alarms:
        recording.set_time("step", sequence=alarm.k)
        recording.set_time("sim_time", duration=alarm.k * T)
        recording.log(
            f"events/alarms/{alarm.vehicle}",
            rr.TextLog(
                f"vehicle {alarm.vehicle}: vehicle {alarm.suspect}'s {alarm.test} is off about"
                f" {alarm.target} ({alarm.statistic:.3g} > {alarm.threshold:.3g})",
                level=rr.TextLogLevel.ERROR,
            ),
        )
    for gap in traffic.logger_gaps:
        k = gap["last_step_before"] or 0
        recording.set_time("step", sequence=k)
        recording.set_time("sim_time", duration=k * T)
        recording.log(
            "events/logger",
            rr.TextLog(
                f"no logger recorded for {gap['seconds']:.2f} s, until step {gap['first_step_after']}"
                f" ({GAP_CAUSES[gap['cause']]})",
                level=rr.TextLogLevel.ERROR,
            ),
        )
    for mark in traffic.hosts:
        recording.set_time("step", sequence=mark.k)
        recording.set_time("sim_time", duration=mark.k * T)
        recording.log(
            f"events/hosts/{mark.host}",
            rr.TextLog(
                f"host {mark.host} " + ("reachable again" if mark.reachable else "cut off from the logger"),
                level=rr.TextLogLevel.INFO if mark.reachable else rr.TextLogLevel.ERROR,
            ),
        )
    recording.send_blueprint(_blueprint(network.vehicles))
    recording.flush()
    return last_step
