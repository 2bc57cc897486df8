"""Hosts emulated on one machine: a Linux network namespace per host, all on one bridge.

``platoon up`` with a ``[hosts]`` layout, as root, first moves itself into a
private network namespace (:func:`enter_private_network`, ``unshare --net``),
so that no packet of the run can leave the machine and parallel runs cannot
meet. There :class:`EmulatedHosts` makes, per host, a namespace held by a
``sleep`` process, with the host's address on one end of a veth pair whose
other end is on a bridge in the launcher's namespace; the launcher reaches
every host over the bridge. A process runs on a host under ``nsenter
--net=/proc/<holder>/ns/net``; cutting a host off (:meth:`EmulatedHosts.cut`)
sets its bridge-side veth down, which stops its packets both ways, as a
failed radio or switch port would.

Each host has its address as a /32 and a default route on its veth, so the
hosts reach each other on the bridge whatever addresses the config gives them.
This kernel has no netem: delay and loss are emulated by the senders.
"""

from __future__ import annotations

import ctypes
import ipaddress
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence

from platoon.core.config import HostSettings
from platoon.core.errors import PlatoonError

__all__ = [
    "BRIDGE",
    "PRIVATE_NETWORK",
    "EmulatedHosts",
    "NetworkEmulationError",
    "can_emulate_hosts",
    "enter_private_network",
    "in_private_network",
    "run_ip",
]

#: The bridge every host's veth is on, in the launcher's private namespace.
BRIDGE = "platoon0"
#: The launcher's own address on the bridge (it follows the plant's step, plays host events).
LAUNCHER_ADDRESS = "169.254.77.1"
#: Set in the environment of a launcher that runs in its private network namespace already.
PRIVATE_NETWORK = "PLATOON_PRIVATE_NETWORK"
_PR_SET_PDEATHSIG = 1


class NetworkEmulationError(PlatoonError, RuntimeError):
    """The emulated hosts could not be made (no root, no ``ip``, an address that is no IPv4)."""


def can_emulate_hosts() -> str | None:
    """None if this process may emulate hosts, else why not (one sentence)."""
    if os.geteuid() != 0:
        return "emulating hosts needs root (network namespaces)"
    missing = [tool for tool in ("ip", "unshare", "nsenter") if not _on_path(tool)]
    if missing:
        return f"emulating hosts needs {', '.join(missing)} (Debian: iproute2, util-linux)"
    return None


def _on_path(tool: str) -> bool:
    return any(
        os.access(os.path.join(d, tool), os.X_OK) for d in os.environ.get("PATH", "").split(os.pathsep)
    )


def in_private_network() -> bool:
    """Whether this process was started in a private network namespace by :func:`enter_private_network`."""
    return os.environ.get(PRIVATE_NETWORK) == str(os.getpid())


def enter_private_network(argv: Sequence[str]) -> None:
    """Replace this process by ``python -m platoon.cli ARGV`` in a new, empty network namespace.

    The PID stays the same (``unshare`` execs Python), so whoever started
    ``platoon up`` can still signal it.
    """
    os.environ[PRIVATE_NETWORK] = str(os.getpid())
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvp("unshare", ["unshare", "--net", "--", sys.executable, "-m", "platoon.cli", *argv])


def run_ip(*arguments: str, namespace_of: int | None = None) -> None:
    """Run ``ip ARGUMENTS`` (inside the network namespace of process ``namespace_of``, if given).

    Raises
    ------
    NetworkEmulationError
        ``ip`` failed: its own message.
    """
    command = ["ip", *arguments]
    if namespace_of is not None:
        command = ["nsenter", f"--net=/proc/{namespace_of}/ns/net", "--", *command]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise NetworkEmulationError(f"`{' '.join(command)}` failed: {done.stderr.strip()}")


def _die_with_parent() -> None:
    """In a child before exec: be killed when the launcher dies, however it dies."""
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


class EmulatedHosts:
    """The hosts of a layout as network namespaces on one bridge; a context manager.

    Parameters
    ----------
    hosts : sequence of HostSettings
        Each needs an IPv4 address.

    Raises
    ------
    NetworkEmulationError
        An address that is not IPv4, or a namespace or device that could not be made.
    """

    def __init__(self, hosts: Sequence[HostSettings]) -> None:
        for host in hosts:
            try:
                ipaddress.IPv4Address(host.address)
            except ValueError:
                raise NetworkEmulationError(
                    f"[hosts.{host.name}] address {host.address!r}: emulated hosts need IPv4 addresses"
                ) from None
        self.hosts = tuple(hosts)
        self._holders: dict[str, subprocess.Popen] = {}

    def __enter__(self) -> EmulatedHosts:
        try:
            run_ip("link", "set", "lo", "up")
            run_ip("link", "add", BRIDGE, "type", "bridge")
            run_ip("addr", "add", f"{LAUNCHER_ADDRESS}/32", "dev", BRIDGE)
            run_ip("link", "set", BRIDGE, "up")
            for host in self.hosts:
                self._add(host)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _add(self, host: HostSettings) -> None:
        holder = subprocess.Popen(
            ["unshare", "--net", "--", "sleep", "infinity"], preexec_fn=_die_with_parent
        )
        self._holders[host.name] = holder
        ours = os.readlink("/proc/self/ns/net")
        deadline = time.monotonic() + 5.0
        while os.readlink(f"/proc/{holder.pid}/ns/net") == ours:  # unshare has not made it yet
            if holder.poll() is not None or time.monotonic() > deadline:
                raise NetworkEmulationError(f"no network namespace for host {host.name}")
            time.sleep(0.005)
        veth = self.device(host.name)
        run_ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", str(holder.pid))
        run_ip("link", "set", veth, "master", BRIDGE, "up")
        inside = holder.pid
        run_ip("link", "set", "lo", "up", namespace_of=inside)
        run_ip("addr", "add", f"{host.address}/32", "dev", "eth0", namespace_of=inside)
        run_ip("link", "set", "eth0", "up", namespace_of=inside)
        run_ip("route", "add", "default", "dev", "eth0", namespace_of=inside)
        run_ip("route", "add", f"{host.address}/32", "dev", BRIDGE)

    @staticmethod
    def device(host: str) -> str:
        """The bridge-side network device of ``host`` (what a host fault sets down)."""
        return f"pl-{host}"

    def namespace_pid(self, host: str) -> int:
        """A process in ``host``'s network namespace (its holder)."""
        return self._holders[host].pid

    def prefix(self, host: str) -> list[str]:
        """What a command is prefixed with to run on ``host``."""
        return ["nsenter", f"--net=/proc/{self.namespace_pid(host)}/ns/net", "--"]

    def cut(self, host: str) -> None:
        """Cut ``host`` off the others: nothing reaches it, nothing leaves it."""
        run_ip("link", "set", self.device(host), "down")

    def heal(self, host: str) -> None:
        """Connect ``host`` again."""
        run_ip("link", "set", self.device(host), "up")

    def close(self) -> None:
        """End the namespaces' holders (the namespaces go with their last process)."""
        for holder in self._holders.values():
            if holder.poll() is None:
                holder.kill()
            holder.wait()
        self._holders.clear()
