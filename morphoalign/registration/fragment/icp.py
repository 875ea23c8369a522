r"""Trimmed ICP on a model's closest-point index: one start exactly, or many starts at once in compiled code.

Both keep the start's handedness and never raise the trimmed energy (the
sum of the ``k`` smallest squared closest-point distances): the matching
step picks the ``k`` best-fitting points and their exact closest model
points, the Procrustes step fits those pairs.  :func:`icp` polishes one
pose with every fragment point; :func:`coarse_icp` runs short ICP from
hundreds of starts (a fit's seed) in one kernel, each closest point by the
k-d tree seeded with the distance grid's candidate.
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit

from morphoalign.registration.fragment.closest import ModelIndex, exact_distances, nearest_nb
from morphoalign.registration.procrustes import procrustes_rotation

#: ICP stops when an iteration lowers the energy by less than this fraction.
ICP_RTOL = 1e-10
#: Largest number of ICP iterations per start.
ICP_ITERATIONS = 100
#: Iterations per start of :func:`coarse_icp` (a seed's short runs).
SEED_ITERATIONS = 30
_STACK = 128



def trimmed_energy(index: ModelIndex, points: np.ndarray, inliers: int):
    """``(energy, inlier rows, closest model rows)`` of already transformed ``points``, exactly."""
    d2, which = exact_distances(index, points)
    order = np.argsort(d2, kind="stable")[:inliers]
    return float(np.sum(d2[order])), np.sort(order), which


def icp(P: np.ndarray, index: ModelIndex, rotation: np.ndarray, translation: np.ndarray, inliers: int,
        *, max_iterations: int = ICP_ITERATIONS,
        deadline: float | None = None) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Trimmed ICP from ``(rotation, translation)`` with exact closest points.

    Alternates the closest points of the ``k`` best-fitting fragment points and
    the Procrustes fit (keeping ``det(rotation)``) of those pairs; neither step
    raises the trimmed energy.  No iteration starts after ``deadline`` (a
    ``time.perf_counter()`` value); the energy of the start is always
    evaluated.  Returns ``(R, t, energy, iterations)``.
    """
    determinant = 1 if np.linalg.det(rotation) > 0 else -1
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    energy, rows, which = trimmed_energy(index, P @ R.T + t, inliers)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        if deadline is not None and time.perf_counter() > deadline:
            iterations -= 1
            break
        A = P[rows]
        B = index.points[which[rows]]
        ca, cb = A.mean(axis=0), B.mean(axis=0)
        R_new = procrustes_rotation(A - ca, B - cb, determinant)
        t_new = cb - R_new @ ca
        e_new, rows_new, which_new = trimmed_energy(index, P @ R_new.T + t_new, inliers)
        if e_new > energy or energy - e_new <= ICP_RTOL * max(energy, 1e-300):
            if e_new < energy:
                R, t, energy = R_new, t_new, e_new
            break
        R, t, energy, rows, which = R_new, t_new, e_new, rows_new, which_new
    return R, t, float(energy), iterations


@njit(cache=True, nogil=True)
def _procrustes(A, B, rows, count, determinant):
    """Orthogonal ``R`` (``det R = determinant``) and ``t`` minimising ``sum ||R a + t - b||^2`` over ``rows``."""
    ca = np.zeros(3)
    cb = np.zeros(3)
    for r in range(count):
        i = rows[r]
        for d in range(3):
            ca[d] += A[i, d]
            cb[d] += B[i, d]
    ca /= count
    cb /= count
    K = np.zeros((3, 3))
    for r in range(count):
        i = rows[r]
        for a in range(3):
            for b in range(3):
                K[a, b] += (B[i, a] - cb[a]) * (A[i, b] - ca[b])
    U, _, Vt = np.linalg.svd(K)
    R = U @ Vt
    if np.linalg.det(R) * determinant < 0:
        for a in range(3):
            U[a, 2] = -U[a, 2]
        R = U @ Vt
    return R, cb - R @ ca


@njit(cache=True, nogil=True)
def _icp_kernel(P, inliers, rotations, translations, iterations, model, use_grid, exact, origin, spacing, nearest,
                tree_points, tree_index, start, end, left, right, box, out_R, out_t, out_energy):
    """Trimmed ICP (exact closest points) from every ``(rotations[s], translations[s])``; best pose of each run."""
    n = P.shape[0]
    size = nearest.shape[0]
    inv = 1.0 / spacing
    Y = np.empty((n, 3))
    matched = np.empty((n, 3))
    d2 = np.empty(n)
    stack_node = np.empty(_STACK, dtype=np.int64)
    stack_bound = np.empty(_STACK)
    for s in range(rotations.shape[0]):
        R = rotations[s].copy()
        t = translations[s].copy()
        determinant = 1.0 if np.linalg.det(R) > 0 else -1.0
        best = np.inf
        for it in range(iterations + 1):
            for i in range(n):
                for d in range(3):
                    Y[i, d] = R[d, 0] * P[i, 0] + R[d, 1] * P[i, 1] + R[d, 2] * P[i, 2] + t[d]
                seed_index = -1
                seed2 = np.inf
                if use_grid:
                    a = min(max(int(np.floor((Y[i, 0] - origin[0]) * inv + 0.5)), 0), size - 1)
                    b = min(max(int(np.floor((Y[i, 1] - origin[1]) * inv + 0.5)), 0), size - 1)
                    c = min(max(int(np.floor((Y[i, 2] - origin[2]) * inv + 0.5)), 0), size - 1)
                    seed_index = nearest[a, b, c]
                    e0 = Y[i, 0] - model[seed_index, 0]
                    e1 = Y[i, 1] - model[seed_index, 1]
                    e2 = Y[i, 2] - model[seed_index, 2]
                    seed2 = e0 * e0 + e1 * e1 + e2 * e2
                if use_grid and not exact:
                    dd, j = seed2, seed_index
                else:
                    dd, j = nearest_nb(tree_points, tree_index, start, end, left, right, box,
                                       Y[i, 0], Y[i, 1], Y[i, 2], seed2, seed_index, stack_node, stack_bound)
                d2[i] = dd
                for d in range(3):
                    matched[i, d] = model[j, d]
            order = np.argsort(d2)
            energy = 0.0
            for r in range(inliers):
                energy += d2[order[r]]
            # Exact closest points make each step non-increasing; stop once it stalls.
            if energy >= best * (1.0 - 1e-10):
                break
            best = energy
            out_R[s] = R
            out_t[s] = t
            out_energy[s] = energy
            if it == iterations:
                break
            R, t = _procrustes(P, matched, order, inliers, determinant)
    return 0


def coarse_icp(points: np.ndarray, index: ModelIndex, inliers: int, rotations: np.ndarray,
               translations: np.ndarray, iterations: int = SEED_ITERATIONS, exact: bool = True):
    """Trimmed ICP from many starts at once: ``(R, t, energy)`` arrays of shapes ``(S, 3, 3)``, ``(S, 3)``, ``(S,)``.

    ``points`` (``s x 3``) are moved as ``R p + t``; each start keeps its
    handedness.  ``energy`` sums the ``inliers`` smallest squared exact
    distances at the returned pose.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    rotations = np.ascontiguousarray(rotations, dtype=np.float64)
    translations = np.ascontiguousarray(translations, dtype=np.float64)
    S = len(rotations)
    out_R = np.empty((S, 3, 3))
    out_t = np.empty((S, 3))
    out_energy = np.empty(S)
    grid = index.grid
    if grid is None:
        origin, spacing, nearest = np.zeros(3), 1.0, np.zeros((1, 1, 1), np.int32)
    else:
        origin, spacing, _, nearest = grid.arrays
    _icp_kernel(points, int(inliers), rotations, translations, int(iterations), index.points, grid is not None, exact,
                origin, float(spacing), nearest, *index.tree.arrays, out_R, out_t, out_energy)
    return out_R, out_t, out_energy
