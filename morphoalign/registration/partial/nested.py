r"""The partial search nested: rotation cubes outside, translation boxes inside, each cube's inner frontier
started from its parent's.

Problem and notation as in :mod:`~morphoalign.registration.partial.search`:
centred clouds ``X`` (``n_x x 3``), ``Y`` (``n_y x 3``), ``k`` matches,
``F(R, t) = min_M E(R, t, M)`` and, for a fixed rotation,
``G(R) = min_t F(R, t)``; ``F* = min_R G(R)``.

Bounds (:class:`~morphoalign.registration.partial.bounds.PartialBound`, proved there)
------------------------------------------------------------------------------------
* Outer, rotation only: if a cube with centre ``R_c`` and largest angle
  ``theta`` to its points holds a global minimiser ``R*``, then
  ``G(R_c) <= F* + Delta_R``, ``Delta_R = 4 sin^2(theta / 2) B``.  There is no
  coupling to the translation: the joint bound of the six-dimensional search,
  ``F(R_c, t_c) - 4 sin^2(theta/2) B - k (2 sin(theta/2) m + delta)^2``, is never
  larger than ``F(R_c, t_c) - k delta^2 - Delta_R``, the bound used here.
  A cube's lower bound takes the smaller of ``Delta_R`` and its own
  anisotropic bound (:class:`~morphoalign.registration.bijective.bounds.AnisotropicBound`
  of the clouds centred at their centroids; the inner searches' levels keep
  ``Delta_R``): ``G(R_c) - F* <= 2 (1 - cos theta) B_w``
  with ``B_w = sum_M <Pi_w x~_i, Pi_w R*^T y~_j>`` over the centred matched
  points, and ``sum_M ||Pi_w x~_i||^2 <= sum_M ||Pi_w (x_i - xbar)||^2 <=
  w^T A_X w`` (the matched subset's own mean minimises the sum; the other
  rows add non-negative terms), the same for ``Y``, so the bijective proof
  goes through with the whole clouds' turning matrices.
* Inner, for the fixed rotation ``R_c``: a translation box of centre ``t_c``
  and half-diagonal ``delta`` holding a minimiser ``t_R`` of ``F(R_c, .)`` has
  ``F(R_c, t_c) - k delta^2 <= G(R_c)`` (``F(R_c, .) <= E(R_c, ., M_R)``, a
  quadratic of curvature ``k`` with its minimum ``G(R_c)`` at ``t_R``).  Every
  such ``t_R`` lies in the box of :func:`~morphoalign.registration.partial.bounds.translation_box`.

A cube's inner search is the engine's (:mod:`morphoalign.registration.search`)
over translation boxes at ``R_c``, one group per cube, with discard level
``ub + Delta_R - tol``; its certified lower bound ``L <= G(R_c)`` gives the
cube the bound ``L - Delta_R`` (``<= F*`` when the cube holds ``R*``), and a
cube whose inner search decides every box above that level is discarded.

Inherited leaves
----------------
Carried bounds come from one Lipschitz fact.  For every matching ``M``,
``|sqrt(E(R', t', M)) - sqrt(E(R, t, M))| <= ||(R' - R) X_M + (t' - t) 1^T||_F
<= ||R' - R||_2 sqrt(S_k) + sqrt(k) ||t' - t||``, with ``S_k`` the sum of the
``k`` largest ``||x_i||^2`` (:func:`~morphoalign.registration.partial.bounds.largest_squares`);
taking the minimum over ``M`` on both sides,

.. math:: \sqrt{F(R', t')} \ge \sqrt{F(R, t)} - \|R' - R\|_2 \sqrt{S_k} - \sqrt{k}\, \|t' - t\| ,

and ``||R' - R||_2 = ||R' - R||_F / sqrt(2)`` for two rotations (of one
component of ``O(3)``).  Every evaluated translation box keeps ``s``, a
certified lower bound on ``sqrt(F)`` at its centre for the rotation it was
evaluated at (the solve's, its screening dual bound's, or the one it carried).
A child cube starts its inner search from its parent's leaves (every box of
the parent's final translation partition, discarded ones included) with
``s`` lowered by ``||R'_c - R_c||_2 sqrt(S_k)``; a box whose carried
``s^2 - k delta^2`` is above the child's level costs no cost matrix, and
the children of an inner box carry ``s`` lowered by ``sqrt(k) ||t' - t||``.
Each carried value bounds ``F`` at the new centre from below, so the inner
quasi-bound ``max(s, 0)^2 - k delta^2 <= G(R'_c)`` holds for the box holding
``t_{R'_c}``, and the leaves cover the translation box: the child's search
is a valid inner search.  A leaf is dropped for good when no descendant of
the cube can need it: every descendant's centre lies within angle ``rho``
(the cube's half-diagonal in exponential coordinates) of ``R_c`` along any
chain of centres, so its carried ``s`` is at least ``s - rho sqrt(S_k)``, and
every descendant's level is at most this cube's; the dropped leaves' smallest
such bound becomes the ``floor`` that enters every descendant's inner lower
bound (as the engine's :class:`~morphoalign.registration.search.Leaves` allow).

Skipped cubes.  The parent's best inner translation gives each child a value
``F(R'_c, t_p) >= G(R'_c)`` for one solve; a child whose value is already at
most its level would be split whatever its inner search found, so the search
is skipped: the child keeps its parent's bound (valid on it, the parent held
it) and its parent's leaves, with the rotation they were evaluated at.

Cost: one ``k``-cardinality assignment per inner box evaluated
(``O(n_x n_y)`` plus the solve); the leaves take ``7`` numbers each.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from morphoalign.assignment import SCREENED, SOLVED, TIMED
from morphoalign.registration.bijective.bounds import cube_angle, make_anisotropic_bound
from morphoalign.registration.geometry import ALTERNATIVES, distinct_poses
from morphoalign.registration.partial.bounds import largest_squares, make_partial_bound, translation_box
from morphoalign.registration.partial.evaluate import evaluate_boxes
from morphoalign.registration.partial.seed import refine_partial
from morphoalign.registration.rotation_cubes import cube_roots, cube_rotations, drop_unneeded_leaves, in_rotation_ball
from morphoalign.registration.search import Boxes, Evaluation, Leaves, search

#: Unit roundoff of float64.
_U = float(np.finfo(np.float64).eps) / 2.0
#: Rotation cubes per batch of inner searches.
OUTER_CHUNK = 64
#: Translation boxes per engine chunk of the inner searches.
INNER_CHUNK = 2048
#: A solved inner box's matching is fitted (an incumbent offered) when its cost is at most this times the
#: outer incumbent: the fit costs about half a solve, and the boxes far above the incumbent never offer a better one.
FIT_BELOW = 2.0
#: Bound each rotation cube from below with the smaller of ``Delta_R`` and its anisotropic bound (off:
#: ``Delta_R`` alone, for measurement; benchmarks/bench_partial_nested.py).
ANISOTROPIC = True
#: Candidate poses kept for the result's alternatives, and the band of energies (times the incumbent) they come from.
POSES = 4096
POSE_BAND = 1.5
#: Memory for the stored leaves (bytes): past it, the cubes of a round start their inner searches from the
#: whole translation box (slower, never wrong).
LEAF_MEMORY = 256 << 20


class _Context:
    """What the outer and inner problems of one search share."""

    def __init__(self, X, Y, k: int, *, reflection: bool, deadline: float | None, polish_iterations: int):
        self.X = np.ascontiguousarray(X, dtype=np.float64)
        self.Y = np.ascontiguousarray(Y, dtype=np.float64)
        self.k = int(k)
        self.bound = make_partial_bound(self.X, self.Y, self.k)
        # B_w of any k matched, centred points is at most the turning sums of the whole clouds about
        # their centroids, so the bijective anisotropic bound holds for G over a cube as well.
        self.anisotropic = make_anisotropic_bound(self.X - self.X.mean(axis=0), self.Y - self.Y.mean(axis=0))
        self.sqrt_sk = float(np.sqrt(largest_squares(self.X, self.k))) * (1.0 + 16 * _U)
        self.sqrt_k = float(np.sqrt(self.k)) * (1.0 + 16 * _U)
        self.t_lower, self.t_upper = translation_box(self.X, self.Y, self.k)
        self.reflection = reflection
        self.deadline = deadline
        self.polish_iterations = int(polish_iterations)
        self.inner_evaluations = 0
        self.inner_screened = 0
        self.skipped = 0
        #: The outer incumbent while its cubes are evaluated.
        self.upper: float | None = None
        #: ``(energy, R, t)`` of the cubes' best feasible solutions within POSE_BAND of the incumbent: the
        #: candidates for the result's other poses.
        self.poses: list = []

    def offer_poses(self, energies: np.ndarray, rotations: np.ndarray, translations: np.ndarray) -> None:
        """Keep the solutions within :data:`POSE_BAND` times the incumbent (at most :data:`POSES` of them)."""
        band = POSE_BAND * (self.upper if self.upper is not None else np.inf)
        for e in np.flatnonzero(energies <= band):
            self.poses.append((float(energies[e]), rotations[e].copy(), translations[e].copy()))
        if len(self.poses) > 2 * POSES:
            self.poses.sort(key=lambda pose: pose[0])
            del self.poses[POSES:]


class TranslationSearches:
    """Inner problem: one translation search per rotation (the engine's groups).

    State per box: ``root`` (``s``, a lower bound on ``sqrt(F)`` at its
    centre), ``centre`` and the solve's ``prices`` (screening of its children).
    Per group it also keeps the best feasible solution any of its solves gave
    (the matching's own best motion, at any rotation): the outer incumbent.
    """

    dimension = 3

    def __init__(self, context: _Context, rotations: np.ndarray, level: np.ndarray):
        self.context = context
        self.rotations = np.ascontiguousarray(rotations, dtype=np.float64)
        self.groups = len(self.rotations)
        #: Per group: boxes whose bound exceeds this cannot matter to the outer test.
        self.level = np.asarray(level, dtype=np.float64)
        G, c = self.groups, context
        self.best_energy = np.full(G, np.inf)
        self.best_rotation = np.zeros((G, 3, 3))
        self.best_translation = np.zeros((G, 3))
        self.best_matching = np.full((G, len(c.X)), -1, np.int64)

    def roots(self) -> Boxes:
        c = self.context
        centre = 0.5 * (c.t_lower + c.t_upper)
        half = np.maximum(0.5 * (c.t_upper - c.t_lower), 1e-12)
        return Boxes.roots(np.repeat(centre[None], self.groups, axis=0), half, group=np.arange(self.groups))

    def solve_at(self, translations: np.ndarray):
        """``F(R_g, translations[g])`` and the solve's feasible solution, one point per group (:func:`evaluate_boxes`)."""
        c = self.context
        G = self.groups
        return evaluate_boxes(c.X, c.Y, c.k, self.rotations, translations, np.zeros(G), np.full(G, np.inf),
                              np.full(G, -1), np.zeros((0, len(c.Y))), screen=False, deadline=c.deadline)

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance) -> Evaluation:
        c = self.context
        m = len(boxes)
        g = boxes.group
        reach = np.linalg.norm(boxes.half_widths, axis=1)
        deltas = c.bound.translation(reach)
        level = np.minimum(incumbent, self.level)[g]
        inherited = np.full(m, -np.inf)
        parent_of = np.full(m, -1, np.int64)
        prices = np.zeros((0, len(c.Y)))
        if "root" in parent_state and m:
            has = boxes.parent >= 0
            rows = boxes.parent[has]
            shift = np.linalg.norm(boxes.centres[has] - parent_state["centre"][rows], axis=1)
            s = parent_state["root"][rows] - c.sqrt_k * shift
            inherited[has] = np.where(s > 0.0, s * s, 0.0)
            if "prices" in parent_state:
                # Inner children: their parent was solved at the same rotation.
                parent_of = boxes.parent
                prices = parent_state["prices"]
        result = evaluate_boxes(c.X, c.Y, c.k, self.rotations[g], boxes.centres, deltas, level, parent_of, prices,
                                inherited=inherited, fit_below=FIT_BELOW * float(np.min(incumbent, initial=np.inf)
                                                                                  if c.upper is None else c.upper),
                                deadline=c.deadline)
        timed = result.status == TIMED
        lower = np.where(timed, np.nan, result.lower)
        solved = np.flatnonzero((result.status == SOLVED) & (result.value < np.inf))
        if len(solved):
            order = solved[np.argsort(result.value[solved], kind="stable")]
            for b in order[::-1]:
                # The best per group is written last.
                if result.value[b] < self.best_energy[g[b]]:
                    self.best_energy[g[b]] = result.value[b]
                    self.best_rotation[g[b]] = result.rotation[b]
                    self.best_translation[g[b]] = result.translation[b]
                    self.best_matching[g[b]] = result.row_to_col[b]
        screened = int(np.count_nonzero(result.status == SCREENED))
        evaluated = m - screened - int(np.count_nonzero(timed))
        c.inner_evaluations += evaluated
        c.inner_screened += screened
        root = np.sqrt(np.maximum(result.centre_lower, 0.0)) * (1.0 - 4 * _U)
        state = {"root": root, "centre": boxes.centres.copy(), "prices": result.prices}
        return Evaluation(lower=lower, value=result.centre_value, state=state, evaluations=evaluated,
                          split=~(lower > level), screened=screened)


class RotationCubes:
    """Outer problem: rotation cubes (component 1 is the reflected copy ``R = -exp([r])``)."""

    dimension = 3
    groups = 1

    def __init__(self, context: _Context, *, inherit: bool = True):
        self.context = context
        self.inherit = inherit
        #: Leaves by id: ``(centres, half_widths, root, source rotation, floor)``.
        self._leaves: dict[int, tuple] = {}
        self._bytes = 0
        self._next = 0
        self._round_parents = None

    def roots(self) -> Boxes:
        return cube_roots(self.context.reflection)

    def admissible(self, boxes: Boxes) -> np.ndarray:
        return in_rotation_ball(boxes)

    def rotations(self, boxes: Boxes) -> np.ndarray:
        return cube_rotations(boxes)

    def _state(self, m: int) -> dict:
        c = self.context
        return {"rotation": np.zeros((m, 3, 3)), "translation": np.zeros((m, 3)),
                "row_to_col": np.full((m, len(c.X)), -1, np.int64), "inner": np.zeros((m, 3)),
                "bound": np.full(m, -np.inf), "leaves": np.full(m, -1, np.int64)}

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance) -> Evaluation:
        c = self.context
        m = len(boxes)
        rotations = self.rotations(boxes)
        ub, tol = float(incumbent[0]), float(tolerance[0])
        c.upper = ub
        h = boxes.half_widths[:, 0]
        delta = c.bound.with_incumbent(ub).rotation(cube_angle(h))
        # The cube's own (anisotropic) bound serves its lower bound only.  Used for the inner searches'
        # level and precision as well, it made the exact matches of the damaged collection 3.6x slower
        # (fewer cubes skipped, inner searches run to a finer level near the optimum; a real damaged
        # pair 1.28x faster): bench_partial_nested.py, results/partial_nested.txt.
        own = np.minimum(delta, c.anisotropic.deltas(boxes.centres, rotations, h)) if ANISOTROPIC else delta
        level = ub + delta - tol
        self._forget(parent_state)
        state = self._state(m)
        value = np.full(m, np.inf)
        lower = np.full(m, -np.inf)
        has = boxes.parent >= 0
        leaf_ids = np.full(m, -1, np.int64)
        if "leaves" in parent_state:
            leaf_ids[has] = parent_state["leaves"][boxes.parent[has]]
        inner_start = np.repeat(0.5 * (c.t_lower + c.t_upper)[None], m, axis=0)
        run = np.ones(m, dtype=bool)
        evaluations = 0
        if "inner" in parent_state and has.any():
            rows = np.flatnonzero(has)
            inner_start[rows] = parent_state["inner"][boxes.parent[rows]]
            probe = TranslationSearches(c, rotations[rows], level[rows]).solve_at(inner_start[rows])
            evaluations += len(rows)
            value[rows] = probe.value
            state["rotation"][rows] = probe.rotation
            state["translation"][rows] = probe.translation
            state["row_to_col"][rows] = probe.row_to_col
            skip = rows[probe.centre_value <= level[rows]]
            # Split whatever their inner search found: the parent's bound and leaves stand in.
            lower[skip] = parent_state["bound"][boxes.parent[skip]]
            state["inner"][skip] = inner_start[skip]
            state["leaves"][skip] = leaf_ids[skip]
            run[skip] = False
            c.skipped += len(skip)
            probe_value = np.full(m, np.inf)
            probe_value[rows] = probe.centre_value
        else:
            probe_value = np.full(m, np.inf)
        todo = np.flatnonzero(run)
        for s in range(0, len(todo), OUTER_CHUNK):
            rows = todo[s:s + OUTER_CHUNK]
            inner = TranslationSearches(c, rotations[rows], level[rows])
            warm = {}
            finite = np.isfinite(probe_value[rows])
            if finite.all():
                warm = {"incumbent": probe_value[rows],
                        "incumbent_state": {"root": np.sqrt(probe_value[rows]), "centre": inner_start[rows],
                                            "prices": np.zeros((len(rows), len(c.Y)))}}
            start = self._start(leaf_ids[rows], rotations[rows]) if self.inherit else None
            result = search(inner, rtol=0.0, atol=np.maximum(0.5 * tol, 0.25 * delta[rows]), stop_above=level[rows],
                            chunk=INNER_CHUNK, deadline=c.deadline, retain=np.inf if self.inherit else None,
                            start=start, **warm)
            evaluations += result.evaluations
            # F >= 0: a bound below zero says nothing more than zero does.
            lower[rows] = np.maximum(result.lower - own[rows], 0.0)
            state["bound"][rows] = lower[rows]
            if "centre" in result.best_state:
                state["inner"][rows] = result.best_state["centre"]
            else:
                state["inner"][rows] = inner_start[rows]
            if self.inherit:
                state["leaves"][rows] = self._keep(result.leaves, rotations[rows], h[rows], level[rows])
            better = inner.best_energy < value[rows]
            pick = rows[better]
            value[pick] = inner.best_energy[better]
            state["rotation"][pick] = inner.best_rotation[better]
            state["translation"][pick] = inner.best_translation[better]
            state["row_to_col"][pick] = inner.best_matching[better]
        state["bound"] = lower.copy()
        c.offer_poses(value, state["rotation"], state["translation"])
        return Evaluation(lower=lower, value=value, evaluations=evaluations, state=state)

    # -- inherited inner frontiers -------------------------------------------

    def _forget(self, parent_state) -> None:
        # A new round splits new parents: only their leaves can be inherited from now on.
        if parent_state is self._round_parents:
            return
        self._round_parents = parent_state
        for centres, *_ in drop_unneeded_leaves(self._leaves, parent_state):
            self._bytes -= centres.nbytes * 7 // 3

    def _keep(self, leaves: Leaves, rotations: np.ndarray, half_edge: np.ndarray, level: np.ndarray) -> np.ndarray:
        """Store each cube's leaves, dropping those no descendant can need (module docstring); their ids."""
        c = self.context
        G = len(rotations)
        if self._bytes > LEAF_MEMORY or "root" not in leaves.state:
            # (no box evaluated at all: a deadline passed first) the children start from the whole box
            return np.full(G, -1, np.int64)
        ids = np.arange(self._next, self._next + G, dtype=np.int64)
        self._next += G
        edges = np.searchsorted(leaves.boxes.group, np.arange(G + 1))
        reach = np.sqrt(3.0) * half_edge * c.sqrt_sk * (1.0 + 16 * _U)
        for g in range(G):
            rows = slice(edges[g], edges[g + 1])
            centres, half = leaves.boxes.centres[rows], leaves.boxes.half_widths[rows]
            root = leaves.state["root"][rows]
            far = root - reach[g]
            never = np.where(far > 0.0, far * far, 0.0) - c.bound.translation(np.linalg.norm(half, axis=1))
            drop = never > level[g]
            floor = float(min(leaves.floor[g], never[drop].min(initial=np.inf)))
            keep = ~drop
            self._leaves[int(ids[g])] = (centres[keep], half[keep], root[keep], rotations[g].copy(), floor)
            self._bytes += centres[keep].nbytes * 7 // 3
        return ids

    def _start(self, ids: np.ndarray, rotations: np.ndarray) -> Leaves | None:
        """The inner searches' start: each cube's parent's leaves, carried to this cube's centre."""
        if np.any(ids < 0) or any(int(i) not in self._leaves for i in ids):
            return None
        c = self.context
        parts = [self._leaves[int(i)] for i in ids]
        counts = np.array([len(p[0]) for p in parts], dtype=np.int64)
        group = np.repeat(np.arange(len(ids), dtype=np.int64), counts)
        centres = np.concatenate([p[0] for p in parts]).reshape(-1, 3)
        half = np.concatenate([p[1] for p in parts]).reshape(-1, 3)
        step = np.array([np.linalg.norm(rotations[g] - parts[g][3]) / np.sqrt(2.0) for g in range(len(ids))])
        step = step * (1.0 + 16 * _U) * c.sqrt_sk
        root = np.concatenate([p[2] for p in parts]) - step[group]
        floor = np.array([p[4] for p in parts])
        lower = np.where(root > 0.0, root * root, 0.0) - c.bound.translation(np.linalg.norm(half, axis=1))
        boxes = Boxes(centres, half, group, np.zeros(len(group), np.int64), np.zeros(len(group), np.int64),
                      np.full(len(group), -1, np.int64))
        return Leaves(boxes, lower, {"root": root, "centre": centres.copy()}, floor)

    def polish(self, values, state, group):
        """Alternate matching and fit from the round's best solution (:func:`refine_partial`)."""
        c = self.context
        if c.polish_iterations <= 0:
            return None
        local = refine_partial(c.X, c.Y, c.k, state["rotation"][0], state["translation"][0],
                               max_iterations=c.polish_iterations)
        polished = self._state(1)
        polished["rotation"][0] = local.rotation
        polished["translation"][0] = local.translation
        polished["row_to_col"][0] = local.row_to_col
        polished["inner"][0] = state["inner"][0]
        polished["bound"][0] = state["bound"][0]
        return np.array([local.energy]), polished, local.evaluations


def nested_search(X, Y, k: int, seed, *, rtol: float, atol: float, reflection: bool,
                  max_evaluations: int | None, deadline: float | None, polish_iterations: int = 20,
                  inherit: bool = True):
    """Run the nested search from the incumbent ``seed`` (a :class:`~morphoalign.registration.partial.seed.LocalPartial`).

    Returns the engine's :class:`~morphoalign.registration.search.SearchResult`
    (state ``rotation``, ``translation``, ``row_to_col`` of the best solution)
    and the shared context (counters).
    """
    context = _Context(X, Y, k, reflection=reflection, deadline=deadline, polish_iterations=polish_iterations)
    outer = RotationCubes(context, inherit=inherit)
    state = outer._state(1)
    state["rotation"][0] = seed.rotation
    state["translation"][0] = seed.translation
    state["row_to_col"][0] = seed.row_to_col
    result = search(outer, rtol=rtol, atol=atol, max_evaluations=max_evaluations, deadline=deadline,
                    chunk=OUTER_CHUNK, incumbent=seed.energy, incumbent_state=state)
    return result, context


def other_poses(context: _Context, energy: float, rotation: np.ndarray, translation: np.ndarray,
                iterations: int = 20, deadline: float | None = None):
    """The best poses the search met that differ from ``(rotation, translation)``, each refined to a local optimum.

    The cubes' solutions (:meth:`_Context.offer_poses`) are thinned to
    distinct poses (:func:`~morphoalign.registration.geometry.distinct_poses`),
    twice as many as kept, each refined by alternation
    (:func:`refine_partial`), and thinned again: a candidate that climbs back
    into the returned pose's basin drops out.  Returns ``(best, others)``:
    ``best`` is ``None``, or a refined solution below ``energy`` (a search
    stopped early can meet one), as ``LocalPartial``; ``others`` is a list of
    ``(energy, R, t, degrees)``; ``evaluations`` the assignment solves spent.
    Past ``deadline`` each refinement stops after its first matching.
    """
    c = context
    candidates = distinct_poses((energy, rotation, translation), c.poses, count=2 * ALTERNATIVES)
    refined = [refine_partial(c.X, c.Y, c.k, R, t, max_iterations=iterations, deadline=deadline)
               for _, R, t, _ in candidates]
    evaluations = sum(r.evaluations for r in refined)
    better = min(refined, key=lambda r: r.energy, default=None)
    best = None
    if better is not None and better.energy < energy:
        best = better
        refined.append(_Refined(energy, rotation, translation))
        energy, rotation, translation = better.energy, better.rotation, better.translation
    poses = [(r.energy, r.rotation, r.translation) for r in refined if r is not best]
    return best, distinct_poses((energy, rotation, translation), poses), evaluations


@dataclass
class _Refined:
    """A pose in the shape of :func:`refine_partial`'s result (energy and motion)."""

    energy: float
    rotation: np.ndarray
    translation: np.ndarray
