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

#: Seconds between two batches of received messages written to the MCAP file: in lockstep, and
#: in real time until the first step (see :func:`batch_wait`).
BATCH_PERIOD = 0.01
#: In real time, how long after a step's deadline its batch is written [s].
AFTER_DEADLINE = 0.01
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


def batch_wait(config: Config, pace: str, step_routed: int, now: int) -> float:
    """Seconds until the logger writes its next batch of received messages.

    ``step_routed`` is when a router stamped the last true state received, ``now`` the time
    now (ns since the epoch; ``step_routed`` 0 before the first). In lockstep a step follows
    the last at once: every :data:`BATCH_PERIOD`. In real time a step's traffic comes within
    its ``deadline`` (no vehicle waits longer for its in-neighbours), so its batch is written
    in the quiet rest of the step, :data:`AFTER_DEADLINE` past the deadline, and the writing,
    most of the logger's CPU, does not compete with the step's own work. At 32 vehicles on two
    cores that took the logger from 7.1 to 5.8 ms of CPU a step, and late neighbour messages
    from 51 to 16 in 2 minutes (medians of four alternated pairs). A forged true state, or a
    host's clock ahead of this one's, moves only the phase of the writes.
    """
    if pace != "realtime" or not step_routed:
        return BATCH_PERIOD
    quiet = config.deployment.deadline + AFTER_DEADLINE
    return (quiet - (now - step_routed) / 1e9) % config.platoon.T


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
            last_message, step, step_routed, wait = time.monotonic(), 0, 0, BATCH_PERIOD
            while not stop.wait(wait):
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
                            step, step_routed = max(step, message.k), record.sent_time
                node.counts["received"] += len(batch)
                marks = [session_mark(lost, back) for lost, back in node.outages.take()]
                if end.stopped_at is None:  # at the end every host's processes leave: no partition
                    for mark in hosts.marks(alive, step):
                        log.warning("hosts: %s", mark.data.decode())
                        marks.append(mark)
                for mark in marks:
                    mcap_log.write(mark)
                if pace == "realtime":
                    mcap_log.end_chunk()  # a batch is a step: to the file before the next one begins
                if batch or marks:
                    last_message = now
                if end.is_over(now, alive, last_message):
                    break
                wait = batch_wait(config, pace, step_routed, time.time_ns())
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
