"""One function in a process of its own: its peak memory is its own, and a crash or a hang of it
cannot take the benchmark with it."""

from __future__ import annotations

import math
import multiprocessing
import queue
import time
from collections.abc import Callable
from typing import Any

__all__ = ["SpawnedProcessError", "call_in_process"]

#: Seconds between looks at whether the process is still there.
POLL = 0.5


class SpawnedProcessError(RuntimeError):
    """The process ended without a result: an exception (its traceback is on stderr), a signal."""


def _put_result(function: Callable[..., Any], args: tuple, results: multiprocessing.Queue) -> None:
    results.put(function(*args))


def call_in_process(function: Callable[..., Any], *args: Any, timeout: float | None = None) -> Any:
    """``function(*args)`` in a spawned process; what it returned.

    ``function`` and ``args`` must pickle (a module's top-level function does); it may start
    processes of its own. The process is killed once it has returned, or once ``timeout``
    seconds are past.

    Raises
    ------
    SpawnedProcessError
        If the process ended without returning (an exception, the OOM killer, a signal).
    TimeoutError
        If it had not returned after ``timeout`` seconds.
    """
    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    # Not a daemon: a daemon may not start processes, and a gain book's design starts its workers.
    process = context.Process(target=_put_result, args=(function, args, results))
    process.start()
    give_up = math.inf if timeout is None else time.monotonic() + timeout
    try:
        while True:
            # Looked at before the wait: a process that has ended has flushed what it put.
            ended = not process.is_alive()
            try:
                return results.get(timeout=max(0.0, min(POLL, give_up - time.monotonic())))
            except queue.Empty:
                if ended:
                    raise SpawnedProcessError(
                        f"{function.__name__} ended with exit code {process.exitcode} and no result"
                    ) from None
                if time.monotonic() >= give_up:
                    raise TimeoutError(f"{function.__name__} had not returned after {timeout} s") from None
    finally:
        process.kill()
        process.join()
