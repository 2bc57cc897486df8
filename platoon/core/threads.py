"""One numerical thread per platoon process.

Every process multiplies matrices of a few dozen rows; a BLAS thread pool in
each of them only makes the processes contend for the cores (a rho-bounded
4-vehicle design ran twice as slow beside a second one). The pool size is read
when numpy loads, so it is set in the environment of the processes we start.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["SINGLE_THREAD", "child_environment", "single_threaded_children"]

#: Environment that keeps OpenBLAS, OpenMP and MKL to one thread.
SINGLE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def child_environment() -> dict[str, str]:
    """This process's environment with :data:`SINGLE_THREAD`, for a child process."""
    return {**os.environ, **SINGLE_THREAD}


@contextmanager
def single_threaded_children() -> Iterator[None]:
    """Within the block, processes started by a library (a process pool) get :data:`SINGLE_THREAD`."""
    saved = {key: os.environ.get(key) for key in SINGLE_THREAD}
    os.environ.update(SINGLE_THREAD)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
