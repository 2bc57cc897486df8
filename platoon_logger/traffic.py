"""A run's traffic decoded into arrays: truth, measurements, every vehicle's estimates, counters.

Built from :class:`platoon_logger.mcap_log.Record` lists, or read straight from
a run's MCAP files one message at a time, so the Rerun recording and the run's
summary are computed the same way from the same bytes.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from platoon.deploy.wire import (
    Alarm,
    Estimate,
    Keys,
    LinkGap,
    LinkMessage,
    LogDecoder,
    Measurement,
    Message,
    RoundMessage,
    Stats,
    Stop,
    Topology,
    Truth,
    WireError,
    parse_key,
)
from platoon_logger.estimates import EstimateStore
from platoon_logger.hosts import HOSTS_TOPIC, HostMark, decode_mark
from platoon_logger.mcap_log import LOGGER_MARKS, LogGap, Record, RunLog

__all__ = ["RunTraffic"]


@dataclass
class RunTraffic:
    """Decoded messages of one run.

    Attributes
    ----------
    vehicles : tuple of int
        The configured platoon (``config.network.vehicles``).
    truth : dict k -> (3n,) array
        True platoon state per step (all configured vehicles).
    measurements : dict vehicle -> dict k -> float
        Every position measurement the plant published.
    estimates : EstimateStore
        Every estimate each vehicle published, ``estimates[vehicle][k] ->
        (vehicles, (N,) array)`` (NaN for the vehicles it said it only placed
        in formation, a step or two after a partition healed).
    topics : Counter
        Messages per key expression.
    rejected : Counter
        Messages that failed to decode, or that name vehicles outside the
        platoon (a true state of other vehicles, an estimate by or of one that
        is not in it), by key expression.
    stats : dict role -> counts
        The counters each process published at its end.
    links : Counter
        Link messages per key expression.
    gaps : Counter
        Gap markers (messages the emulated network dropped) per link key.
    events : list of Topology
        Every topology switch, in the order logged.
    alarms : list of Alarm
        Every alarm a vehicle raised about a neighbour's message (:mod:`platoon.core.monitor`).
    logger_gaps : list of dict
        Each time no logger recorded: ``cause`` (``restart``: one died, another
        took over, between two segments of the log; ``session``: the router
        closed the logger's session), ``seconds``, ``last_step_before``,
        ``first_step_after`` (the true states recorded on either side; None
        where there was none).
    hosts : list of HostMark
        Each time the logger's side lost or regained a host (a partition, a
        host that died), as the logger marked it.
    truth_routed : dict k -> int
        When the first router stamped each step's true state [ns since the epoch].
    estimates_routed : dict k -> int
        When it stamped each step's last estimate (of any vehicle).
    last_step : int or None
        Step of the plant's stop message, if it was recorded: the last stop
        before the plant's counters (the plant sends them right after its stop)
        that names the last step with a true state (the plant stops at the
        step it published last). A stop from anyone else that breaks either
        rule does not move it.
    """

    vehicles: tuple[int, ...]
    truth: dict[int, np.ndarray] = field(default_factory=dict)
    measurements: dict[int, dict[int, float]] = field(default_factory=lambda: defaultdict(dict))
    estimates: EstimateStore = field(init=False)
    topics: Counter = field(default_factory=Counter)
    rejected: Counter = field(default_factory=Counter)
    stats: dict[str, dict[str, int]] = field(default_factory=dict)
    links: Counter = field(default_factory=Counter)
    gaps: Counter = field(default_factory=Counter)
    events: list[Topology] = field(default_factory=list)
    alarms: list[Alarm] = field(default_factory=list)
    truth_routed: dict[int, int] = field(default_factory=dict)
    estimates_routed: dict[int, int] = field(default_factory=dict)
    last_step: int | None = None
    logger_gaps: list[dict[str, Any]] = field(default_factory=list)
    hosts: list[HostMark] = field(default_factory=list)
    _plant_finished: bool = field(default=False, repr=False)
    _truth_records: list[tuple[Record, int]] = field(default_factory=list, repr=False)  # payloads dropped

    def __post_init__(self) -> None:
        self.estimates = EstimateStore(self.vehicles)

    @classmethod
    def from_records(
        cls,
        keys: Keys,
        vehicles: tuple[int, ...],
        records: Collection[Record],
        progress: Callable[[int, int], None] | None = None,
        gaps: Sequence[LogGap] = (),
    ) -> RunTraffic:
        """Decode the ``records`` of the platoon of ``vehicles`` in order; ``progress(done, total)`` is
        told as it goes, if given.

        ``gaps`` are the log's gaps (:attr:`RunLog.gaps`: of restarted loggers, and of lost sessions).
        """
        traffic, decoder = cls(vehicles), LogDecoder(keys)
        total = len(records) if progress is not None else 0
        for index, record in enumerate(records):
            traffic.add(decoder, record)
            if progress is not None:
                progress(index + 1, total)
        traffic._place_gaps(gaps)
        return traffic

    @classmethod
    def from_log(
        cls,
        keys: Keys,
        vehicles: tuple[int, ...],
        log: RunLog,
        progress: Callable[[int, int], None] | None = None,
    ) -> RunTraffic:
        """Decode a run's whole log a message at a time, as :meth:`from_records`.

        Nothing but the decoded traffic is kept: the records of a 10-minute
        32-vehicle run would be some 700 MB.
        """
        traffic = cls.from_records(keys, vehicles, log, progress)
        traffic._place_gaps(log.gaps)
        return traffic

    def _place_gaps(self, gaps: Sequence[LogGap]) -> None:
        """Put each of the log's ``gaps`` into ``logger_gaps``, with the steps either side of it."""
        for gap in gaps:
            times = [(gap.time_of(record), k) for record, k in self._truth_records]
            before = [k for t, k in times if t <= gap.after]
            after = [k for t, k in times if t >= gap.before]
            self.logger_gaps.append(
                {
                    "cause": gap.cause,
                    "seconds": gap.seconds,
                    "last_step_before": max(before, default=None),
                    "first_step_after": min(after, default=None),
                }
            )

    def add(self, decoder: LogDecoder, record: Record) -> Message | None:
        """Decode one record into the arrays; the message, or None for one that fails to decode (counted).

        One ``decoder`` reads the whole log (it parses a payload sent on several links once). The
        logger's own marks are not messages: those of hosts (:data:`HOSTS_TOPIC`) go to ``hosts``;
        those of lost sessions are gaps (:attr:`~platoon_logger.mcap_log.RunLog.gaps`).
        """
        if record.topic == HOSTS_TOPIC:
            self.hosts.append(decode_mark(record))
            return None
        if record.topic.startswith(LOGGER_MARKS):
            return None
        self.topics[record.topic] += 1
        try:
            message = decoder(record.topic, record.data)
        except WireError:
            self.rejected[record.topic] += 1
            return None
        if not self._in_platoon(message):
            self.rejected[record.topic] += 1
            return None
        match message:
            case Truth(k=k, x=x):
                self.truth[k] = x
                self.estimates.saw_step(k)
                self.truth_routed.setdefault(k, record.sent_time)
                self._truth_records.append((replace(record, data=b""), k))
            case Measurement(k=k, y=y):
                self.measurements[int(parse_key(decoder.keys, record.topic)[1]["i"])][k] = y
            case Estimate(k=k, vehicle=vehicle, vehicles=vehicles, xhat=xhat, placed=placed):
                self.estimates_routed[k] = max(self.estimates_routed.get(k, 0), record.sent_time)
                if placed:  # states the vehicle only guessed are no estimate: NaN, like those it lacks
                    xhat = xhat.copy()
                    for v in placed:
                        xhat[3 * vehicles.index(v) : 3 * vehicles.index(v) + 3] = np.nan
                self.estimates.put(vehicle, k, vehicles, xhat)
            case LinkMessage() | RoundMessage():
                self.links[record.topic] += 1
            case LinkGap():
                self.gaps[record.topic] += 1
            case Stats(role=role, counts=counts):
                self.stats[role] = counts
                self._plant_finished |= role == "plant"
            case Stop(k=k) if not self._plant_finished and k == self.steps:
                self.last_step = k  # the plant stops at the last step it published
            case Topology():
                self.events.append(message)
            case Alarm():
                self.alarms.append(message)
        return message

    def _in_platoon(self, message: Message) -> bool:
        """Whether ``message`` names only vehicles of the platoon (a true state: every one of them)."""
        match message:
            case Truth(vehicles=vehicles):
                return vehicles == self.vehicles
            case Estimate(vehicle=vehicle, vehicles=vehicles):
                return self.estimates.in_platoon((vehicle, *vehicles))
        return True

    @property
    def steps(self) -> int:
        """Last step with a true state."""
        return max(self.truth, default=0)
