"""What every platoon process does as it goes live."""

from __future__ import annotations

import gc
import weakref

import pytest

from platoon.deploy.process_args import freeze_startup_heap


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
