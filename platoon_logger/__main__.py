"""The logger of a run as its own process.

    python -m platoon_logger --config C --run RUN --mcap FILE [--rrd FILE] [--connect EP]

It records every message under ``platoon/RUN/**`` into MCAP (exact wire bytes,
receive time, the config as metadata) until the plant's stop message has been
followed by the counters of every live process and a moment of quiet, or by a
grace period that grows with the run's size (:mod:`platoon_logger.ending`; the
processes whose counters are missing then are logged), then writes the Rerun
recording. SIGINT or SIGTERM end it cleanly too.

The log goes into segments, ``FILE``, ``FILE-2.mcap`` and so on: a new one every
``[deployment] log_segment_messages`` messages, so that the MCAP writer's
index does not grow all run, and a logger started while ``FILE``
already holds a segment of the run (the one before it died) records into the
next one. Its Rerun recording covers all of them.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from platoon import versions
from platoon.core.config import Config
from platoon.deploy.process_args import (
    exit_with,
    freeze_startup_heap,
    load_process_config,
    process_parser,
    setup_logging,
)
from platoon.deploy.transport import (
    NO_FILES,
    LivelinessWatch,
    SessionFiles,
    open_node,
    stop_on_signals,
)
from platoon.deploy.wire import Keys, Stop, Truth, WireError, decode
from platoon_logger.ending import RunEnd
from platoon_logger.hosts import HostWatch
from platoon_logger.mcap_log import (
    Record,
    RunLog,
    RunLogWriter,
    session_mark,
)
from platoon_logger.traffic import RunTraffic

__all__ = ["main"]

log = logging.getLogger("platoon")

#: Seconds between two batches of received messages written to the MCAP file.
BATCH_PERIOD = 0.01
#: Niceness of the thread that writes the file: it yields the cores to the platoon, whose
#: steps it would delay otherwise. It needs a few percent of a core. Zenoh's threads keep the
#: platoon's priority: the whole logger at niceness 19 lost 0.8 s of a 4-vehicle run's traffic
#: and 9 s of a 32-vehicle one's (after a freeze of every vehicle), none at its own priority in
#: the same runs; starved Zenoh threads that miss the session's keep-alives, so that the router
#: closes the session after its lease, would explain it (not confirmed).
WRITER_NICENESS = 5


def _lower_this_threads_priority() -> None:
    if sys.platform == "linux":  # where a thread id names one thread, not the process
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WRITER_NICENESS)


def _decoded(keys: Keys, record: Record) -> object:
    """The message ``record`` holds, or None for garbage (a forged stop is not a stop)."""
    try:
        return decode(keys, record.topic, record.data)
    except WireError:
        return None


def main(
    config: Config,
    config_text: str,
    run: str,
    connect: Sequence[str],
    mcap: Path,
    rrd: Path | None,
    pace: str = "lockstep",
    files: SessionFiles = NO_FILES,
) -> int:
    """Record run ``run`` until it stops; returns the exit status."""
    keys = Keys(run)
    end = RunEnd()
    metadata = {"config": {"toml": config_text, "run": run, "pace": pace}, "versions": versions()}
    with (
        stop_on_signals() as stop,
        open_node(
            keys, "logger", config.zenoh, connect, config.deployment.startup_timeout, files, stop
        ) as node,
    ):
        # The segment is begun once the session is open: a logger that cannot reach the router
        # leaves no empty one behind.
        mcap_log = RunLogWriter(mcap, metadata, config.deployment.log_segment_messages)
        if mcap_log.path != mcap:
            log.warning("%s holds the run's earlier segments: recording into %s", mcap, mcap_log.path.name)
        try:
            stats_prefix = keys.stats("")
            recorded_counters: set[str] = set()  # whose counters are in the recorder, for Node.close

            def note_counters(key: str) -> None:
                if key.startswith(stats_prefix):
                    recorded_counters.add(key[len(stats_prefix) :])

            def has_counters(role: str) -> bool:
                recorder.take()  # what the process sent before its query: its counters too
                return role in recorded_counters

            recorder = node.record(keys.everything, note_counters)
            node.serve_recorded(has_counters)
            watch, hosts = LivelinessWatch(node.session, keys), HostWatch(config)
            freeze_startup_heap()
            node.announce()
            _lower_this_threads_priority()  # after Zenoh's threads started: they keep theirs
            last_message, step = time.monotonic(), 0
            while not stop.wait(BATCH_PERIOD):
                now, alive = time.monotonic(), watch.roles() - {"logger"}
                end.saw_alive(alive)
                # Decoding waits for the end: during the run the logger only writes bytes (and
                # follows the plant's step and stop).
                batch = [Record(*sample) for sample in recorder.drain()]
                for record in batch:
                    mcap_log.write(record)
                    if record.topic.startswith(stats_prefix):
                        end.saw_counters(record.topic[len(stats_prefix) :])
                    elif record.topic in (keys.stop, keys.truth):
                        message = _decoded(keys, record)
                        if isinstance(message, Stop):
                            end.saw_stop(now)
                        elif isinstance(message, Truth):
                            step = max(step, message.k)
                node.counts["received"] += len(batch)
                marks = [session_mark(lost, back) for lost, back in node.outages.take()]
                if end.stopped_at is None:  # at the end every host's processes leave: no partition
                    for mark in hosts.marks(alive, step):
                        log.warning("hosts: %s", mark.data.decode())
                        marks.append(mark)
                for mark in marks:
                    mcap_log.write(mark)
                if batch or marks:
                    last_message = now
                if end.is_over(now, alive, last_message):
                    break
            watch.undeclare()
        finally:
            mcap_log.close()
    if end.stopped_at is not None and end.missing():
        missing = ", ".join(end.missing())
        log.warning("the counters of %s did not arrive (waited up to %.1f s)", missing, end.grace)
    if rrd is not None:
        # Imported here, not at the top: Rerun takes half a second to import, and a logger
        # restarted during a run must be recording again before then.
        from platoon_logger.rerun_view import write_recording

        # Read back from the log, not kept from the run (at 1 KB a message, a 32-vehicle run's
        # logger grew by 87 MB a minute), a message at a time. It covers every segment so far.
        write_recording(rrd, run, config, RunTraffic.from_log(keys, config.network.vehicles, RunLog(mcap)))
    return 0


if __name__ == "__main__":
    parser = process_parser(__doc__.splitlines()[0])
    parser.add_argument("--mcap", type=Path, required=True, help="MCAP file to write")
    parser.add_argument("--rrd", type=Path, help="Rerun recording to write at the end")
    args = parser.parse_args()
    setup_logging("logger", args.log_level)
    config = load_process_config(args, "logger")
    exit_with(
        "logger",
        lambda: main(
            config,
            args.config.read_text(),
            args.run,
            args.connect,
            args.mcap,
            args.rrd,
            args.pace,
            args.session_files,
        ),
    )
