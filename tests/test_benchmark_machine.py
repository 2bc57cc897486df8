"""What the benchmarks write beside their results about the machine and the checkout."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

import numpy as np

from benchmarks.machine import describe

REPO = Path(__file__).resolve().parent.parent


def _git(repo: Path, *args: str) -> str:
    command = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *args]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout.strip()


def test_the_description_names_this_interpreter_its_packages_and_cpus():
    machine = describe(REPO)
    assert machine["python"].endswith(platform.python_version())
    assert machine["packages"]["numpy"] == np.__version__
    assert machine["cpus"] == len(os.sched_getaffinity(0))
    assert machine["kernel"] == platform.release()


def test_the_commit_is_the_checkouts_and_says_when_its_files_were_changed(tmp_path):
    assert describe(tmp_path)["commit"] is None  # not a checkout
    _git(tmp_path, "init", "-q")
    (tmp_path / "a.txt").write_text("one\n")
    _git(tmp_path, "add", "a.txt")
    _git(tmp_path, "commit", "-q", "-m", "one")
    head = _git(tmp_path, "rev-parse", "HEAD")
    (tmp_path / "untracked.txt").write_text("not part of the checkout\n")
    assert describe(tmp_path)["commit"] == head
    (tmp_path / "a.txt").write_text("two\n")
    assert describe(tmp_path)["commit"] == f"{head}-dirty"
