"""Closed-form orthogonal Procrustes (Kabsch) with a prescribed determinant.

For corresponded point sets ``P`` and ``Q`` (rows ``p_i``, ``q_i``; ``n x d``, ``d`` = 2 or 3)
the rotation minimising ``sum_i ||R p_i - q_i||^2`` over ``{R : R^T R = I,
det R = s}`` (``s = +1`` rotations, ``s = -1`` reflections) maximises
``tr(R^T K)`` with ``K = Q^T P = sum_i q_i p_i^T``.  With the SVD
``K = U diag(k_1, ..., k_d) V^T`` (decreasing, non-negative) the optimum is

.. math:: R = U \\, \\mathrm{diag}(1, \\ldots, 1, \\epsilon) \\, V^T, \\qquad \\epsilon = s \\det(U V^T),

(von Neumann's trace inequality; the smallest singular direction absorbs the
sign) and the maximum is ``k_1 + ... + k_{d-1} + epsilon k_d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ProcrustesFit:
    """Best orthogonal map with a given determinant for fixed correspondences.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Orthogonal matrix with ``det == determinant`` taking ``p_i`` towards ``q_i``.
    energy : float
        ``sum_i ||R p_i - q_i||^2`` at that matrix (squared length units).
    determinant : int
        ``+1`` or ``-1``.
    """

    rotation: np.ndarray
    energy: float
    determinant: int


def procrustes_rotation(P: np.ndarray, Q: np.ndarray, determinant: int = 1) -> np.ndarray:
    """Orthogonal ``R`` with ``det R = determinant`` minimising ``sum_i ||R p_i - q_i||^2``.

    Parameters
    ----------
    P, Q : ndarray, shape (n, d)
        Corresponded points (row ``i`` of ``P`` matches row ``i`` of ``Q``);
        not re-centred here.
    determinant : {1, -1}
        Component of ``O(d)`` to search.

    Returns
    -------
    ndarray, shape (d, d)

    Notes
    -----
    ``O(n)`` for the d x d cross-covariance plus a constant-size SVD.
    """
    if determinant not in (1, -1):
        raise ValueError(f"determinant must be +1 or -1, got {determinant!r}")
    K = np.asarray(Q, dtype=np.float64).T @ np.asarray(P, dtype=np.float64)
    U, _, Vt = np.linalg.svd(K)
    signs = np.ones(K.shape[0])
    signs[-1] = determinant * (1.0 if np.linalg.det(U @ Vt) > 0 else -1.0)
    return (U * signs) @ Vt


def alignment_energy(P: np.ndarray, Q: np.ndarray, rotation: np.ndarray,
                     permutation: np.ndarray | None = None) -> float:
    """``E(R, pi) = sum_i ||R p_i - q_pi(i)||^2`` (squared length units).

    ``permutation=None`` means the identity correspondence.
    """
    Qm = Q if permutation is None else Q[np.asarray(permutation)]
    diff = P @ np.asarray(rotation).T - Qm
    return float(np.sum(diff * diff))


def procrustes_fit(P: np.ndarray, Q: np.ndarray, determinant: int = 1) -> ProcrustesFit:
    """:func:`procrustes_rotation` together with its energy."""
    R = procrustes_rotation(P, Q, determinant)
    return ProcrustesFit(rotation=R, energy=alignment_energy(P, Q, R), determinant=determinant)


def best_orthogonal_fit(P: np.ndarray, Q: np.ndarray, *, reflection: bool = True) -> ProcrustesFit:
    """The better of the ``det = +1`` and (if ``reflection``) ``det = -1`` fits.

    Ties go to the rotation (``det = +1``), so the result is deterministic.
    """
    best = procrustes_fit(P, Q, 1)
    if reflection:
        other = procrustes_fit(P, Q, -1)
        if other.energy < best.energy:
            best = other
    return best


@dataclass
class GeneralisedProcrustes:
    """Generalised Procrustes superimposition of specimens with a given correspondence.

    Attributes
    ----------
    rotations : ndarray, shape (N, d, d)
        Orthogonal ``R_i`` taking specimen ``i`` onto the consensus,
        ``x_consensus = R_i x_i`` (``det R_i = -1`` for a reflection).
    consensus : ndarray, shape (k, d)
        The mean shape, centred, at unit centroid size.
    energy : float
        ``sum_i ||X_i R_i^T - consensus||^2`` at the end (squared units of
        the clouds).
    iterations : int
        Sweeps done.
    """

    rotations: np.ndarray
    consensus: np.ndarray
    energy: float
    iterations: int


def generalised_procrustes(clouds, *, reflection: bool = True, start: int = 0, tolerance: float = 1e-12,
                           max_iterations: int = 100) -> GeneralisedProcrustes:
    """Rotate every specimen onto their common mean shape (GPA with the permutation fixed).

    For centred clouds ``X_i`` (``k x d``, row ``j`` the same landmark in
    every specimen) the rotation step of generalised Procrustes analysis
    (Gower 1975; geomorph's ``gpagen``) minimises

    .. math:: \\sum_i \\| X_i R_i^T - M \\|^2, \\qquad M = \\frac{1}{N} \\sum_i X_i R_i^T,

    over orthogonal ``R_i``.  It alternates the consensus ``M`` (rescaled to
    unit centroid size) and, for each specimen, the ordinary Procrustes fit
    onto it (:func:`best_orthogonal_fit`: both determinants when
    ``reflection``, so that a mirrored specimen is found as ``det R_i = -1``
    instead of being forced into the wrong handedness).  Each sweep does
    not increase the objective; it stops when the relative decrease is below
    ``tolerance``.  The consensus starts as specimen ``start``, so the
    result is deterministic and the frames need no further gauge than
    ``R_start^T``.  Scaling is left to the caller (the clouds are expected
    at unit centroid size).

    Parameters
    ----------
    clouds : sequence of ndarray, each (k, d)
        Centred clouds in one landmark order.
    reflection : bool
        Allow ``det R_i = -1``.
    start : int
        Index of the specimen whose shape starts the consensus.

    Returns
    -------
    GeneralisedProcrustes

    Notes
    -----
    ``O(N k d^2)`` per sweep; a handful of sweeps for real landmark data.
    """
    X = np.stack([np.asarray(c, dtype=np.float64) for c in clouds])
    rotations = np.stack([np.eye(X.shape[2])] * len(X))
    consensus = X[start].copy()
    previous = np.inf
    energy = np.inf
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        rotations = np.stack([best_orthogonal_fit(x, consensus, reflection=reflection).rotation for x in X])
        moved = X @ np.transpose(rotations, (0, 2, 1))
        mean = moved.mean(axis=0)
        size = float(np.linalg.norm(mean))
        energy = float(np.sum((moved - mean) ** 2))
        consensus = mean / size if size > 0 else mean
        if previous - energy <= tolerance * max(energy, 1e-300):
            break
        previous = energy
    return GeneralisedProcrustes(rotations=rotations, consensus=consensus, energy=energy, iterations=iterations)
