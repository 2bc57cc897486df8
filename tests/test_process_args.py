"""What every platoon process does as it goes live, and the arguments its command line takes."""

from __future__ import annotations

import argparse
import gc
import subprocess
import sys
import weakref

import pytest

from platoon.deploy.process_args import freeze_startup_heap, int_at_least


class _Node:
    """A container the collector tracks; two of them make a reference cycle."""

    other: _Node | None = None


@pytest.fixture
def thawed():
    """Collection back to normal after the test: pytest's own heap must not stay frozen."""
    yield
    gc.unfreeze()


def test_the_startup_heap_is_frozen_and_its_garbage_freed_first(thawed):
    kept, garbage = _Node(), _Node()
    garbage.other = _Node()
    garbage.other.other = garbage  # a cycle: only a collection frees it
    dead = weakref.ref(garbage)
    del garbage
    frozen_before = gc.get_freeze_count()

    freeze_startup_heap()

    assert dead() is None  # collected, not kept for the process's life
    assert gc.get_freeze_count() > frozen_before
    assert not any(obj is kept for obj in gc.get_objects())  # no longer walked by a collection


@pytest.mark.parametrize(
    ("text", "match"), [("-1", r"must be at least 0, got -1"), ("two", r"'two' is not an integer")]
)
def test_a_count_argument_is_an_integer_of_at_least_its_minimum(text, match):
    assert int_at_least(0)("0") == 0 and int_at_least(0)("3") == 3
    with pytest.raises(argparse.ArgumentTypeError, match=match):
        int_at_least(0)(text)


def test_a_router_refuses_a_negative_count_of_mesh_links_with_a_usage_error():
    command = [
        sys.executable,
        "-m",
        "platoon.deploy.router",
        "--listen",
        "tcp/127.0.0.1:9",
        "--mesh-links",
        "-1",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 2 and "--mesh-links: must be at least 0, got -1" in done.stderr
    assert "Traceback" not in done.stderr
