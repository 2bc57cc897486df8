"""Survivable networks: which failures a network tolerates; the benchmarks' network families.

A directed network that is k-node and k-link connected stays strongly connected
after any k - 1 vehicles or any k - 1 links fail, which is what the distributed
observer needs to keep every survivor tracking every survivor.
:mod:`platoon.core.netdesign` designs such networks for accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

from platoon.core.estimation import ErrorModel
from platoon.core.graph import Network
from platoon.core.model import VehicleModel

__all__ = ["NetworkReport", "check_network", "circulant", "ring_with_chords"]


@dataclass(frozen=True)
class NetworkReport:
    """What :func:`check_network` found.

    Attributes
    ----------
    node_connectivity, link_connectivity : int
        Of the nominal network.
    breaking_links, breaking_vehicles : list of tuples
        Single and double failures after which the network is no longer strongly connected.
    fixed_mode_failures : list of str
        Scenarios (nominal or single failures that keep strong connectivity) with fixed modes.
    """

    node_connectivity: int
    link_connectivity: int
    breaking_links: list[tuple[tuple[int, int], ...]]
    breaking_vehicles: list[tuple[int, ...]]
    fixed_mode_failures: list[str]

    def to_dict(self) -> dict:
        return {
            "node_connectivity": self.node_connectivity,
            "link_connectivity": self.link_connectivity,
            "breaking_links": [[list(link) for link in failure] for failure in self.breaking_links],
            "breaking_vehicles": [list(failure) for failure in self.breaking_vehicles],
            "fixed_mode_failures": self.fixed_mode_failures,
        }


def _without(network: Network, vehicles=(), links=()) -> Network:
    for src, dst in links:
        network = network.without_link(src, dst)
    for vehicle in vehicles:
        network = network.without_vehicle(vehicle)
    return network


def check_network(network: Network, model: VehicleModel, depth: int = 2) -> NetworkReport:
    """Connectivity, the failures of up to ``depth`` links or vehicles that break it, fixed modes."""
    breaking_links = [
        failure
        for size in range(1, depth + 1)
        for failure in combinations(network.links, size)
        if not _without(network, links=failure).is_strongly_connected()
    ]
    breaking_vehicles = [
        failure
        for size in range(1, min(depth, network.n - 2) + 1)
        for failure in combinations(network.vehicles, size)
        if not _without(network, vehicles=failure).is_strongly_connected()
    ]
    candidates = {"nominal": network}
    candidates |= {f"link-{s}-{d}": network.without_link(s, d) for s, d in network.links}
    candidates |= {f"node-{v}": network.without_vehicle(v) for v in network.vehicles} if network.n > 2 else {}
    fixed = [
        name
        for name, candidate in candidates.items()
        if candidate.is_strongly_connected() and ErrorModel(model, candidate).fixed_modes(separable=True).size
    ]
    return NetworkReport(
        network.node_connectivity(), network.link_connectivity(), breaking_links, breaking_vehicles, fixed
    )


def ring_with_chords(n: int) -> list[list[int]]:
    """Links of a bidirectional ring plus a chord from every vehicle to the one two ahead, sorted.

    Three out-links per vehicle, diameter about n / 4: the benchmarks' network of
    every size.
    """
    links = set()
    for i in range(1, n + 1):
        following = i % n + 1
        links |= {(i, following), (following, i), (i, (i + 1) % n + 1)}
    return [list(link) for link in sorted(links)]


def circulant(n: int) -> list[list[int]]:
    """Links from every vehicle to those 1, 2, 4, ... ahead and behind (around the ring), sorted."""
    offsets = [2**k for k in range(n.bit_length()) if 2**k < n]
    links = {(i, (i - 1 + s * o) % n + 1) for i in range(1, n + 1) for o in offsets for s in (1, -1)}
    return [list(link) for link in sorted(link for link in links if link[0] != link[1])]
