"""The Rerun viewer as a process of ours: a window, or headless for a screenshot.

The viewer listens on a free loopback port only (its default is every
interface) and the recording is streamed to it over gRPC, as ``rr.spawn``
would. A viewer with a window outlives the command that started it; a
headless one is ended once its screenshot is saved.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TypeVar

import rerun

from platoon.core.config import Config
from platoon.core.errors import PlatoonError
from platoon.deploy.launcher import free_loopback_port, listens
from platoon_logger.rerun_view import StreamError, stream_recording
from platoon_logger.traffic import RunTraffic

__all__ = [
    "SETTLE",
    "STARTUP_TIMEOUT",
    "Viewer",
    "ViewerError",
    "grpc_url",
    "require_display",
    "require_viewer_at",
    "spawn_viewer",
]

#: Seconds a spawned viewer may take to listen, to show the whole recording, and to settle.
STARTUP_TIMEOUT = 60.0
#: Seconds between two screenshots that must be the same for the picture to count as settled.
SETTLE = 1.0

_Answer = TypeVar("_Answer")


class ViewerError(PlatoonError, RuntimeError):
    """The viewer could not be started, reached or asked for a screenshot."""


def grpc_url(port: int, host: str = "127.0.0.1") -> str:
    """The URL the Rerun SDK streams to for a viewer listening on ``host:port``."""
    return f"rerun+http://{host}:{port}/proxy"


def require_display() -> None:
    """Raise :class:`ViewerError` unless a window can be opened (on Linux: X11 or Wayland is set)."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise ViewerError(
            "no display to open the viewer on: use --save OUT.rrd, --screenshot PNG (headless), "
            "or --rerun URL to stream to a viewer running elsewhere"
        )


def require_viewer_at(url: str) -> None:
    """Raise :class:`ViewerError` unless ``url`` is a viewer URL that something listens at.

    The SDK would keep retrying a URL that nobody answers, and drop the data.
    """
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname or not parts.port:
        raise ViewerError(f"--rerun URL must look like rerun+http://HOST:PORT/proxy, got {url!r}")
    if not listens(parts.hostname, parts.port, timeout=5):
        raise ViewerError(f"no Rerun viewer answers at {url}")


@dataclass
class Viewer:
    """A running viewer that this process started; ``log`` holds its output."""

    process: subprocess.Popen
    url: str
    log: Path
    headless: bool

    def wait_until_showing(self, last_step: int, timeout: float = STARTUP_TIMEOUT) -> None:
        """Block until the viewer holds the recording up to ``last_step`` and has laid out its views.

        The blueprint is sent after the data, but the viewer ingests the two
        as separate streams: it has everything only once both are in.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            state = self._ask(rerun.Viewer.get_state)
            recording = next((r for r in state.recordings if r.store_id == state.active_recording), None)
            step = next((t for t in recording.timelines if t.name == "step"), None) if recording else None
            if step is not None and step.end is not None and step.end >= last_step and state.views:
                return
            time.sleep(0.1)
        raise ViewerError(f"the viewer did not show the recording within {timeout:.0f} s")

    def save_screenshot(self, path: Path, timeout: float = STARTUP_TIMEOUT) -> int:
        """Save what the viewer shows as a PNG at ``path``, once the picture has settled.

        The viewer fills its plots over several frames after the data is in,
        and its startup notices fade out after a while: the picture is taken
        when two in a row, ``SETTLE`` seconds apart, are the same. Returns how
        many pictures that took.
        """
        previous, taken = None, 0
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            picture = self._ask(rerun.Viewer.take_screenshot)
            taken += 1
            if picture == previous:
                path.write_bytes(picture)
                return taken
            previous = picture
            time.sleep(SETTLE)
        raise ViewerError(f"the viewer's picture did not settle within {timeout:.0f} s")

    def exited_because(self) -> str | None:
        """Why the viewer exited (from its log), or None while it runs."""
        try:
            self.process.wait(timeout=2)  # it may be dying right now, e.g. of a panic
        except subprocess.TimeoutExpired:
            return None
        lines = [line.strip() for line in self.log.read_text(errors="replace").splitlines() if line.strip()]
        for marker in ("panicked", "ERROR", "Error"):
            found = [i for i, line in enumerate(lines) if marker in line]
            if found:
                reason = " ".join(lines[found[0] : found[0] + 2])
                break
        else:
            reason = lines[-1] if lines else f"exit status {self.process.returncode}"
        if self.headless:
            reason += " (a headless viewer needs a Vulkan driver: on Debian, mesa-vulkan-drivers)"
        return reason

    def stream(self, run: str, config: Config, traffic: RunTraffic) -> int:
        """Stream a run's recording into this viewer; returns the last step sent.

        Raises
        ------
        ViewerError
            The viewer exited (or stopped answering) while it received the recording.
        """
        try:
            return stream_recording(self.url, run, config, traffic)
        except StreamError as error:
            raise self._lost(error) from None

    @cached_property
    def _client(self) -> rerun.Viewer:
        return rerun.Viewer.connect(self.url)

    def _ask(self, question: Callable[[rerun.Viewer], _Answer]) -> _Answer:
        """Ask the viewer over its control API; a lost viewer becomes a :class:`ViewerError`."""
        try:
            return question(self._client)
        except (ConnectionError, TimeoutError) as error:
            raise self._lost(error) from None

    def _lost(self, error: Exception) -> ViewerError:
        """The error to raise for a viewer that stopped answering: why it exited, if it did."""
        reason = self.exited_because()
        return ViewerError(
            f"the Rerun viewer exited: {reason}" if reason else f"the Rerun viewer does not answer: {error}"
        )


@contextmanager
def spawn_viewer(headless: bool, window_size: str | None = None) -> Iterator[Viewer]:
    """Start a Rerun viewer on a free loopback port; yield once it listens.

    A headless viewer is ended when the context exits; one with a window is
    left to the user, in a session of its own so the terminal's Ctrl-C does
    not reach it. Either is ended if the block raises.

    Raises
    ------
    ViewerError
        No display for a window, or the viewer exited before it listened.
    """
    if not headless:
        require_display()
    port = free_loopback_port()
    command = [sys.executable, "-m", "rerun_cli", "--bind", "127.0.0.1", "--port", str(port)]
    command += ["--hide-welcome-screen", "--expect-data-soon"]
    if headless:
        command.append("--headless")
    if window_size:
        command += ["--window-size", window_size]
    with tempfile.TemporaryDirectory() as scratch:
        log = Path(scratch) / "viewer.log"
        with log.open("wb") as output:
            # A session of its own: the group holds the viewer and the launcher it runs under.
            process = subprocess.Popen(
                command,
                stdout=output,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        viewer = Viewer(process, grpc_url(port), log, headless)
        try:
            deadline = time.monotonic() + STARTUP_TIMEOUT
            while not listens("127.0.0.1", port):
                if process.poll() is not None:
                    raise ViewerError(
                        f"the Rerun viewer exited at startup (pid {process.pid}): {viewer.exited_because()}"
                    )
                if time.monotonic() > deadline:
                    raise ViewerError(
                        f"the Rerun viewer did not listen within {STARTUP_TIMEOUT:.0f} s (pid {process.pid})"
                    )
                time.sleep(0.05)
            yield viewer
        except BaseException:
            _end(process)
            raise
        if headless:
            _end(process)


def _end(process: subprocess.Popen) -> None:
    """End the viewer's process group: SIGTERM, then SIGKILL if it lingers."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            break
        try:
            process.wait(timeout=5)
            break
        except subprocess.TimeoutExpired:
            continue
