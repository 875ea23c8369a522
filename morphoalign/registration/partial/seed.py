"""First incumbents of the partial search: alternating matching and fit from principal-axis starts, and
translation votes over a rotation grid (robust to outlier clusters).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from itertools import permutations, product

import numpy as np
from numba import njit

from morphoalign.assignment.partial import (
    partial_assignment_nb,
)
from morphoalign.registration.bijective.local import principal_axes

#: Unit roundoff of float64.
from morphoalign.registration.partial.evaluate import _cost_matrix_nb
from morphoalign.registration.partial.fit import matched_fit_nb


@dataclass
class LocalPartial:
    """A local optimum of the partial energy: alternating matching and fit.

    Attributes
    ----------
    rotation, translation : ndarray
    row_to_col : ndarray of int64, shape (n_x,)
    energy : float
    evaluations : int
        ``k``-cardinality assignments solved.
    """

    rotation: np.ndarray
    translation: np.ndarray
    row_to_col: np.ndarray
    energy: float
    evaluations: int


def refine_partial(X, Y, k: int, rotation, translation, *, max_iterations: int = 100,
                   deadline: float | None = None) -> LocalPartial:
    """Alternate ``M <- argmin_M E(R, t, M)`` and ``(R, t) <- argmin E(., ., M)`` (determinant kept).

    Both steps never increase ``E``; the loop stops when a matching repeats,
    after ``max_iterations`` assignments or, after the first, once
    ``deadline`` (``time.perf_counter()``) has passed.  No certificate.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    determinant = 1 if np.linalg.det(R) > 0 else -1
    C = np.empty((len(X), len(Y)))
    seen: set[bytes] = set()
    best = LocalPartial(R, t, np.full(len(X), -1, np.int64), np.inf, 0)
    evaluations = 0
    for _ in range(max(int(max_iterations), 1)):
        if evaluations and _past(deadline):
            break
        _cost_matrix_nb(X, Y, np.ascontiguousarray(R), t, C)
        record = partial_assignment_nb(C, k, np.inf)
        evaluations += 1
        key = record.row_to_col.tobytes()
        R, t, energy = matched_fit_nb(X, Y, record.row_to_col, determinant)
        if energy < best.energy:
            best = LocalPartial(R, t, record.row_to_col, float(energy), 0)
        if key in seen:
            break
        seen.add(key)
    best.evaluations = evaluations
    return best


def _past(deadline: float | None) -> bool:
    """Whether a ``time.perf_counter()`` deadline (``None``: none) has passed."""
    return deadline is not None and time.perf_counter() > deadline


def _octahedral_rotations() -> np.ndarray:
    """The 24 rotations mapping the coordinate axes onto themselves (signed permutation matrices, det +1)."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[np.arange(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return np.array(out)


_OCTAHEDRAL = _octahedral_rotations()


def local_partial(X, Y, k: int, *, reflection: bool = True, deadline: float | None = None) -> LocalPartial:
    """Best of :func:`refine_partial` from 24 (48 with reflections) starts (translation 0 for centred clouds).

    Past ``deadline`` (``time.perf_counter()``) no further start is tried
    (the first always is).

    The starts map the principal axes of ``X`` onto those of ``Y`` in every
    order and orientation (``U_Y g U_X^T`` for the 24 rotations ``g`` of the
    octahedral group, times ``diag(1, 1, -1)`` for the reflected ones):
    with outliers the principal axes of the two clouds need not correspond.
    """
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    UX, UY = principal_axes(X), principal_axes(Y)
    mirrors = [np.eye(3), np.diag([1.0, 1.0, -1.0])] if reflection else [np.eye(3)]
    best = None
    evaluations = 0
    for mirror in mirrors:
        for g in _OCTAHEDRAL:
            R = UY @ g @ mirror @ UX.T
            if np.linalg.det(R) < 0 and not reflection:
                R = R @ np.diag([1.0, 1.0, -1.0])
            if best is not None and _past(deadline):
                break
            local = refine_partial(X, Y, k, R, np.zeros(3), deadline=deadline)
            evaluations += local.evaluations
            if best is None or local.energy < best.energy:
                best = local
    best.evaluations = evaluations
    return best


#: Rotation grids (cubes per axis of ``r``) whose centres start the translation votes of :func:`vote_partial`.
VOTE_GRIDS = (6, 8)


#: Points per cloud the votes use (a farthest-point subsample of larger clouds).
VOTE_POINTS = 100


#: Scored vote starts refined by alternation.
VOTE_REFINED = 32


@njit(cache=True, nogil=True)
def _translation_votes_nb(X, Y, R, h, origin, size, counts):
    """Mode of the translations ``y_j - R x_i`` over all pairs, on a grid of cell ``h``: ``(votes, t)``.

    ``counts`` (``size^3`` zeros) is the histogram; it is left zero.  A
    rotation near a partial match's puts that match's ``k`` pairs in one
    cell; ``t`` is the mean of the votes of the fullest cell.  ``O(n_x n_y)``.
    """
    nx, ny = X.shape[0], Y.shape[0]
    best, best_cell = 0, 0
    for sweep in range(2):
        t = np.zeros(3)
        votes = 0
        for i in range(nx):
            m0 = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2]
            m1 = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2]
            m2 = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2]
            for j in range(ny):
                v0, v1, v2 = Y[j, 0] - m0, Y[j, 1] - m1, Y[j, 2] - m2
                a = min(max(int((v0 - origin[0]) / h), 0), size - 1)
                b = min(max(int((v1 - origin[1]) / h), 0), size - 1)
                c = min(max(int((v2 - origin[2]) / h), 0), size - 1)
                cell = (a * size + b) * size + c
                if sweep == 0:
                    counts[cell] += 1
                    if counts[cell] > best:
                        best, best_cell = counts[cell], cell
                else:
                    counts[cell] = 0
                    if cell == best_cell:
                        t[0] += v0
                        t[1] += v1
                        t[2] += v2
                        votes += 1
        if sweep == 1:
            return best, t / max(votes, 1)
    return best, np.zeros(3)


#: Vote starts refined with every point when the votes used subsamples (the best after refining on them).
VOTE_FULL = 4


#: Rotation steps (radians) of the hill climb on the votes, coarse to fine.
VOTE_STEPS = (0.3, 0.15, 0.075, 0.04)


_AXES = np.concatenate([np.eye(3), -np.eye(3)])


def _climb_votes(X, Y, R, t, h, origin, size, counts):
    """Turn ``R`` by :data:`VOTE_STEPS` about the six signed axes while the fullest vote cell grows.

    A grid rotation is up to half a grid cell from the true one, which
    scatters the true pairs' votes over several cells; climbing gathers
    them again before the alternation, whose basin is narrow with many
    outliers.  Deterministic (first improving step taken).
    """
    from morphoalign.registration.bijective.qbnb import rotations_from_exponential

    votes, t = _translation_votes_nb(X, Y, R, h, origin, size, counts)
    for step in VOTE_STEPS:
        turns = rotations_from_exponential(step * _AXES)
        improved = True
        while improved:
            improved = False
            for turn in turns:
                trial = turn @ R
                v, u = _translation_votes_nb(X, Y, trial, h, origin, size, counts)
                if v > votes:
                    R, t, votes, improved = trial, u, v, True
                    break
    return R, t


def vote_partial(X, Y, k: int, *, reflection: bool = True, deadline: float | None = None) -> LocalPartial:
    """A start robust to outliers: translation votes over a rotation grid, scored and refined.

    For every rotation of :func:`~morphoalign.registration.bijective.qbnb.grid_rotations`
    (:data:`VOTE_GRIDS`, both components with ``reflection``) the
    translation is the mode of ``y_j - R x_i`` over all pairs (two cell
    sizes: the median nearest-neighbour spacing of ``Y`` and twice it),
    counted on subsamples of at most :data:`VOTE_POINTS` points.  Every
    motion is scored by ``F(R, t)`` on the subsamples; the
    :data:`VOTE_REFINED` best and the :data:`VOTE_REFINED` most voted are
    climbed to more votes (:func:`_climb_votes`) and refined with every
    point (:func:`refine_partial`); with subsamples, refined on them first
    and only the :data:`VOTE_FULL` best then with every point.  Unlike
    principal axes, the mode ignores points that have no partner: a
    rotation near the true one gathers the ``k`` matched pairs in one cell
    whatever the outliers do.  ``O(g n^2)`` for ``g`` rotations
    (``g = 416`` per component); deterministic.  Past ``deadline``
    (``time.perf_counter()``) no further refinement starts; one that
    finds no start returns energy ``inf``.
    """
    from scipy.spatial import cKDTree

    from morphoalign.registration.bijective.qbnb import grid_rotations
    from morphoalign.sampling import farthest_point_sampling

    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    Xv = X if len(X) <= VOTE_POINTS else np.ascontiguousarray(X[np.sort(farthest_point_sampling(X, VOTE_POINTS))])
    Yv = Y if len(Y) <= VOTE_POINTS else np.ascontiguousarray(Y[np.sort(farthest_point_sampling(Y, VOTE_POINTS))])
    spacing = float(np.median(cKDTree(Yv).query(Yv, k=2)[0][:, 1])) if len(Yv) > 1 else 0.0
    reach = float(np.max(np.linalg.norm(Xv, axis=1)))
    low, high = Yv.min(axis=0) - reach, Yv.max(axis=0) + reach
    # At most 128 cells per axis (duplicate or very unevenly spread points).
    spacing = max(spacing, float(np.max(high - low)) / 128.0)
    rotations = grid_rotations(VOTE_GRIDS, reflection=reflection)
    candidates = []
    if spacing > 0:
        for h in (spacing, 2.0 * spacing):
            size = int(np.max((high - low) / h)) + 1
            counts = np.zeros(size**3, dtype=np.int32)
            for index, R in enumerate(rotations):
                votes, t = _translation_votes_nb(Xv, Yv, R, h, low, size, counts)
                candidates.append((-votes, index, len(candidates), t))
    # Scored on the subsamples too, with the matches in proportion.
    k_votes = max(1, min(int(round(k * min(len(Xv), len(Yv)) / min(len(X), len(Y)))), len(Xv), len(Yv)))
    C = np.empty((len(Xv), len(Yv)))
    scored = []
    for votes, index, order, t in candidates:
        if scored and _past(deadline):
            break
        _cost_matrix_nb(Xv, Yv, rotations[index], t, C)
        scored.append((partial_assignment_nb(C, k_votes, np.inf).lower, votes, order))
    # The best by energy and the most voted (a cell of many votes may still
    # be a grid cell away from the true rotation), each climbed and refined.
    by_energy = sorted(scored, key=lambda c: (c[0], c[2]))[:VOTE_REFINED]
    by_votes = sorted(scored, key=lambda c: (c[1], c[2]))[:VOTE_REFINED]
    chosen = sorted({c[2] for c in by_energy + by_votes})
    evaluations = len(scored)
    best = None
    size = int(np.max((high - low) / spacing)) + 1
    counts = np.zeros(size**3, dtype=np.int32)
    subsampled = Xv is not X or Yv is not Y
    starts = []
    for order in chosen:
        if starts and _past(deadline):
            break
        _, index, _, t = candidates[order]
        R, t = _climb_votes(Xv, Yv, rotations[index], t, spacing, low, size, counts)
        if subsampled:
            # refined on the subsamples first; only the best few with every point
            local = refine_partial(Xv, Yv, k_votes, R, t, deadline=deadline)
            evaluations += local.evaluations
            starts.append((local.energy, order, local.rotation, local.translation))
        else:
            starts.append((0.0, order, R, t))
    starts.sort(key=lambda c: c[:2])
    for _, _, R, t in starts[:VOTE_FULL] if subsampled else starts:
        if best is not None and _past(deadline):
            break
        local = refine_partial(X, Y, k, R, t, deadline=deadline)
        evaluations += local.evaluations
        if best is None or local.energy < best.energy:
            best = local
    if best is None:
        best = LocalPartial(np.eye(3), np.zeros(3), np.full(len(X), -1, np.int64), np.inf, 0)
    best.evaluations = evaluations
    return best


def seed_partial(X, Y, k: int, *, reflection: bool = True, deadline: float | None = None) -> LocalPartial:
    """The search's first incumbent: the better of :func:`local_partial` and :func:`vote_partial`.

    Both stop starting refinements past ``deadline`` (``time.perf_counter()``).
    """
    axes = local_partial(X, Y, k, reflection=reflection, deadline=deadline)
    votes = vote_partial(X, Y, k, reflection=reflection, deadline=deadline)
    best = votes if votes.energy < axes.energy else axes
    best.evaluations = axes.evaluations + votes.evaluations
    return best
