"""Quasi branch and bound over O(d) for the rigid-bijective problem (Dym & Kovalsky 2019, Algorithm 1).

Problem.  For centred clouds ``P``, ``Q`` (``n x d``, ``d`` = 2 or 3)
minimise ``E(R, pi) = sum_i ||R p_i - q_pi(i)||^2`` over orthogonal ``R``
and permutations ``pi``; equivalently minimise ``F(R) = min_pi E(R, pi)``
(one linear assignment per evaluation).

Search space.  In 3-D, rotations are ``R_r = exp([r])`` with exponential
coordinates ``r`` in the cube ``[-pi, pi]^3``, whose inscribed ball of
radius ``pi`` already covers ``SO(3)``; cubes lying wholly outside that ball
are dropped.  In 2-D a rotation is one angle in ``[-pi, pi]`` (``D = 1``);
the clouds are embedded in the plane ``z = 0`` of ``R^3`` and the angle is
the exponential coordinate about the ``z`` axis, so the same kernels and
bounds apply.  ``O(d)`` is two copies of ``SO(d)``: each *component* ``k``
has a fixed orthogonal ``M_k`` and searches ``R_r M_k`` (``M = -I`` in 3-D,
where every reflection is ``-S``; ``M = diag(1, -1)`` in 2-D, where ``-I``
is a rotation).  Both copies are searched together, sharing one upper
bound.  For a collinear 3-D cloud the minimisers form circles, so the
search is restricted to a plane of exponential coordinates instead
(:func:`search_plane`; squares, ``D = 2``).

Algorithm.  The search is :func:`morphoalign.registration.search.search`
(breadth first, one round per depth ``g``, cubes of half-edge
``h = pi / 2^g``) over :class:`RigidBijectiveProblem`: for each live cube
with centre ``c`` it computes ``F(c)`` and the quasi-lower bound
``qlb = F(c) - Delta(h)`` (:mod:`morphoalign.registration.bijective.bounds`); the
engine keeps the incumbent, the certified lower bound ``min qlb``, discards
cubes with ``qlb > ub``, parks cubes within the tolerance and splits the
rest into ``2^D`` children.  The search stops when
``ub - lb <= max(atol, rtol * ub)``.  The default ``atol`` is the precision
to which the assignment kernel certifies ``F``: ``RESOLUTION (||P||^2 +
||Q||^2)`` (without it an exact match, ``F* = 0``, could never be certified
relatively); a smaller ``atol`` is honoured, and a search that cannot reach
it stops at the cubes' resolution, uncertified.  ``F >= 0``, so every lower
bound is clamped at zero.

Inexact evaluations.  A quasi-lower bound stays valid when ``F(c)`` is
replaced by any certified lower bound ``L(c) <= F(c)``, and the incumbent
needs only a feasible permutation, whose energy is recomputed directly from
``(R, pi)`` (``sum ||R p - q||^2``, not ``||P||^2 + ||Q||^2 - 2 <.,.>``,
which loses all precision near zero).  So each centre is evaluated by
:func:`morphoalign.registration.bijective.evaluate.evaluate_cubes`: a child is first
screened with the dual bound of its parent's auction prices (``O(n^2)``, no
solve); otherwise an integer auction warm-started from the parent runs only
until its certified bracket decides the discard test, or until it is
narrower than ``max(tol / 8, gap_fraction * Delta(h))`` for kept cubes.
The discard tests are made with ``Delta(h)`` plus the float64 rounding
margin of ``||P||^2 + ||Q||^2 - 2 upper``, the same margin the quasi-lower
bound subtracts.  :class:`SearchOptions` switches each speed-up off for
measurement.

Complexity.  Each evaluation is one assignment (``O(n^2)`` per auction
phase, a few phases when warm-started); with a quadratic quasi-lower bound
the number of evaluations per depth stays bounded near isolated
minimisers, so ``O(log(1/eps))`` depths suffice (Theorem 2 of the paper).
Memory ``O(m n)`` for the prices and permutations of the ``m`` live cubes,
capped by ``max_boxes``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from morphoalign.assignment import SCREENED, SOLVED
from morphoalign.registration.bijective.bounds import AnisotropicBound, CubeBound, make_anisotropic_bound, make_bound
from morphoalign.registration.bijective.evaluate import (
    DECIDE,
    SCREEN,
    STOP_WHEN_KEPT,
    WARM,
    evaluate_cubes,
    max_inner_assignment,
    sum_sq_of,
)
from morphoalign.registration.bijective.local import refine
from morphoalign.registration.geometry import embed_3d, embed_rotation, matched_energy
from morphoalign.registration.result import SolverResult, certify
from morphoalign.registration.search import Boxes, Budget, Evaluation, search

#: Cubes evaluated between two checks of the budget and of the incumbent.
_CHUNK = 256
#: Smallest certifiable gap relative to ||P||^2 + ||Q||^2 (the default ``atol``).
RESOLUTION = 1e-8
#: Below this half-edge (radians) cubes no longer resolve distinct rotations.
_MIN_HALF_EDGE = 1e-9
#: Default memory (512 MiB) for the live cubes' warm-start state (bytes); ``max_boxes``
#: follows from it and the cloud size.
FRONTIER_MEMORY = 1 << 29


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
    anisotropic : bool
        With the ``"tight"`` bound in 3-D, give each cube the smaller of
        ``Delta(h)`` and its own anisotropic ``Delta(c, h)``
        (:class:`~morphoalign.registration.bijective.bounds.AnisotropicBound`).
    """

    screen: bool = True
    warm_start: bool = True
    early_decisions: bool = True
    stop_when_kept: bool = False
    gap_fraction: float = 0.05
    polish_iterations: int = 0
    park_settled: bool = True
    anisotropic: bool = True

    @property
    def flags(self) -> int:
        return ((SCREEN if self.screen else 0) | (WARM if self.warm_start else 0)
                | (DECIDE if self.early_decisions else 0)
                | (STOP_WHEN_KEPT if self.stop_when_kept else 0))




@dataclass(kw_only=True)
class QbnbSearch(SolverResult):
    """Result of :func:`qbnb_search`: a :class:`~morphoalign.registration.result.SolverResult` and the pose.

    Attributes
    ----------
    rotation : ndarray, shape (d, d)
        Best orthogonal matrix found (``det = -1`` when it came from the
        reflected copy).
    permutation : ndarray of int64, shape (n,)
        Assignment optimal for ``rotation``.
    energy : float
        Upper bound: ``E(rotation, permutation)``, computed directly.
    lower_bound : float
        Certified lower bound on ``min E`` over the searched components (``>= 0``).
    certified : bool
        True when ``energy - lower_bound`` met the tolerance.
    tolerance : float
        ``max(atol, rtol * energy)`` with the ``atol`` used.
    evaluations : int
        Assignment problems solved: the incumbent's (``seed_evaluations``),
        the rounds' and the final polish's (``final_evaluations``).
    evaluations_per_round : list of int
    history : list of (int, float, float)
        ``(evaluations so far, upper, lower)`` after each depth.
    stop_reason : str
        One of :data:`morphoalign.registration.result.STOP_REASONS`.
    screened : int
        Cubes discarded by a parent's dual bound without any solve.
    live_boxes : int
        Cubes still alive when the search stopped.
    """

    rotation: np.ndarray
    permutation: np.ndarray
    history: list[tuple[int, float, float]] = field(default_factory=list)
    screened: int = 0
    live_boxes: int = 0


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


def grid_rotations(per_axis, *, reflection: bool = False) -> np.ndarray:
    """Rotations at the cube centres of regular grids of ``r`` in ``[-pi, pi]^3`` inside the ball of radius ``pi``.

    ``per_axis`` lists the grids' cubes per axis (e.g. ``(3, 4)``: 51
    rotations, spacing ``2 pi / 3`` and ``pi / 2`` radians).  With
    ``reflection`` the reflected component follows as ``-exp([r])``, the
    search's convention.  Deterministic; shape ``(s, 3, 3)``.
    """
    centres = []
    for per in per_axis:
        a = (np.arange(per) + 0.5) / per * 2.0 * np.pi - np.pi
        grid = np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)
        centres.append(grid[np.linalg.norm(grid, axis=1) <= np.pi])
    if not centres:
        return np.empty((0, 3, 3))
    R = rotations_from_exponential(np.concatenate(centres))
    return np.concatenate([R, -R]) if reflection else R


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
        # Only V is needed: a full U would be an n x n matrix.
        _, s, vt = np.linalg.svd(X, full_matrices=len(X) < 3)
        s = np.concatenate([s, np.zeros(3 - len(s))])
        if s[1] <= 1e-12 * max(s[0], 1e-300):
            return vt[1:3].copy()
    return np.eye(3)


def _outside_ball(centres: np.ndarray, half_widths, radius: float = np.pi) -> np.ndarray:
    """True for boxes (half-widths (m, D) or a scalar) whose every point is farther than ``radius`` from 0."""
    gap = np.maximum(np.abs(centres) - half_widths, 0.0)
    return np.sum(gap * gap, axis=1) > radius * radius


class RigidBijectiveProblem:
    """The rigid-bijective problem as a :mod:`~morphoalign.registration.search` problem.

    Boxes are cubes of exponential coordinates ``c`` (``D`` = 3, 2 or 1; the
    rotation is ``exp([c @ basis])``) with a component label ``k`` (the
    searched map is ``exp([c @ basis]) M_k``).  The state of a cube is its
    auction prices and permutation (warm starts for its children) and its
    rotation.

    Parameters
    ----------
    P, Q : ndarray, shape (n, 3)
        Centred clouds (2-D clouds embedded with ``z = 0``).
    basis : ndarray, shape (D, 3)
        Rows spanning the searched exponential coordinates.
    components : ndarray, shape (K, 3, 3)
        ``M_k`` of each component.
    cube_bound : CubeBound
    options : SearchOptions
    workers : int
    planar : bool
        2-D clouds (embedded with ``z = 0``).
    anisotropic : AnisotropicBound, optional
        Per-cube bounds, each cube taking the smaller of it and ``cube_bound``'s
        (3-D cubes of the full exponential coordinates only).
    """

    groups = 1

    def __init__(self, P, Q, basis, components, cube_bound: CubeBound, options: "SearchOptions", workers: int = 1,
                 planar: bool = False, anisotropic: AnisotropicBound | None = None):
        self.P = np.ascontiguousarray(P, dtype=np.float64)
        self.Q = np.ascontiguousarray(Q, dtype=np.float64)
        self.n = len(self.P)
        self.basis = np.asarray(basis, dtype=np.float64)
        self.dimension = len(self.basis)
        self.components = np.asarray(components, dtype=np.float64)
        self.cube_bound = cube_bound
        self.options = options
        self.workers = workers
        self.planar = bool(planar)
        self.anisotropic = anisotropic
        self.sum_sq = sum_sq_of(self.P, self.Q)
        # Rounding of sum_sq - 2 upper - delta in float64.
        self.rounding = 1e-13 * max(self.sum_sq, 1e-300)

    def roots(self) -> Boxes:
        k = len(self.components)
        return Boxes.roots(np.zeros((k, self.dimension)), np.pi, component=np.arange(k))

    def admissible(self, boxes: Boxes) -> np.ndarray:
        return ~_outside_ball(boxes.centres, boxes.half_widths)

    def rotations(self, boxes: Boxes) -> np.ndarray:
        """``exp([c @ basis]) M_k`` of each box, shape (m, 3, 3)."""
        return rotations_from_exponential(boxes.centres @ self.basis) @ self.components[boxes.component]

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance) -> Evaluation:
        rotations = self.rotations(boxes)
        half_edges = boxes.half_widths[:, 0]
        # Cubes of one breadth-first round share their half-edge; any mix is
        # evaluated correctly, one half-edge at a time.
        if np.all(half_edges == half_edges[0]):
            return self._evaluate_cubes(rotations, boxes.centres, boxes.parent, float(half_edges[0]), parent_state,
                                        incumbent, tolerance)
        sizes = np.unique(half_edges)
        parts = []
        for h in sizes:
            rows = np.flatnonzero(half_edges == h)
            parts.append((rows, self._evaluate_cubes(rotations[rows], boxes.centres[rows], boxes.parent[rows], float(h),
                                                     parent_state, incumbent, tolerance)))
        order = np.argsort(np.concatenate([rows for rows, _ in parts]), kind="stable")
        return Evaluation(
            lower=np.concatenate([e.lower for _, e in parts])[order],
            value=np.concatenate([e.value for _, e in parts])[order],
            split=np.concatenate([e.split for _, e in parts])[order],
            evaluations=sum(e.evaluations for _, e in parts), screened=sum(e.screened for _, e in parts),
            state={k: np.concatenate([e.state[k] for _, e in parts])[order] for k in parts[0][1].state})

    def _evaluate_cubes(self, rotations, centres, parent, half_edge, parent_state, incumbent, tolerance
                        ) -> Evaluation:
        n = self.n
        parent_prices = parent_state.get("prices", np.zeros((0, n)))
        parent_perms = parent_state.get("permutation", np.zeros((0, n), dtype=np.int64))
        tol = float(tolerance[0])
        delta = float(self.cube_bound.delta(half_edge))
        deltas = delta
        if self.anisotropic is not None:
            deltas = np.minimum(self.anisotropic.deltas(centres, rotations, half_edge), delta)
        # The discard test F - (delta + rounding) > incumbent is the
        # quasi-lower bound's own test, margin included.
        margin_delta = deltas + self.rounding
        flags = self.options.flags if delta > 2.0 * tol else self.options.flags & ~STOP_WHEN_KEPT
        result = evaluate_cubes(
            self.P, self.Q, rotations, np.ones(len(rotations)), parent, parent_prices, parent_perms,
            delta=margin_delta, incumbent=float(incumbent[0]),
            target_gap=max(0.125 * tol, self.options.gap_fraction * delta), flags=flags, workers=self.workers)
        is_solved = result.status != SCREENED
        values = np.where(is_solved, result.value, np.inf)
        # The kernel's value ||P||^2 + ||Q||^2 - 2 benefit loses all
        # precision near zero; the rows that can become the incumbent
        # (within rounding of the chunk's best) get E computed directly.
        best = float(np.min(values, initial=np.inf))
        near = np.flatnonzero(values <= best + 4.0 * self.rounding) if best < incumbent[0] + 4.0 * self.rounding \
            else ()
        if len(near):
            values[near] = matched_energy(self.P, self.Q, rotations[near], result.permutations[near])
        solved = int(np.count_nonzero(is_solved))
        return Evaluation(lower=np.maximum(result.lower - margin_delta, 0.0), value=values, evaluations=solved,
                          screened=len(rotations) - solved, split=result.status == SOLVED,
                          state={"prices": result.prices, "permutation": result.permutations, "rotation": rotations})

    def polish(self, values, state, groups):
        """Alternating assignment / Procrustes from the best centre of a depth (``polish_iterations``)."""
        if not self.options.polish_iterations:
            return None
        # It lands on the local optimum of its basin: the incumbent reaches
        # the global optimum depths earlier than cube centres alone would.
        # Planar clouds are refined in 2-D, where the determinant is the
        # component's (a 3-D fit could mirror the plane and flip z).
        d = 2 if self.planar else 3
        polished = refine(self.P[:, :d], self.Q[:, :d], state["rotation"][0][:d, :d],
                          max_iterations=self.options.polish_iterations)
        rotation = embed_rotation(polished.rotation)
        energy = matched_energy(self.P, self.Q, rotation[None], polished.permutation[None])
        return energy, {"prices": np.zeros((1, self.n)), "permutation": polished.permutation[None],
                        "rotation": rotation[None]}, polished.evaluations


def search_space(P: np.ndarray, Q: np.ndarray, planar: bool, reflection: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(basis, components)`` of the search for clouds embedded in 3-D.

    ``planar``: 2-D clouds (one angle about ``z``; the reflected copy is
    ``diag(1, -1, 1)``).  Otherwise 3-D: the full cube, or a plane of it for
    collinear clouds (:func:`search_plane`, where rotations alone already
    reach every map), with the copy ``-I`` for reflections.
    """
    if planar:
        basis = np.array([[0.0, 0.0, 1.0]])
        mirror = np.diag([1.0, -1.0, 1.0])
    else:
        basis = search_plane(P, Q)
        mirror = -np.eye(3)
    components = [np.eye(3)]
    if reflection and (planar or len(basis) == 3):
        components.append(mirror)
    return basis, np.array(components)


def default_max_boxes(n: int) -> int:
    """Live cubes whose warm-start state fits :data:`FRONTIER_MEMORY`."""
    per_box = 16 * n + 9 * 8 + 8 * 8
    return max(1024, FRONTIER_MEMORY // per_box)


def qbnb_search(P: np.ndarray, Q: np.ndarray, *, bound: str | CubeBound = "tight",
                rtol: float = 1e-4, atol: float | None = None, reflection: bool = True,
                incumbent_rotation: np.ndarray | None = None,
                max_evaluations: int | None = None, time_limit: float | None = None,
                deadline: float | None = None, max_boxes: int | None = None,
                workers: int = 1, options: "SearchOptions | None" = None) -> QbnbSearch:
    """Certified global minimum of ``E(R, pi)`` over ``R`` in ``O(d)`` (or ``SO(d)``).

    Parameters
    ----------
    P, Q : ndarray, shape (n, d)
        Centred clouds (not re-centred here), ``d`` = 2 or 3.
    bound : str or CubeBound
        ``"tight"``, ``"paper"`` or ``"lipschitz"``.
    rtol, atol : float
        Stop when ``upper - lower <= max(atol, rtol * upper)``; ``atol``
        defaults to ``RESOLUTION * (||P||^2 + ||Q||^2)``.
    reflection : bool
        Search ``O(d)`` (both components) if true, ``SO(d)`` only if false.
    incumbent_rotation : ndarray, shape (d, d), optional
        A starting guess (e.g. from the local method); ``F`` is evaluated
        there to seed the upper bound.
    max_evaluations : int, optional
        Stop (uncertified) after this many assignment solves.
    time_limit, deadline : float, optional
        Stop (uncertified) after ``time_limit`` seconds or at the
        ``time.perf_counter()`` value ``deadline``.
    max_boxes : int, optional
        Cap on live cubes (default: :func:`default_max_boxes`); the search
        stops uncertified (``"box limit"``) rather than exceed it.
    workers : int
        Threads evaluating the cubes of one depth (results do not depend on it).
    options : SearchOptions, optional
        Evaluation strategy; the defaults are the fastest measured.

    Returns
    -------
    QbnbSearch
    """
    options = SearchOptions() if options is None else options
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    d = P.shape[1]
    n = len(P)
    P3, Q3 = embed_3d(P), embed_3d(Q)
    basis, components = search_space(P3, Q3, planar=d == 2, reflection=reflection)
    dimension = len(basis)
    if isinstance(bound, CubeBound):
        cube_bound = replace(bound, dimension=dimension)
    else:
        cube_bound = make_bound(bound, P3, Q3, dimension=dimension)
    anisotropic = None
    if options.anisotropic and cube_bound.name == "tight" and d == 3 and dimension == 3:
        anisotropic = make_anisotropic_bound(P3, Q3)
    problem = RigidBijectiveProblem(P3, Q3, basis, components, cube_bound, options, workers, planar=d == 2,
                                    anisotropic=anisotropic)
    # The assignment kernel certifies F to about 2e-9 (||P||^2 + ||Q||^2):
    # below this gap the bounds cannot make progress.
    floor = RESOLUTION * max(problem.sum_sq, 1e-300)
    atol = floor if atol is None else float(atol)

    seeded = 0
    incumbent = None
    incumbent_state = None
    if incumbent_rotation is not None:
        R0 = embed_rotation(incumbent_rotation)
        if reflection or np.linalg.det(R0) > 0:
            match = max_inner_assignment(P3 @ R0.T, Q3)
            seeded = 1
            incumbent = matched_energy(P3, Q3, R0[None], match.permutation[None])
            incumbent_state = {"prices": np.zeros((1, n)), "permutation": match.permutation[None],
                               "rotation": R0[None]}
    deadline = Budget.start(time_limit=time_limit, deadline=deadline).deadline
    result = search(problem, rtol=rtol, atol=atol, max_evaluations=None if max_evaluations is None else
                    max(max_evaluations - seeded, 0), deadline=deadline,
                    max_boxes=default_max_boxes(n) if max_boxes is None else max_boxes,
                    min_half_width=_MIN_HALF_EDGE, chunk=_CHUNK, park=options.park_settled, resolution=floor,
                    incumbent=incumbent, incumbent_state=incumbent_state)
    energy = float(result.upper[0])
    if np.isfinite(energy):
        rotation = result.best_state["rotation"][0].copy()
        permutation = result.best_state["permutation"][0].copy()
    else:
        rotation, permutation = np.eye(3), np.arange(n, dtype=np.int64)
    polished_evaluations = 0
    lower = min(max(float(result.lower[0]), 0.0), energy)
    if np.isfinite(energy) and energy - lower > rtol * energy and result.stop_reason[0] != "evaluation budget":
        # Not certified, or certified only by the absolute floor: the bounds
        # cannot close the gap further (or a budget ran out), and the
        # incumbent may still sit in a slightly worse basin than the best.
        # Alternating refinement from it and from the most promising live
        # cubes lands on their basins' optima: near a zero optimum (a copy)
        # that closes the gap exactly, since the lower bound is then 0.  (An
        # evaluation budget is a budget: nothing runs beyond it.)
        polished = _polish_frontier(problem, result, rotation, deadline)
        polished_evaluations = polished[3]
        if polished[0] < energy:
            energy, rotation, permutation = polished[0], polished[1], polished[2]
    found = certify(result, energy, rtol=rtol, atol=atol, trust_engine=True, seed_evaluations=seeded,
                    final_evaluations=polished_evaluations)
    history = [(seeded + e, float(u[0]), float(lo[0])) for e, u, lo in result.history]
    return QbnbSearch(**found.solver_fields(), rotation=rotation[:d, :d].copy(), permutation=permutation,
                      history=history, screened=result.screened, live_boxes=result.live_boxes)


#: Live cubes refined after a search that stopped uncertified.
_POLISHED_CUBES = 8


def _polish_frontier(problem: RigidBijectiveProblem, result, incumbent: np.ndarray, deadline: float | None):
    """``(energy, rotation (3, 3), permutation, evaluations)``: the best refinement of the incumbent and of
    the live cubes of lowest bound."""
    d = 2 if problem.planar else 3
    starts = [incumbent]
    if result.frontier is not None and len(result.frontier) and "rotation" in result.frontier_state:
        order = np.lexsort((np.arange(len(result.frontier_lower)), result.frontier_lower))[:_POLISHED_CUBES]
        starts += [result.frontier_state["rotation"][k] for k in order]
    best = (np.inf, None, None)
    evaluations = 0
    for start in starts:
        if deadline is not None and time.perf_counter() > deadline:
            break
        refined = refine(problem.P[:, :d], problem.Q[:, :d], start[:d, :d], max_iterations=50, deadline=deadline)
        evaluations += refined.evaluations
        rotation = embed_rotation(refined.rotation)
        energy = float(matched_energy(problem.P, problem.Q, rotation[None], refined.permutation[None])[0])
        if energy < best[0]:
            best = (energy, rotation, refined.permutation)
    return best + (evaluations,)
