"""Where a run's processes run: one host with one router, or the hosts of a config's ``[hosts]``.

Every host runs a Zenoh router; every process connects to its own host's
router; the routers form a full mesh (each dials the routers of the hosts
listed before it, so every pair has one link). In a mesh any two hosts are one
router hop apart, and a host that fails or is cut off takes no other host's
path with it; Zenoh's link-state routing between routers keeps the mesh free
of loops. A router listens twice: for its host's processes, and on a mesh
port for the other routers, over mutual TLS when the bus is closed (Zenoh's
password check only lets the dialed router check the dialer; certificates
from the run's CA let each check the other).

A vehicle senses its own position on board. The plant process simulates the
whole platoon on its host, so on every other host that runs vehicles a
``sensors-<host>`` process replays the same seeded plant and publishes that
host's measurements (:mod:`plant_sim.sensors`): cut off from the plant's host,
the host's vehicles still hear their own sensors.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from platoon.core.config import Config, HostSettings

__all__ = [
    "ONE_HOST",
    "HostPlan",
    "host_plans",
    "measured_vehicles",
    "mesh_protocol",
    "router_role",
    "sensor_roles",
    "vehicles_of",
]

#: The name of the one host of a run without ``[hosts]``.
ONE_HOST = "local"


@dataclass(frozen=True)
class HostPlan:
    """One host of a run: its router's endpoints and the processes it runs.

    ``listen`` is where its router binds (for its processes, then for the
    other routers), ``local`` where the host's own processes dial it and
    ``public`` where the other hosts' routers do (they differ in containers:
    ``0.0.0.0``, the service name, the host's address). ``dial`` are the other
    routers this one connects to; ``mesh_links`` counts its links to other
    routers, those it dials and those that dial it.
    """

    name: str
    router: str  # the router's role: "router", or "router-<host>" with several hosts
    listen: tuple[str, ...]
    local: str
    public: str
    dial: tuple[str, ...]
    mesh_links: int
    roles: tuple[str, ...]


def router_role(host: str, hosts: int) -> str:
    """The role (process name, log file) of ``host``'s router: ``router`` when it is the only one."""
    return "router" if hosts <= 1 else f"router-{host}"


def vehicles_of(host: HostSettings) -> tuple[int, ...]:
    """The vehicles whose processes ``host`` runs."""
    return tuple(int(role.removeprefix("vehicle-")) for role in host.roles if role.startswith("vehicle-"))


def sensor_roles(config: Config) -> dict[str, tuple[int, ...]]:
    """``sensors-<host>`` -> the vehicles it measures: every host with vehicles but not the plant."""
    return {
        f"sensors-{host.name}": vehicles_of(host)
        for host in config.hosts
        if "plant" not in host.roles and vehicles_of(host)
    }


def measured_vehicles(config: Config) -> tuple[int, ...]:
    """The vehicles whose measurements the plant itself publishes (the others' sensors publish theirs)."""
    by_sensors = {v for vehicles in sensor_roles(config).values() for v in vehicles}
    return tuple(v for v in config.network.vehicles if v not in by_sensors)


def mesh_protocol(config: Config) -> str:
    """The protocol of the links between the hosts' routers: TLS unless the bus is open."""
    return "tcp" if config.security.mode == "open" else "tls"


def host_plans(
    config: Config,
    endpoints: Callable[[HostSettings], tuple[tuple[str, ...], str, str]],
    one_host: tuple[str, str],
    peers: tuple[str, ...] = (),
) -> tuple[HostPlan, ...]:
    """The hosts of ``config`` with their routers' ``(listen, local, public)`` endpoints.

    ``endpoints(host)`` gives them for each host of ``[hosts]``; a config
    without hosts runs everything on one host whose router listens on
    ``one_host[0]``, is dialed at ``one_host[1]`` and dials ``peers``
    (``[zenoh] router_peers``).
    """
    if not config.hosts:
        listen, local = one_host
        roles = ("logger", *(f"vehicle-{v}" for v in config.network.vehicles), "plant")
        return (HostPlan(ONE_HOST, "router", (listen,), local, local, peers, len(peers), roles),)
    plans = []
    sensors = {role.removeprefix("sensors-"): role for role in sensor_roles(config)}
    for index, host in enumerate(config.hosts):
        listen, local, public = endpoints(host)
        roles = tuple(host.roles) + ((sensors[host.name],) if host.name in sensors else ())
        dial = tuple(plan.public for plan in plans[:index])
        router = router_role(host.name, len(config.hosts))
        # Every host's router dials those of the hosts before it: a full mesh.
        plans.append(HostPlan(host.name, router, listen, local, public, dial, len(config.hosts) - 1, roles))
    return tuple(plans)
