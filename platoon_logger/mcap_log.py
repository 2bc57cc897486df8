"""MCAP capture of a run's traffic: one channel per key expression, the exact wire bytes.

Chunks span 20 ms of messages and go to the file as they end, so a logger
killed before it could finish still leaves a file from which
:func:`read_records` recovers all but its last 20 ms. Every file is read a
chunk at a time, in file order.

A run's log is a sequence of segments: ``traffic.mcap``, ``traffic-2.mcap``, ...
(:func:`platoon.deploy.run_files.next_segment`). A logger begins a new one every
so many messages (:class:`RunLogWriter`), and a logger restarted
during a run (the launcher restarts one that died) records into the next one.
:class:`RunLog` reads them as one run, and says where the gaps are: between a dead
logger's segment and its successor's, and where a logger's session with its router
was lost (:func:`session_mark`).
"""

from __future__ import annotations

import heapq
import io
import json
import logging
import math
import struct
import time
from array import array
from bisect import bisect_right
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from operator import attrgetter
from pathlib import Path
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Message, Metadata
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from platoon.deploy.run_files import next_segment, segments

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
    "RunLog",
    "RunLogWriter",
    "read_metadata",
    "read_records",
    "read_run_records",
    "session_mark",
]

log = logging.getLogger("platoon")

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
#: Metadata record of a segment that continues the one before it, written by the same logger
#: (``{"previous": its file name}``): no time went unrecorded between the two.
_CONTINUES = "continues"
_LOG_TIME = attrgetter("log_time")
#: The head of every record of an MCAP file (opcode, length), and of a message record's body
#: (channel, sequence, log time, publish time): little-endian, as the MCAP specification has them.
_RECORD_HEAD, _MESSAGE_HEAD = struct.Struct("<BQ"), struct.Struct("<HIQQ")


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

    def __len__(self) -> int:
        """Messages written so far."""
        return self._count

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
            self.end_chunk()

    def end_chunk(self) -> None:
        """End the open chunk and write it through to the file, where a killed writer cannot lose it."""
        if self._chunk_began is not None:
            self._writer.flush()
            self._chunk_began = None

    def close(self) -> None:
        """Write the summary section and close the file."""
        self._writer.finish()
        self._file.close()


class RunLogWriter:
    """One logger's writer of a run's log: a new segment every ``segment_messages`` messages.

    The MCAP writer keeps an index entry for every channel of every chunk
    until it finishes a file (for its summary: the offsets of the chunk's
    message indexes), about 70 bytes a message; a logger that runs for hours
    writes many files, so that its memory does not grow with the run. Each
    one after the first says in its metadata that it continues the one
    before: :class:`RunLog` sees no gap there, as it does between a dead
    logger's segment and its successor's.

    Parameters
    ----------
    first : path
        The run's first segment. The logger begins at the first segment not yet
        written (:func:`~platoon.deploy.run_files.next_segment`): a restarted
        logger never overwrites its predecessor's.
    metadata : mapping of str to mapping of str to str
        Metadata records (the run's config, say), written first in every segment.
    segment_messages : int
        Messages per segment (``[deployment] log_segment_messages``).

    Attributes
    ----------
    path : Path
        The segment being written.
    """

    def __init__(
        self,
        first: str | Path,
        metadata: Mapping[str, Mapping[str, str]],
        segment_messages: int,
    ) -> None:
        self.first = Path(first)
        self.path = next_segment(first)
        self._metadata = metadata
        self._segment_messages = segment_messages
        self._log = McapLog(self.path, metadata)

    def write(self, record: Record) -> None:
        """Append one message, to a new segment if this one is full."""
        if len(self._log) >= self._segment_messages:
            self._log.close()
            previous, self.path = self.path, next_segment(self.first)
            self._log = McapLog(self.path, {**self._metadata, _CONTINUES: {"previous": previous.name}})
            log.info(
                "%s is full (%d messages): recording on into %s",
                previous.name,
                self._segment_messages,
                self.path.name,
            )
        self._log.write(record)

    def end_chunk(self) -> None:
        """Write what was written so far through to the file (:meth:`McapLog.end_chunk`)."""
        self._log.end_chunk()

    def close(self) -> None:
        """Finish the segment being written."""
        self._log.close()


def _summary_and_metadata(stream: BinaryIO) -> tuple[Summary | None, dict[str, dict[str, str]]]:
    """An MCAP file's summary (None for a killed writer's torn file) and its metadata records.

    A torn file's metadata are read from its head: the writer puts them there
    before any message.
    """
    try:
        reader = make_reader(stream)
        summary = reader.get_summary()
        if summary is not None:
            return summary, {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except (*_TORN, OSError):  # OSError: shorter than a footer, the reader seeks before its start
        pass
    stream.seek(0)
    metadata = {}
    try:
        for record in StreamReader(stream, emit_chunks=True).records:
            if isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, (Chunk, Message, DataEnd)):
                break
    except _TORN:
        pass  # torn within its head
    return None, metadata


class _Segment:
    """One segment's messages, read lazily in log-time order; what reading it found.

    A file is read a chunk at a time, in file order. A finished file's chunk
    index says when a message can go (:meth:`_messages`), so memory does not
    grow with the file. A file whose writer never finished (killed logger) has
    no index: the messages of every complete chunk are recovered and sorted by
    log time all at once (such a file is the rare one).

    Attributes
    ----------
    recovered : bool
        Whether it has to be recovered (or, found while read, a finished file was damaged).
    first, last : int or None
        Log times of its first and last message (None until read, or when empty).
    metadata : dict of str to dict of str to str
        Its metadata records.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.first: int | None = None
        self.last: int | None = None
        self._count: int | None = None  # as the summary says; None: not known without reading
        with open(path, "rb") as stream:
            summary, self.metadata = _summary_and_metadata(stream)
        self.recovered = summary is None
        self._chunks = None if summary is None else _ChunkPlaces.of(summary)
        if summary is not None and summary.statistics is not None:
            self._count = summary.statistics.message_count

    @property
    def continues(self) -> bool:
        """Whether the logger that wrote the segment before it wrote it too (no gap between them)."""
        return _CONTINUES in self.metadata

    def __len__(self) -> int:
        if self._count is None:  # a torn file, which has no summary to say
            self._count = sum(1 for _ in self._recovered())
        return self._count

    def is_empty(self) -> bool:
        """Whether it holds no message (a torn file is read up to its first one)."""
        if self._count is not None:
            return self._count == 0
        return next(self._recovered(), None) is None

    def __iter__(self) -> Iterator[Record]:
        count = 0
        for record in self._messages():
            if self.first is None:
                self.first = record.log_time
            self.last = record.log_time
            count += 1
            yield record
        self._count = count  # what a torn segment holds is known now, without reading it again

    def _messages(self) -> Iterator[Record]:
        """The file's messages in log-time order, its chunks read in file order.

        A message is handed over once no chunk still unread can hold an earlier
        one (:class:`_ChunkPlaces`). Chunks go in log-time order, so what waits
        is the chunk being read. A torn file has no index: all of it waits, and
        is sorted at the end. (mcap's own ordered reader keeps the messages of
        the chunks it has open in a heap compared in Python, a third of the time
        of reading a log; its stream reader parses every chunk's message
        indexes, which this reader does not need.)
        """
        if self._chunks is None:
            yield from sorted(self._recovered(), key=_LOG_TIME)
            return
        topics = dict(self._chunks.topics)
        waiting: list[Record] = []
        with open(self.path, "rb") as stream:
            try:
                for offset, release_before in zip(self._chunks.offsets, self._chunks.release, strict=True):
                    stream.seek(offset + 1 + 8)  # past the chunk record's opcode and length
                    waiting += _records_in(Chunk.read(ReadDataStream(stream)), topics)
                    waiting.sort(key=_LOG_TIME)  # stable: a tie keeps the order of the file
                    upto = bisect_right(waiting, release_before, key=_LOG_TIME)
                    ready = waiting[:upto]
                    del waiting[:upto]
                    yield from _handed_over(ready)
            except _TORN:
                # A chunk the index names is not whole: the file was damaged after it was
                # finished. What came before it is all there is.
                self.recovered = True
        waiting.sort(key=_LOG_TIME)
        yield from _handed_over(waiting)

    def _recovered(self) -> Iterator[Record]:
        """A torn file's messages in file order: those of every complete chunk."""
        topics: dict[int, str] = {}
        with open(self.path, "rb") as stream:
            try:
                for record in _data_records(stream):
                    yield from _records_in(record, topics)
            except _TORN:
                pass  # its torn tail: keep what came before it


@dataclass(frozen=True)
class _ChunkPlaces:
    """What reading a finished file needs of its summary, kept instead of the summary itself.

    mcap's chunk indexes hold an entry per channel of each chunk: the summary of
    a 32-vehicle run's segment of 500,000 messages takes 37 MB, this 0.1 MB. It
    is read once, when the segment is opened.

    Attributes
    ----------
    offsets : list of int
        Where each chunk's record begins, in file order.
    release : list of float
        Per chunk, the first log time of the chunks after it (inf after the last):
        once a chunk is read, every message before that time can go.
    topics : dict of int to str
        The topic of each channel id.
    """

    offsets: list[int]
    release: list[float]
    topics: dict[int, str]

    @classmethod
    def of(cls, summary: Summary) -> _ChunkPlaces:
        chunks = sorted(summary.chunk_indexes, key=attrgetter("chunk_start_offset"))
        release, first = [], math.inf
        for chunk in reversed(chunks):
            release.append(first)
            first = min(first, chunk.message_start_time)
        topics = {channel: info.topic for channel, info in summary.channels.items()}
        return cls([chunk.chunk_start_offset for chunk in chunks], release[::-1], topics)


def _data_records(stream: BinaryIO) -> Iterator[Chunk | Channel | Message]:
    """The chunks, channels and messages of an MCAP file's data, in file order, up to its end.

    Every other record (the header, message indexes, metadata) is skipped by its length
    unread: mcap's stream reader parses each, and a chunk's message indexes are an entry per
    message again.

    Raises
    ------
    McapError, EOFError, struct.error
        Not an MCAP file, or one that ends within a record (a torn tail).
    """
    if stream.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
        raise McapError("not an MCAP file")
    while head := stream.read(_RECORD_HEAD.size):
        opcode, length = _RECORD_HEAD.unpack(head)
        if opcode == Opcode.DATA_END:
            return
        if opcode not in (Opcode.CHUNK, Opcode.CHANNEL, Opcode.MESSAGE):
            stream.seek(length, io.SEEK_CUR)
            continue
        body = stream.read(length)
        if len(body) < length:
            raise EOFError(f"a record of {length} bytes ends {length - len(body)} bytes early")
        fields = ReadDataStream(io.BytesIO(body))
        match opcode:
            case Opcode.CHUNK:
                yield Chunk.read(fields)
            case Opcode.CHANNEL:
                yield Channel.read(fields)
            case Opcode.MESSAGE:
                yield Message.read(fields, length)


def _records_in(record: object, topics: dict[int, str]) -> list[Record]:
    """The messages in a record of a file's data (a chunk's, or a message outside any) as records.

    The channels declared on the way, in a chunk or outside, go into ``topics``.
    A chunk's records are cut out of it here, by their heads (an opcode and a
    length; a message's channel, sequence and two times), not by mcap's
    reader, which builds a stream read and an object per field and per
    message: reading a segment of a 32-vehicle run's log took 2.4 times as long.

    Raises
    ------
    McapError
        A message on a channel not declared before it, or a record whose length does not fit
        its chunk: the file is damaged there.
    """
    match record:
        case Message(channel_id=channel, log_time=log_time, data=data, publish_time=publish_time):
            return [Record(_topic(topics, channel), log_time, data, publish_time)]
        case Channel(id=channel, topic=topic):
            topics[channel] = topic
        case Chunk():
            stream, size = get_chunk_data_stream(record)
            data = stream.read(size)
            records, at = [], 0
            while at < size:
                opcode, length = _RECORD_HEAD.unpack_from(data, at)
                at += _RECORD_HEAD.size
                if at + length > size or (opcode == Opcode.MESSAGE and length < _MESSAGE_HEAD.size):
                    raise McapError(f"a record of {length} bytes at byte {at} of a chunk does not fit it")
                if opcode == Opcode.MESSAGE:
                    channel, _, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, at)
                    payload = data[at + _MESSAGE_HEAD.size : at + length]
                    records.append(Record(_topic(topics, channel), log_time, payload, publish_time))
                elif opcode == Opcode.CHANNEL:
                    channel = Channel.read(ReadDataStream(io.BytesIO(data[at : at + length])))
                    topics[channel.id] = channel.topic
                at += length
            return records
    return []


def _handed_over(records: list[Record]) -> Iterator[Record]:
    """Each of ``records`` in turn, let go of as it is handed over: a reader keeps none it has read."""
    records.reverse()
    while records:
        yield records.pop()


def _topic(topics: dict[int, str], channel: int) -> str:
    if channel not in topics:
        raise McapError(f"a message on channel {channel}, which the file has not declared")
    return topics[channel]


def read_records(path: str | Path) -> tuple[list[Record], bool]:
    """Every message of an MCAP file, in log-time order, and whether it had to be recovered.

    A file whose writer never finished (killed logger) is recovered: the
    messages of every complete chunk (:class:`_Segment`).
    """
    segment = _Segment(Path(path))
    records = list(segment)
    return records, segment.recovered


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Metadata records of an MCAP file, finished or a killed writer's."""
    with open(path, "rb") as stream:
        return _summary_and_metadata(stream)[1]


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


def _session_gaps(marks: Sequence[dict[str, int]], routed: array) -> list[LogGap]:
    """The gaps of the lost sessions ``marks`` name, between the routed times either side of each.

    ``routed`` holds the routed time of every message of the run (the logger's marks left out).
    """
    times = np.sort(np.frombuffer(routed, dtype=np.int64))
    gaps = []
    for mark in marks:
        before_loss = int(np.searchsorted(times, mark["lost"], side="right"))
        after_return = int(np.searchsorted(times, mark["back"], side="left"))
        after = int(times[before_loss - 1]) if before_loss else mark["lost"]
        before = int(times[after_return]) if after_return < len(times) else mark["back"]
        gaps.append(LogGap(after, before, SESSION_LOST))
    return gaps


class RunLog:
    """A run's log: its segments from ``first`` on, read as one, a message at a time.

    Iterating yields every message in log-time order, the segments merged as
    they are read: what it holds grows with the run's number of messages (8
    bytes each, their routed times), not with the log. ``len`` is the number
    of messages (from the files' summaries; a killed logger's segment is read
    to count it).

    Attributes
    ----------
    first : Path
        The first segment.
    """

    def __init__(self, first: str | Path) -> None:
        self.first = Path(first)
        self._segments = [_Segment(path) for path in segments(first)]
        self._gaps: list[LogGap] | None = None

    def __len__(self) -> int:
        return sum(len(segment) for segment in self._segments)

    def is_empty(self) -> bool:
        """Whether no segment holds a message (without reading a torn one through)."""
        return all(segment.is_empty() for segment in self._segments)

    def __iter__(self) -> Iterator[Record]:
        marks: list[dict[str, int]] = []
        routed = array("q")
        # heapq.merge keeps the segments' order among equal times: a segment's tail may overlap
        # the next one's head.
        for record in heapq.merge(*self._segments, key=attrgetter("log_time")):
            yield record
            if record.topic == SESSION_TOPIC:
                marks.append(json.loads(record.data))
            elif not record.topic.startswith(LOGGER_MARKS):
                routed.append(record.sent_time)
        read = [segment for segment in self._segments if segment.first is not None]
        restarts = [
            LogGap(before.last, after.first) for before, after in pairwise(read) if not after.continues
        ]
        self._gaps = sorted(restarts + _session_gaps(marks, routed), key=lambda gap: gap.after)

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """The metadata of the first segment that holds the run's config (every segment does,
        unless it was torn within its head); empty if none does."""
        return next((segment.metadata for segment in self._segments if "config" in segment.metadata), {})

    @property
    def recovered(self) -> bool:
        """Whether any segment had to be recovered (its logger was killed)."""
        return any(segment.recovered for segment in self._segments)

    @property
    def gaps(self) -> list[LogGap]:
        """In order, those between a dead logger's segment and its successor's, and those of lost sessions
        (the logger's :func:`session_mark`); known once the log has been read through.

        Raises
        ------
        RuntimeError
            The log has not been read to its end.
        """
        if self._gaps is None:
            raise RuntimeError(f"{self.first}: the gaps of a log are known once it has been read through")
        return self._gaps


def read_run_records(first: str | Path) -> tuple[list[Record], bool, list[LogGap]]:
    """Every message of a run's segments as one list, whether any was recovered, and the gaps.

    As :class:`RunLog`, keeping every message.
    """
    log = RunLog(first)
    records = list(log)
    return records, log.recovered, log.gaps
