"""The benchmarks' one-function processes: a result, a crash or a hang ends them, never hangs the caller."""

from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor

import pytest

from benchmarks.spawned import SpawnedProcessError, call_in_process


def _own_pid_and(value: int) -> tuple[int, int]:
    return os.getpid(), value


def _exit_without_result(code: int) -> None:
    os._exit(code)  # as the OOM killer or a crashed solver leaves it: nothing put


def _raise(message: str) -> None:
    raise ValueError(message)


def _sleep(seconds: float) -> None:
    time.sleep(seconds)


def _from_workers(values: list[int]) -> list[int]:
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(abs, values))  # as a gain book's design runs its scenarios


def test_the_result_comes_back_from_another_process():
    pid, value = call_in_process(_own_pid_and, 7)
    assert (value, pid != os.getpid()) == (7, True)


def test_the_function_may_start_processes_of_its_own():
    assert call_in_process(_from_workers, [-1, 2, -3]) == [1, 2, 3]


@pytest.mark.parametrize(
    ("function", "argument", "match"),
    [
        (_exit_without_result, 3, "_exit_without_result ended with exit code 3 and no result"),
        (_raise, "no stabilising start", "_raise ended with exit code 1 and no result"),
    ],
)
def test_a_process_that_ends_without_a_result_is_an_error_not_a_hang(function, argument, match):
    with pytest.raises(SpawnedProcessError, match=match):
        call_in_process(function, argument)


def test_a_process_past_its_timeout_is_killed():
    start = time.monotonic()
    with pytest.raises(TimeoutError, match=r"_sleep had not returned after 1\.0 s"):
        call_in_process(_sleep, 60.0, timeout=1.0)
    assert time.monotonic() - start < 10.0  # not the minute it would sleep
