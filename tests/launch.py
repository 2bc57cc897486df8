"""Starting ``platoon up`` or a lone router from a test; nothing it started outlives the test."""

from __future__ import annotations

import ctypes
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from platoon.deploy.launcher import free_loopback_port
from platoon.deploy.router import ROUTER_LISTENING
from platoon.deploy.security import credentials_path
from platoon.deploy.transport import SessionFiles, open_session, zenoh_config
from platoon.deploy.wire import Keys

#: Seconds a lone router has to exit after SIGTERM.
ROUTER_EXIT_TIMEOUT = 10

REPO = Path(__file__).resolve().parent.parent


def _ours(pid: int, marker: str) -> bool:
    """True if ``pid`` is still a process whose command line names ``marker`` (our output dir)."""
    try:
        return marker in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return False


@contextmanager
def platoon_up(config: Path, out: Path, *arguments: str) -> Iterator[subprocess.Popen]:
    """Run ``platoon up CONFIG --out OUT ARGUMENTS`` in the background.

    On exit (also when the test failed) the launcher gets SIGTERM, then every
    process listed in its ``processes.json`` that still runs gets SIGKILL: only
    processes this test started (their command lines name ``out`` or the run's
    router endpoint).
    """
    command = [sys.executable, "-m", "platoon.cli", "up", str(config), "--out", str(out), *arguments]
    launcher = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield launcher
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGTERM)
            try:
                launcher.wait(timeout=20)
            except subprocess.TimeoutExpired:
                launcher.kill()
        launcher.communicate()
        pids, run = out / "processes.json", out / "run.json"
        if pids.is_file():
            markers = [str(out)] + ([json.loads(run.read_text())["endpoint"]] if run.is_file() else [])
            for pid in json.loads(pids.read_text()).values():
                if any(_ours(pid, marker) for marker in markers):
                    os.kill(pid, signal.SIGKILL)


def run_platoon(config: Path, out: Path, *arguments: str, timeout: float = 300) -> None:
    """Run ``platoon up`` to its end and require it to succeed."""
    with platoon_up(config, out, *arguments) as up:
        _, stderr = up.communicate(timeout=timeout)
    assert up.returncode == 0, stderr


@contextmanager
def router_process(
    protocol: str = "tcp", arguments: Sequence[str] = (), env: dict[str, str] | None = None
) -> Iterator[tuple[str, subprocess.Popen]]:
    """A router process on a free loopback port, listening (with ``arguments``); its endpoint and process.

    A router still there :data:`ROUTER_EXIT_TIMEOUT` seconds after its SIGTERM gets SIGABRT, on
    which Python's fault handler prints where each of its threads was: the test fails with that.
    """
    endpoint = f"{protocol}/127.0.0.1:{free_loopback_port()}"
    command = [sys.executable, "-m", "platoon.deploy.router", "--listen", endpoint, *arguments]
    env = {**(os.environ if env is None else env), "PYTHONFAULTHANDLER": "1"}
    router = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert ROUTER_LISTENING in router.stderr.readline()
        yield endpoint, router
    finally:
        _end_router(router)


def _end_router(router: subprocess.Popen) -> None:
    """SIGTERM ``router``; fail with where its threads were if it has not exited in time (it is killed)."""
    router.terminate()
    try:
        router.wait(timeout=ROUTER_EXIT_TIMEOUT)
        return
    except subprocess.TimeoutExpired:
        pass
    router.send_signal(signal.SIGABRT)
    router.send_signal(signal.SIGCONT)  # a stopped router takes its signals once it runs
    try:
        stderr = router.communicate(timeout=ROUTER_EXIT_TIMEOUT)[1]
    except subprocess.TimeoutExpired:
        stderr = "(nor did it answer SIGABRT)"
    router.kill()
    router.wait()
    raise AssertionError(f"the router did not exit within {ROUTER_EXIT_TIMEOUT} s of SIGTERM:\n{stderr}")


@contextmanager
def loopback_router(credentials: Path | None = None, tls: bool = False) -> Iterator[str]:
    """A router process on a free loopback port (with its credentials, if any); its endpoint."""
    arguments = () if credentials is None else ("--credentials", str(credentials))
    with router_process("tls" if tls else "tcp", arguments) as (endpoint, _):
        yield endpoint


def sigterm_on_a_zenoh_thread(pid: int, timeout: float = 30) -> None:
    """SIGTERM to one of the Zenoh threads of process ``pid``, once it has one.

    The kernel may hand a process's signal to any of its threads that does not
    block it; this makes it one of Zenoh's, the case a main thread's wait misses.
    """
    thread = next(iter(_opening(pid, timeout)))
    assert ctypes.CDLL(None, use_errno=True).tgkill(pid, thread, signal.SIGTERM) == 0


def ctrl_c_once_opening(pid: int, timeout: float = 30) -> None:
    """SIGINT to process ``pid`` once it has Zenoh threads: it is opening its session."""
    _opening(pid, timeout)
    os.kill(pid, signal.SIGINT)


def _opening(pid: int, timeout: float) -> dict[int, str]:
    """Process ``pid``'s Zenoh threads, once it has any (:func:`zenoh_threads`)."""
    ends = time.monotonic() + timeout
    while not (threads := zenoh_threads(pid)):
        assert time.monotonic() < ends, f"process {pid} opened no Zenoh session within {timeout} s"
        time.sleep(0.05)
    return threads


def zenoh_threads(pid: int) -> dict[int, str]:
    """Zenoh's threads in process ``pid``: thread id -> its runtime (rx, tx, app, acc or net)."""
    threads = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
        except FileNotFoundError:  # a thread that has just ended
            continue
        if match := re.fullmatch(r"(rx|tx|app|acc|net)-\d+", name):
            threads[int(task.name)] = match[1]
    return threads


@contextmanager
def started(command: Sequence[str], **popen: Any) -> Iterator[subprocess.Popen]:
    """``command`` running (stderr piped unless ``popen`` says otherwise), killed at exit if it runs."""
    process = subprocess.Popen(command, text=True, **{"stderr": subprocess.PIPE, **popen})
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


def client_session(endpoint: str, credentials: Path | None = None) -> zenoh.Session:
    """A plain Zenoh client session at ``endpoint``: a test's own voice on the bus."""
    config = zenoh_config("client", 500, connect=[endpoint], files=SessionFiles(credentials=credentials))
    return open_session(config, [endpoint])


def wait_for_file(path: Path, launcher: subprocess.Popen, timeout: float) -> dict:
    """Parsed JSON at ``path`` once the launcher has written it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file():
            try:
                return json.loads(path.read_text())
            except json.JSONDecodeError:
                pass  # being written
        assert launcher.poll() is None, f"launcher exited early: {launcher.communicate()}"
        time.sleep(0.05)
    raise AssertionError(f"{path} did not appear within {timeout} s")


def wait_for_line(path: Path, text: str, launcher: subprocess.Popen, timeout: float) -> None:
    """Return once a line of the log at ``path`` holds ``text``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file() and text in path.read_text():
            return
        assert launcher.poll() is None, f"launcher exited early: {launcher.communicate()}"
        time.sleep(0.05)
    raise AssertionError(f"no line of {path} says {text!r} within {timeout} s")


def wait_until(done: Callable[[], bool], launcher: subprocess.Popen, timeout: float, what: str) -> None:
    """Return once ``done()`` holds; fail naming ``what`` after ``timeout`` s or if the launcher exits."""
    deadline = time.monotonic() + timeout
    while not done():
        assert launcher.poll() is None, f"launcher exited before {what}: {launcher.communicate()}"
        assert time.monotonic() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.01)


def _rerun_rrd(*arguments: str) -> subprocess.CompletedProcess:
    """``rerun rrd ...``, the CLI shipped in the rerun-sdk wheel."""
    rerun = Path(sys.executable).with_name("rerun")
    return subprocess.run([str(rerun), "rrd", *arguments], capture_output=True, text=True, check=False)


def assert_rrd_verifies(path: Path) -> None:
    """``rerun rrd verify`` accepts the recording at ``path``."""
    done = _rerun_rrd("verify", str(path))
    assert done.returncode == 0, done.stderr


def rrd_entities(path: Path) -> set[str]:
    """The entity paths of the recording at ``path`` (from ``rerun rrd print``)."""
    done = _rerun_rrd("print", str(path))
    assert done.returncode == 0, done.stderr
    return set(re.findall(r" - (/\S+) - ", done.stdout))


class PlantStep:
    """The plant's step as a run goes, followed on its truth key: a test's clock for timed actions."""

    def __init__(self, session, keys) -> None:
        self.k = 0
        self._subscriber = session.declare_subscriber(keys.truth, self._on_truth)

    def _on_truth(self, sample) -> None:
        self.k = msgpack.unpackb(sample.payload.to_bytes())["k"]

    def undeclare(self) -> None:
        self._subscriber.undeclare()


def _reach_plant_step(run: dict, step: int, alive: Callable[[], None], timeout: float) -> None:
    """Return once the plant of ``run`` (its run.json) published ``step``'s truth, heard as the
    operator; ``alive()`` fails the wait first if what is waited on is gone."""
    with client_session(run["endpoint"], credentials_path(run["secrets"], "operator")) as session:
        plant = PlantStep(session, Keys(run["run"]))
        deadline = time.monotonic() + timeout
        while plant.k < step:
            alive()
            assert time.monotonic() < deadline, f"the plant was not at step {step} within {timeout} s"
            time.sleep(0.01)
        plant.undeclare()


def wait_for_more_steps(run_dir: Path, more: int, launcher: subprocess.Popen, timeout: float) -> int:
    """Return ``k + more`` once the plant of the run in ``run_dir`` (on loopback) has published
    that step's truth, ``k`` being the step it was at when asked."""
    run = wait_for_file(run_dir / "run.json", launcher, timeout)
    with client_session(run["endpoint"], credentials_path(run["secrets"], "operator")) as session:
        plant = PlantStep(session, Keys(run["run"]))
        wait_until(lambda: plant.k > 0, launcher, timeout, "the plant's next step")
        target = plant.k + more
        wait_until(lambda: plant.k >= target, launcher, timeout, f"the plant's step {target}")
        plant.undeclare()
    return target


def wait_for_plant_step(run_dir: Path, step: int, launcher: subprocess.Popen, timeout: float) -> None:
    """Return once the plant of the run in ``run_dir`` is at ``step``: a live action's cue.

    A run on emulated hosts has its routers in the launcher's network namespace: the wait is then
    made there, by this module run under ``nsenter`` (as ``platoon fault`` is).
    """

    def alive() -> None:
        assert launcher.poll() is None, f"launcher exited early: {launcher.communicate()}"

    run = wait_for_file(run_dir / "run.json", launcher, timeout)
    namespace = run.get("network_namespace")
    if namespace is None:
        _reach_plant_step(run, step, alive, timeout)
        return
    here = [sys.executable, "-m", "tests.launch", str(run_dir), str(step), str(timeout)]
    with started(["nsenter", f"--net=/proc/{namespace}/ns/net", "--", *here], cwd=REPO) as waiter:
        wait_until(lambda: waiter.poll() is not None, launcher, timeout + 30, f"step {step}")
        assert waiter.returncode == 0, waiter.communicate()[1]


if __name__ == "__main__":  # wait_for_plant_step's wait inside a run's network namespace
    directory, at, within = Path(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
    _reach_plant_step(json.loads((directory / "run.json").read_text()), at, lambda: None, within)
