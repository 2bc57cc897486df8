r"""Communication network of the platoon: links, consensus weights, connectivity.

A network is a set of vehicle ids (1-based, as in the paper) and directed links
``(src, dst)``: ``src`` sends to ``dst``, so ``src`` is an in-neighbour of
``dst``. Every vehicle is its own in-neighbour (the self loop of ``W``).

The consensus matrix is the simple average over in-neighbours,

.. math::  w_{ij} = 1 / |N(i)| \text{ for } j \in N(i), \qquad W 1 = 1 .
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import TYPE_CHECKING

import numpy as np

from platoon.core.errors import PlatoonError

if TYPE_CHECKING:
    import networkx as nx

__all__ = [
    "SWITCH_DELAY",
    "Network",
    "NetworkError",
    "Scenario",
    "automorphisms",
    "failure_scenarios",
    "first_isomorphic",
    "first_targets",
    "maps_onto",
    "scenario_id",
    "surviving_network",
]


#: A change of the network (a link announced down or back, a suspect isolated) takes effect this
#: many steps after it was announced, so every vehicle has heard it and all switch at the same sample.
SWITCH_DELAY = 2


class NetworkError(PlatoonError, ValueError):
    """A network that the observer cannot run on (unknown ids, not strongly connected)."""


@dataclass(frozen=True)
class Network:
    """Directed communication network over a set of vehicles.

    Parameters
    ----------
    vehicles : tuple of int
        Vehicle ids in state order (the order of the blocks of the platoon state).
    links : tuple of (int, int)
        Directed links ``(src, dst)``, ``src != dst``, both in ``vehicles``.
    """

    vehicles: tuple[int, ...]
    links: tuple[tuple[int, int], ...]

    def __post_init__(self) -> None:
        known = set(self.vehicles)
        if len(known) != len(self.vehicles):
            raise NetworkError(f"duplicate vehicle ids in {list(self.vehicles)}")
        for src, dst in self.links:
            if src not in known or dst not in known:
                raise NetworkError(f"link {src} -> {dst} names a vehicle not in {sorted(known)}")
            if src == dst:
                raise NetworkError(f"link {src} -> {dst} is a self loop (self loops are implicit)")
        if len(set(self.links)) != len(self.links):
            raise NetworkError("duplicate links")

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return len(self.vehicles)

    def slot(self, vehicle: int) -> int:
        """0-based position of ``vehicle`` in state order."""
        return self.vehicles.index(vehicle)

    def in_neighbors(self, vehicle: int) -> tuple[int, ...]:
        """In-neighbours of ``vehicle``, itself included, in summation order (state order)."""
        return self._in_neighbors.get(vehicle, ())

    def out_neighbors(self, vehicle: int) -> tuple[int, ...]:
        """Vehicles that ``vehicle`` sends to, in state order (itself excluded)."""
        return self._out_neighbors.get(vehicle, ())

    # Computed once per network, in one pass over the links: a vehicle asks at every step, and
    # after a kill every survivor makes the new network's at once (a pass over every link for
    # every vehicle was 0.36 ms at 32 vehicles, and more with the caches cold).
    @cached_property
    def _in_neighbors(self) -> dict[int, tuple[int, ...]]:
        senders: dict[int, list[int]] = {v: [v] for v in self.vehicles}
        for src, dst in self.links:
            senders[dst].append(src)
        return {v: self._in_state_order(members) for v, members in senders.items()}

    @cached_property
    def _out_neighbors(self) -> dict[int, tuple[int, ...]]:
        receivers: dict[int, list[int]] = {v: [] for v in self.vehicles}
        for src, dst in self.links:
            receivers[src].append(dst)
        return {v: self._in_state_order(members) for v, members in receivers.items()}

    @cached_property
    def _slots(self) -> dict[int, int]:
        return {vehicle: slot for slot, vehicle in enumerate(self.vehicles)}

    def _in_state_order(self, members: list[int]) -> tuple[int, ...]:
        return tuple(sorted(members, key=self._slots.__getitem__))

    @cached_property
    def W(self) -> np.ndarray:
        """(n, n) row-stochastic consensus matrix, simple average over in-neighbours."""
        W = np.zeros((self.n, self.n))
        for row, vehicle in enumerate(self.vehicles):
            senders = self.in_neighbors(vehicle)
            for sender in senders:
                W[row, self.slot(sender)] = 1.0 / len(senders)
        if not np.allclose(W.sum(axis=1), 1.0, rtol=0.0, atol=1e-12):
            raise AssertionError("consensus matrix is not row-stochastic")
        return W

    @cached_property
    def digraph(self) -> nx.DiGraph:
        """The network as a networkx digraph (no self loops)."""
        import networkx as nx  # for the designs' graph measures: a vehicle's process does without it

        graph = nx.DiGraph()
        graph.add_nodes_from(self.vehicles)
        graph.add_edges_from(self.links)
        return graph

    def is_strongly_connected(self) -> bool:
        """True when every vehicle's information reaches every other vehicle.

        That is, the first vehicle reaches every vehicle along the links, and every
        vehicle reaches it (along the links reversed).
        """
        first = self.vehicles[:1]
        return all(len(_reached(first, step)) == self.n for step in (self._out_neighbors, self._senders))

    def unreachable(self) -> tuple[int, tuple[int, ...]] | None:
        """The first vehicle (state order) whose information misses some vehicles.

        Returns
        -------
        (source, missed) or None
            ``missed`` are the vehicles ``source`` cannot reach; None when the
            network is strongly connected.
        """
        for source in self.vehicles:
            reached = _reached((source,), self._out_neighbors)
            missed = tuple(v for v in self.vehicles if v not in reached)
            if missed:
                return source, missed
        return None

    def hops_to(self, receiver: int) -> dict[int, int]:
        """Fewest hops from each vehicle that reaches ``receiver`` to it (0 for itself).

        With one exchange a sample, news from ``h`` hops away is ``h - 1`` samples old
        there; with ``r`` exchanges, ``ceil(h / r) - 1``.
        """
        hops, frontier, h = {receiver: 0}, [receiver], 0
        while frontier:
            h += 1
            frontier = [j for v in frontier for j in self._senders[v] if j not in hops]
            for j in frontier:
                hops.setdefault(j, h)
        return hops

    def diameter(self) -> int:
        """Most hops from one vehicle to another (the network must be strongly connected)."""
        self.require_strongly_connected()
        return max(max(self.hops_to(v).values()) for v in self.vehicles)

    def require_strongly_connected(self) -> None:
        """Raise :class:`NetworkError` naming the vehicles that cannot be reached."""
        gap = self.unreachable()
        if gap is not None:
            source, missed = gap
            names = ", ".join(str(v) for v in missed)
            raise NetworkError(
                f"the network is not strongly connected: vehicle(s) {names} cannot be "
                f"reached from vehicle {source}"
            )

    @cached_property
    def _senders(self) -> dict[int, tuple[int, ...]]:
        """The in-neighbours of each vehicle, itself excluded: the links reversed."""
        return {v: tuple(j for j in self.in_neighbors(v) if j != v) for v in self.vehicles}

    def node_connectivity(self) -> int:
        """Fewest vehicles whose removal breaks strong connectivity (0 if already broken)."""
        import networkx as nx

        if self.n < 2 or not self.is_strongly_connected():
            return 0
        return nx.node_connectivity(self.digraph)

    def link_connectivity(self) -> int:
        """Fewest links whose removal breaks strong connectivity (0 if already broken)."""
        import networkx as nx

        if self.n < 2 or not self.is_strongly_connected():
            return 0
        return nx.edge_connectivity(self.digraph)

    def without_vehicle(self, vehicle: int) -> Network:
        """The network after ``vehicle`` fails: its states and links are gone."""
        return Network(
            vehicles=tuple(v for v in self.vehicles if v != vehicle),
            links=tuple(link for link in self.links if vehicle not in link),
        )

    def without_link(self, src: int, dst: int) -> Network:
        """The network after the link ``src -> dst`` fails."""
        if (src, dst) not in self.links:
            raise NetworkError(f"there is no link {src} -> {dst}")
        return Network(self.vehicles, tuple(link for link in self.links if link != (src, dst)))


def _reached(sources: Iterable[int], step: dict[int, tuple[int, ...]]) -> set[int]:
    """Every vehicle reached from ``sources`` (included) by following ``step`` (vehicle -> next vehicles)."""
    reached = set(sources)
    frontier = list(reached)
    while frontier:
        for nxt in step[frontier.pop()]:
            if nxt not in reached:
                reached.add(nxt)
                frontier.append(nxt)
    return reached


@dataclass(frozen=True)
class Scenario:
    """One topology the gain book holds: an id and the network it stands for."""

    id: str
    network: Network


def scenario_id(dead: Iterable[int], down: Iterable[tuple[int, int]]) -> str:
    """Gain-book id of a failure set: ``nominal``, ``node-3``, ``link-1-3``, or ``node-2+link-1-3``."""
    parts = [f"node-{v}" for v in sorted(dead)] + [f"link-{s}-{d}" for s, d in sorted(down)]
    return "+".join(parts) or "nominal"


def surviving_network(nominal: Network, dead: Iterable[int], down: Iterable[tuple[int, int]]) -> Network:
    """``nominal`` without the dead vehicles (and their links) and the links that are down."""
    network = nominal
    for vehicle in sorted(dead):
        network = network.without_vehicle(vehicle)
    for link in sorted(down):
        if link in network.links:
            network = network.without_link(*link)
    return network


def failure_scenarios(network: Network) -> list[Scenario]:
    """The nominal network and every single failure that keeps it strongly connected.

    Ids are ``nominal``, ``link-<src>-<dst>`` and ``node-<id>``, in that order.
    """
    scenarios = [Scenario("nominal", network)]
    for src, dst in network.links:
        candidate = network.without_link(src, dst)
        if candidate.is_strongly_connected():
            scenarios.append(Scenario(scenario_id((), [(src, dst)]), candidate))
    if network.n > 2:
        for vehicle in network.vehicles:
            candidate = network.without_vehicle(vehicle)
            if candidate.is_strongly_connected():
                scenarios.append(Scenario(scenario_id([vehicle], ()), candidate))
    return scenarios


@lru_cache(maxsize=8)  # the book asks for the nominal's, and so does its nominal design
def automorphisms(network: Network, limit: int = 1024) -> list[dict[int, int]]:
    """Renamings of the vehicles that map ``network`` onto itself, the identity first.

    ``(s, d)`` is a link exactly when ``(sigma[s], sigma[d])`` is. At most
    ``limit`` of them, in the order networkx's VF2 finds them: a complete
    network has ``n!``. The list is shared between callers: do not modify it.
    """
    from networkx.algorithms.isomorphism import DiGraphMatcher

    found = DiGraphMatcher(network.digraph, network.digraph).isomorphisms_iter()
    return [dict(sigma) for sigma, _ in zip(found, range(limit), strict=False)]


def first_targets(network: Network, symmetries: Iterable[dict[int, int]]) -> list[tuple[int, np.ndarray]]:
    """Per target slot ``m``, the first slot that one of the ``symmetries`` maps onto it, and how.

    A design done target by target (every vehicle's estimate of vehicle ``m`` on
    its own) needs to design only the first target of each set the symmetries
    (:func:`automorphisms` of ``network``) map onto each other: target
    ``pi(first)``'s problem is ``first``'s with the vehicles renamed by ``pi``.

    Returns
    -------
    list of (int, (n,) int array)
        Per slot ``m``, in state order, ``(first, pi)`` with ``first <= m`` and
        ``pi[first] == m``: ``pi[slot]`` is the slot that ``slot`` is renamed
        to. ``first == m`` (and ``pi`` the identity) when no earlier target maps onto ``m``.
    """
    renamings = [np.array([network.slot(sigma[v]) for v in network.vehicles]) for sigma in symmetries]
    identity = np.arange(network.n)
    firsts: list[tuple[int, np.ndarray]] = []
    designed: list[int] = []
    for m in range(network.n):
        earlier = [(first, pi) for first in designed for pi in renamings if pi[first] == m]
        if not earlier:
            designed.append(m)
        firsts.append(earlier[0] if earlier else (m, identity))
    return firsts


def first_isomorphic(
    networks: Sequence[Network], symmetries: Iterable[dict[int, int]] = ()
) -> list[tuple[int, dict[int, int]]]:
    """For each network, the first of ``networks`` that is the same up to renaming its vehicles.

    The observer's error dynamics depend on the links only (every vehicle has
    the same model and sensor), so two networks that a renaming of the vehicles
    maps onto each other have the same designs, renamed. On the paper's network,
    symmetric under swapping vehicles 2 and 4, losing link 1 -> 2 is losing
    link 1 -> 4; on a ring, every vehicle's loss is the first's.

    Parameters
    ----------
    networks : sequence of Network
    symmetries : iterable of dict
        Renamings to try first (the :func:`automorphisms` of the network the
        ``networks`` are failures of): a failure that one of them maps onto an
        earlier one is found without a graph search. The rest are matched by
        networkx's VF2 among the networks with the same Weisfeiler-Lehman hash.

    Returns
    -------
    list of (int, dict)
        Per network, in order, the index ``first`` of the earliest network
        isomorphic to it (its own index if none before it is) and the renaming:
        ``networks[first]``'s vehicle ``v`` is this network's ``renaming[v]``,
        and ``(s, d)`` is a link of the one exactly when ``(renaming[s],
        renaming[d])`` is a link of the other.
    """
    symmetries = list(symmetries)
    found: list[tuple[int, dict[int, int]]] = []
    images: dict[tuple[frozenset, frozenset], tuple[int, dict[int, int]]] = {}
    hashed: dict[str, list[int]] = {}  # Weisfeiler-Lehman hash -> indices of the firsts
    for index, network in enumerate(networks):
        match = images.get(_renamed(network, None))
        if match is not None:
            found.append(match)
            continue
        key = _hash(network)
        match = _searched(network, [(first, networks[first]) for first in hashed.get(key, ())])
        if match is None:
            match = (index, {vehicle: vehicle for vehicle in network.vehicles})
            for sigma in symmetries:
                if all(vehicle in sigma for vehicle in network.vehicles):
                    renaming = {vehicle: sigma[vehicle] for vehicle in network.vehicles}
                    images.setdefault(_renamed(network, renaming), (index, renaming))
            hashed.setdefault(key, []).append(index)
        found.append(match)
    return found


def maps_onto(source: Network, target: Network, renaming: dict[int, int]) -> bool:
    """True when ``renaming`` (``source``'s vehicle -> ``target``'s) maps ``source`` onto ``target``.

    That is, it names every vehicle of ``source``, its names are ``target``'s
    vehicles, and ``(s, d)`` is a link of ``source`` exactly when
    ``(renaming[s], renaming[d])`` is a link of ``target``.
    """
    return set(renaming) == set(source.vehicles) and _renamed(source, renaming) == _renamed(target, None)


def _renamed(network: Network, renaming: dict[int, int] | None) -> tuple[frozenset, frozenset]:
    """The vehicles and links of ``network`` with its vehicles renamed (None: as they are)."""
    name = (lambda vehicle: vehicle) if renaming is None else renaming.__getitem__
    return (
        frozenset(map(name, network.vehicles)),
        frozenset((name(src), name(dst)) for src, dst in network.links),
    )


def _hash(network: Network) -> str:
    """Weisfeiler-Lehman hash of ``network``: equal for isomorphic networks."""
    import warnings

    import networkx as nx

    with warnings.catch_warnings():  # networkx 3.5 says its hashes changed: we compare ours only
        warnings.simplefilter("ignore", UserWarning)
        return nx.weisfeiler_lehman_graph_hash(network.digraph)


def _searched(
    network: Network, candidates: Iterable[tuple[int, Network]]
) -> tuple[int, dict[int, int]] | None:
    """The first ``(index, candidate)`` VF2 finds isomorphic to ``network``, and the renaming onto it."""
    from networkx.algorithms.isomorphism import DiGraphMatcher

    for first, candidate in candidates:
        matcher = DiGraphMatcher(candidate.digraph, network.digraph)
        if matcher.is_isomorphic():
            return first, dict(matcher.mapping)
    return None
