"""The files of a run's output directory that two layers name: the log, its segments, the recording.

The launcher names them on the logger's command line; the logger writes the
log (and in compose the recording); the command line reads them back and
writes the recording of ``platoon up``. A logger restarted during a run (the
launcher restarts one that died) records into the next segment:
``traffic.mcap``, ``traffic-2.mcap``, ...
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["RECORDING", "TRAFFIC_LOG", "next_segment", "segment_path", "segments"]

#: The run's MCAP log: its first segment.
TRAFFIC_LOG = "traffic.mcap"
#: The Rerun recording of the run, written at its end.
RECORDING = "traffic.rrd"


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
