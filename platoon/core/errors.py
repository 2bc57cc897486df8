"""The one base of the errors a user's input or the environment can cause.

``platoon`` (the command line) and every process print a :class:`PlatoonError`
as one line, never as a traceback. Each subclass also derives from the builtin
exception it refines (``ValueError`` for bad input, ``RuntimeError`` for what
went wrong while running), so callers may catch either.
"""

from __future__ import annotations

__all__ = ["DesignError", "PlatoonError"]


class PlatoonError(Exception):
    """Base of every error of this project that is meant for a user to read."""


class DesignError(PlatoonError, RuntimeError):
    """The gain design found no gain meeting its target (``platoon`` exits with 1, not 2)."""
