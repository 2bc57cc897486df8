"""MCAP capture of a run's traffic: one channel per key expression, the exact wire bytes.

Chunks span 20 ms of messages and go to the file as they end, so a logger
killed before it could finish still leaves a file from which
:func:`read_records` recovers all but its last 20 ms (with the non-seeking
reader, in file order).

A logger restarted during a run (the launcher restarts one that died) records
into the next segment of the run: ``traffic.mcap``, ``traffic-2.mcap``, ...
(:func:`next_segment`); :func:`read_run_records` reads them as one run, and
says where the gaps between them are, and where a logger's session with its
router was lost (:func:`session_mark`).
"""

from __future__ import annotations

import json
import struct
import time
from bisect import bisect_left, bisect_right
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

__all__ = [
    "GAP_CAUSES",
    "LOGGER_MARKS",
    "MESSAGE_ENCODING",
    "RESTARTED",
    "SESSION_LOST",
    "SESSION_TOPIC",
    "LogGap",
    "McapLog",
    "Record",
    "next_segment",
    "read_metadata",
    "read_records",
    "read_run_records",
    "segment_path",
    "segments",
    "session_gaps",
    "session_mark",
]

MESSAGE_ENCODING = "msgpack"
#: Prefix of the MCAP channels of the logger's own marks: outside the run's key space, which is
#: all the logger records from the bus, so no message on the bus can forge one.
LOGGER_MARKS = "logger:"
#: The channel of the logger's marks of a lost session with its router (:func:`session_mark`).
SESSION_TOPIC = LOGGER_MARKS + "session"
#: Causes of a :class:`LogGap`: a logger was restarted (a new segment), or the logger's router
#: closed its session (it took the logger for dead) and what it held for it was lost.
RESTARTED, SESSION_LOST = "restart", "session"
#: Each cause of a gap, as a reader is told it.
GAP_CAUSES = {RESTARTED: "the logger was restarted", SESSION_LOST: "the router closed the logger's session"}
#: What the mcap reader raises on a file whose writer died mid-record (a torn tail).
_TORN = (McapError, EOFError, ValueError, KeyError, struct.error, zstandard.ZstdError)
#: A killed writer loses the chunk it has open: a chunk ends, and goes to the file, once its
#: messages span this long [ns] (a fifth of a real-time step at any size of platoon, eight steps
#: of the paper's platoon in lockstep)...
_CHUNK_SPAN = 20_000_000
#: ... or once it holds this many bytes. Chunks of 4 KiB instead were 1.6 steps of the paper's
#: platoon but 200 a second of a 32-vehicle one, each compressed on its own and each an entry of
#: the index the writer keeps until the end: that logger grew by 0.13 MB a second.
_CHUNK_SIZE = 1024 * 1024


@dataclass(frozen=True)
class Record:
    """One captured message: its key, receive time, payload and the time it was sent.

    Times are ns since the epoch. ``publish_time`` is when the first router on
    its way stamped it (:func:`platoon.deploy.transport.routed_time_ns`), or the
    receive time for what no router carried (the logger's own marks).
    """

    topic: str
    log_time: int
    data: bytes
    publish_time: int | None = None  # None: the log time

    @property
    def sent_time(self) -> int:
        """``publish_time``, or the log time where there is none."""
        return self.log_time if self.publish_time is None else self.publish_time


class McapLog:
    """Writer of a run's MCAP file.

    Parameters
    ----------
    path : path
        File to create.
    metadata : mapping of str to mapping of str to str
        Metadata records (the run's config, say), written first.
    """

    def __init__(self, path: str | Path, metadata: Mapping[str, Mapping[str, str]]) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file, chunk_size=_CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="platoon-logger")
        for name, data in metadata.items():
            self._writer.add_metadata(name, dict(data))
        self._channels: dict[str, int] = {}
        self._count = 0
        self._chunk_began: int | None = None  # the log time of the open chunk's first message

    def write(self, record: Record) -> None:
        """Append one message on the channel of its topic (registered on first use)."""
        channel = self._channels.get(record.topic)
        if channel is None:
            channel = self._writer.register_channel(record.topic, MESSAGE_ENCODING, schema_id=0)
            self._channels[record.topic] = channel
        self._writer.add_message(
            channel, record.log_time, record.data, record.sent_time, sequence=self._count
        )
        self._count += 1
        if self._chunk_began is None:
            self._chunk_began = record.log_time
        elif record.log_time - self._chunk_began >= _CHUNK_SPAN:
            self._writer.flush()  # ends the chunk and writes it through to the file
            self._chunk_began = None

    def close(self) -> None:
        """Write the summary section and close the file."""
        self._writer.finish()
        self._file.close()


def read_records(path: str | Path) -> tuple[list[Record], bool]:
    """Every message of an MCAP file, in log-time order, and whether it had to be recovered.

    A file whose writer never finished (killed logger) fails the indexed
    reader; the non-seeking reader then recovers the messages of every
    complete chunk, in file order (sorted here by log time).
    """
    with open(path, "rb") as stream:
        try:
            reader = make_reader(stream)
            records = [
                Record(c.topic, m.log_time, m.data, m.publish_time) for _, c, m in reader.iter_messages()
            ]
            return records, False
        except _TORN:
            pass
    records = []
    with open(path, "rb") as stream:
        try:
            for _, channel, message in NonSeekingReader(stream).iter_messages(log_time_order=False):
                records.append(Record(channel.topic, message.log_time, message.data, message.publish_time))
        except _TORN:
            pass  # the torn tail of a killed writer: keep what came before it
    records.sort(key=lambda r: r.log_time)
    return records, True


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Metadata records of a finished MCAP file (empty for a recovered one)."""
    with open(path, "rb") as stream:
        try:
            return {m.name: dict(m.metadata) for m in make_reader(stream).iter_metadata()}
        except _TORN:
            return {}


def segment_path(first: str | Path, index: int) -> Path:
    """Segment ``index`` (1-based) of the run whose first segment is ``first``."""
    first = Path(first)
    return first if index == 1 else first.with_name(f"{first.stem}-{index}{first.suffix}")


def segments(first: str | Path) -> list[Path]:
    """The run's segments that exist, in order (stopping at the first one missing)."""
    found = []
    while (path := segment_path(first, len(found) + 1)).is_file():
        found.append(path)
    return found


def next_segment(first: str | Path) -> Path:
    """Where a logger of the run starting now writes: the first segment not yet written.

    Nothing is ever overwritten; ``platoon up`` clears a directory's old
    segments before it starts a run.
    """
    return segment_path(first, len(segments(first)) + 1)


@dataclass(frozen=True)
class LogGap:
    """Time no logger recorded [ns since the epoch], and why (:data:`RESTARTED` or :data:`SESSION_LOST`).

    After a restart, ``after`` and ``before`` are the receive times of the last
    message of a segment and of the first of the next. After a lost session they
    are the routed times of the last message recorded before the loss and of
    the first after it: what the routers carried in between did not reach the log.
    """

    after: int
    before: int
    cause: str = RESTARTED

    @property
    def seconds(self) -> float:
        return (self.before - self.after) / 1e9

    def time_of(self, record: Record) -> int:
        """``record``'s time on this gap's clock: routed for a lost session, else received."""
        return record.sent_time if self.cause == SESSION_LOST else record.log_time


def session_mark(lost: int, back: int) -> Record:
    """The logger's mark that its session with its router was lost at ``lost`` and back at ``back`` [ns].

    A JSON ``{"lost", "back"}`` on :data:`SESSION_TOPIC`.
    """
    return Record(SESSION_TOPIC, time.time_ns(), json.dumps({"lost": lost, "back": back}).encode())


def session_gaps(records: Sequence[Record]) -> list[LogGap]:
    """The gaps of the sessions lost that ``records`` mark, between the messages routed either side."""
    marks = [json.loads(r.data) for r in records if r.topic == SESSION_TOPIC]
    if not marks:
        return []
    routed = sorted(r.sent_time for r in records if not r.topic.startswith(LOGGER_MARKS))
    gaps = []
    for mark in marks:
        before_loss, after_return = bisect_right(routed, mark["lost"]), bisect_left(routed, mark["back"])
        after = routed[before_loss - 1] if before_loss else mark["lost"]
        before = routed[after_return] if after_return < len(routed) else mark["back"]
        gaps.append(LogGap(after, before, SESSION_LOST))
    return gaps


def read_run_records(first: str | Path) -> tuple[list[Record], bool, list[LogGap]]:
    """Every message of a run's segments as one log; whether any was recovered; its gaps, in order.

    The gaps are those between segments and those of lost sessions (:func:`session_gaps`).
    """
    records: list[Record] = []
    recovered, gaps = False, []
    for path in segments(first):
        part, torn = read_records(path)
        recovered |= torn
        if records and part:
            gaps.append(LogGap(records[-1].log_time, part[0].log_time))
        records += part
    records.sort(key=lambda r: r.log_time)  # a segment's tail may overlap the next one's head
    return records, recovered, sorted(gaps + session_gaps(records), key=lambda gap: gap.after)
