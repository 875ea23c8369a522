"""The local alignment of auto3dgm: principal-axis starts refined by alternating minimisation.

For centred clouds ``P`` and ``Q`` (``n x d``, ``d`` = 2 or 3) with
principal axes ``U_P``, ``U_Q`` (eigenvectors of the scatter matrices
``P^T P``, ``Q^T Q``, sorted by decreasing eigenvalue), the starts are the
``2^d`` matrices

.. math:: R_s = U_Q \\, \\mathrm{diag}(s_1, \\ldots, s_d) \\, U_P^T, \\qquad s \\in \\{\\pm 1\\}^d,

half of them in each component of ``O(d)`` (eight in 3-D, as in auto3dgm).  Each start is refined by alternating

1. ``pi <- argmin_pi E(R, pi)`` (a linear assignment), and
2. ``R <- argmin_{R, det R = det R_s} E(R, pi)`` (closed-form Procrustes),

until a permutation repeats.  Both steps never increase ``E``, so the
energy sequence is non-increasing and the loop ends (finitely many
permutations).  The best refined start is returned; it is a local optimum
only, with no certificate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from itertools import product

import numpy as np

from morphoalign.registration.bijective.evaluate import max_inner_assignment
from morphoalign.registration.geometry import embed_3d
from morphoalign.registration.procrustes import procrustes_rotation
from morphoalign.sampling import farthest_point_sampling

#: Points per cloud on which :func:`seed_alignment` refines the starts.
SEED_SUBSAMPLE = 200
#: Best subsample starts that :func:`seed_alignment` refines again at full size.
SEED_FULL_STARTS = 1


@dataclass
class LocalAlignment:
    """Result of :func:`align_local`.

    Attributes
    ----------
    rotation : ndarray, shape (d, d)
        Best orthogonal matrix found (takes ``P`` onto ``Q``).
    permutation : ndarray of int64, shape (n,)
        Assignment optimal for ``rotation``.
    energy : float
        ``E(rotation, permutation)``.
    evaluations : int
        Number of linear assignments solved over all starts.
    start_energies : list of float
        Final energy reached from each start, in the order of the starts.
    timed_out : bool
        True when the deadline stopped the refinement early.
    """

    rotation: np.ndarray
    permutation: np.ndarray
    energy: float
    evaluations: int
    start_energies: list[float] = field(default_factory=list)
    timed_out: bool = False


def principal_axes(points: np.ndarray) -> np.ndarray:
    """Columns: unit principal axes of a centred cloud, by decreasing variance.

    Parameters
    ----------
    points : ndarray, shape (n, d)

    Returns
    -------
    ndarray, shape (d, d)
        Orthogonal matrix whose column ``k`` is the ``k``-th principal axis.
        Each axis is oriented so that its largest-magnitude component is
        positive, which makes the choice deterministic; the sign is immaterial
        to :func:`align_local`, which tries all sign patterns.
    """
    scatter = points.T @ points
    eigenvalues, vectors = np.linalg.eigh(scatter)
    vectors = vectors[:, ::-1].copy()
    for k in range(vectors.shape[1]):
        if vectors[np.argmax(np.abs(vectors[:, k])), k] < 0:
            vectors[:, k] = -vectors[:, k]
    return vectors


def principal_axis_starts(P: np.ndarray, Q: np.ndarray, *, reflection: bool = True) -> list[np.ndarray]:
    """The ``2^d`` (half as many if ``reflection`` is false) sign-pattern starts ``U_Q diag(s) U_P^T``."""
    UP = principal_axes(P)
    UQ = principal_axes(Q)
    starts = []
    for signs in product((1.0, -1.0), repeat=P.shape[1]):
        R = UQ @ np.diag(signs) @ UP.T
        if reflection or np.linalg.det(R) > 0:
            starts.append(R)
    return starts


def refine(P: np.ndarray, Q: np.ndarray, rotation: np.ndarray, *, max_iterations: int = 1000,
           deadline: float | None = None):
    """Alternate assignment and Procrustes from ``rotation`` until a permutation repeats.

    The determinant of ``rotation`` is kept.  Returns a :class:`LocalAlignment`
    for this single start.  Each iteration costs one assignment (an auction:
    ``O(n^2)`` per scaling phase).  At the ``time.perf_counter()`` value
    ``deadline`` the loop stops after the current iteration (``timed_out``).
    """
    determinant = 1 if np.linalg.det(rotation) > 0 else -1
    sum_sq = float(np.sum(P * P) + np.sum(Q * Q))
    P3, Q3 = embed_3d(P), embed_3d(Q)
    d = P.shape[1]
    R = rotation
    seen: set[bytes] = set()
    best_R, best_perm, best_energy = None, None, np.inf
    evaluations = 0
    timed_out = False
    match = None
    for _ in range(max_iterations):
        R3 = np.eye(3)
        R3[:d, :d] = R
        # Each step moves R a little: the previous solve warm-starts the next.
        match = max_inner_assignment(P3 @ R3.T, Q3, warm=match)
        evaluations += 1
        energy = max(sum_sq - 2.0 * match.value, 0.0)
        if energy < best_energy:
            best_R, best_perm, best_energy = R, match.permutation, energy
        key = match.permutation.tobytes()
        if key in seen:
            break
        if deadline is not None and time.perf_counter() > deadline:
            timed_out = True
            break
        seen.add(key)
        R = procrustes_rotation(P, Q[match.permutation], determinant)
    return LocalAlignment(rotation=best_R, permutation=best_perm, energy=float(best_energy),
                          evaluations=evaluations, start_energies=[float(best_energy)], timed_out=timed_out)


def align_local(P: np.ndarray, Q: np.ndarray, *, reflection: bool = True,
                deadline: float | None = None) -> LocalAlignment:
    """auto3dgm's local alignment of two centred clouds of equal size.

    Parameters
    ----------
    P, Q : ndarray, shape (n, d)
        Centred point clouds, ``d`` = 2 or 3.
    reflection : bool
        Also try the starts with ``det = -1`` (search all of ``O(d)``).
    deadline : float, optional
        ``time.perf_counter()`` value after which no further iteration or
        start is begun (the best so far is returned, ``timed_out``).

    Returns
    -------
    LocalAlignment
        Best of the refined starts (ties go to the earlier start).

    Notes
    -----
    Cost: (number of starts) x (iterations per start) assignments
    (auctions, ``O(n^2)`` per scaling phase); typically a handful of
    iterations per start.
    """
    best = None
    energies = []
    evaluations = 0
    timed_out = False
    for start in principal_axis_starts(P, Q, reflection=reflection):
        if best is not None and deadline is not None and time.perf_counter() > deadline:
            timed_out = True
            break
        result = refine(P, Q, start, deadline=deadline)
        evaluations += result.evaluations
        energies.append(result.energy)
        timed_out |= result.timed_out
        if best is None or result.energy < best.energy:
            best = result
    return LocalAlignment(rotation=best.rotation, permutation=best.permutation, energy=best.energy,
                          evaluations=evaluations, start_energies=energies, timed_out=timed_out)


def seed_alignment(P: np.ndarray, Q: np.ndarray, *, reflection: bool = True, deadline: float | None = None,
                   subsample: int | None = SEED_SUBSAMPLE, full_starts: int = SEED_FULL_STARTS) -> LocalAlignment:
    """A cheap local alignment to seed the certified search: the starts refined on subsamples.

    The principal-axis starts of :func:`align_local` are refined by
    :func:`refine` on farthest-point subsamples of ``subsample`` points of
    each cloud (the starts themselves come from the full clouds), and only
    the ``full_starts`` best of them (by subsample energy) are refined again
    on all ``n`` points.  The result is a local optimum of the full problem
    like :func:`align_local`'s, though not necessarily the same one; the
    search only takes it as its first incumbent (whose energy it recomputes
    exactly), so the certified optimum does not depend on it.

    Parameters
    ----------
    P, Q : ndarray, shape (n, d)
        Centred point clouds, ``d`` = 2 or 3.
    reflection : bool
        Also try the starts with ``det = -1``.
    deadline : float, optional
        As in :func:`align_local`.
    subsample : int or None
        Points per subsample; ``None`` or ``>= n``: this is :func:`align_local`.
    full_starts : int
        Subsample results refined at full size (at least 1).

    Returns
    -------
    LocalAlignment
        ``energy`` and ``permutation`` are those of the full problem;
        ``evaluations`` counts the assignments at both sizes, and
        ``start_energies`` the subsample energies of the starts.

    Notes
    -----
    Cost: ``2^d`` refinements at ``O(subsample^2)`` per assignment phase,
    an ``O(n subsample)`` farthest-point sample of each cloud, plus
    ``full_starts`` refinements at ``O(n^2)``, which start close to their
    local optimum (a few warm-started iterations).  At ``n = 1,000`` this
    is about 15x cheaper than :func:`align_local` on the molars
    (``benchmarks/results/seed.txt``).
    """
    n = len(P)
    if subsample is None or subsample >= n:
        return align_local(P, Q, reflection=reflection, deadline=deadline)
    if full_starts < 1:
        raise ValueError(f"full_starts must be at least 1, got {full_starts}")
    # FPS on each cloud separately: the subsamples cover both shapes evenly
    # whatever the order of the rows.
    Ps = P[farthest_point_sampling(embed_3d(P), subsample)]
    Qs = Q[farthest_point_sampling(embed_3d(Q), subsample)]
    coarse = [refine(Ps, Qs, start, deadline=deadline) for start in principal_axis_starts(P, Q, reflection=reflection)]
    evaluations = sum(result.evaluations for result in coarse)
    timed_out = any(result.timed_out for result in coarse)
    energies = [result.energy for result in coarse]
    best = None
    # Stable order: ties go to the earlier start, as in align_local.
    for index in np.argsort(energies, kind="stable")[:full_starts]:
        if best is not None and deadline is not None and time.perf_counter() > deadline:
            timed_out = True
            break
        result = refine(P, Q, coarse[index].rotation, deadline=deadline)
        evaluations += result.evaluations
        timed_out |= result.timed_out
        if best is None or result.energy < best.energy:
            best = result
    return LocalAlignment(rotation=best.rotation, permutation=best.permutation, energy=best.energy,
                          evaluations=evaluations, start_energies=energies, timed_out=timed_out)
