"""The local alignment of auto3dgm: principal-axis starts refined by alternating minimisation.

For centred clouds ``P`` and ``Q`` (``n x 3``) with principal axes
``U_P``, ``U_Q`` (eigenvectors of the scatter matrices ``P^T P``, ``Q^T Q``,
sorted by decreasing eigenvalue), the starts are the eight matrices

.. math:: R_s = U_Q \\, \\mathrm{diag}(s_1, s_2, s_3) \\, U_P^T, \\qquad s \\in \\{\\pm 1\\}^3,

four in each component of ``O(3)``.  Each start is refined by alternating

1. ``pi <- argmin_pi E(R, pi)`` (a linear assignment), and
2. ``R <- argmin_{R, det R = det R_s} E(R, pi)`` (closed-form Procrustes),

until a permutation repeats.  Both steps never increase ``E``, so the
energy sequence is non-increasing and the loop ends (finitely many
permutations).  The best refined start is returned; it is a local optimum
only, with no certificate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import product

import numpy as np

from morphoalign.registration.evaluate import max_inner_assignment
from morphoalign.registration.procrustes import procrustes_rotation


@dataclass
class LocalAlignment:
    """Result of :func:`align_local`.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Best orthogonal matrix found (takes ``P`` onto ``Q``).
    permutation : ndarray of int64, shape (n,)
        Assignment optimal for ``rotation``.
    energy : float
        ``E(rotation, permutation)``.
    evaluations : int
        Number of linear assignments solved over all starts.
    start_energies : list of float
        Final energy reached from each start, in the order of the starts.
    """

    rotation: np.ndarray
    permutation: np.ndarray
    energy: float
    evaluations: int
    start_energies: list[float] = field(default_factory=list)


def principal_axes(points: np.ndarray) -> np.ndarray:
    """Columns: unit principal axes of a centred cloud, by decreasing variance.

    Parameters
    ----------
    points : ndarray, shape (n, 3)

    Returns
    -------
    ndarray, shape (3, 3)
        Orthogonal matrix whose column ``k`` is the ``k``-th principal axis.
        Each axis is oriented so that its largest-magnitude component is
        positive, which makes the choice deterministic; the sign is immaterial
        to :func:`align_local`, which tries all sign patterns.
    """
    scatter = points.T @ points
    eigenvalues, vectors = np.linalg.eigh(scatter)
    vectors = vectors[:, ::-1].copy()
    for k in range(3):
        if vectors[np.argmax(np.abs(vectors[:, k])), k] < 0:
            vectors[:, k] = -vectors[:, k]
    return vectors


def principal_axis_starts(P: np.ndarray, Q: np.ndarray, *, reflection: bool = True) -> list[np.ndarray]:
    """The eight (four if ``reflection`` is false) sign-pattern starts ``U_Q diag(s) U_P^T``."""
    UP = principal_axes(P)
    UQ = principal_axes(Q)
    starts = []
    for signs in product((1.0, -1.0), repeat=3):
        R = UQ @ np.diag(signs) @ UP.T
        if reflection or np.linalg.det(R) > 0:
            starts.append(R)
    return starts


def refine(P: np.ndarray, Q: np.ndarray, rotation: np.ndarray, *, max_iterations: int = 1000):
    """Alternate assignment and Procrustes from ``rotation`` until a permutation repeats.

    The determinant of ``rotation`` is kept.  Returns a :class:`LocalAlignment`
    for this single start.  Each iteration costs one ``O(n^3)`` assignment.
    """
    determinant = 1 if np.linalg.det(rotation) > 0 else -1
    sum_sq = float(np.sum(P * P) + np.sum(Q * Q))
    R = rotation
    seen: set[bytes] = set()
    best_R, best_perm, best_energy = None, None, np.inf
    evaluations = 0
    for _ in range(max_iterations):
        match = max_inner_assignment(P @ R.T, Q)
        evaluations += 1
        energy = max(sum_sq - 2.0 * match.value, 0.0)
        if energy < best_energy:
            best_R, best_perm, best_energy = R, match.permutation, energy
        key = match.permutation.tobytes()
        if key in seen:
            break
        seen.add(key)
        R = procrustes_rotation(P, Q[match.permutation], determinant)
    return LocalAlignment(rotation=best_R, permutation=best_perm, energy=float(best_energy),
                          evaluations=evaluations, start_energies=[float(best_energy)])


def align_local(P: np.ndarray, Q: np.ndarray, *, reflection: bool = True) -> LocalAlignment:
    """auto3dgm's local alignment of two centred clouds of equal size.

    Parameters
    ----------
    P, Q : ndarray, shape (n, 3)
        Centred point clouds.
    reflection : bool
        Also try the four starts with ``det = -1`` (search all of ``O(3)``).

    Returns
    -------
    LocalAlignment
        Best of the refined starts (ties go to the earlier start).

    Notes
    -----
    Cost: (number of starts) x (iterations per start) assignments of
    ``O(n^3)`` each; typically a handful of iterations per start.
    """
    best = None
    energies = []
    evaluations = 0
    for start in principal_axis_starts(P, Q, reflection=reflection):
        result = refine(P, Q, start)
        evaluations += result.evaluations
        energies.append(result.energy)
        if best is None or result.energy < best.energy:
            best = result
    return LocalAlignment(rotation=best.rotation, permutation=best.permutation, energy=best.energy,
                          evaluations=evaluations, start_energies=energies)
