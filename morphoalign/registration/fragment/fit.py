r"""Certified rigid closest-point fitting of a fragment to a complete model (nested qBnB).

Problem.  For a fragment ``P`` (``n`` points) and a model cloud ``Q`` (``m``
points, usually ``m >> n``) minimise over orthogonal ``R`` (``det R = +1``, or
either sign with ``reflection``) and translations ``t``

.. math:: F(R, t) = \min_{|S| = k} \sum_{i \in S} \min_j \| R p_i + t - q_j \|^2 ,

with ``k = n - floor(trim n)`` inliers (Go-ICP's trimming; ``k = n`` without
it).  The fragment is centred first; the returned transform maps the
original fragment coordinates into the model's frame.

Search (Dym & Kovalsky 2019, Section 3.4, nested as in Go-ICP).  An outer
qBnB over rotations in exponential coordinates (the cube ``[-pi, pi]^3``,
cubes outside the ball of radius ``pi`` dropped, one copy per component of
``O(3)``: ``R = -exp([r])`` for the reflected one) evaluates each rotation
cube by an inner qBnB over translations under the cube's centre rotation.
The inner searches of a chunk of rotation cubes run together as the groups
of one :func:`morphoalign.registration.search.search` call, and the outer
search is another call of the same engine.  The bounds are those of
:mod:`morphoalign.registration.fragment.bounds`: an inner box gets the
largest of ``F(R_c, x) - k rho^2 - cross``, the Lipschitz bound over the box
and the joint (Go-ICP) bound over the rotation cube times the box plus
``Delta_R(h)``; an outer cube gets the inner search's lower bound minus
``Delta_R(h)``.  ``Delta_R`` is each cube's own: the smaller of ``Delta_R(h)``
and the cube's anisotropic bound
(:func:`~morphoalign.registration.fragment.bounds.anisotropic_rotation_delta`);
everything below holds cube by cube.  With ``ub`` the incumbent and ``tol`` the tolerance:

* an inner search stops once its bracket is within ``max(tol / 2, Delta_R / 4)``
  or its lower bound exceeds ``ub + Delta_R - tol`` (the rotation cube is then
  discarded or settled); inner boxes above that level are never split;
* each inner search starts from the translation boxes its parent cube's
  search left (its *leaves*, :class:`~morphoalign.registration.search.Leaves`),
  not from the whole translation box, each keeping its bound (below);
* each inner search starts from the parent cube's best translation (a
  feasible value, hence an incumbent), and a rotation cube whose value there
  is already at most ``ub + Delta_R - tol`` is split without an inner search
  (whatever that search found, the cube would be split): its parent's bound,
  valid on it, stands in;
* the incumbent is seeded with ICP from a grid of rotations times a set of
  placements of the fragment on the model (:mod:`morphoalign.registration.fragment.seed`:
  a fragment's centroid lies far from the model's, and ICP started at the
  model's centroid wraps a small fragment round the model's middle), and
  refined by ICP from each round's best cube (the engine's ``polish``).  A
  low first incumbent pays twice: every cube is tested against it, and
  certification needs ``lower >= ub - tol`` (on a 30% fragment of a real
  molar at Go-ICP's tolerance the search certifies at its first cube once
  the seed is right, and needed 23 million translation boxes to find the
  pose when it was not).

Inherited leaves.  Every inner bound above is a quasi-lower bound of the
same kind: for the rotation cube ``C`` (half-edge ``h``) and a translation
box ``T``, ``b(C, T) <= F* + Delta_R(h)`` whenever ``(R*, t*)`` lies in
``C x T`` (the quadratic bound needs ``t*`` in ``T`` and ``R*`` in ``C``; the
Lipschitz bound is at most ``F(R_c, t*)``, itself at most ``F* +
Delta_R(h)``; the joint bound is a true lower bound of ``F`` on ``C x T``
plus ``Delta_R(h)``).  So ``b*(T) = b(C, T) - Delta_R(h)`` satisfies

.. math:: (R^*, t^*) \in C \times T \implies b^*(T) \le F^* ,

and for a child cube ``C' \subset C`` the hypothesis ``(R*, t*) in C' x T``
implies ``(R*, t*) in C x T``: **``b*(T)`` holds for every child** (and for
every sub-box of ``T``), with the child's ``Delta_R(h / 2)`` added back.  A
child's inner search therefore starts from the parent's leaves with the
bounds ``max(b(C', T), b*(T) + Delta_R(h / 2))``; a leaf already above the
child's threshold costs no look-up.  What the parent discarded splits in
two.  A box with ``b(C, T) > ub + Delta_R(h) - tol`` has ``b*(T) > ub - tol
>= ub' - tol`` for every later incumbent ``ub'``: it stays irrelevant for
every child and is left out, its bound kept in the leaves' floor (which
enters each child's lower bound, so that a reported lower bound never
exceeds ``F*``).  A box discarded only because its bound exceeded the inner
incumbent ``min_t F(R_c, t)`` was irrelevant to the parent's question alone
(the child's centre rotation has another inner minimum), so it is kept as a
leaf and re-checked.  The inner search of a cube ``C`` at depth ``d`` thus
starts at the resolution its parent reached instead of re-deriving it from
the root (``tests/test_fragment.py`` samples the inherited bounds at ICP fixed
points, where the same bounds hold).

Budgets (``max_evaluations``, ``max_lookups``, by default
:data:`MAX_LOOKUPS`, and ``time_limit``) are kept by the outer problem: once spent, the remaining
cubes keep their parents' bounds and are not split, so the returned lower
bound stays certified.  The deadline also reaches the seed's ICP, the inner
searches (whose unevaluated boxes keep their parents' bounds, still valid)
and the polishing ICP.

What is not proven is said: the result's ``verdict`` states the interval
known to hold the minimum, or that there is no bound yet (lower bound 0),
and ``alternatives`` lists the best other poses met on the way (every ICP
result with all points: the seed's starts and each round's polish), more
than :data:`DISTINCT_ANGLE` degrees apart, so that a fit whose answer is one
of several nearly equal poses shows it.

Closest points (:mod:`morphoalign.registration.fragment.closest`).  With a distance grid every
point's distance is first bracketed ``l_i <= d_i <= u_i`` from the grid
(``O(1)``); the box's bounds use the ``l_i`` and its value the ``u_i``, so both
hold for exact distances.  When the bracket is too wide to decide the box and
wider than ``max(tol / 4, (k rho^2 + cross) / 4)``, the box is evaluated exactly
(k-d tree seeded with the grid's candidate).  Without a grid every evaluation
is exact.  The final incumbent is re-evaluated exactly, so ``energy`` and the
certificate refer to exact closest-point distances.

Threads (``workers``) share the translation boxes of each inner round; a
box's results depend on that box alone, so the fit does not depend on them.

Complexity.  ``O(n)`` grid look-ups per inner box (``O(n log m)`` when exact);
the number of boxes per depth stays bounded near isolated minimisers
(quadratic bounds), so the depths needed grow like ``log(1 / tol)``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from morphoalign.registration.bijective.bounds import AnisotropicBound, cube_angle, make_turning_bound
from morphoalign.registration.bijective.evaluate import _pool
from morphoalign.registration.fragment.bounds import (
    anisotropic_rotation_delta,
    outlier_norm_sum,
    rotation_constant,
    rotation_delta,
    translation_box,
    translation_delta,
)
from morphoalign.registration.fragment.closest import (
    GRID_SIZE,
    ModelIndex,
    build_model_index,
    nearest_in_cells_nb,
    nearest_nb,
)
from morphoalign.registration.fragment.icp import icp, trimmed_energy
from morphoalign.registration.fragment.quality import foreign_warning
from morphoalign.registration.fragment.seed import seed
from morphoalign.registration.geometry import distinct_poses
from morphoalign.registration.result import SolverResult, certify, deprecated_alias, verdict
from morphoalign.registration.rotation_cubes import cube_roots, cube_rotations, drop_unneeded_leaves, in_rotation_ball
from morphoalign.registration.search import Boxes, Budget, Evaluation, Leaves, check_search_options, search

#: Rotation cubes whose inner searches run together (one engine call).
OUTER_CHUNK = 256
#: Inner boxes per evaluation call.
INNER_CHUNK = 4096
#: Smallest certifiable gap, relative to ``n`` times the squared extent of the clouds.
RESOLUTION = 1e-12
_STACK = 128
#: Fewest translation boxes per thread worth a thread of their own.
PARALLEL_BOXES = 256
#: Exact closest points of a point whose candidate lies within this many grid spacings are found by scanning the
#: grid's cells (at most ``(2 CELL_REACH + 2)^3`` of them), farther ones by the k-d tree.
CELL_REACH = 3.0
#: Default budget of :func:`fit_fragment` in closest-point look-ups: translation boxes times fragment points
#: (a box costs ``n`` grid look-ups).  Enough for 200-point plane-cut fragments of 20% of a real molar
#: (``benchmarks/results/fragment_real.txt``: they need 3.2e9 to 3.8e9), 22 to 29 s on two cores.
MAX_LOOKUPS = 4_000_000_000
#: Start each rotation cube's inner search from its parent's leaves (see the module docstring).
INHERIT_LEAVES = True
#: Give each rotation cube the smaller of ``Delta_R(h)`` and its anisotropic bound (off: ``Delta_R(h)`` alone,
#: for measurement; benchmarks/bench_fragment_real.py).
ANISOTROPIC = True


# ---------------------------------------------------------------------------
# closest-point energies of translation boxes
# ---------------------------------------------------------------------------

@njit(cache=True, nogil=True, inline="always")
def _smallest_sum(values, k):
    """Sum of the ``k`` smallest entries (``values`` is reordered)."""
    n = values.shape[0]
    if k >= n:
        return values.sum()
    part = np.partition(values, k - 1)
    return part[:k].sum()


@njit(cache=True, nogil=True, inline="always")
def _box_bound(lo, norms, reach, spread, delta, rotation_delta_g, inliers, work):
    """``(bound, low)`` of one translation box from per-point lower bounds ``lo <= d_i``."""
    n = lo.shape[0]
    for i in range(n):
        work[i] = lo[i] * lo[i]
    low = _smallest_sum(work, inliers)
    # True lower bound over the translation box (rotation fixed) ...
    for i in range(n):
        r = lo[i] - reach
        work[i] = r * r if r > 0.0 else 0.0
    lipschitz = _smallest_sum(work, inliers)
    # ... and over the rotation cube times the box (rotation uncertainty
    # 2 sin(theta / 2) ||p_i||), which bounds F* itself: add Delta_R.
    for i in range(n):
        r = lo[i] - reach - spread * norms[i]
        work[i] = r * r if r > 0.0 else 0.0
    joint = _smallest_sum(work, inliers) + rotation_delta_g
    return max(low - delta, lipschitz, joint), low


@njit(cache=True, nogil=True)
def _translation_kernel(X, U, norms, group, centres, reach, delta, spread, rotation_delta, threshold, target,
                        precision, inherited, inliers, use_grid, cell_reach, model, origin, spacing, distance,
                        nearest, cell_start, cell_points, cell_index, tree_points, tree_index, start, end, left, right, box,
                        lower_out, value_out, exact_out):
    n = X.shape[1]
    lo = np.empty(n)
    up = np.empty(n)
    cand = np.empty(n, dtype=np.int64)
    work = np.empty(n)
    stack_node = np.empty(_STACK, dtype=np.int64)
    stack_bound = np.empty(_STACK)
    size = distance.shape[0]
    flat_distance = distance.reshape(-1)
    inv = 1.0 / spacing
    queries = 0
    for b in range(centres.shape[0]):
        g = group[b]
        c0, c1, c2 = centres[b, 0], centres[b, 1], centres[b, 2]
        if inherited[b] > threshold[b]:
            # Decided by the bound it inherits: no look-up.
            lower_out[b] = inherited[b]
            value_out[b] = np.inf
            exact_out[b] = False
            continue
        exact = not use_grid
        if use_grid:
            # Lower bounds first (one grid look-up per point): most boxes are
            # decided by them and never need a feasible value.
            # In grid units (U = (X - origin) / spacing + 1/2, see TranslationSearches):
            # node (a, b, c) sits at u = (a, b, c) + 1/2 and the point's cell is floor(u).
            # Without trimming the three bounds' sums are accumulated on the way.
            s0, s1, s2 = c0 * inv, c1 * inv, c2 * inv
            r_b = reach[b]
            spread_g = spread[g]
            sum_low = 0.0
            sum_lipschitz = 0.0
            sum_joint = 0.0
            for i in range(n):
                u0 = U[g, i, 0] + s0
                u1 = U[g, i, 1] + s1
                u2 = U[g, i, 2] + s2
                a = min(max(int(np.floor(u0)), 0), size - 1)
                bb = min(max(int(np.floor(u1)), 0), size - 1)
                cc = min(max(int(np.floor(u2)), 0), size - 1)
                e0 = u0 - 0.5 - a
                e1 = u1 - 0.5 - bb
                e2 = u2 - 0.5 - cc
                cell = (a * size + bb) * size + cc
                r = max(flat_distance[cell] - spacing * np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) * (1.0 + 1e-12), 0.0)
                lo[i] = r
                cand[i] = cell
                # Branch-free: max() compiles to a select.
                q = max(r - r_b, 0.0)
                w = max(q - spread_g * norms[i], 0.0)
                sum_low += r * r
                sum_lipschitz += q * q
                sum_joint += w * w
            if inliers == n:
                low = sum_low
                bound = max(sum_low - delta[b], sum_lipschitz, sum_joint + rotation_delta[g])
            else:
                bound, low = _box_bound(lo, norms, r_b, spread_g, delta[b], rotation_delta[g], inliers, work)
            bound = max(bound, inherited[b])
            if bound > threshold[b]:
                lower_out[b] = bound
                value_out[b] = np.inf
                exact_out[b] = False
                continue
            flat = nearest.reshape(-1)
            for i in range(n):
                j = flat[cand[i]]
                cand[i] = j
                f0 = X[g, i, 0] + c0 - model[j, 0]
                f1 = X[g, i, 1] + c1 - model[j, 1]
                f2 = X[g, i, 2] + c2 - model[j, 2]
                up[i] = np.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
                work[i] = up[i] * up[i]
            high = _smallest_sum(work, inliers)
        else:
            for i in range(n):
                lo[i] = 0.0
                up[i] = np.inf
                cand[i] = -1
            low = 0.0
            high = np.inf
        # Exact distances pay only when they can discard the box (its bound
        # can reach high - delta) or when the box is small enough for its
        # bracket to matter to the group's certificate.
        if not use_grid or (high - low > target[b] and (high - delta[b] > threshold[b] or delta[b] <= precision[b])):
            # Refine the widest brackets first, until the box is decided or
            # its bracket is narrow enough (all points when trimming, whose
            # sums are not additive).
            for i in range(n):
                work[i] = up[i] * up[i] - lo[i] * lo[i] if use_grid else 0.0
            order = np.argsort(-work)
            for j in range(n):
                i = order[j]
                if use_grid and up[i] <= cell_reach:
                    # A small ball: the model's points by cell beat a descent of the tree.
                    d2, _ = nearest_in_cells_nb(cell_start, cell_points, cell_index, origin, spacing, size,
                                                X[g, i, 0] + c0, X[g, i, 1] + c1, X[g, i, 2] + c2,
                                                up[i] * up[i], cand[i])
                else:
                    d2, _ = nearest_nb(tree_points, tree_index, start, end, left, right, box,
                                       X[g, i, 0] + c0, X[g, i, 1] + c1, X[g, i, 2] + c2,
                                       up[i] * up[i], cand[i], stack_node, stack_bound)
                queries += 1
                lo[i] = np.sqrt(d2)
                up[i] = lo[i]
                if use_grid and inliers == n and (j + 1) % 16 == 0:
                    low = 0.0
                    high = 0.0
                    for q in range(n):
                        low += lo[q] * lo[q]
                        high += up[q] * up[q]
                    if high - low <= target[b] or low - delta[b] > threshold[b]:
                        break
            for i in range(n):
                work[i] = up[i] * up[i]
            high = _smallest_sum(work, inliers)
            bound, low = _box_bound(lo, norms, reach[b], spread[g], delta[b], rotation_delta[g], inliers, work)
            exact = high - low <= 0.0
        lower_out[b] = max(bound, inherited[b], 0.0)
        value_out[b] = high
        exact_out[b] = exact
    return queries


# ---------------------------------------------------------------------------
# the two problems of the engine
# ---------------------------------------------------------------------------

@dataclass
class _Context:
    """Data shared by the outer and inner problems of one fit."""

    P: np.ndarray
    index: ModelIndex
    inliers: int
    rotation_constant: float
    #: ``A_P`` of the centred fragment, for each cube's own outer bound.
    turning: AnisotropicBound
    outlier_sum: float
    box_centre: np.ndarray
    box_half: np.ndarray
    use_grid: bool
    norms: np.ndarray
    workers: int = 1
    #: The fit's budget: translation boxes (spent here) and the deadline.
    budget: Budget = field(default_factory=Budget)
    inner_evaluations: int = 0
    exact_evaluations: int = 0
    exact_queries: int = 0
    #: ``(energy, R, t)`` of every ICP result with all points (centred fragment): the candidate poses.
    poses: list = field(default_factory=list)

    def grid_arrays(self) -> tuple:
        grid = self.index.grid
        if grid is None:
            return (np.zeros(3), 1.0, np.zeros((1, 1, 1), np.float32), np.zeros((1, 1, 1), np.int32),
                    np.zeros(2, np.int32), np.zeros((0, 3)), np.zeros(0, np.int64))
        return grid.arrays + grid.cells


class TranslationSearches:
    """Inner problem: one translation search per rotation (the engine's groups).

    ``X[g]`` is the fragment rotated by group ``g``'s rotation; ``cross`` and
    the rotation cube's half-edge enter the trimmed bound.
    """

    dimension = 3

    def __init__(self, context: _Context, X: np.ndarray, rotation_half_edge: np.ndarray, rotation_delta: np.ndarray,
                 threshold: np.ndarray):
        self.context = context
        #: Per group: boxes whose bound exceeds this cannot matter to the outer test.
        self.threshold = np.asarray(threshold, dtype=np.float64)
        self.X = np.ascontiguousarray(X, dtype=np.float64)
        origin, spacing = context.grid_arrays()[:2]
        #: The rotated fragment in the distance grid's units, shifted by half a cell (the kernel's look-ups).
        self.U = np.ascontiguousarray((self.X - origin) / spacing + 0.5)
        self.groups = len(X)
        #: ``||S - I||_op = 2 sin(theta / 2)`` of each group's rotation cube.
        self.spread = 2.0 * np.sin(0.5 * cube_angle(rotation_half_edge))
        self.cross_scale = 2.0 * self.spread * context.outlier_sum
        self.rotation_delta = np.ascontiguousarray(rotation_delta, dtype=np.float64)

    def roots(self) -> Boxes:
        c = self.context
        return Boxes.roots(np.repeat(c.box_centre[None], self.groups, axis=0), c.box_half,
                           group=np.arange(self.groups))

    def values(self, translations: np.ndarray) -> np.ndarray:
        """Certified upper bounds of ``F(R_g, translations[g])`` (one point per group)."""
        G = self.groups
        boxes = Boxes.roots(translations, np.zeros(3), group=np.arange(G))
        return self.evaluate(boxes, {}, np.full(G, np.inf), np.full(G, np.inf), bounds=False).value

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance, bounds: bool = True) -> Evaluation:
        c = self.context
        m = len(boxes)
        reach = np.linalg.norm(boxes.half_widths, axis=1)
        delta = translation_delta(reach, c.inliers) + self.cross_scale[boxes.group] * reach
        threshold = np.minimum(incumbent, self.threshold)[boxes.group] if bounds else np.full(m, np.inf)
        target = np.maximum(0.25 * tolerance[boxes.group], 0.25 * delta)
        lower = np.empty(m)
        value = np.empty(m)
        exact = np.zeros(m, dtype=np.bool_)
        centres = np.ascontiguousarray(boxes.centres)
        precision = np.broadcast_to(tolerance, (self.groups,))[boxes.group].copy()
        # The bound a box inherits (in units of F*, see the module docstring), in this search's units.
        inherited = np.full(m, -np.inf)
        if "bound" in parent_state:
            inherited = parent_state["bound"][boxes.parent] + self.rotation_delta[boxes.group]
        grid = c.grid_arrays()
        shared = (c.inliers, c.use_grid, CELL_REACH * grid[1], c.index.points, *grid, *c.index.tree.arrays)

        def run(block: slice) -> int:
            # Row slices are contiguous views: the kernel writes each box's results in place.
            return _translation_kernel(self.X, self.U, c.norms, boxes.group[block], centres[block], reach[block],
                                       delta[block], self.spread, self.rotation_delta, threshold[block],
                                       target[block], precision[block], inherited[block], *shared,
                                       lower[block], value[block], exact[block])

        workers = max(1, min(c.workers, m // PARALLEL_BOXES))
        if workers == 1:
            queries = run(slice(0, m))
        else:
            # Threads over the GIL-free kernel (as the pair solver's cubes); each box's
            # results depend on that box alone, so they do not depend on the split.
            edges = np.linspace(0, m, workers + 1).astype(int)
            futures = [_pool(workers).submit(run, slice(edges[k], edges[k + 1])) for k in range(workers)]
            queries = sum(f.result() for f in futures)
        # Boxes decided by the bound they inherit cost no look-up: screened, not spent.
        screened = int(np.count_nonzero(inherited > threshold))
        if bounds:
            c.inner_evaluations += m - screened
            c.budget.spend(m - screened)
        c.exact_evaluations += int(np.count_nonzero(exact))
        c.exact_queries += int(queries)
        # A box above its group's threshold is decided: keep its bound, never split it.
        state = {"translation": boxes.centres.copy(), "bound": lower - self.rotation_delta[boxes.group]}
        return Evaluation(lower=lower, value=value, state=state, evaluations=m - screened, split=lower <= threshold,
                          screened=screened)


class RotationSearch:
    """Outer problem: rotation cubes (component 1 is the reflected copy ``R = -exp([r])``)."""

    dimension = 3
    groups = 1

    #: The engine neither spends nor cuts by the budget: the evaluations here are rotation cubes, the budget's
    #: translation boxes, and every box keeps a valid bound when it runs out.
    spends_budget = True

    def __init__(self, context: _Context, *, reflection: bool, inherit: bool = True):
        self.context = context
        self.reflection = reflection
        self.outer_evaluations = 0
        #: Start each cube's inner search from its parent's leaves (else from the whole translation box).
        self.inherit = inherit
        #: Leaves of the inner searches, by id (the cubes' state ``"leaves"``): ``(centres, half_widths, bound)``
        #: of the translation boxes, bounds in units of ``F*``, and the floor of the rest.
        self._leaves: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}
        self._next_leaves = 0
        self._round_parents = None

    @property
    def deadline(self) -> float | None:
        return self.context.budget.deadline

    def _out_of_budget(self) -> bool:
        # Once out, the remaining boxes keep their parents' bounds, unsplit.
        return self.context.budget.exhausted()

    def roots(self) -> Boxes:
        return cube_roots(self.reflection)

    def admissible(self, boxes: Boxes) -> np.ndarray:
        return in_rotation_ball(boxes)

    def rotations(self, boxes: Boxes) -> np.ndarray:
        return cube_rotations(boxes)

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance) -> Evaluation:
        c = self.context
        m = len(boxes)
        rotations = self.rotations(boxes)
        if self._out_of_budget():
            # Budgets are kept here rather than by the engine so that every box
            # keeps a valid bound: its parent's, and it is not split further.
            parent = np.maximum(boxes.parent, 0)
            bound = parent_state["bound"][parent] if "bound" in parent_state else np.full(m, -np.inf)
            bound = np.where(boxes.parent >= 0, bound, -np.inf)
            return Evaluation(lower=bound, value=np.full(m, np.inf), split=np.zeros(m, dtype=bool),
                              state={"rotation": rotations, "translation": np.zeros((m, 3)), "bound": bound,
                                     "leaves": np.full(m, -1, np.int64)})
        ub = float(incumbent[0])
        tol = float(tolerance[0])
        h = boxes.half_widths[:, 0]
        delta = rotation_delta(h, c.rotation_constant, ub)
        if ANISOTROPIC:
            delta = np.minimum(delta, anisotropic_rotation_delta(c.turning, boxes.centres, rotations, h, ub))
        self._forget_leaves(parent_state)
        leaf_ids = np.full(m, -1, dtype=np.int64)
        if "leaves" in parent_state:
            has = boxes.parent >= 0
            leaf_ids[has] = parent_state["leaves"][boxes.parent[has]]
        # An inner lower bound above ub + Delta_R discards the rotation cube,
        # one above ub + Delta_R - tol settles it: boxes beyond that never matter.
        decided = ub + delta - tol
        X = np.einsum("gab,nb->gna", rotations, c.P)
        lower = np.full(m, -np.inf)
        value = np.full(m, np.inf)
        translations = np.repeat(c.box_centre[None], m, axis=0)
        run = np.ones(m, dtype=bool)
        if "translation" in parent_state:
            # The parent's best translation gives every child a feasible value.
            # A child whose value is already at most ub + Delta_R - tol will be
            # split whatever its inner search finds, so that search is skipped:
            # the parent's bound, valid on the child, stands in for its bound.
            has_parent = boxes.parent >= 0
            rows = np.flatnonzero(has_parent)
            translations[rows] = parent_state["translation"][boxes.parent[rows]]
            probe = TranslationSearches(c, X[rows], h[rows], delta[rows], decided[rows])
            value[rows] = probe.values(translations[rows])
            skip = np.zeros(m, dtype=bool)
            skip[rows] = value[rows] <= decided[rows]
            lower[skip] = parent_state["bound"][boxes.parent[skip]]
            run = ~skip
        # A skipped cube keeps its parent's leaves (their bounds hold on it).
        own_leaves = np.where(run, -1, leaf_ids)
        evaluations = 0
        todo = np.flatnonzero(run)
        for s in range(0, len(todo), OUTER_CHUNK):
            rows = todo[s:s + OUTER_CHUNK]
            if self._out_of_budget():
                lower[rows] = np.where(boxes.parent[rows] >= 0,
                                       parent_state["bound"][np.maximum(boxes.parent[rows], 0)]
                                       if "bound" in parent_state else -np.inf, -np.inf)
                continue
            inner = TranslationSearches(c, X[rows], h[rows], delta[rows], decided[rows])
            warm = {}
            if np.isfinite(value[rows]).all():
                warm = {"incumbent": value[rows],
                        "incumbent_state": {"translation": translations[rows], "bound": np.full(len(rows), -np.inf)}}
            start = self._start(leaf_ids[rows], delta[rows]) if self.inherit else None
            # The deadline reaches the inner searches: a search it stops keeps a valid bound.
            result = search(inner, rtol=0.0, atol=np.maximum(0.5 * tol, 0.25 * delta[rows]),
                            stop_above=decided[rows], chunk=INNER_CHUNK, deadline=self.deadline,
                            retain=decided[rows] if self.inherit else None, start=start, **warm)
            evaluations += result.evaluations
            lower[rows] = result.lower - delta[rows]
            if self.inherit:
                own_leaves[rows] = self._keep(result.leaves, delta[rows])
            better = result.upper < value[rows]
            value[rows] = np.minimum(value[rows], result.upper)
            if "translation" in result.best_state:
                translations[rows[better]] = result.best_state["translation"][better]
        self.outer_evaluations += int(len(todo))
        return Evaluation(lower=lower, value=value, evaluations=evaluations + m - len(todo),
                          state={"rotation": rotations, "translation": translations, "bound": lower.copy(),
                                 "leaves": own_leaves})

    # -- inherited inner frontiers -----------------------------------------------

    def _forget_leaves(self, parent_state) -> None:
        # A new round splits new parents: only their leaves can be inherited from now on.
        if parent_state is self._round_parents:
            return
        self._round_parents = parent_state
        drop_unneeded_leaves(self._leaves, parent_state)

    def _keep(self, leaves: Leaves, delta: np.ndarray) -> np.ndarray:
        """Store each group's leaves (bounds to units of ``F*``); their ids, per group."""
        G = len(delta)
        ids = np.arange(self._next_leaves, self._next_leaves + G, dtype=np.int64)
        self._next_leaves += G
        edges = np.searchsorted(leaves.boxes.group, np.arange(G + 1))
        for g in range(G):
            rows = slice(edges[g], edges[g + 1])
            self._leaves[int(ids[g])] = (leaves.boxes.centres[rows], leaves.boxes.half_widths[rows],
                                         leaves.state["bound"][rows] if "bound" in leaves.state
                                         else leaves.lower[rows] - delta[g], float(leaves.floor[g] - delta[g]))
        return ids

    def _start(self, ids: np.ndarray, delta: np.ndarray) -> Leaves | None:
        """The inner searches' start: each cube's parent's leaves, bounds in this cube's units."""
        if np.any(ids < 0) or any(int(i) not in self._leaves for i in ids):
            return None
        parts = [self._leaves[int(i)] for i in ids]
        counts = np.array([len(p[0]) for p in parts], dtype=np.int64)
        group = np.repeat(np.arange(len(ids), dtype=np.int64), counts)
        centres = np.concatenate([p[0] for p in parts]).reshape(-1, 3)
        half = np.concatenate([p[1] for p in parts]).reshape(-1, 3)
        bound = np.concatenate([p[2] for p in parts])
        floor = np.array([p[3] for p in parts]) + delta
        boxes = Boxes(centres, half, group, np.zeros(len(group), np.int64), np.zeros(len(group), np.int64),
                      np.full(len(group), -1, np.int64))
        return Leaves(boxes, bound + delta[group], {"translation": centres.copy(), "bound": bound}, floor)

    def polish(self, values, state, group):
        """ICP (exact closest points) from the round's best rotation cube: an early, exact incumbent."""
        c = self.context
        R, t, energy, iterations = icp(c.P, c.index, state["rotation"][0], state["translation"][0], c.inliers,
                                       deadline=self.deadline)
        c.poses.append((energy, R, t))
        return (np.array([energy]), {"rotation": R[None], "translation": t[None], "bound": state["bound"][:1],
                                     "leaves": np.full(1, -1, np.int64)}, 0)


# ---------------------------------------------------------------------------
# result
# ---------------------------------------------------------------------------

@dataclass
class FragmentPose:
    """Another pose found by a fit, distinct from the returned one (:attr:`FragmentFit.alternatives`).

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Orthogonal; maps fragment coordinates as ``rotation @ p + translation``.
    translation : ndarray, shape (3,)
    energy : float
        ``F`` there, with exact closest points (squared model units).
    rmse : float
        ``sqrt(energy / k)`` (model units).
    angle : float
        Degrees between this rotation and the returned fit's (:func:`~morphoalign.registration.geometry.angle_between`).
    is_reflection : bool
        ``det(rotation) < 0``.
    """

    rotation: np.ndarray
    translation: np.ndarray
    energy: float
    rmse: float
    angle: float
    is_reflection: bool

    reflection = deprecated_alias("reflection", "is_reflection")

    def to_dict(self) -> dict[str, Any]:
        return {"rotation": np.asarray(self.rotation, dtype=float).tolist(),
                "translation": np.asarray(self.translation, dtype=float).tolist(),
                "energy": float(self.energy), "rmse": float(self.rmse), "angle": float(self.angle),
                "reflection": bool(self.is_reflection)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FragmentPose":
        return cls(rotation=np.asarray(d["rotation"], dtype=float).reshape(3, 3),
                   translation=np.asarray(d["translation"], dtype=float).reshape(3), energy=float(d["energy"]),
                   rmse=float(d["rmse"]), angle=float(d["angle"]),
                   is_reflection=bool(d["is_reflection"] if "is_reflection" in d else d["reflection"]))


@dataclass
class FragmentFit:
    """Certified rigid closest-point fit of a fragment to a model.

    The transform maps fragment coordinates into the model's frame:
    ``y = rotation @ p + translation``.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Orthogonal; ``det = -1`` when ``reflection``.
    translation : ndarray, shape (3,)
    energy : float
        ``F`` at the returned transform with exact closest points: the sum of
        the ``k`` smallest squared distances (squared model units).
    rmse : float
        ``sqrt(energy / k)`` (model units).
    inliers : ndarray of int64, shape (k,)
        Rows of the fragment counted in ``energy`` (all rows without trimming).
    lower_bound : float
        Certified lower bound on the global minimum of ``F`` (exact distances).
    gap : float
        ``energy - lower_bound`` (non-negative).
    certified : bool
        True when ``gap <= max(atol, rtol * energy)``.
    is_reflection : bool
        True when ``det(rotation) < 0``.
    outer_evaluations : int
        Rotation cubes evaluated.
    evaluations : int
        Translation boxes evaluated (each ``n`` closest-point queries): what
        the budget counts.
    exact_evaluations : int
        Translation boxes evaluated with exact closest points.
    evaluations_per_depth : list of int
        The search's work at each outer depth: translation boxes, and one per
        rotation cube whose inner search its parent's bound made unneeded.
    seconds : float
        Wall-clock time of the fit, the model index build included.
    index_seconds : float
        Time spent building the closest-point structures (0 when given).
    stop_reason : str
        ``"certified"`` or the budget that stopped the search.
    trim : float
        Fraction of fragment points allowed to be outliers.
    tolerance : float
        ``max(atol, rtol * energy)``: the gap certification asked for (squared model units).
    verdict : str
        What the fit proves, in words (:func:`verdict`): certified, the interval
        holding the minimum, or :data:`~morphoalign.registration.result.NO_BOUND` when the lower bound is 0.
    alternatives : list of FragmentPose
        Up to :data:`ALTERNATIVES` other poses found (by the seed's ICP starts
        and the search's incumbents), lowest energy first, each more than
        :data:`DISTINCT_ANGLE` degrees from the returned rotation and from each
        other.  When one's energy is close to ``energy`` and the fit is not
        certified, the answer may be either.
    seed_evaluations, final_evaluations : int
        Translation boxes evaluated before the first and after the last
        round (0: the seed and the polish run ICP, no boxes).
    evaluations_per_round : list of int
        Translation boxes evaluated at each outer depth:
        ``seed_evaluations + sum(evaluations_per_round) + final_evaluations == evaluations``.
    warning : str
        ``""``, or the words for a residual a piece of the model would not leave
        (:func:`~morphoalign.registration.fragment.quality.foreign_warning`): the
        fragment may belong to another specimen, however well its pose is proven.
    """

    rotation: np.ndarray
    translation: np.ndarray
    energy: float
    rmse: float
    inliers: np.ndarray
    lower_bound: float
    gap: float
    certified: bool
    is_reflection: bool
    outer_evaluations: int
    evaluations: int
    exact_evaluations: int
    evaluations_per_depth: list[int] = field(default_factory=list)
    seconds: float = 0.0
    index_seconds: float = 0.0
    stop_reason: str = "certified"
    trim: float = 0.0
    tolerance: float = 0.0
    verdict: str = ""
    alternatives: list[FragmentPose] = field(default_factory=list)
    seed_evaluations: int = 0
    final_evaluations: int = 0
    evaluations_per_round: list[int] = field(default_factory=list)
    warning: str = ""

    reflection = deprecated_alias("reflection", "is_reflection")
    inner_evaluations = deprecated_alias("inner_evaluations", "evaluations")

    @property
    def solver(self) -> SolverResult:
        """The certificate and the work of this fit (translation boxes) as a :class:`SolverResult`."""
        return SolverResult.of(self, self.evaluations_per_round)

    @property
    def matrix(self) -> np.ndarray:
        """The transform as a homogeneous 4 x 4 matrix: ``[y; 1] = matrix @ [p; 1]``."""
        M = np.eye(4)
        M[:3, :3] = self.rotation
        M[:3, 3] = self.translation
        return M

    def apply(self, points) -> np.ndarray:
        """``points @ rotation.T + translation``: fragment points (``n x 3``) in the model's frame."""
        return np.asarray(points, dtype=np.float64) @ np.asarray(self.rotation).T + np.asarray(self.translation)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form: the keys of the first format, in its order (``reflection``,
        ``inner_evaluations``), then the newer ones; :meth:`from_dict` inverts it."""
        return {
            "rotation": np.asarray(self.rotation, dtype=float).tolist(),
            "translation": np.asarray(self.translation, dtype=float).tolist(),
            "energy": float(self.energy),
            "rmse": float(self.rmse),
            "inliers": np.asarray(self.inliers, dtype=np.int64).tolist(),
            "lower_bound": float(self.lower_bound),
            "gap": float(self.gap),
            "certified": bool(self.certified),
            "reflection": bool(self.is_reflection),
            "outer_evaluations": int(self.outer_evaluations),
            "inner_evaluations": int(self.evaluations),
            "exact_evaluations": int(self.exact_evaluations),
            "evaluations_per_depth": [int(x) for x in self.evaluations_per_depth],
            "seconds": float(self.seconds),
            "index_seconds": float(self.index_seconds),
            "stop_reason": self.stop_reason,
            "trim": float(self.trim),
            "tolerance": float(self.tolerance),
            "verdict": self.verdict,
            "alternatives": [a.to_dict() for a in self.alternatives],
            "seed_evaluations": int(self.seed_evaluations),
            "final_evaluations": int(self.final_evaluations),
            "evaluations_per_round": [int(x) for x in self.evaluations_per_round],
            "warning": self.warning,
        }

    def to_json(self, **kwargs: Any) -> str:
        """Serialise to a JSON string (arrays as nested lists)."""
        return json.dumps(self.to_dict(), **kwargs)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FragmentFit":
        values = dict(d)
        values["rotation"] = np.asarray(d["rotation"], dtype=float).reshape(3, 3)
        values["translation"] = np.asarray(d["translation"], dtype=float).reshape(3)
        values["inliers"] = np.asarray(d["inliers"], dtype=np.int64)
        values["evaluations_per_depth"] = [int(x) for x in d["evaluations_per_depth"]]
        for old, new in (("reflection", "is_reflection"), ("inner_evaluations", "evaluations")):
            if new not in values and old in values:
                values[new] = values[old]
        values["alternatives"] = [FragmentPose.from_dict(a) for a in d.get("alternatives", [])]
        return cls(**{key: values[key] for key in cls.__dataclass_fields__ if key in values})

    @classmethod
    def from_json(cls, text: str) -> "FragmentFit":
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))


# ---------------------------------------------------------------------------
# driver
# ---------------------------------------------------------------------------

def check_clouds(fragment, model) -> tuple[np.ndarray, np.ndarray]:
    """The fragment and model as float arrays (n x 3, m x 3), or a :class:`~morphoalign.errors.ParameterError`.

    A fit needs a fragment of at least 3 points not all on one line (the
    rotation about that line would be undetermined: a flat direction of
    ``F`` that no bound closes) and a model whose points do not all coincide,
    all coordinates finite.  A line is detected by the singular values
    ``s_1 >= s_2`` of the centred fragment: ``s_2 <= 1e-9 s_1``.
    """
    from morphoalign.errors import ParameterError

    clouds = []
    for name, X in (("fragment", fragment), ("model", model)):
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != 3:
            raise ParameterError(name, f"must have shape (n, 3), got {X.shape}")
        if len(X) < 1:
            raise ParameterError(name, "is empty")
        if not np.all(np.isfinite(X)):
            raise ParameterError(name, "contains NaN or infinite coordinates")
        clouds.append(np.ascontiguousarray(X))
    P, Q = clouds
    if len(P) < 3:
        raise ParameterError("fragment", f"needs at least 3 points, got {len(P)}")
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    if s[1] <= 1e-9 * s[0] or s[0] == 0:
        raise ParameterError("fragment", "its points lie on one line (or coincide): the rotation about it is "
                                         "undetermined")
    if not np.ptp(Q, axis=0).any():
        raise ParameterError("model", "all its points coincide")
    return P, Q


def locality_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """Rows of ``points`` in Morton (Z-curve) order: neighbours in the order are neighbours in space.

    Rigid motions keep neighbours together, so the grid cells that one box's
    points visit in turn stay close in memory (fewer cache misses).
    """
    lo = points.min(axis=0)
    scale = (2**bits - 1) / max(float(np.max(points.max(axis=0) - lo)), 1e-300)
    q = ((points - lo) * scale).astype(np.int64)
    code = np.zeros(len(points), dtype=np.int64)
    for bit in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return np.argsort(code, kind="stable")


def fit_context(P: np.ndarray, index: ModelIndex, inliers: int, *, workers: int = 1) -> _Context:
    """What the two searches of a fit share: the centred fragment ``P`` (``n x 3``), the model's index, the
    bounds' constants and the translation box (:func:`~morphoalign.registration.fragment.bounds.translation_box`)."""
    box_centre, box_half = translation_box(index.points, P, inliers)
    return _Context(P=P, index=index, inliers=inliers, rotation_constant=rotation_constant(P),
                    turning=make_turning_bound(P),
                    outlier_sum=outlier_norm_sum(P, inliers), box_centre=box_centre, box_half=box_half,
                    use_grid=index.grid is not None, norms=np.linalg.norm(P, axis=1), workers=int(workers))


def inlier_count(n: int, trim: float) -> int:
    """``k = n - floor(trim n)``, at least 1."""
    return max(1, n - int(np.floor(trim * n + 1e-12)))


def fit_fragment(fragment, model, *, rtol: float = 1e-4, atol: float = 0.0, trim: float = 0.0,
                 reflection: bool = True, max_evaluations: int | None = None,
                 max_lookups: int | None = MAX_LOOKUPS, time_limit: float | None = None,
                 grid_size: int | None = GRID_SIZE, index: ModelIndex | None = None, workers: int = 1) -> FragmentFit:
    """Globally optimal rigid closest-point fit of ``fragment`` to ``model``, with a certificate.

    Parameters
    ----------
    fragment : array_like, shape (n, 3)
        Points of the partial specimen.
    model : array_like, shape (m, 3)
        Points of the complete model (all its vertices, or a dense sample).
    rtol, atol : float
        Stop when ``energy - lower_bound <= max(atol, rtol * energy)``
        (``atol`` in squared model units; Go-ICP's MSE threshold ``e`` is
        ``atol = e * k``).  ``atol`` is raised to at least
        ``RESOLUTION * n * extent^2``, the rounding floor of the energies.
    trim : float
        Fraction in ``[0, 1)`` of fragment points allowed to be outliers: the
        energy sums the best ``k = n - floor(trim n)`` points.
    reflection : bool
        Also search ``det R = -1`` (a mirrored fragment, returned with
        ``reflection=True``); the default, as on the command line.  False
        searches rotations only.
    max_evaluations : int, optional
        Budget in translation-box evaluations; exceeded -> ``certified=False``
        with the gap reached.
    max_lookups : int or None
        Budget in closest-point look-ups, ``n`` per translation box: the search
        stops after ``floor(max_lookups / n)`` boxes (the smaller budget of the
        two counts), ``certified=False`` with the gap reached.  The default
        :data:`MAX_LOOKUPS` certifies 200-point fragments of 20% of a real
        molar (22 to 29 s on two cores); None (with ``max_evaluations``
        None) searches until certified.
    time_limit : float, optional
        Budget in seconds from the call (the seed's ICP, the final exact
        evaluation and the model's index included; pass ``index`` to keep the
        index build, which is not interrupted, out of it); exceeded ->
        ``certified=False``.
        The search checks it between chunks of at most :data:`INNER_CHUNK`
        translation boxes and ICP between iterations, so it overruns by a
        small fraction of a second plus one final exact evaluation.
    grid_size : int or None
        Nodes per axis of the certified distance grid
        (:func:`morphoalign.registration.fragment.closest.build_distance_grid`); ``None`` evaluates
        every box with exact closest points.
    index : ModelIndex, optional
        A prebuilt :func:`morphoalign.registration.fragment.closest.build_model_index` of ``model``
        (reused across fragments); ``grid_size`` is then ignored.
    workers : int
        Threads sharing the translation boxes of each round (the results do
        not depend on it).

    Returns
    -------
    FragmentFit

    Raises
    ------
    ParameterError
        (A ``ValueError``.) Bad shapes, non-finite coordinates, a degenerate
        fragment or model (:func:`check_clouds`) or bad options.
    """
    from morphoalign.errors import ParameterError

    start = time.perf_counter()
    P0, Q = check_clouds(fragment, model)
    check_search_options(rtol=rtol, atol=atol, max_evaluations=max_evaluations, max_lookups=max_lookups,
                         time_limit=time_limit, workers=workers)
    if not 0 <= trim < 1:
        raise ParameterError("trim", f"must be in [0, 1), got {trim}")
    if grid_size is not None and grid_size < 2:
        raise ParameterError("grid_size", f"must be at least 2 or None, got {grid_size}")
    if index is None:
        index = build_model_index(Q, grid_size=grid_size)
    elif len(index.points) != len(Q) or not np.array_equal(index.points, Q):
        raise ParameterError("index", "was not built from model")
    index_seconds = time.perf_counter() - start

    # Squared distances are computed to about 1e-16 of the squared extent each;
    # gaps below this floor cannot be certified (a fragment lying exactly on the
    # model has F* = 0, which no relative tolerance alone can certify).
    extent = float(max(np.max(np.ptp(Q, axis=0)), np.max(np.ptp(P0, axis=0)), 1e-300))
    atol = max(atol, RESOLUTION * len(P0) * extent * extent)
    centroid = P0.mean(axis=0)
    order = locality_order(P0)
    P = P0[order] - centroid
    n = len(P)
    k = inlier_count(n, trim)
    context = fit_context(P, index, k, workers=workers)

    budget = max_evaluations
    if max_lookups is not None:
        budget = min(budget or np.iinfo(np.int64).max, max(1, int(max_lookups) // n))
    context.budget = Budget.start(time_limit=time_limit, max_evaluations=budget, now=start)
    deadline = context.budget.deadline
    R_seed, t_seed, e_seed = seed(P, Q, index, k, reflection=reflection, deadline=deadline, poses=context.poses)

    outer = RotationSearch(context, reflection=reflection, inherit=INHERIT_LEAVES)
    result = search(outer, rtol=rtol, atol=atol, chunk=OUTER_CHUNK * 4, budget=context.budget, incumbent=e_seed,
                    incumbent_state={"rotation": R_seed[None], "translation": t_seed[None],
                                     "bound": np.full(1, -np.inf), "leaves": np.full(1, -1, np.int64)})

    R = np.asarray(result.best_state["rotation"][0], dtype=np.float64)
    t = np.asarray(result.best_state["translation"][0], dtype=np.float64)
    # The incumbent's value may come from grid upper bounds: polish and re-evaluate exactly.
    R, t, energy, _ = icp(P, index, R, t, k, deadline=deadline)
    _, rows, _ = trimmed_energy(index, P @ R.T + t, k)
    # The engine certified against its incumbent, which may be a grid upper bound
    # above the exact energy; the claim made here is about the exact energy.
    engine_reason = "resolution" if result.stop_reason[0] == "certified" else result.stop_reason[0]
    found = certify(result, energy, rtol=rtol, atol=atol, stop_reason=context.budget.reason or engine_reason,
                    per_round=result.spent_per_round)
    alternatives = [FragmentPose(rotation=Ra, translation=ta - Ra @ centroid, energy=ea,
                                 rmse=float(np.sqrt(max(ea, 0.0) / k)), angle=angle,
                                 is_reflection=bool(np.linalg.det(Ra) < 0))
                    for ea, Ra, ta, angle in distinct_poses((energy, R, t), context.poses)]
    translation = t - R @ centroid
    rmse = float(np.sqrt(max(energy, 0.0) / k))
    return FragmentFit(rotation=R, translation=translation, energy=float(energy), rmse=rmse,
                       inliers=np.sort(order[rows]).astype(np.int64),
                       lower_bound=found.lower_bound, gap=found.gap, certified=found.certified,
                       is_reflection=bool(np.linalg.det(R) < 0), outer_evaluations=outer.outer_evaluations,
                       evaluations=context.inner_evaluations, exact_evaluations=context.exact_evaluations,
                       evaluations_per_depth=[int(x) for x in result.evaluations_per_round],
                       seconds=time.perf_counter() - start, index_seconds=index_seconds,
                       stop_reason=found.stop_reason, trim=float(trim), tolerance=found.tolerance,
                       verdict=verdict(energy, found.lower_bound, found.tolerance, found.stop_reason),
                       alternatives=alternatives, seed_evaluations=found.seed_evaluations,
                       final_evaluations=found.final_evaluations,
                       evaluations_per_round=list(found.evaluations_per_round),
                       warning=foreign_warning(rmse, Q, proven=float(np.sqrt(max(found.lower_bound, 0.0) / k))))
