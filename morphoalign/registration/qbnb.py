"""Quasi branch and bound over O(3) for the rigid-bijective problem (Dym & Kovalsky 2019, Algorithm 1).

Problem.  For centred clouds ``P``, ``Q`` (``n x 3``) minimise
``E(R, pi) = sum_i ||R p_i - q_pi(i)||^2`` over orthogonal ``R`` and
permutations ``pi``; equivalently minimise ``F(R) = min_pi E(R, pi)`` (one
linear assignment per evaluation).

Search space.  Rotations are ``R_r = exp([r])`` with exponential coordinates
``r`` in the cube ``[-pi, pi]^3``, whose inscribed ball of radius ``pi`` already
covers ``SO(3)``; cubes lying wholly outside that ball are dropped.  In 3-D
every reflection is ``-S`` with ``S`` a rotation, and
``E(-S, pi; P, Q) = E(S, pi; -P, Q)``, so the reflected component is the
same search with ``P`` replaced by ``-P``.  Both copies are searched
together, breadth first, sharing one upper bound.  For a collinear cloud
the minimisers form circles, so the search is restricted to a plane of
exponential coordinates instead (:func:`search_plane`; squares, ``D = 2``).

Algorithm (per depth ``g``, cubes of half-edge ``h = pi / 2^g``).
For each live cube with centre ``c`` compute ``F(c)`` and the quasi-lower
bound ``qlb = F(c) - Delta(h)`` (:mod:`morphoalign.registration.bounds`).
The incumbent ``ub`` is the best ``F(c)`` seen (seeded by the caller, e.g.
with the local method).  ``lb = min qlb`` over the live cubes is a certified
lower bound on the global minimum: the cubes partition the search space, one
of them holds a global minimiser, and its ``qlb`` is at most ``F*``.  A cube
with ``qlb > ub`` holds no global minimiser and is discarded; one with
``qlb > ub - tol(ub)`` is parked (its ``qlb`` stays in ``lb``, it is never
split: certification does not need it refined); the others are split into
``2^D = 8`` children.  The search stops when
``ub - lb <= max(atol, rtol * ub, resolution)``, where ``resolution =
1e-8 (||P||^2 + ||Q||^2)`` is the precision to which the assignment kernel
certifies ``F`` (without it, an exact match with ``F* = 0`` could never be
certified relatively).  It also stops at ``max_evaluations`` or ``time_limit``; the
lower bound is then taken over the evaluated cubes and, for cubes not yet
evaluated, their parents' bounds, and the result is not certified.

Inexact evaluations.  A quasi-lower bound stays valid when ``F(c)`` is
replaced by any certified lower bound ``L(c) <= F(c)``, and the incumbent
needs only a feasible permutation.  So each centre is evaluated by
:func:`morphoalign.registration.evaluate.evaluate_cubes`: a child is first
screened with the dual bound of its parent's auction prices (``O(n^2)``, no
solve); otherwise an integer auction warm-started from the parent runs only
until its certified bracket decides the discard test, or until it is
narrower than ``max(tol / 8, gap_fraction * Delta(h))`` for kept cubes.
:class:`SearchOptions` switches each of these off for measurement.

Complexity.  Each evaluation is one assignment (``O(n^2)`` per auction
phase, a few phases when warm-started); with a quadratic quasi-lower bound
the number of evaluations per depth stays bounded near isolated
minimisers, so ``O(log(1/eps))`` depths suffice (Theorem 2 of the paper).
Memory ``O(m n)`` for the prices and permutations of the ``m`` live cubes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from itertools import product

import numpy as np

from morphoalign.registration.bounds import CubeBound, make_bound
from morphoalign.registration.evaluate import (
    DECIDE,
    SCREEN,
    SCREENED,
    SOLVED,
    STOP_WHEN_KEPT,
    WARM,
    evaluate_cubes,
    max_inner_assignment,
    sum_sq_of,
)
from morphoalign.registration.local import refine

#: Cubes evaluated between two checks of the budget and of the incumbent.
_CHUNK = 256
#: Smallest certifiable gap relative to ||P||^2 + ||Q||^2.
RESOLUTION = 1e-8
#: Below this half-edge (radians) cubes no longer resolve distinct rotations.
_MIN_HALF_EDGE = 1e-9

# Offsets of the 2^D children of a cube, in units of the child half-edge.
_CHILD_OFFSETS = {d: np.array(list(product((-1.0, 1.0), repeat=d))) for d in (2, 3)}


@dataclass(frozen=True)
class SearchOptions:
    """How cube centres are evaluated (each option measured in ``benchmarks/bench_pairs.py``).

    None of them changes what is certified; they change only how much work a
    cube costs.

    Attributes
    ----------
    screen : bool
        Discard a child without solving when the dual bound of its parent's
        prices already shows ``F(c) - Delta > ub``.
    warm_start : bool
        Start each auction from the parent's prices and permutation.
    early_decisions : bool
        Stop an auction as soon as its certified bracket decides the discard test.
    stop_when_kept : bool
        Also stop once the feasible value shows the cube cannot be discarded
        (cheaper solves, but coarser prices for the children; off by default).
    gap_fraction : float
        Kept cubes are solved to a benefit gap of ``max(tol / 8, gap_fraction * Delta(h))``:
        far from certification the bracket only has to be small next to the
        cube bound itself.
    polish_iterations : int
        If positive, refine the best centre of each depth by alternating
        assignment / Procrustes (at most this many iterations) for an earlier
        incumbent (off by default: it did not pay on the teeth benchmark).
    park_settled : bool
        Do not split cubes whose quasi-lower bound already lies within the
        tolerance of the incumbent; keep only their bound.
    """

    screen: bool = True
    warm_start: bool = True
    early_decisions: bool = True
    stop_when_kept: bool = False
    gap_fraction: float = 0.05
    polish_iterations: int = 0
    park_settled: bool = True

    @property
    def flags(self) -> int:
        return ((SCREEN if self.screen else 0) | (WARM if self.warm_start else 0)
                | (DECIDE if self.early_decisions else 0)
                | (STOP_WHEN_KEPT if self.stop_when_kept else 0))


@dataclass
class QbnbSearch:
    """Result of :func:`qbnb_search`.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Best orthogonal matrix found (``det = -1`` when it came from the
        reflected copy).
    permutation : ndarray of int64, shape (n,)
        Assignment optimal for ``rotation``.
    energy : float
        Upper bound: ``E(rotation, permutation)``.
    lower_bound : float
        Certified lower bound on ``min E`` over the searched components.
    certified : bool
        True when ``energy - lower_bound`` met the tolerance.
    evaluations : int
        Assignment problems solved.
    evaluations_per_depth : list of int
    history : list of (int, float, float)
        ``(evaluations so far, upper, lower)`` after each depth.
    stop_reason : str
        ``"tolerance"``, ``"max_evaluations"``, ``"time_limit"`` or
        ``"resolution"`` (cubes too small to refine further).
    screened : int
        Cubes discarded by a parent's dual bound without any solve.
    """

    rotation: np.ndarray
    permutation: np.ndarray
    energy: float
    lower_bound: float
    certified: bool
    evaluations: int
    evaluations_per_depth: list[int] = field(default_factory=list)
    history: list[tuple[int, float, float]] = field(default_factory=list)
    stop_reason: str = "tolerance"
    screened: int = 0


def rotations_from_exponential(r: np.ndarray) -> np.ndarray:
    """``exp([r])`` for each row of ``r`` (Rodrigues' formula).

    Parameters
    ----------
    r : ndarray, shape (m, 3)
        Exponential coordinates (axis times angle, radians).

    Returns
    -------
    ndarray, shape (m, 3, 3)
    """
    r = np.atleast_2d(np.asarray(r, dtype=np.float64))
    theta = np.linalg.norm(r, axis=1)
    safe = np.where(theta > 0, theta, 1.0)
    w = r / safe[:, None]
    K = np.zeros((len(r), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -w[:, 2], w[:, 1]
    K[:, 1, 0], K[:, 1, 2] = w[:, 2], -w[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -w[:, 1], w[:, 0]
    s = np.sin(theta)[:, None, None]
    c = (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * K + c * (K @ K)


def _subdivide(centres: np.ndarray, half_edge: float) -> np.ndarray:
    """Centres of the ``2^D`` children (half-edge ``half_edge / 2``) of each cube, parent-major."""
    child = 0.5 * half_edge
    d = centres.shape[1]
    return (centres[:, None, :] + child * _CHILD_OFFSETS[d][None]).reshape(-1, d)


def search_plane(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Rows spanning the exponential coordinates to search: ``I`` (3-D) or a plane (collinear clouds).

    If ``P`` lies on a line through the origin with direction ``u``, then
    ``E(R, pi)`` depends on ``R`` only through ``R u``, so ``F`` is constant
    along a circle of rotations and its minimisers are never isolated (qBnB
    would need ever more cubes per depth).  Every direction ``R u`` is
    reached by ``exp([r])`` with ``r`` perpendicular to ``u`` and ``|r| <= pi``
    (rotate about ``u x Ru``), reflections included, so searching that disk
    of rotations (squares, ``D = 2``) finds the same minimum.  The same holds
    with ``Q``'s direction ``v`` when ``Q`` is collinear (``E`` depends on ``R^T v``).

    Returns
    -------
    ndarray, shape (D, 3)
        Orthonormal rows; ``r = c @ basis`` for search coordinates ``c``.
    """
    for X in (P, Q):
        _, s, vt = np.linalg.svd(X, full_matrices=True)
        s = np.concatenate([s, np.zeros(3 - len(s))])
        if s[1] <= 1e-12 * max(s[0], 1e-300):
            return vt[1:3].copy()
    return np.eye(3)


def _outside_ball(centres: np.ndarray, half_edge: float, radius: float = np.pi) -> np.ndarray:
    """True for cubes whose every point is farther than ``radius`` from the origin."""
    gap = np.maximum(np.abs(centres) - half_edge, 0.0)
    return np.sum(gap * gap, axis=1) > radius * radius


def qbnb_search(P: np.ndarray, Q: np.ndarray, *, bound: str | CubeBound = "tight",
                rtol: float = 1e-4, atol: float = 0.0, reflection: bool = True,
                incumbent_rotation: np.ndarray | None = None,
                max_evaluations: int | None = None, time_limit: float | None = None,
                workers: int = 1, options: SearchOptions | None = None) -> QbnbSearch:
    """Certified global minimum of ``E(R, pi)`` over ``R`` in ``O(3)`` (or ``SO(3)``).

    Parameters
    ----------
    P, Q : ndarray, shape (n, 3)
        Centred clouds (not re-centred here).
    bound : str or CubeBound
        ``"tight"``, ``"paper"`` or ``"lipschitz"``.
    rtol, atol : float
        Stop when ``upper - lower <= max(atol, rtol * upper)``.
    reflection : bool
        Search ``O(3)`` (both components) if true, ``SO(3)`` only if false.
    incumbent_rotation : ndarray, shape (3, 3), optional
        A starting guess (e.g. from the local method); ``F`` is evaluated
        there to seed the upper bound.
    max_evaluations : int, optional
        Stop (uncertified) after this many assignment solves.
    time_limit : float, optional
        Stop (uncertified) after this many seconds.
    workers : int
        Threads evaluating the cubes of one depth (results do not depend on it).
    options : SearchOptions, optional
        Evaluation strategy; the defaults are the fastest measured.

    Returns
    -------
    QbnbSearch
    """
    start_time = time.perf_counter()
    options = SearchOptions() if options is None else options
    P = np.ascontiguousarray(P, dtype=np.float64)
    Q = np.ascontiguousarray(Q, dtype=np.float64)
    n = len(P)
    basis = search_plane(P, Q)
    dimension = len(basis)
    children_per_cube = 2 ** dimension
    if isinstance(bound, CubeBound):
        cube_bound = replace(bound, dimension=dimension)
    else:
        cube_bound = make_bound(bound, P, Q, dimension=dimension)
    sum_sq = sum_sq_of(P, Q)
    # The assignment kernel certifies F to about 2e-9 sum_sq (integer
    # quantisation), so gaps below RESOLUTION * sum_sq cannot be closed.
    resolution = RESOLUTION * max(sum_sq, 1e-300)
    # Rounding of sum_sq - 2 upper - delta in float64.
    rounding = 1e-13 * max(sum_sq, 1e-300)
    # For collinear clouds the rotations already reach every R u (see search_plane).
    signs = np.array([1.0, -1.0] if reflection and dimension == 3 else [1.0])

    evaluations = 0
    screened = 0
    best_energy = np.inf
    best_rotation = np.eye(3)
    best_permutation = np.arange(n, dtype=np.int64)

    if incumbent_rotation is not None:
        R0 = np.asarray(incumbent_rotation, dtype=np.float64)
        if reflection or np.linalg.det(R0) > 0:
            match = max_inner_assignment(P @ R0.T, Q)
            evaluations += 1
            best_energy = max(sum_sq - 2.0 * match.value, 0.0)
            best_rotation, best_permutation = R0, match.permutation

    def tolerance(upper: float) -> float:
        return max(atol, rtol * upper, resolution)

    half_edge = np.pi
    centres = np.zeros((len(signs), dimension))
    copy_of = np.arange(len(signs))
    parent_of = np.full(len(signs), -1, dtype=np.int64)
    parent_qlb = np.full(len(signs), -np.inf)
    parent_prices = np.zeros((0, n))
    parent_perms = np.zeros((0, n), dtype=np.int64)
    lower = 0.0
    # Smallest qlb of the cubes set aside unsplit (see below).
    parked_lower = np.inf
    history: list[tuple[int, float, float]] = []
    per_depth: list[int] = []
    stop_reason = "tolerance"
    certified = False

    while True:
        m = len(centres)
        delta = float(cube_bound.delta(half_edge))
        rotations = rotations_from_exponential(centres @ basis) if m else np.zeros((0, 3, 3))
        cube_signs = signs[copy_of]
        lower_f = np.full(m, -np.inf)
        value_f = np.full(m, np.inf)
        status = np.full(m, -1, dtype=np.int8)
        prices = np.zeros((m, n))
        perms = np.zeros((m, n), dtype=np.int64)
        done = 0
        solved_here = 0
        while done < m:
            if max_evaluations is not None and evaluations >= max_evaluations:
                stop_reason = "max_evaluations"
                break
            if time_limit is not None and time.perf_counter() - start_time > time_limit:
                stop_reason = "time_limit"
                break
            # Chunks of fixed size (never above the remaining budget) keep the
            # budget checks frequent and the results independent of ``workers``.
            size = min(_CHUNK, m - done)
            if max_evaluations is not None:
                size = min(size, max_evaluations - evaluations)
            chunk = slice(done, done + size)
            tol = tolerance(best_energy)
            # Far from certification the bounds only need to decide discards;
            # near it they are solved to a fraction of the tolerance.
            result = evaluate_cubes(
                P, Q, rotations[chunk], cube_signs[chunk], parent_of[chunk],
                parent_prices, parent_perms, delta=delta, incumbent=best_energy,
                target_gap=max(0.125 * tol, options.gap_fraction * delta),
                flags=options.flags if delta > 2.0 * tol else options.flags & ~STOP_WHEN_KEPT,
                workers=workers)
            status[chunk] = result.status
            lower_f[chunk] = result.lower
            value_f[chunk] = result.value
            prices[chunk] = result.prices
            perms[chunk] = result.permutations
            solved = int(np.count_nonzero(result.status != SCREENED))
            evaluations += solved
            solved_here += solved
            screened += size - solved
            k = int(np.argmin(result.value))
            if result.value[k] < best_energy:
                best_energy = float(result.value[k])
                best_rotation = cube_signs[done + k] * rotations[done + k]
                best_permutation = result.permutations[k].copy()
            done += size
        if options.polish_iterations and done and np.isfinite(value_f[:done]).any():
            # Alternating assignment / Procrustes from the best centre of this
            # depth lands on the local optimum of its basin: the incumbent
            # reaches the global optimum depths earlier than cube centres
            # alone would, and every later discard test profits.
            k = int(np.argmin(value_f[:done]))
            polished = refine(P, Q, cube_signs[k] * rotations[k], max_iterations=options.polish_iterations)
            evaluations += polished.evaluations
            solved_here += polished.evaluations
            if polished.energy < best_energy:
                best_energy = polished.energy
                best_rotation = polished.rotation
                best_permutation = polished.permutation
        per_depth.append(solved_here)
        qlb = lower_f - delta - rounding
        # Unevaluated cubes keep their parent's bound (the parent contains them).
        qlb[done:] = parent_qlb[done:]
        generation_lower = min(float(np.min(qlb)) if m else best_energy, parked_lower)
        lower = max(lower, min(generation_lower, best_energy))
        history.append((evaluations, float(best_energy), float(lower)))
        # (an infinite incumbent, possible only before any evaluation, has an
        # infinite tolerance and must never count as certified)
        if np.isfinite(best_energy) and best_energy - lower <= tolerance(best_energy):
            certified = True
            stop_reason = "tolerance"
            break
        if done < m:
            break
        if half_edge < _MIN_HALF_EDGE:
            stop_reason = "resolution"
            break
        # A cube whose qlb already exceeds ub - tol(ub) never needs splitting:
        # its qlb stays a valid bound for its region, and since u - tol(u)
        # does not decrease with u (rtol < 1; a larger rtol certifies at the
        # first depth), it still clears every later (smaller) incumbent's
        # tolerance.  It is parked: only its qlb is kept.
        solved = status == SOLVED
        settled = qlb > best_energy - tolerance(best_energy)
        parked = solved & settled & (qlb <= best_energy)
        if options.park_settled and parked.any():
            parked_lower = min(parked_lower, float(np.min(qlb[parked])))
            keep = np.flatnonzero(solved & (qlb <= best_energy) & ~settled)
        else:
            keep = np.flatnonzero(solved & (qlb <= best_energy))
        children = _subdivide(centres[keep], half_edge)
        half_edge *= 0.5
        inside = ~_outside_ball(children, half_edge)
        centres = children[inside]
        copy_of = np.repeat(copy_of[keep], children_per_cube)[inside]
        parent_qlb = np.repeat(qlb[keep], children_per_cube)[inside]
        parent_of = np.repeat(np.arange(len(keep), dtype=np.int64), children_per_cube)[inside]
        parent_prices = prices[keep]
        parent_perms = perms[keep]

    return QbnbSearch(rotation=best_rotation, permutation=best_permutation,
                      energy=float(best_energy), lower_bound=float(lower), certified=certified,
                      evaluations=evaluations, evaluations_per_depth=per_depth, history=history,
                      stop_reason=stop_reason, screened=screened)
