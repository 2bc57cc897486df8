"""Replaying a recorded run: into a Rerun recording, or back onto Zenoh at its recorded timing.

A run's MCAP is the single source of truth: the recording replayed here is laid
out by the same module as the logger's live one (:mod:`platoon_logger.rerun_view`).
"""

from __future__ import annotations

import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from platoon.core.config import Config, ConfigError, load_config, parse_config
from platoon.deploy.transport import confirm_recorded
from platoon.deploy.wire import ENCODING, Keys
from platoon_logger.mcap_log import (
    LOGGER_MARKS,
    LogGap,
    Record,
    read_metadata,
    read_run_records,
    segments,
)

__all__ = ["RecordedRun", "open_recorded_run", "republish"]


@dataclass(frozen=True)
class RecordedRun:
    """What an MCAP file holds: its run name, config, messages, and whether it had to be recovered."""

    run: str
    config: Config
    records: list[Record]
    recovered: bool
    gaps: list[LogGap] = field(default_factory=list)  # between the log's segments (a logger restarted)


def open_recorded_run(path: str | Path, config_path: str | Path | None = None) -> RecordedRun:
    """Read a run's MCAP; its config comes from the file's metadata, or ``config_path``.

    A file left by a killed logger has no metadata: then ``config_path`` is needed.

    Raises
    ------
    ConfigError
        No config in the file and none given, or the file holds no platoon messages.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such MCAP file")
    records, recovered, gaps = read_run_records(path)
    if not records:
        raise ConfigError(f"{path}: holds no messages")
    # The first segment a logger finished holds the config (a killed logger's has none).
    metadata = next((m for m in map(read_metadata, segments(path)) if "config" in m), {}).get("config", {})
    if config_path is not None:
        config = load_config(config_path)
    elif "toml" in metadata:
        config = parse_config(tomllib.loads(metadata["toml"]), f"{path} (metadata)")
    else:
        raise ConfigError(f"{path}: the file has no config (a killed logger's?): pass --config")
    parts = records[0].topic.split("/")
    run = metadata.get("run") or (parts[1] if len(parts) > 1 and parts[0] == "platoon" else "")
    if not run:
        raise ConfigError(f"{path}: cannot tell the run name from {records[0].topic!r}")
    return RecordedRun(run, config, records, recovered, gaps)


def republish(
    session: zenoh.Session,
    records: Sequence[Record],
    source: Keys,
    target: Keys,
    speed: float,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Put every record back on its key (run ``source`` renamed to ``target``) at its recorded pace.

    ``speed`` scales time (2 replays twice as fast; 0 as fast as possible). The
    payloads are the recorded bytes, unchanged. The logger's own marks
    (:data:`~platoon_logger.mcap_log.LOGGER_MARKS`) were never on the bus and
    stay off it. Returns the number of messages put.
    """
    publishers: dict[str, zenoh.Publisher] = {}
    prefix = source.root + "/"
    messages = [record for record in records if not record.topic.startswith(LOGGER_MARKS)]
    started, first = time.monotonic(), messages[0].log_time if messages else 0
    try:
        for index, record in enumerate(messages):
            if speed > 0:
                due = started + (record.log_time - first) / 1e9 / speed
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
            if progress is not None:
                progress(index + 1, len(messages))
    finally:
        confirm_recorded(session, target)  # a session closed at once may drop its tail
        for publisher in publishers.values():
            publisher.undeclare()
    return len(messages)
