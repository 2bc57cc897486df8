r"""Gains and consensus weights that minimise the distributed observer's steady-state error.

The ``h2`` method works target by target (see :mod:`platoon.core.estimation`): vehicle
``i`` corrects its estimate of vehicle ``m`` with ``m``'s position through the
gain ``g[m, i]`` (3 numbers, for each ``m`` it hears). This loses nothing:
vehicles move independently, so at the separable optimum the gradient in every
cross term of a full block ``K_i`` vanishes (tests/test_h2.py checks it). Per
target ``m``, with ``Z_m = I - blockdiag_i(g[m, i] C)``, ``M_m = W_m kron A`` and
``F_m = Z_m M_m``, the error covariance solves

.. math::  P_m = F_m P_m F_m^T + Z_m \bar Q Z_m^T + r g_m g_m^T ,

``Qbar = 1 1^T kron q B B^T``. The objective ``J = sum_m tr(Omega P_m)`` weighs
every entry by the inverse of the centralized filter's variance, so each counts
by its ratio to the best achievable (unweighted, the barely observable
accelerations would swamp the positions). With the adjoint
``S_m = F_m^T S_m F_m + Omega``,

.. math::

    \partial J / \partial Z_m &= 2 S_m (Z_m \bar Q + F_m P_m M_m^T), \qquad
    \partial J / \partial g[m, i] = -(\partial J / \partial Z_m)_{ii} C^T + 2 r (S_m g_m)_i \\
    \partial J / \partial M_m &= 2 Z_m^T S_m F_m P_m, \qquad
    \partial J / \partial W_m[i, j] = \langle (\partial J / \partial M_m)_{ij}, A \rangle .

The consensus weights are the network's average (the paper's), or optimised
too: one ``W`` shared by all targets, or one ``W_m`` per target (a vehicle then
trusts each neighbour about the vehicles that neighbour hears sooner, which
brings the design to the information limit of one exchange per sample). Weights
are a softmax over each vehicle's in-neighbours, so they stay positive,
row-stochastic and on the links. L-BFGS-B runs on gains and weights together
from the local Kalman gains and the average (per target: the shortest-path
tree of :func:`routing_weights`, which stabilises where the average may not).

A bound ``rho(Ahat) <= max_rho`` is kept by a barrier: the discounted
covariance ``P_a = (F / a) P_a (F / a)^T + Q`` with ``a = max_rho`` is finite only
while ``rho(F) < a``, so ``J + barrier * tr(P_a)`` cannot cross the bound.

Cost: ``n`` pairs of Lyapunov equations of size ``3 n`` per evaluation, against one
pair of size ``3 n^2`` for a general block-diagonal gain.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import networkx as nx
import numpy as np
import scipy.linalg
import scipy.optimize

from platoon.core.config import CONSENSUS
from platoon.core.errors import DesignError
from platoon.core.estimation import (
    RHO_TOLERANCE,
    ErrorModel,
    per_vehicle_filter,
    spectral_radius,
)
from platoon.core.graph import Network, first_targets

__all__ = ["H2Result", "design_h2", "h2_cost", "local_kalman_gains", "routing_weights", "warm_start"]

#: Weight of the discounted-covariance barrier that keeps rho below ``max_rho``.
BARRIER = 1e-3
_UNSTABLE = 1e12


@dataclass(frozen=True)
class H2Result:
    """Outcome of :func:`design_h2`.

    Attributes
    ----------
    reduced_gains : list of (N, |N(i)|) arrays
        The gains ``G_i`` (separable).
    weights : (n, n, n) array
        Consensus weights ``w[m, i, j]``.
    rho, objective : float
        Spectral radius of the error dynamics and ``J = tr(Omega P)``.
    iterations : int
    seconds : float
    """

    reduced_gains: list[np.ndarray]
    weights: np.ndarray
    rho: float
    objective: float
    iterations: int
    seconds: float


def h2_cost(
    error_model: ErrorModel,
    g: np.ndarray,
    input_variance: float,
    noise_variance: float,
    max_rho: float | None = None,
    discounted_only: bool = False,
) -> tuple[float, np.ndarray, np.ndarray]:
    """``J = sum_m tr(Omega P_m)`` (plus the barrier if ``max_rho``) and its gradients.

    Parameters
    ----------
    error_model : ErrorModel
        Model, network and the consensus weights ``w[m, i, j]``.
    g : (n, n, 3) array
        Per-target gains ``g[m, i]`` (entries of vehicles that do not hear ``m`` are ignored).
    input_variance, noise_variance : float
    max_rho : float, optional
        Add ``BARRIER * tr(P_a)``, the covariance discounted by ``max_rho``.
    discounted_only : bool
        Leave out ``J``: minimising the discounted covariance alone pulls rho
        below ``max_rho`` (a start for the bounded design).

    Returns
    -------
    value : float
        ``inf`` when the gains miss the stability (or rho) bound, with zero gradients.
    gradient_g : (n, n, 3) array
    gradient_w : (n, n, n) array
        Gradient in each ``w[m, i, j]`` (zero off the links).
    """
    n = error_model.network.n
    hears = (error_model.network.W > 0).T  # hears[m, i]: vehicle i hears vehicle m
    g = g * hears[:, :, None]
    Omega, Qbar = _weighting(error_model, input_variance, noise_variance)
    terms = _terms(max_rho, discounted_only)
    value, gradient_g, gradient_w = 0.0, np.zeros_like(g), np.zeros((n, n, n))
    for m in range(n):
        system = error_model.target_system(m, g[m], input_variance, noise_variance)
        for scale, weight in terms:
            target = _target_terms(error_model, system, g[m], Qbar, noise_variance, Omega, scale)
            if target is None:
                return np.inf, np.zeros_like(g), np.zeros((n, n, n))
            value += weight * target[0]
            gradient_g[m] += weight * target[1]
            gradient_w[m] += weight * target[2]
    pattern = error_model.network.W > 0
    return value, gradient_g * hears[:, :, None], gradient_w * pattern


def _weighting(error_model: ErrorModel, input_variance: float, noise_variance: float):
    """``Omega`` (as a vector) and ``Qbar`` of the objective (see the module's docstring)."""
    model, n = error_model.model, error_model.network.n
    P = per_vehicle_filter(model, input_variance, noise_variance).P
    return np.tile(1.0 / np.diag(P), n), input_variance * np.kron(np.ones((n, n)), model.B @ model.B.T)


def _target_terms(error_model, system, g_m, Qbar, noise_variance, Omega, scale):
    """One target's ``tr(Omega P_m)`` and its gradients in ``g_m`` and ``W_m``, for ``F_m / scale``.

    ``system`` is the target's ``(Z_m, M_m, noise covariance)``; None when
    ``F_m / scale`` is not Schur stable.
    """
    n, A = error_model.network.n, error_model.model.A
    Z, M, Q = system
    M = M / scale
    F = Z @ M
    solved = _lyapunov_pair(F, Q, np.diag(Omega))
    if solved is None:
        return None
    P, S = solved
    dZ = (2 * S @ (Z @ Qbar + F @ P @ M.T)).reshape(n, 3, n, 3)
    slots = np.arange(n)
    gradient_g = -dZ[slots, :, slots, 0] + 2 * noise_variance * (S @ g_m.reshape(-1)).reshape(n, 3)
    dM = (2 * Z.T @ S @ F @ P / scale).reshape(n, 3, n, 3)
    gradient_w = np.einsum("iajb,ab->ij", dM, A)
    return float(Omega @ np.diag(P)), gradient_g, gradient_w


#: L-BFGS-B stops once an iteration lowers ``J`` by less than this fraction. SciPy's default
#: (2.2e-9) spent most of a design's iterations on the last 3e-5 of ``J`` (16 vehicles: 2089
#: iterations to 208 here, for 2.6e-5 of ``J``; every ``limit_ratio`` stays within 1e-4 of 1).
_FTOL = 1e-7

#: Doublings :func:`_lyapunov_pair` takes at most: ``F^(2^30)`` has not decayed when
#: ``rho(F) > 1 - 2e-8``, so it counts as unstable, as a mode on the unit circle must.
_DOUBLINGS = 30


def _lyapunov_pair(F: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``P = F P F^T + Q`` and ``S = F^T S F + R`` by doubling; None unless ``F`` is Schur stable.

    ``P = sum_k F^k Q F^(k T)`` summed in doublings: ``P <- P + F_j P F_j^T``,
    ``F_j <- F_j^2``, until ``F_j`` has decayed (the tail left is of order
    ``|F_j|^2 |P|``), ``S`` the same with ``F^T``. For the ``3 n`` systems of a
    target this is about ten products of ``3 n`` matrices, a tenth of the time of
    the eigenvalues and two Schur-based solves it replaces (96 x 96: 1.3 ms
    against 14 ms), and a powers sequence that does not decay is the
    stability test.
    """
    P, S, F_j = Q, R, F
    for _ in range(_DOUBLINGS):
        P = P + F_j @ P @ F_j.T
        S = S + F_j.T @ S @ F_j
        F_j = F_j @ F_j
        size = np.abs(F_j).max()
        if size < 1e-10:
            return P, S
        if not size < 1e50:  # growing (or NaN): unstable
            return None
    return None


def local_kalman_gains(error_model: ErrorModel, input_variance: float, noise_variance: float) -> np.ndarray:
    """(n, n, 3) start gains: every vehicle applies one vehicle's Kalman gain to each position it hears."""
    model = error_model.model
    P = scipy.linalg.solve_discrete_are(
        model.A.T, model.C.T, input_variance * model.B @ model.B.T, np.array([[noise_variance]])
    )
    k = (P @ model.C.T / (model.C @ P @ model.C.T + noise_variance)).ravel()
    hears = (error_model.network.W > 0).T
    return hears[:, :, None] * k


def routing_weights(network, leak: float = 1e-3) -> np.ndarray:
    """(n, n, n) per-target start weights: trust the in-neighbours nearest to the target.

    About vehicle ``m``, vehicle ``i`` puts almost all its weight on the in-neighbours
    fewest hops from ``m`` (``m`` itself on its own estimate), ``leak`` on the
    others. At ``leak = 0`` the errors about ``m`` flow down a tree rooted at ``m``,
    whose dynamics are triangular with only ``m``'s own filter on the diagonal:
    stabilising with the local Kalman gains on any strongly connected network,
    where the average is not (a 24-vehicle ring with chords, say).
    """
    n = network.n
    hops = dict(nx.all_pairs_shortest_path_length(network.digraph))
    weights = np.zeros((n, n, n))
    for m, target in enumerate(network.vehicles):
        for i, vehicle in enumerate(network.vehicles):
            senders = network.in_neighbors(vehicle)
            nearest = min(hops[target][j] for j in senders)
            for j in senders:
                weights[m, i, network.slot(j)] = 1.0 if hops[target][j] == nearest else leak
    return weights / weights.sum(axis=2, keepdims=True)


def _starts(error_model, consensus, bounded, input_variance, noise_variance) -> list[np.ndarray]:
    """Consensus weights to start from: the model's, or per target routing trees.

    A nearly exact tree starts an unbounded design almost at its optimum. A rho
    bound needs the estimates mixed more, and softmax weights near zero barely
    move, so a bounded design also starts from a leakier tree (if stabilising):
    each start can end in a local minimum the other avoids.
    """
    if consensus != "per-target":
        return [np.array(error_model.consensus)]
    starts = []
    for leak in (1e-3, 0.1) if bounded else (1e-3,):
        weights = routing_weights(error_model.network, leak)
        start = ErrorModel(error_model.model, error_model.network, weights)
        gains = start.separable_gains(local_kalman_gains(start, input_variance, noise_variance))
        if start.rho(gains) < 1.0 - RHO_TOLERANCE:
            starts.append(weights)
    return starts or [routing_weights(error_model.network)]


class _Packing:
    """The free variables of a design as one vector: gains where heard, then weight logits.

    Weights are ``w[m, i, :] = softmax(theta[m, i, links of i])``; ``shared`` uses one
    ``theta[i, :]`` for all targets, ``average`` none (the start weights stay).
    """

    def __init__(self, error_model: ErrorModel, consensus: str, start_weights: np.ndarray) -> None:
        n = error_model.network.n
        self.n, self.consensus, self.start_weights = n, consensus, start_weights
        self.links = error_model.network.W > 0
        self.hears = self.links.T
        # One (n, n) layer of logits per free W: none, one for all targets, or one per target.
        self.logit_mask = {
            "average": np.zeros((0, n, n), bool),
            "shared": self.links[None],
            "per-target": np.broadcast_to(self.links, (n, n, n)),
        }[consensus]

    def pack(self, g: np.ndarray) -> np.ndarray:
        """Gains ``g`` and the start weights as the vector L-BFGS-B moves."""
        weights = self.start_weights[: len(self.logit_mask)]  # the free layers (shared: all alike)
        logits = np.log(np.where(weights > 0, weights, 1.0))
        return np.concatenate([g[self.hears].ravel(), logits[self.logit_mask]])

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gains ``g[m, i]`` and weights ``w[m, i, j]`` of a packed vector."""
        g = np.zeros((self.n, self.n, 3))
        count = 3 * int(self.hears.sum())
        g[self.hears] = x[:count].reshape(-1, 3)
        if self.consensus == "average":
            return g, self.start_weights
        logits = np.full(self.logit_mask.shape, -np.inf)
        logits[self.logit_mask] = x[count:]
        weights = np.exp(logits - logits.max(axis=2, keepdims=True))
        weights /= weights.sum(axis=2, keepdims=True)
        return g, np.broadcast_to(weights, (self.n, self.n, self.n))

    def gradient(self, gradient_g: np.ndarray, gradient_w: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Gradient in the packed vector, through the softmax: ``w (dJ/dw - <w, dJ/dw>)``."""
        parts = [gradient_g[self.hears].ravel()]
        if self.consensus != "average":
            through = weights * (gradient_w - np.sum(weights * gradient_w, axis=2, keepdims=True))
            if self.consensus == "shared":
                through = through.sum(axis=0, keepdims=True)
            parts.append(through[self.logit_mask])
        return np.concatenate(parts)


def design_h2(
    error_model: ErrorModel,
    input_variance: float,
    noise_variance: float,
    consensus: str = "per-target",
    max_rho: float | None = None,
    max_iterations: int = 1000,
    start: tuple[np.ndarray, np.ndarray] | None = None,
    symmetries: Sequence[dict[int, int]] = (),
) -> H2Result:
    """Minimise ``J = tr(Omega P)`` over separable gains (and consensus weights), L-BFGS-B.

    With per-target weights the targets are independent: ``J`` and the barrier
    are sums over them and rho is the largest of theirs, so each target's gains
    ``g[m, :]`` and weights ``W_m`` are designed on their own, each problem with
    ``3 |hearers| + |links|`` variables and one pair of ``3 n`` Lyapunov
    equations an evaluation, and each stops when it has converged. A target
    that one of the ``symmetries`` maps an earlier target onto has that
    target's problem renamed, so it takes that design, renamed: with the
    renaming ``pi`` of the state slots, ``g[pi(m), pi(i)] = g[m, i]`` and
    ``w[pi(m), pi(i), pi(j)] = w[m, i, j]`` (on a ring, every target is the first).

    Parameters
    ----------
    error_model : ErrorModel
        Model and network; its consensus weights are the start (kept if
        ``consensus`` is ``average``); per target the start is :func:`routing_weights`.
    input_variance, noise_variance : float
        Noise of the plant and the sensors.
    consensus : {"average", "shared", "per-target"}
        Which consensus weights to optimise along with the gains.
    max_rho : float, optional
        Keep ``rho(Ahat) < max_rho`` by the discounted-covariance barrier.
    max_iterations : int
        L-BFGS-B iterations of the main run (of each target's, per target).
    start : (g, weights), optional
        Gains ``g[m, i]`` ``(n, n, 3)`` and weights ``w[m, i, j]`` ``(n, n, n)`` on this
        network to start from instead (:func:`warm_start`: a failure scenario
        from the nominal design); where they cannot meet ``max_rho`` the usual
        starts are tried.
    symmetries : sequence of dict
        Renamings of the vehicles that map the network onto itself
        (:func:`platoon.core.graph.automorphisms`); used with per-target weights.

    Raises
    ------
    ValueError
        Unknown ``consensus``.
    DesignError
        No start gains are stabilising, or no gain meets ``max_rho``.
    """
    if consensus not in CONSENSUS:
        raise ValueError(f"consensus must be one of {', '.join(CONSENSUS)}, got {consensus!r}")
    began = time.perf_counter()
    gains = local_kalman_gains(error_model, input_variance, noise_variance)
    cold = [
        (gains, w)
        for w in _starts(error_model, consensus, max_rho is not None, input_variance, noise_variance)
    ]
    firsts = tuple(first_targets(error_model.network, symmetries))
    problem = _Problem(
        error_model, consensus, input_variance, noise_variance, max_rho, max_iterations, firsts
    )
    if consensus == "per-target":
        result = problem.per_target([start] if start is not None else cold, cold if start is not None else [])
    else:
        result = problem.joint([start] if start is not None else cold, cold if start is not None else [])
    return replace(result, seconds=time.perf_counter() - began)


def warm_start(
    g: np.ndarray, weights: np.ndarray, network: Network, scenario: Network
) -> tuple[np.ndarray, np.ndarray]:
    """Gains ``g[m, i]`` and weights ``w[m, i, j]`` designed on ``network``, on a failure ``scenario`` of it.

    The survivors keep their gains about the survivors; a weight on a lost
    in-neighbour is spread over the ones left, in proportion to their weights.
    A failure scenario's design starts there, near its optimum, instead of
    from scratch.
    """
    keep = [network.slot(v) for v in scenario.vehicles]
    links = scenario.W > 0
    g = g[np.ix_(keep, keep)] * links.T[:, :, None]
    weights = weights[np.ix_(keep, keep, keep)] * links
    return g, weights / weights.sum(axis=2, keepdims=True)  # every vehicle keeps its own estimate


@dataclass(frozen=True)
class _Problem:
    """One design's settings; :meth:`joint` and :meth:`per_target` solve it."""

    error_model: ErrorModel
    consensus: str
    input_variance: float
    noise_variance: float
    max_rho: float | None
    max_iterations: int
    firsts: tuple[tuple[int, np.ndarray], ...]  # per target, the one it is renamed from (first_targets)

    def joint(self, starts, fallbacks) -> H2Result:
        """All targets at once (their weights shared, or the average): the best run of ``starts``."""

        def run(start_g: np.ndarray, start_w: np.ndarray) -> H2Result:
            packing = _Packing(self.error_model, self.consensus, start_w)
            x, iterations = self._optimise(
                lambda x, bound, only: self._joint_cost(packing, x, bound, only),
                packing.pack(start_g),
                lambda x: self._joint_rho(packing, x),
            )
            return self._result(*packing.unpack(x), iterations)

        results = _runs(run, starts, fallbacks)
        best = min(results, key=lambda result: result.objective)
        return replace(best, iterations=sum(result.iterations for result in results))

    def per_target(self, starts, fallbacks) -> H2Result:
        """Each target on its own: from every one of ``starts``, keeping the best run.

        With ``fallbacks`` (``starts`` is a warm start) each target runs from just
        the start of lowest cost among both: the nominal design on the
        survivors is next to the optimum where a failure barely touches the
        target, the routing tree where it does (a vehicle gone from a ring).
        """
        n = self.error_model.network.n
        g, weights, iterations = np.zeros((n, n, 3)), np.zeros((n, n, n)), 0
        for m, (first, pi) in enumerate(self.firsts):
            if first != m:  # g[pi(first), pi(i)] = g[first, i], w[pi(first), pi(i), pi(j)] = w[first, i, j]
                g[m][pi] = g[first]
                weights[m][np.ix_(pi, pi)] = weights[first]
                continue
            candidates = [(start_g[m], start_w[m]) for start_g, start_w in [*starts, *fallbacks]]
            g[m], weights[m], used = self._target(m, candidates, choose=bool(fallbacks))
            iterations += used
        return self._result(g, weights, iterations)

    def _target(self, m: int, starts, choose: bool) -> tuple[np.ndarray, np.ndarray, int]:
        """Target ``m``'s gains ``g[m, :]`` and weights ``W_m``, and the iterations it took.

        ``starts`` are ``(g_m, W_m)`` pairs; with ``choose`` only the one of lowest
        cost runs (all of them if none meets the bound yet: each gets the homotopy).
        """
        error_model = self.error_model
        links = error_model.network.W > 0
        hears = links[:, m]  # the vehicles that hear m
        count = 3 * int(hears.sum())
        Omega, Qbar = _weighting(error_model, self.input_variance, self.noise_variance)

        def pack(g_m: np.ndarray, w_m: np.ndarray) -> np.ndarray:
            return np.concatenate([g_m[hears].ravel(), np.log(np.maximum(w_m[links], 1e-300))])

        def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            g = np.zeros((len(hears), 3))
            g[hears] = x[:count].reshape(-1, 3)
            logits = np.full(links.shape, -np.inf)
            logits[links] = x[count:]
            w = np.exp(logits - logits.max(axis=1, keepdims=True))
            return g, w / w.sum(axis=1, keepdims=True)

        def cost(x: np.ndarray, bound: float | None, discounted_only: bool) -> tuple[float, np.ndarray]:
            g, w = unpack(x)
            system = error_model.target_system(m, g, self.input_variance, self.noise_variance, w)
            value, gradient_g, gradient_w = 0.0, np.zeros_like(g), np.zeros_like(w)
            for scale, weight in _terms(bound, discounted_only):
                terms = _target_terms(error_model, system, g, Qbar, self.noise_variance, Omega, scale)
                if terms is None:
                    return _UNSTABLE, np.zeros_like(x)
                value += weight * terms[0]
                gradient_g += weight * terms[1]
                gradient_w += weight * terms[2]
            through = w * (gradient_w - np.sum(w * gradient_w, axis=1, keepdims=True))  # the softmax
            return value, np.concatenate([gradient_g[hears].ravel(), through[links]])

        def rho_of(x: np.ndarray) -> float:
            g, w = unpack(x)
            return spectral_radius(error_model.correction(g) @ np.kron(w, error_model.model.A))

        packed = [pack(*start) for start in starts]
        if choose:
            values = [cost(x, self.max_rho, False)[0] for x in packed]
            if min(values) < _UNSTABLE:
                packed = [packed[int(np.argmin(values))]]
        runs = _runs(lambda x: self._optimise(cost, x, rho_of), [(x,) for x in packed], [])
        x, _ = min(runs, key=lambda run: cost(run[0], None, False)[0])
        return *unpack(x), sum(used for _, used in runs)

    def _joint_cost(self, packing, x, bound, discounted_only):
        g, weights = packing.unpack(x)
        value, gradient_g, gradient_w = h2_cost(
            ErrorModel(self.error_model.model, self.error_model.network, weights),
            g,
            self.input_variance,
            self.noise_variance,
            bound,
            discounted_only,
        )
        if not np.isfinite(value):
            return _UNSTABLE, np.zeros_like(x)
        return value, packing.gradient(gradient_g, gradient_w, weights)

    def _joint_rho(self, packing, x) -> float:
        g, weights = packing.unpack(x)
        designed = ErrorModel(self.error_model.model, self.error_model.network, weights)
        return designed.rho(designed.separable_gains(g))

    def _optimise(self, cost, x, rho_of) -> tuple[np.ndarray, int]:
        """L-BFGS-B on ``cost(x, bound, discounted_only)`` from ``x``, after the rho homotopy if bounded."""

        def minimise(x, bound, discounted_only=False, iterations=self.max_iterations):
            if cost(x, bound, discounted_only)[0] >= _UNSTABLE:
                raise DesignError(
                    f"the start gains (local Kalman gains, {self.consensus} consensus) are not stabilising"
                    + (f" below rho {bound:.3f}" if bound else "")
                    + "; another [design] consensus may be"
                )
            return scipy.optimize.minimize(
                cost,
                x,
                args=(bound, discounted_only),
                jac=True,
                method="L-BFGS-B",
                options={"maxiter": iterations, "gtol": 1e-10, "ftol": _FTOL},
            )

        iterations = 0
        if self.max_rho is not None:
            # Homotopy: minimise the covariance discounted just above the current rho, which pulls
            # rho down, until the start meets the bound.
            for _ in range(50):
                rho = rho_of(x)
                if rho < self.max_rho - 1e-3:
                    break
                step = minimise(x, rho + 0.01, discounted_only=True, iterations=50)
                x, iterations = step.x, iterations + step.nit
            else:
                raise DesignError(
                    f"could not bring rho below {self.max_rho} (reached {rho:.3f}): raise max_rho"
                )
        result = minimise(x, self.max_rho)
        return result.x, int(iterations + result.nit)

    def _result(self, g: np.ndarray, weights: np.ndarray, iterations: int) -> H2Result:
        designed = ErrorModel(self.error_model.model, self.error_model.network, np.array(weights))
        gains = designed.separable_gains(g)
        H = designed.selections()
        return H2Result(
            reduced_gains=[K @ h.T for K, h in zip(gains, H, strict=True)],
            weights=np.array(weights),
            rho=designed.rho(gains),
            objective=h2_cost(designed, g, self.input_variance, self.noise_variance)[0],
            iterations=iterations,
            seconds=0.0,
        )


def _runs(run, starts, fallbacks) -> list:
    """``run(g, weights)`` from every start; from the fallbacks only if no start meets the bound.

    Raises
    ------
    DesignError
        The first failure, when no start at all meets it.
    """
    runs, failures = [], []
    for group in (starts, fallbacks):
        for start in group:
            try:
                runs.append(run(*start))
            except DesignError as failure:  # this start cannot meet the bound; another may
                failures.append(failure)
        if runs:
            return runs
    raise failures[0]


def _terms(max_rho: float | None, discounted_only: bool) -> list[tuple[float, float]]:
    """``(scale, weight)`` of the objective's parts: ``J`` (unless ``discounted_only``), the barrier."""
    terms = [] if discounted_only else [(1.0, 1.0)]
    if max_rho is not None:
        terms.append((max_rho, BARRIER))
    return terms
