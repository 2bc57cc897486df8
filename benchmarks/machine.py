"""What a benchmark ran on and at, written beside its results: a number means little without it.

Our machines are shared 2-core VMs whose speed changes by the hour, and a result is compared
with others run at another commit, on another interpreter or another machine; the JSON of every
benchmark carries :func:`describe` under ``machine``.
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

from platoon import versions

__all__ = ["describe"]


def _cpu_model() -> str | None:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:  # not Linux
        return platform.processor() or None
    return next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), None)


def _commit(repo: Path) -> str | None:
    """The checkout's commit, with ``-dirty`` when its tracked files differ from it; None outside git."""
    try:
        head = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        changed = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):  # no git, or not a checkout
        return None
    return head + ("-dirty" if changed else "")


def describe(repo: Path) -> dict:
    """The interpreter, the packages, the CPUs this process may use and the commit of ``repo``.

    Returns
    -------
    dict
        ``python`` (its version and implementation), ``packages`` (what :func:`platoon.versions`
        gives a run's log), ``cpus`` (how many this process may run on), ``cpu_model``, ``kernel``
        and ``commit`` (None outside a git checkout).
    """
    return {
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "packages": versions(),
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "cpu_model": _cpu_model(),
        "kernel": platform.release(),
        "commit": _commit(repo),
    }
