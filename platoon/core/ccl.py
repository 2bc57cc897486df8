r"""Block-diagonal observer gain by cone-complementarity linearisation (the paper's LMI).

``Ahat = (I - K D_C)(W kron A_g)`` is Schur stable with decay rate ``alpha``
(``rho(Ahat) < alpha``) iff some ``X > 0`` satisfies ``alpha^2 X - Ahat^T X Ahat > 0``,
i.e. with ``Y = X^{-1}``

.. math::  \begin{pmatrix} \alpha^2 X & \hat A^T \\ \hat A & Y \end{pmatrix} \succ 0 ,
           \qquad \begin{pmatrix} X & I \\ I & Y \end{pmatrix} \succeq 0 ,
           \qquad \operatorname{tr}(XY) = N .

The rank condition ``XY = I`` is non-convex; cone-complementarity linearisation
(El Ghaoui, Oustry and Ait Rami, 1997) minimises its linearisation
``tr(X_k Y + Y_k X)`` over the LMIs, repeatedly, until ``tr(XY) < N + eps``.
``Ahat`` is affine in the gain, and each ``K_i = G_i H_i`` only has the columns
of its in-neighbours' positions, so the variables are ``X``, ``Y`` and the
reduced ``(N, |N(i)|)`` blocks ``G_i``.

Each iteration builds a new problem with the previous ``X_k, Y_k`` as
constants: with cvxpy Parameters a trial used 15 times the memory.

``per_target`` (the gain book's default) restricts each ``K_i`` to the
separable structure the h2 design uses, vehicle ``i`` correcting its estimate
of vehicle ``m`` with ``m``'s position only (``g[m, i]``, 3 numbers). Then
``Ahat`` is, up to a permutation, ``blockdiag_m F_m`` with
``F_m = Z_m (W_m kron A)`` of size ``3 n``, so ``rho(Ahat) < alpha`` iff every
``F_m`` has a Lyapunov certificate: ``n`` LMIs of size ``3 n`` (``6 n`` with
``Y``) instead of one of size ``3 n^2``, each linearised problem small enough to
keep as a cvxpy problem with Parameters ``X_k, Y_k``. This is a restriction of
the paper's full blocks; on the paper's network it reaches the same rho or a
lower one (tests/test_design.py), in a fraction of the time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import cvxpy as cp
import numpy as np

from platoon.core.errors import DesignError
from platoon.core.estimation import RHO_TOLERANCE, ErrorModel, spectral_radius
from platoon.core.graph import first_targets

__all__ = ["CCLResult", "design_ccl", "design_ccl_min_rho", "design_ccl_per_target"]

#: Margin that stands in for the strict inequalities of the LMIs.
_STRICT = 1e-7


@dataclass(frozen=True)
class CCLResult:
    """Outcome of a CCL design.

    Attributes
    ----------
    reduced_gains : list of (N, |N(i)|) arrays
        ``G_i`` per vehicle, in the network's vehicle order.
    rho : float
        Spectral radius of ``Ahat`` with these gains.
    alpha : float
        Decay-rate target the gains were designed for.
    iterations : int
        CCL iterations of the final design (linearised problems solved).
    seconds : float
        Wall time of the whole design, bisection included.
    trace_gap : float
        ``tr(XY) - N`` at the end (0 when ``XY = I`` exactly).
    """

    reduced_gains: list[np.ndarray]
    rho: float
    alpha: float
    iterations: int
    seconds: float
    trace_gap: float


def _lmi_problem(
    error_model: ErrorModel,
    alpha: float,
    objective: Callable[[cp.Variable, cp.Variable], cp.Expression],
) -> tuple[cp.Problem, cp.Variable, cp.Variable, list[cp.Variable]]:
    """The LMIs of the module docstring with the given objective in ``(X, Y)``."""
    N, n = error_model.N, error_model.network.n
    M = error_model.consensus_dynamics
    size = n * N
    X = cp.Variable((size, size), symmetric=True)
    Y = cp.Variable((size, size), symmetric=True)
    G = [cp.Variable((N, H.shape[0])) for H in error_model.selections()]
    # Block row i of Ahat: M_i - G_i H_i M_i, affine in G_i.
    rows = []
    for i, H in enumerate(error_model.selections()):
        M_i = M[i * N : (i + 1) * N, :]
        rows.append(M_i - G[i] @ (H @ M_i))
    A_hat = cp.vstack(rows)
    I = np.eye(size)
    constraints = [
        cp.bmat([[alpha**2 * X, A_hat.T], [A_hat, Y]]) >> _STRICT * np.eye(2 * size),
        cp.bmat([[X, I], [I, Y]]) >> 0,
    ]
    return cp.Problem(cp.Minimize(objective(X, Y)), constraints), X, Y, G


def _solve(problem: cp.Problem, solver: str) -> None:
    try:
        problem.solve(solver=solver)
    except cp.SolverError as error:
        raise DesignError(f"solver {solver} failed: {error}") from None
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise DesignError(f"the LMIs are {problem.status} at this decay rate")


def design_ccl(
    error_model: ErrorModel,
    alpha: float = 1.0,
    solver: str = "SCS",
    max_iterations: int = 30,
    eps: float = 1e-3,
) -> CCLResult:
    """Block-diagonal gains with ``rho(Ahat) < alpha`` by cone-complementarity linearisation.

    Parameters
    ----------
    error_model : ErrorModel
        Model and network.
    alpha : float
        Decay-rate target in (0, 1]; 1 asks only for stability.
    solver : str
        cvxpy solver name ("SCS" by default; Clarabel is far slower here).
    max_iterations : int
        Cap on linearised problems after the initial feasibility problem.
    eps : float
        Stop when ``tr(X Y) < N + eps`` (N the size of ``Ahat``), as in the paper.

    Raises
    ------
    DesignError
        The LMIs are infeasible, or no iterate reached ``rho < alpha``.
    """
    start = time.perf_counter()
    size = error_model.network.n * error_model.N
    problem, X, Y, G = _lmi_problem(error_model, alpha, lambda X, Y: cp.trace(X + Y))
    _solve(problem, solver)
    X_k, Y_k = X.value, Y.value
    best: tuple[float, list[np.ndarray], float, int] | None = None
    for iteration in range(1, max_iterations + 1):
        problem, X, Y, G = _lmi_problem(
            error_model, alpha, lambda X, Y, X_k=X_k, Y_k=Y_k: cp.trace(X_k @ Y + Y_k @ X)
        )
        _solve(problem, solver)
        X_k, Y_k = X.value, Y.value
        gains = [g.value for g in G]
        rho = spectral_radius(error_model.closed_loop(error_model.full_gains(gains)))
        gap = float(np.trace(X_k @ Y_k)) - size
        if best is None or rho < best[0]:
            best = (rho, gains, gap, iteration)
        if gap < eps:
            break
    rho, gains, gap, iteration = best
    if rho >= alpha - RHO_TOLERANCE:
        raise DesignError(
            f"no gain with rho < {alpha} after {max_iterations} iterations (best rho = {rho:.4f})"
        )
    return CCLResult(gains, rho, alpha, iteration, time.perf_counter() - start, gap)


def _target_problems(error_model: ErrorModel, m: int, alpha: float):
    """Target ``m``'s LMIs: ``(feasibility, linearised, g, X, Y, X_k, Y_k, hears, M_m)``.

    ``F_m = Z_m M_m`` with ``M_m = W_m kron A`` and row block ``i`` of ``Z_m M_m``
    ``M_i - g[m, i] (C M_i)`` for each vehicle ``i`` that hears ``m`` (``M_i`` for the
    others): affine in the gains ``g``, one row of 3 per hearer.
    """
    n, model = error_model.network.n, error_model.model
    size = 3 * n
    M = np.kron(np.asarray(error_model.consensus[m]), model.A)
    hears = error_model.network.W[:, m] > 0
    X = cp.Variable((size, size), symmetric=True)
    Y = cp.Variable((size, size), symmetric=True)
    g = cp.Variable((int(hears.sum()), 3))
    rows, hearer = [], 0
    for i in range(n):
        M_i = M[3 * i : 3 * i + 3]
        if hears[i]:
            rows.append(M_i - cp.reshape(g[hearer], (3, 1), order="C") @ (model.C @ M_i))
            hearer += 1
        else:
            rows.append(M_i)
    F = cp.vstack(rows)
    I = np.eye(size)
    constraints = [
        cp.bmat([[alpha**2 * X, F.T], [F, Y]]) >> _STRICT * np.eye(2 * size),
        cp.bmat([[X, I], [I, Y]]) >> 0,
    ]
    X_k = cp.Parameter((size, size), symmetric=True)
    Y_k = cp.Parameter((size, size), symmetric=True)
    feasibility = cp.Problem(cp.Minimize(cp.trace(X + Y)), constraints)
    linearised = cp.Problem(cp.Minimize(cp.trace(X_k @ Y + Y_k @ X)), constraints)
    return feasibility, linearised, g, X, Y, X_k, Y_k, hears, M


def design_ccl_per_target(
    error_model: ErrorModel,
    alpha: float = 1.0,
    solver: str = "SCS",
    max_iterations: int = 30,
    eps: float = 1e-3,
    refinements: int = 1,
    symmetries: Sequence[dict[int, int]] = (),
) -> CCLResult:
    """Separable gains with ``rho(Ahat) < alpha``: CCL on each target's LMIs (see the module's docstring).

    ``rho(Ahat)`` is the largest of the targets' radii, and a target's design is
    cheap, so after every target meets ``alpha`` the worst ones (within 0.01
    of the largest radius) are designed again for a decay rate 0.01 below it,
    ``refinements`` times or until one fails: the rho a full-block design
    reaches or better, in a fraction of its time. A target that one of the
    ``symmetries`` (:func:`platoon.core.graph.automorphisms` of the network)
    maps an earlier target onto takes that target's gains, renamed
    (:func:`platoon.core.graph.first_targets`). Parameters and errors otherwise as
    :func:`design_ccl`; ``eps`` bounds each target's ``tr(X_m Y_m) - 3 n``,
    ``iterations`` counts the linearised problems of the targets designed,
    ``trace_gap`` sums the gaps of all.

    Raises
    ------
    DesignError
        A target's LMIs are infeasible, or no iterate reached ``rho < alpha``.
    """
    start = time.perf_counter()
    n = error_model.network.n
    firsts = first_targets(error_model.network, symmetries)
    designed = [m for m, (first, _) in enumerate(firsts) if first == m]
    targets = {m: _design_target(error_model, m, alpha, solver, max_iterations, eps) for m in designed}
    for _ in range(refinements):
        lower = max(target[0] for target in targets.values()) - 0.01
        worst = [m for m in designed if targets[m][0] >= lower]
        try:
            again = {m: _design_target(error_model, m, lower, solver, max_iterations, eps) for m in worst}
        except DesignError:
            break  # this decay rate is out of reach for one of them: keep the last
        for m, target in again.items():
            targets[m] = (*target[:3], targets[m][3] + target[3])
    for m, (first, pi) in enumerate(firsts):
        if first != m:  # the same radius and gap; g[pi(first), pi(i)] = g[first, i]
            renamed = np.empty_like(targets[first][1])
            renamed[pi] = targets[first][1]
            targets[m] = (targets[first][0], renamed, targets[first][2], 0)
    targets = [targets[m] for m in range(n)]
    g = np.array([target[1] for target in targets])
    gains = error_model.separable_gains(g)
    reduced = [K @ H.T for K, H in zip(gains, error_model.selections(), strict=True)]
    return CCLResult(
        reduced,
        max(target[0] for target in targets),
        alpha,
        sum(target[3] for target in targets),
        time.perf_counter() - start,
        sum(target[2] for target in targets),
    )


def _design_target(
    error_model: ErrorModel, m: int, alpha: float, solver: str, max_iterations: int, eps: float
) -> tuple[float, np.ndarray, float, int]:
    """CCL on target ``m``'s LMIs at decay rate ``alpha``: ``(rho_m, g[m], gap, iterations)``.

    Raises
    ------
    DesignError
        The LMIs are infeasible, or no iterate reached ``rho_m < alpha``.
    """
    n = error_model.network.n
    feasibility, linearised, gains, X, Y, X_k, Y_k, hears, M = _target_problems(error_model, m, alpha)
    _solve(feasibility, solver)
    best: tuple[float, np.ndarray, float, int] | None = None
    for iteration in range(1, max_iterations + 1):
        X_k.value, Y_k.value = _symmetric(X.value), _symmetric(Y.value)
        _solve(linearised, solver)
        g_m = np.zeros((n, 3))
        g_m[hears] = gains.value
        rho = spectral_radius(error_model.correction(g_m) @ M)
        gap = float(np.trace(X.value @ Y.value)) - 3 * n
        if best is None or rho < best[0]:
            best = (rho, g_m, gap, iteration)
        if gap < eps:
            break
    rho, g_m, gap, _ = best
    if rho >= alpha - RHO_TOLERANCE:
        raise DesignError(
            f"no gain about vehicle slot {m} with rho < {alpha:.4f} after {max_iterations} iterations"
            f" (best rho = {rho:.4f})"
        )
    return rho, g_m, gap, iteration


def _symmetric(value: np.ndarray) -> np.ndarray:
    return (value + value.T) / 2  # a solver's symmetric variable, to its last bit


def design_ccl_min_rho(
    error_model: ErrorModel,
    solver: str = "SCS",
    max_iterations: int = 30,
    eps: float = 1e-3,
    bisect_steps: int = 6,
    alpha: float = 1.0,
    per_target: bool = True,
    symmetries: Sequence[dict[int, int]] = (),
) -> CCLResult:
    """CCL at decay rate ``alpha``, then bisect the decay rate to push ``rho`` down.

    The bisection keeps the smallest ``alpha`` whose design succeeds; each step
    is a full design (:func:`design_ccl_per_target`, which takes the
    ``symmetries``, or with ``per_target`` False the paper's full blocks,
    :func:`design_ccl`). With ``bisect_steps = 0`` this is one design.
    """
    start = time.perf_counter()
    design_ccl_at = partial(design_ccl_per_target, symmetries=symmetries) if per_target else design_ccl
    best = design_ccl_at(error_model, alpha, solver, max_iterations, eps)
    low, high = 0.0, min(alpha, best.rho)
    for _ in range(bisect_steps):
        trial = (low + high) / 2
        try:
            result = design_ccl_at(error_model, trial, solver, max_iterations, eps)
        except DesignError:
            low = trial
        else:
            best = result if result.rho < best.rho else best
            high = min(trial, result.rho)
    return CCLResult(
        best.reduced_gains, best.rho, best.alpha, best.iterations, time.perf_counter() - start, best.trace_gap
    )
