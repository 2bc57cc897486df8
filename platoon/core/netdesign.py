r"""Networks designed for the estimate: the links that minimise the worst vehicle's information limit.

With ``r`` exchanges a sample (``r = 1``: the paper's single time-scale), vehicle ``i``
knows vehicle ``m``'s measurement of step ``k - d`` at best, ``d = ceil(h / r) - 1`` for
``h >= 1`` hops from ``m`` to ``i`` (``d = 0`` for itself). Vehicles move and sense
independently, so no observer on the network beats the per-vehicle Kalman filter's
estimate of that step predicted ``d`` steps ahead (:func:`platoon.core.estimation.
information_limit_mse`). Over the centralized filter's position MSE, vehicle ``i`` is
limited to

.. math::  L_i = \frac{1}{n} \sum_m c_{d(m \to i)}, \qquad
           c_d = \frac{(P_d)_{pp}}{(P_0)_{pp}}, \quad P_{d+1} = A P_d A^T + q B B^T ,

and :func:`design_network` chooses the links that minimise ``max_i L_i`` (then the
mean) for a radio budget of ``in_degree`` links a vehicle, a ``reach`` (a vehicle
hears only vehicles at most ``reach`` places away in the platoon) and ``kappa``-node
and ``kappa``-link connectivity. Every vehicle gets exactly ``in_degree`` in-links:
a link more never loses accuracy.

The search is simulated annealing over head swaps, ``(a -> b, c -> d)`` to
``(c -> b, a -> d)``, which keep every in- and out-degree (with ``in_degree = kappa``
changing one link alone always breaks the connectivity), restricted to networks that a
symmetry maps onto themselves: rotations by ``p`` places for each ``p`` that divides
``n`` (none when a reach forbids wrapping around), the mirror ``i -> n + 1 - i`` under a
reach, and no symmetry. Every swap is made on all images of the two links at once.
Symmetry shrinks the search, and the gain book renames what a symmetry maps onto
something designed (:func:`platoon.core.graph.first_isomorphic`); the best network of
all searches is kept. Seeded: the same arguments give the same network.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from platoon.core.errors import PlatoonError
from platoon.core.estimation import per_vehicle_filter
from platoon.core.graph import Network
from platoon.core.model import VehicleModel

__all__ = [
    "DesignedNetwork",
    "NetworkDesignError",
    "best_circulant",
    "delay_costs",
    "design_network",
    "directed_circulant",
    "hop_distances",
    "information_limits",
    "ring",
    "zigzag_ring",
]

#: The paper's model and variances: what a design is for unless told otherwise.
PAPER_MODEL = VehicleModel(T=0.1, tau=0.5)
PAPER_INPUT_VARIANCE = 0.1
PAPER_NOISE_VARIANCE = 0.04

#: Weight of the mean limit beside the worst in the annealing's objective: the mean gives the
#: search a slope where a swap leaves the worst vehicle as it is.
_MEAN_WEIGHT = 0.5
#: The annealing's temperature falls geometrically from the first to the last (in units of L).
_TEMPERATURES = (0.05, 0.002)


class NetworkDesignError(PlatoonError, ValueError):
    """The constraints admit no network (a reach too short, a kappa above the in-degree, ...)."""


def delay_costs(
    model: VehicleModel, input_variance: float, noise_variance: float, longest: int
) -> np.ndarray:
    """(longest + 1,) position MSE of news ``d`` samples old, over the centralized filter's.

    ``c[d] = (P_d)_pp / (P_0)_pp`` with ``P_0`` the per-vehicle Kalman filter's
    covariance and ``P_{d+1} = A P_d A^T + q B B^T``; ``c[0] = 1``.
    """
    P = per_vehicle_filter(model, input_variance, noise_variance).P
    Q = model.process_covariance(1, input_variance)
    costs = [P[0, 0]]
    for _ in range(longest):
        P = model.A @ P @ model.A.T + Q
        costs.append(P[0, 0])
    return np.array(costs) / costs[0]


def hop_distances(adjacency: np.ndarray, receivers: Sequence[int] | None = None) -> np.ndarray | None:
    """Hops from every vehicle to each receiver: ``(len(receivers), n)``, None if some are unreached.

    ``adjacency[s, d] = 1`` for a link ``s -> d`` (0-based slots); row ``i`` of the
    result holds ``h(m -> i)`` for every ``m`` (``0`` for ``i`` itself).
    """
    n = len(adjacency)
    rows = np.arange(n) if receivers is None else np.asarray(receivers)
    senders = adjacency.T  # senders[j, m] = 1: m -> j
    reached = np.zeros((len(rows), n))  # reached[i, m] = 1: m's news is at i
    reached[np.arange(len(rows)), rows] = 1.0
    hops = np.zeros((len(rows), n))
    for _ in range(n):
        unreached = reached == 0
        if not unreached.any():
            return hops
        hops += unreached
        # m's news is at i one hop later when m sends to a j whose news is at i already.
        reached = np.minimum(reached + reached @ senders, 1.0)
    return None


def _delays(hops: np.ndarray, rounds: int) -> np.ndarray:
    """Samples of delay ``ceil(h / rounds) - 1`` of news ``h`` hops away (0 for oneself)."""
    return np.maximum(-(-hops.astype(int) // rounds) - 1, 0)


def information_limits(
    network: Network,
    model: VehicleModel = PAPER_MODEL,
    input_variance: float = PAPER_INPUT_VARIANCE,
    noise_variance: float = PAPER_NOISE_VARIANCE,
    rounds: int = 1,
) -> np.ndarray:
    """(n,) each vehicle's position-MSE limit ``L_i`` over the centralized filter's, in state order.

    Raises
    ------
    NetworkDesignError
        If the network is not strongly connected (some news never arrives).
    """
    hops = hop_distances(_adjacency(network))
    if hops is None:
        raise NetworkDesignError("the network is not strongly connected: some vehicle never hears another")
    costs = delay_costs(model, input_variance, noise_variance, network.n)
    return costs[_delays(hops, rounds)].mean(axis=1)


def _adjacency(network: Network) -> np.ndarray:
    adjacency = np.zeros((network.n, network.n))
    for src, dst in network.links:
        adjacency[network.slot(src), network.slot(dst)] = 1.0
    return adjacency


def _network(n: int, links: Sequence[tuple[int, int]]) -> Network:
    """The 0-based ``links`` among vehicles ``1..n`` as a :class:`Network` (ids 1-based)."""
    return Network(tuple(range(1, n + 1)), tuple(sorted((s + 1, d + 1) for s, d in links)))


def ring(n: int) -> Network:
    """The bidirectional ring ``1 - 2 - ... - n - 1``: two in-links a vehicle, diameter ``n / 2``."""
    return _network(n, _both_ways([(i, (i + 1) % n) for i in range(n)]))


def zigzag_ring(n: int) -> Network:
    """The ring ``1 -> 3 -> 5 ... -> 4 -> 2 -> 1`` both ways: every link spans at most 2 places."""
    order = [*range(0, n, 2), *reversed(range(1, n, 2))]
    return _network(n, _both_ways([(order[q], order[(q + 1) % n]) for q in range(n)]))


def _both_ways(links: list[tuple[int, int]]) -> list[tuple[int, int]]:
    return sorted(set(links) | {(d, s) for s, d in links})


def best_circulant(
    n: int,
    in_degree: int,
    kappa: int,
    model: VehicleModel = PAPER_MODEL,
    input_variance: float = PAPER_INPUT_VARIANCE,
    noise_variance: float = PAPER_NOISE_VARIANCE,
) -> tuple[Network, float] | None:
    """The directed circulant ``i -> i + s`` (s in a set of ``in_degree`` offsets) of least worst limit.

    Every vehicle of a circulant has the same limit. Only ``kappa``-node and
    ``kappa``-link connected circulants count; ties go to the smallest offsets.

    Returns
    -------
    (Network, float) or None
        The circulant and its limit; None if no circulant has the connectivity.
    """
    costs = delay_costs(model, input_variance, noise_variance, n)
    rotations = _Connectivity(n, kappa, [(np.arange(n) + t) % n for t in range(n)])
    best = None
    for offsets in itertools.combinations(range(1, n), in_degree):
        links = _circulant_links(n, offsets)
        adjacency = np.zeros((n, n))
        adjacency[tuple(np.array(links).T)] = 1.0
        hops = hop_distances(adjacency, [0])
        if hops is None:
            continue
        limit = float(costs[_delays(hops, 1)].mean())
        if (best is None or limit < best[1] - 1e-12) and rotations.holds(links):
            best = (_network(n, links), limit)
    return best


def directed_circulant(n: int, offsets: Sequence[int]) -> Network:
    """The network ``i -> i + s`` (mod n) for every ``s`` of ``offsets``: ``(1, 2)`` is a ring with chords."""
    return _network(n, _circulant_links(n, offsets))


def _circulant_links(n: int, offsets: Sequence[int]) -> list[tuple[int, int]]:
    return [(i, (i + s) % n) for i in range(n) for s in offsets]


@dataclass(frozen=True)
class DesignedNetwork:
    """What :func:`design_network` found.

    Attributes
    ----------
    network : Network
    limits : (n,) array
        Every vehicle's limit ``L_i`` (position MSE over the centralized filter's).
    symmetry : str
        The symmetry the network was searched under: ``rotation by p``, ``mirror`` or ``none``.
    evaluations : int
        Networks the searches evaluated, all symmetries together.
    """

    network: Network
    limits: np.ndarray
    symmetry: str
    evaluations: int

    @property
    def worst(self) -> float:
        """The worst vehicle's limit, ``max_i L_i``."""
        return float(self.limits.max())


def design_network(
    vehicles: int,
    kappa: int,
    in_degree: int | None = None,
    reach: int | None = None,
    model: VehicleModel = PAPER_MODEL,
    input_variance: float = PAPER_INPUT_VARIANCE,
    noise_variance: float = PAPER_NOISE_VARIANCE,
    rounds: int = 1,
    evaluations: int = 10_000,
    seed: int = 0,
) -> DesignedNetwork:
    """The links that minimise the worst vehicle's information limit under the radio's constraints.

    Parameters
    ----------
    vehicles : int
        ``n``; ids ``1..n`` are the platoon order (the leader first).
    kappa : int
        Node and link connectivity the network must have, ``1 <= kappa <= in_degree``.
    in_degree : int, optional
        In-links a vehicle (the radio budget); default ``kappa``, the fewest that
        ``kappa``-connectivity allows.
    reach : int, optional
        A link joins vehicles at most ``reach`` places apart (default: any two).
    model, input_variance, noise_variance
        What the limit is computed for (default: the paper's).
    rounds : int
        Exchanges a sample the limit assumes (``ceil(h / rounds) - 1`` samples of delay).
    evaluations : int
        Networks each symmetry's search evaluates.
    seed : int

    Raises
    ------
    NetworkDesignError
        If the constraints admit no network.
    """
    in_degree = kappa if in_degree is None else in_degree
    _require_feasible(vehicles, kappa, in_degree, reach)
    start = _start(vehicles, in_degree, reach)
    if not _Connectivity(vehicles, kappa).holds(start):
        raise NetworkDesignError(
            f"no {kappa}-connected start for {vehicles} vehicles with {in_degree} in-links"
            + ("" if reach is None else f" and reach {reach}")
        )
    costs = delay_costs(model, input_variance, noise_variance, vehicles)
    best: tuple[float, float, list[tuple[int, int]], str] | None = None
    total = 0
    for name, group in _symmetries(vehicles, reach):
        if not _invariant(start, group):
            continue
        connectivity = _Connectivity(vehicles, kappa, group)
        search = _Annealing(vehicles, costs, rounds, group, reach, connectivity, random.Random(seed))
        found, done = search.run(start, evaluations)
        total += done
        worst, mean = search.score(found)
        if best is None or (worst, mean) < best[:2]:
            best = (worst, mean, found, name)
    assert best is not None  # the search without symmetry always runs
    network = _network(vehicles, best[2])
    limits = information_limits(network, model, input_variance, noise_variance, rounds)
    return DesignedNetwork(network, limits, best[3], total)


def _require_feasible(n: int, kappa: int, in_degree: int, reach: int | None) -> None:
    if not 1 <= kappa < n:
        raise NetworkDesignError(f"kappa must be in 1..{n - 1} for {n} vehicles, got {kappa}")
    if not kappa <= in_degree < n:
        raise NetworkDesignError(
            f"in-degree must be in {kappa}..{n - 1} for {n} vehicles and kappa {kappa} "
            f"(kappa-connectivity needs kappa in-links a vehicle), got {in_degree}"
        )
    if reach is not None and reach < 2 * math.ceil(in_degree / 2):
        raise NetworkDesignError(
            f"reach must be at least {2 * math.ceil(in_degree / 2)} for {in_degree} in-links a vehicle "
            f"(the vehicles at the ends of the platoon need them), got {reach}"
        )


def _start(n: int, in_degree: int, reach: int | None) -> list[tuple[int, int]]:
    """A start with ``in_degree`` in- and out-links a vehicle: offsets +1, -1, +2, -2, ... around a ring.

    The ring is the platoon's order (any reach wraps around it), or the zigzag
    order 1, 3, 5, ..., 4, 2 under a reach: a step of ``s`` along it spans at
    most ``2 s`` places.
    """
    order = list(range(n)) if reach is None else [*range(0, n, 2), *reversed(range(1, n, 2))]
    offsets = [s * sign for s in range(1, n) for sign in (1, -1)][:in_degree]
    return sorted({(order[q], order[(q + s) % n]) for q in range(n) for s in offsets})


def _symmetries(n: int, reach: int | None) -> list[tuple[str, list[np.ndarray]]]:
    """The groups the searches run under, as lists of vehicle permutations (identity first).

    Without a reach: rotations by each ``p`` that divides ``n`` (``p = 1``, the
    circulants, is :func:`best_circulant`'s), then none. With one: the mirror, then none.
    """
    slots = np.arange(n)
    if reach is None:
        groups = [
            (f"rotation by {p}", [(slots + t) % n for t in range(0, n, p)]) for p in range(2, n) if n % p == 0
        ]
    else:
        groups = [("mirror", [slots, n - 1 - slots])]
    return [*groups, ("none", [slots])]


def _invariant(links: Sequence[tuple[int, int]], group: list[np.ndarray]) -> bool:
    present = set(links)
    return all((int(g[s]), int(g[d])) in present for g in group for s, d in links)


class _Annealing:
    """Simulated annealing of head swaps within one symmetry group."""

    def __init__(self, n, costs, rounds, group, reach, connectivity, rng):
        self.n, self.costs, self.rounds, self.group, self.reach = n, costs, rounds, group, reach
        self.connectivity, self.rng = connectivity, rng
        # One receiver of each orbit stands for the orbit: the symmetry gives its members equal limits.
        self.receivers = connectivity.vehicle_representatives
        self.orbit_shares = np.array([len({int(g[v]) for g in group}) for v in self.receivers]) / n

    def score(self, links: Sequence[tuple[int, int]]) -> tuple[float, float]:
        """(worst, mean) limit of a network of 0-based links (inf if not strongly connected)."""
        adjacency = np.zeros((self.n, self.n))
        for s, d in links:
            adjacency[s, d] = 1.0
        hops = hop_distances(adjacency, self.receivers)
        if hops is None:
            return math.inf, math.inf
        limits = self.costs[_delays(hops, self.rounds)].mean(axis=1)
        return float(limits.max()), float(limits @ self.orbit_shares)

    def swap(self, links: list[tuple[int, int]], first: int, second: int) -> list[tuple[int, int]] | None:
        """``links`` with the heads of two links swapped on all their images, or None if not allowed."""
        (a, b), (c, d) = links[first], links[second]
        removed = {(int(g[s]), int(g[t])) for g in self.group for s, t in ((a, b), (c, d))}
        added = {(int(g[s]), int(g[t])) for g in self.group for s, t in ((c, b), (a, d))}
        if len(added) != len(removed) or removed & added or any(s == t for s, t in added):
            return None
        if self.reach is not None and any(abs(s - t) > self.reach for s, t in added):
            return None
        kept = set(links) - removed
        if kept & added or len(kept) != len(links) - len(removed):
            return None
        return sorted(kept | added)

    def run(self, links: list[tuple[int, int]], evaluations: int) -> tuple[list[tuple[int, int]], int]:
        """The best network met in ``evaluations`` swaps from ``links``, and how many were evaluated."""
        worst, mean = self.score(links)
        current = worst + _MEAN_WEIGHT * mean
        best, best_score = links, (worst, mean)
        hot, cold = _TEMPERATURES
        done = attempts = 0
        while done < evaluations and attempts < 20 * evaluations:
            attempts += 1
            candidate = self.swap(links, *self.rng.sample(range(len(links)), 2))
            if candidate is None:
                continue
            temperature = hot * (cold / hot) ** (done / evaluations)
            done += 1
            worst, mean = self.score(candidate)
            value = worst + _MEAN_WEIGHT * mean
            if value > current and self.rng.random() >= math.exp((current - value) / temperature):
                continue
            if not self.connectivity.holds(candidate):
                continue
            links, current = candidate, value
            if (worst, mean) < best_score:
                best, best_score = links, (worst, mean)
        return best, done


class _Connectivity:
    """Whether 0-based links among ``n`` vehicles are ``kappa``-node and ``kappa``-link connected.

    By definition: every removal of ``kappa - 1`` vehicles or of ``kappa - 1``
    links leaves the network strongly connected, each test a reachability
    over bit masks. Under a symmetry of the network (``group``), a removal is
    as good as its image, so only the removals that hold one representative of
    an orbit of vehicles (or links) are tried: every removal has an image that does.
    """

    def __init__(self, n: int, kappa: int, group: Sequence[np.ndarray] = ()):
        self.n, self.kappa, self.everyone = n, kappa, (1 << n) - 1
        self.group = list(group) or [np.arange(n)]
        self.vehicle_representatives = _representatives(range(n), lambda v: [int(g[v]) for g in self.group])

    def holds(self, links: Sequence[tuple[int, int]]) -> bool:
        out, into = [0] * self.n, [0] * self.n
        for s, d in links:
            out[s] |= 1 << d
            into[d] |= 1 << s
        for dead in self._removals(range(self.n), self.vehicle_representatives):
            alive = self.everyone & ~sum(1 << v for v in dead)
            if not self._strongly_connected(out, into, alive):
                return False
        link_representatives = _representatives(
            links, lambda link: [(int(g[link[0]]), int(g[link[1]])) for g in self.group]
        )
        for cut in self._removals(links, link_representatives):
            out_cut, into_cut = list(out), list(into)
            for s, d in cut:
                out_cut[s] &= ~(1 << d)
                into_cut[d] &= ~(1 << s)
            if not self._strongly_connected(out_cut, into_cut, self.everyone):
                return False
        return True

    def _removals(self, members: Sequence, representatives: list) -> Iterator[tuple]:
        """Every set of ``kappa - 1`` of ``members`` that holds a representative, once each."""
        if self.kappa == 1:
            yield ()
            return
        taken: set = set()  # a set with an earlier representative came with that one
        for representative in representatives:
            taken.add(representative)
            others = [member for member in members if member not in taken]
            for rest in itertools.combinations(others, self.kappa - 2):
                yield (representative, *rest)

    @staticmethod
    def _strongly_connected(out: list[int], into: list[int], alive: int) -> bool:
        first = alive & -alive
        return all(_reach(first, step, alive) == alive for step in (out, into))


def _representatives(members: Iterable, images: Callable[[object], list]) -> list:
    """The first member of each orbit (``images(member)``: the member's images, itself among them)."""
    seen: set = set()
    firsts = []
    for member in members:
        if member not in seen:
            seen.update(images(member))
            firsts.append(member)
    return firsts


def _reach(start: int, step: list[int], alive: int) -> int:
    """The vehicles (bit mask) reached from ``start`` along ``step`` within ``alive``."""
    seen = frontier = start
    while frontier:
        following = 0
        while frontier:
            low = frontier & -frontier
            following |= step[low.bit_length() - 1]
            frontier ^= low
        frontier = following & alive & ~seen
        seen |= frontier
    return seen
