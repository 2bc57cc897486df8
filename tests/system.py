"""What some tests need from the system, and the skip markers that name it when it is missing.

``scripts/setup.sh`` installs these Debian packages when it runs as root with
apt; elsewhere the tests that need them are skipped with the package's name.
"""

from __future__ import annotations

import ctypes.util
import os
import shutil
import subprocess
from collections.abc import Iterable
from pathlib import Path

import pytest

from platoon.deploy.netns import can_emulate_hosts

__all__ = [
    "VULKAN_ICD_DIRECTORIES",
    "WINDOW_LIBRARIES",
    "missing_window_libraries",
    "needs_containers",
    "needs_docker_compose",
    "needs_network_namespaces",
    "needs_viewer_window",
    "needs_vulkan",
    "vulkan_driver",
]

#: The X client libraries the Rerun viewer's window loads at start (winit), by ``find_library`` name.
WINDOW_LIBRARIES = ("X11", "X11-xcb", "Xcursor", "Xrandr", "Xi", "xkbcommon-x11")
#: Where the Vulkan loader looks for installable client drivers (one JSON manifest per driver).
VULKAN_ICD_DIRECTORIES = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")


def vulkan_driver(
    directories: Iterable[str | Path] = VULKAN_ICD_DIRECTORIES, loader: str | None = "vulkan"
) -> bool:
    """Whether a Vulkan driver can be loaded: the loader library and at least one driver manifest.

    The headless Rerun viewer renders with it (on Debian, ``mesa-vulkan-drivers``
    renders on the CPU). ``loader=None`` skips the library check.
    """
    has_loader = loader is None or ctypes.util.find_library(loader) is not None
    return has_loader and any(any(Path(d).glob("*.json")) for d in directories)


needs_vulkan = pytest.mark.skipif(
    not vulkan_driver(), reason="no Vulkan driver for the headless Rerun viewer (Debian: mesa-vulkan-drivers)"
)


def missing_window_libraries(names: Iterable[str] = WINDOW_LIBRARIES) -> list[str]:
    """The libraries of ``names`` that the dynamic loader cannot find."""
    return [name for name in names if ctypes.util.find_library(name) is None]


needs_viewer_window = pytest.mark.skipif(
    shutil.which("Xvfb") is None or bool(missing_window_libraries()),
    reason="no Xvfb X server or X client libraries for the viewer's window (Debian: xvfb, libxcursor1, "
    "libxrandr2, libxi6, libx11-xcb1, libxkbcommon-x11-0)",
)
needs_docker_compose = pytest.mark.skipif(
    shutil.which("docker-compose") is None, reason="no docker-compose (Debian: docker-compose)"
)

#: What scripts/compose-local.sh runs the compose file with, where no registry or Docker engine is
#: (iptables: netavark sets up the containers' network with it; without it no container starts).
CONTAINER_TOOLS = ("podman", "runc", "mmdebstrap", "docker-compose", "iptables")
#: podman's network backend with DNS between containers (the CNI plugins it falls back to have none).
NETWORK_TOOLS = ("/usr/lib/podman/netavark", "/usr/lib/podman/aardvark-dns")


def podman_works() -> bool:
    """Whether podman, set up as compose-local.sh sets it up, works here (not in a bare chroot, say)."""
    try:
        done = subprocess.run(
            ["podman", "--runtime", "runc", "--cgroup-manager", "cgroupfs", "info"],
            capture_output=True,
            timeout=60,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


needs_containers = pytest.mark.skipif(
    os.geteuid() != 0
    or any(shutil.which(tool) is None for tool in CONTAINER_TOOLS)
    or not all(os.access(tool, os.X_OK) for tool in NETWORK_TOOLS)
    or not podman_works(),
    reason="running containers here needs root, a working podman, and runc, mmdebstrap, docker-compose, "
    "iptables, netavark, aardvark-dns (Debian: podman runc mmdebstrap docker-compose iptables netavark "
    "aardvark-dns)",
)


def _network_namespaces_work() -> bool:
    """Whether this process may make network namespaces (root, ip, unshare, and a kernel that lets it)."""
    if can_emulate_hosts() is not None:
        return False
    done = subprocess.run(["unshare", "--net", "ip", "link"], capture_output=True, check=False)
    return done.returncode == 0


needs_network_namespaces = pytest.mark.skipif(
    not _network_namespaces_work(),
    reason="emulated hosts need root and network namespaces (Debian: iproute2, util-linux)",
)
