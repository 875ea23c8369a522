"""Small array geometry shared by the registration solvers: embeddings, direct energies, angles and the
normalising scale."""

from __future__ import annotations

import math

import numpy as np


def embed_3d(X: np.ndarray) -> np.ndarray:
    """``(n, 3)`` C-contiguous float64 copy of a 2-D or 3-D cloud (2-D clouds in the plane ``z = 0``).

    The assignment kernels work on ``(n, 3)`` arrays; a planar embedding
    leaves every inner product, norm and energy unchanged.
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] not in (2, 3):
        raise ValueError(f"expected an (n, 2) or (n, 3) array, got shape {X.shape}")
    if X.shape[1] == 3:
        return np.ascontiguousarray(X)
    return np.ascontiguousarray(np.column_stack([X, np.zeros(len(X))]))


def embed_rotation(R: np.ndarray) -> np.ndarray:
    """``3 x 3`` matrix acting as the ``d x d`` matrix ``R`` on the first ``d`` coordinates (``z`` fixed)."""
    R = np.asarray(R, dtype=np.float64)
    out = np.eye(3)
    out[: R.shape[0], : R.shape[1]] = R
    return out


def matched_energy(P: np.ndarray, Q: np.ndarray, rotation: np.ndarray, permutation: np.ndarray) -> np.ndarray:
    """``E = sum_i ||R p_i - q_pi(i)||^2`` computed directly, for a batch of ``m`` solutions.

    Parameters
    ----------
    P, Q : ndarray, shape (n, d)
    rotation : ndarray, shape (m, d, d)
    permutation : ndarray of int, shape (m, n)

    Returns
    -------
    ndarray, shape (m,)
        Accurate to the rounding of ``E`` itself, also near zero (unlike
        ``||P||^2 + ||Q||^2 - 2 sum <R p, q>``).  ``O(m n d)``.
    """
    diff = np.einsum("mab,nb->mna", rotation, P) - Q[permutation]
    return np.einsum("mna,mna->m", diff, diff)


def rotation_angle(matrix: np.ndarray) -> float:
    """Geodesic angle in degrees of an orthogonal 3x3 (or 2x2) ``matrix`` from the identity.

    For a rotation by ``theta``, ``||M - I||_F = 2 sqrt(2) sin(theta / 2)``,
    so ``theta = 2 arcsin(||M - I||_F / (2 sqrt 2))``, in ``[0, 180]``: unlike
    ``arccos((tr M - 1) / 2)`` it keeps full precision near 0. 180 for a
    reflection (``det M < 0``), which no rotation reaches.
    """
    m = np.asarray(matrix, dtype=float)
    if np.linalg.det(m) < 0:
        return 180.0
    half = np.linalg.norm(m - np.eye(len(m))) / (2.0 * np.sqrt(2.0))
    return float(np.degrees(2.0 * np.arcsin(min(1.0, half))))


def angle_between(A: np.ndarray, B: np.ndarray) -> float:
    """Degrees between two orthogonal 3 x 3 matrices: :func:`rotation_angle` of ``A^T B``, or of the rotation
    ``-A^T B`` when their handedness differs (two poses of opposite handedness are then compared as shapes)."""
    M = np.asarray(A, dtype=np.float64).T @ np.asarray(B, dtype=np.float64)
    return rotation_angle(-M if np.linalg.det(M) < 0 else M)


def normalising_scale(Pc: np.ndarray, Qc: np.ndarray) -> float:
    """A power of two ``s`` near the RMS norm of the centred clouds (``0`` if every point is at the centroid).

    Dividing by a power of two is exact in floating point, so the solver
    works on clouds of norm ~1 whatever the input's units (no underflow
    near 1e-160, no overflow near 1e154) and every energy scales back by
    ``s^2`` exactly.

    Raises
    ------
    ValueError
        When the energies themselves (``~ n s^2``) would overflow float64.
    """
    largest = max(float(np.max(np.abs(Pc))), float(np.max(np.abs(Qc))))
    if largest == 0.0:
        return 0.0
    # Scale by the largest magnitude first so the squares cannot over- or underflow.
    unit = 2.0 ** math.frexp(largest)[1]
    rms = unit * math.sqrt((float(np.sum((Pc / unit) ** 2)) + float(np.sum((Qc / unit) ** 2))) / (2 * len(Pc)))
    scale = 2.0 ** math.frexp(rms)[1]
    if not math.isfinite(16.0 * len(Pc) * scale * scale):
        raise ValueError(f"P and Q: coordinates up to {largest:.3g} give energies beyond float64; rescale the clouds")
    return scale


#: Distinct poses a result lists besides its own (a fit's or a partial pair's ``alternatives``).
ALTERNATIVES = 3
#: Two poses are distinct when their rotations are more than this many degrees apart (or of opposite handedness).
DISTINCT_ANGLE = 15.0


def distinct_poses(best: tuple, poses: list, *, count: int = ALTERNATIVES,
                   angle: float = DISTINCT_ANGLE) -> list[tuple[float, np.ndarray, np.ndarray, float]]:
    """The lowest-energy ``poses`` more than ``angle`` degrees from ``best`` and from each other.

    ``best`` and each pose are ``(energy, R, t)``; poses are taken in order of
    energy (ties in the order given), and one is kept when its rotation is
    more than ``angle`` degrees (:func:`~morphoalign.registration.geometry.angle_between`, opposite handedness
    always counts as distinct) from the best's and from every pose already
    kept.  Returns at most ``count`` tuples ``(energy, R, t, degrees to best)``.
    """
    kept: list[tuple[float, np.ndarray, np.ndarray, float]] = []
    order = sorted(range(len(poses)), key=lambda i: (poses[i][0], i))
    for i in order:
        energy, R, t = poses[i]
        if len(kept) >= count:
            break
        apart = [angle_between(other, R) for other in [best[1]] + [k[1] for k in kept]]
        differs = [np.linalg.det(other) * np.linalg.det(R) < 0 for other in [best[1]] + [k[1] for k in kept]]
        if all(a > angle or d for a, d in zip(apart, differs)):
            kept.append((float(energy), R, t, apart[0]))
    return kept
