r"""The closed-form rigid fit of a fixed partial matching, and the partial energy.

Decomposition for a fixed matching
----------------------------------
Let ``xbar``, ``ybar`` be the means of the matched ``x_i`` and ``y_j``, and
``x~_i = x_i - xbar``, ``y~_j = y_j - ybar``.  The cross terms vanish
(``sum_M x~_i = 0``), so

.. math:: E(R, t, M) = E_0(R, M) + k \| R \bar x + t - \bar y \|^2, \qquad
          E_0(R, M) = \sum_M \| R \tilde x_i - \tilde y_j \|^2 .

Hence ``t = ybar - R xbar`` is optimal for every ``R``, and ``R`` is the
Procrustes rotation of the centred matched subsets (:func:`fit_matched`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

#: Unit roundoff of float64.


#: Unit roundoff of float64.
_U = 2.0**-53


@dataclass
class MatchedFit:
    """Best rigid motion for a fixed partial matching.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Orthogonal, ``det == determinant``.
    translation : ndarray, shape (3,)
    energy : float
        ``sum_{(i,j)} ||R x_i + t - y_j||^2`` at the optimum (squared length units).
    determinant : int
    """

    rotation: np.ndarray
    translation: np.ndarray
    energy: float
    determinant: int


@njit(cache=True, nogil=True)
def matched_fit_nb(X, Y, row_to_col, determinant):
    """Jitted :func:`fit_matched`: ``(rotation, translation, energy)``.

    Closed form: ``t = ybar - R xbar`` and ``R = U diag(1, 1, d) V^T`` from
    the SVD ``K = sum_M y~_j x~_i^T = U diag(k) V^T``, ``d = determinant *
    sign(det(U V^T))`` (the minimum is ``sum ||x~||^2 + sum ||y~||^2 - 2 (k_1 +
    k_2 + d k_3)``; the returned energy is summed directly).  ``O(n_x)``.
    """
    nx = X.shape[0]
    xbar = np.zeros(3)
    ybar = np.zeros(3)
    k = 0
    for i in range(nx):
        j = row_to_col[i]
        if j >= 0:
            for a in range(3):
                xbar[a] += X[i, a]
                ybar[a] += Y[j, a]
            k += 1
    R = np.eye(3)
    if k == 0:
        if determinant < 0:
            R = -R
        return R, np.zeros(3), 0.0
    xbar /= k
    ybar /= k
    K = np.zeros((3, 3))
    for i in range(nx):
        j = row_to_col[i]
        if j >= 0:
            for a in range(3):
                for b in range(3):
                    K[a, b] += (Y[j, a] - ybar[a]) * (X[i, b] - xbar[b])
    U, s, Vt = np.linalg.svd(K)
    d = float(determinant)
    if np.linalg.det(U @ Vt) < 0:
        d = -d
    D = np.eye(3)
    D[2, 2] = d
    R = U @ D @ Vt
    t = ybar - R @ xbar
    # The energy summed directly: sx + sy - 2 (k_1 + k_2 + d k_3) loses all
    # precision near an exact match.
    energy = 0.0
    for i in range(nx):
        j = row_to_col[i]
        if j >= 0:
            for a in range(3):
                e = R[a, 0] * X[i, 0] + R[a, 1] * X[i, 1] + R[a, 2] * X[i, 2] + t[a] - Y[j, a]
                energy += e * e
    return R, t, energy


def _cloud(points, name):
    X = np.ascontiguousarray(points, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return X


def _matching(row_to_col, nx, ny):
    m = np.ascontiguousarray(row_to_col, dtype=np.int64)
    matched = m[m >= 0] if m.ndim == 1 else m
    if m.shape != (nx,) or np.any(m < -1) or np.any(matched >= ny) or len(np.unique(matched)) != len(matched):
        raise ValueError(f"row_to_col must map {nx} rows to distinct columns in [0, {ny}) or -1")
    return m


def fit_matched(X, Y, row_to_col, determinant: int = 1) -> MatchedFit:
    """Rigid motion minimising ``sum_{i matched} ||R x_i + t - y_{row_to_col[i]}||^2``.

    Parameters
    ----------
    X : array_like, shape (n_x, 3)
    Y : array_like, shape (n_y, 3)
    row_to_col : array_like of int, shape (n_x,)
        Partner of ``x_i`` in ``Y``, ``-1`` for unmatched points.
    determinant : {1, -1}
        Component of ``O(3)``.

    Returns
    -------
    MatchedFit
        See :func:`matched_fit_nb` for the closed form; ``O(n_x)``.
    """
    if determinant not in (1, -1):
        raise ValueError(f"determinant must be +1 or -1, got {determinant!r}")
    X = _cloud(X, "X")
    Y = _cloud(Y, "Y")
    m = _matching(row_to_col, len(X), len(Y))
    R, t, energy = matched_fit_nb(X, Y, m, determinant)
    return MatchedFit(rotation=R, translation=t, energy=float(energy), determinant=determinant)


def partial_energy(X, Y, rotation, translation, row_to_col) -> float:
    """``E(R, t, M) = sum_{i matched} ||R x_i + t - y_{row_to_col[i]}||^2`` (squared length units)."""
    X = _cloud(X, "X")
    Y = _cloud(Y, "Y")
    m = _matching(row_to_col, len(X), len(Y))
    rows = np.flatnonzero(m >= 0)
    diff = X[rows] @ np.asarray(rotation, dtype=np.float64).T + np.asarray(translation, dtype=np.float64) - Y[m[rows]]
    return float(np.sum(diff * diff))
