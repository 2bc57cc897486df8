"""Replaying a recorded run: into a Rerun recording, or back onto Zenoh at its recorded timing.

A run's MCAP is the single source of truth: the recording replayed here is laid
out by the same module as the logger's live one (:mod:`platoon_logger.rerun_view`).
"""

from __future__ import annotations

import time
import tomllib
from collections.abc import Callable, Collection
from dataclasses import dataclass
from pathlib import Path

import zenoh

from platoon.core.config import Config, ConfigError, load_config, parse_config
from platoon.deploy.transport import confirm_recorded
from platoon.deploy.wire import ENCODING, Keys
from platoon_logger.mcap_log import LOGGER_MARKS, Record, RunLog

__all__ = ["RecordedRun", "open_recorded_run", "republish"]


@dataclass(frozen=True)
class RecordedRun:
    """What an MCAP file holds: its run name, config, and its log (read as it is used)."""

    run: str
    config: Config
    log: RunLog


def open_recorded_run(path: str | Path, config_path: str | Path | None = None) -> RecordedRun:
    """Read a run's MCAP; its config comes from the file's metadata, or ``config_path``.

    A killed logger's file holds it too (at its head); ``config_path`` is needed
    for a file that has none.

    Raises
    ------
    ConfigError
        No config in the file and none given, or the file holds no platoon messages.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such MCAP file")
    log = RunLog(path)
    if log.is_empty():
        raise ConfigError(f"{path}: holds no messages")
    metadata = log.metadata.get("config", {})  # read with each segment's summary, not again
    if config_path is not None:
        config = load_config(config_path)
    elif "toml" in metadata:
        config = parse_config(tomllib.loads(metadata["toml"]), f"{path} (metadata)")
    else:
        raise ConfigError(f"{path}: the file has no config (torn within its head?): pass --config")
    run = metadata.get("run")
    if not run:  # a file torn within its head: its keys name the run
        topic = next(iter(log)).topic
        parts = topic.split("/")
        run = parts[1] if len(parts) > 1 and parts[0] == "platoon" else ""
        if not run:
            raise ConfigError(f"{path}: cannot tell the run name from {topic!r}")
    return RecordedRun(run, config, log)


def republish(
    session: zenoh.Session,
    records: Collection[Record],
    source: Keys,
    target: Keys,
    speed: float,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Put every record back on its key (run ``source`` renamed to ``target``) at its recorded pace.

    The pace is the sent times' (when a router first carried each message): the logger takes
    what arrived in batches, in real time a step's at once (see ``platoon_logger.__main__``).

    ``speed`` scales time (2 replays twice as fast; 0 as fast as possible). The
    payloads are the recorded bytes, unchanged. The logger's own marks
    (:data:`~platoon_logger.mcap_log.LOGGER_MARKS`) were never on the bus and
    stay off it. ``progress(done, total)`` counts the records read. Returns the
    number of messages put.
    """
    publishers: dict[str, zenoh.Publisher] = {}
    prefix = source.root + "/"
    total = len(records) if progress is not None else 0
    started = first = None
    put = 0
    try:
        for index, record in enumerate(records):
            if progress is not None:
                progress(index + 1, total)
            if record.topic.startswith(LOGGER_MARKS):
                continue
            if first is None:
                started, first = time.monotonic(), record.sent_time
            if speed > 0:
                due = started + (record.sent_time - first) / 1e9 / speed
                time.sleep(max(0.0, due - time.monotonic()))
            key = (
                target.root + "/" + record.topic[len(prefix) :]
                if record.topic.startswith(prefix)
                else record.topic
            )
            if key not in publishers:
                publishers[key] = session.declare_publisher(
                    key, encoding=zenoh.Encoding(ENCODING), congestion_control=zenoh.CongestionControl.BLOCK
                )
            publishers[key].put(record.data)
            put += 1
    finally:
        confirm_recorded(session, target)  # a session closed at once may drop its tail
        for publisher in publishers.values():
            publisher.undeclare()
    return put
