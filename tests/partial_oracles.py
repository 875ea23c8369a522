"""Independent oracle for the partial-overlap tests: every k-matching, each with closed-form Procrustes."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations, permutations

import numpy as np
from registration_oracles import energy_rounding_bound
from scipy.spatial.transform import Rotation

from morphoalign.assignment.partial import scipy_partial_assignment


@dataclass
class PartialOptimum:
    """Global minimum of ``sum_{(i,j) in M} ||R x_i + t - y_j||^2`` over ``k``-matchings and rigid motions."""

    energy: float
    row_to_col: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    determinant: int


def all_matchings(nx: int, ny: int, k: int) -> np.ndarray:
    """Every ``k``-matching as ``(rows, cols)`` index arrays, shape (count, 2, k)."""
    out = [(rows, cols) for rows in combinations(range(nx), k) for cols in permutations(range(ny), k)]
    return np.array(out, dtype=np.int64).reshape(len(out), 2, k)


def brute_force_partial(X: np.ndarray, Y: np.ndarray, k: int, *, reflection: bool = True) -> PartialOptimum:
    """Enumerate all ``k``-matchings (``n <= 6``); for each the best motion in closed form.

    For matched subsets with means ``xbar``, ``ybar`` the optimal translation
    is ``ybar - R xbar`` and the optimal orthogonal ``R`` of determinant ``s``
    reaches ``tr = k_1 + k_2 + s sign(det K) k_3`` for ``K = sum y~ x~^T``
    with singular values ``k_1 >= k_2 >= k_3`` (Kabsch); the energy is
    ``sum ||x~||^2 + sum ||y~||^2 - 2 tr``.
    """
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    M = all_matchings(len(X), len(Y), k)
    xs = X[M[:, 0]]  # (count, k, 3)
    ys = Y[M[:, 1]]
    xc = xs - xs.mean(axis=1, keepdims=True)
    yc = ys - ys.mean(axis=1, keepdims=True)
    K = np.einsum("mia,mib->mab", yc, xc)
    U, s, Vt = np.linalg.svd(K)
    sign = np.sign(np.linalg.det(U @ Vt))
    const = np.sum(xc * xc, axis=(1, 2)) + np.sum(yc * yc, axis=(1, 2))
    energies = [const - 2.0 * (s[:, 0] + s[:, 1] + sign * s[:, 2])]
    if reflection:
        energies.append(const - 2.0 * (s[:, 0] + s[:, 1] - sign * s[:, 2]))
    E = np.stack(energies)
    which, m = np.unravel_index(np.argmin(E), E.shape)
    determinant = 1 if which == 0 else -1
    d = determinant * sign[m]
    R = U[m] @ np.diag([1.0, 1.0, d]) @ Vt[m]
    t = ys[m].mean(axis=0) - R @ xs[m].mean(axis=0)
    row_to_col = np.full(len(X), -1, dtype=np.int64)
    row_to_col[M[m, 0]] = M[m, 1]
    return PartialOptimum(energy=max(float(E[which, m]), 0.0), row_to_col=row_to_col, rotation=R,
                          translation=t, determinant=determinant)


def centred(X: np.ndarray) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    return X - X.mean(axis=0)


def reports_its_energy(result, X: np.ndarray, Y: np.ndarray) -> bool:
    """A partial result's energy is that of its own motion and matching, to rounding.

    ``sum ||R x_i + t - y_M(i)||^2`` over the matched rows, recomputed in the
    caller's coordinates, within :func:`registration_oracles.energy_rounding_bound`.
    """
    matched = result.permutation >= 0
    diff = X[matched] @ np.asarray(result.rotation).T + result.translation - Y[result.permutation[matched]]
    direct = float(np.sum(diff * diff))
    return abs(result.energy - direct) <= energy_rounding_bound(direct, X[matched], Y[result.permutation[matched]])


def expm(r):
    """The rotation of exponential coordinates ``r``."""
    return Rotation.from_rotvec(r).as_matrix()


def F(X, Y, k, R, t):
    """min over k-matchings at a fixed motion, by scipy on the padded problem (independent of our kernel)."""
    C = (((X @ R.T + t)[:, None, :] - Y[None, :, :]) ** 2).sum(-1)
    return scipy_partial_assignment(C, k)[1]


def G(X, Y, matchings, R):
    """min over t and k-matchings at a fixed rotation, by enumeration, and the minimising translation."""
    xs = X[matchings[:, 0]] @ R.T
    ys = Y[matchings[:, 1]]
    d = (xs - xs.mean(axis=1, keepdims=True)) - (ys - ys.mean(axis=1, keepdims=True))
    energies = np.sum(d * d, axis=(1, 2))
    m = int(np.argmin(energies))
    return float(energies[m]), ys[m].mean(0) - xs[m].mean(0)


def shared_part_problem(rng, nx, ny, k):
    """A shared part under a random motion, plus unrelated points and noise (centred clouds)."""
    X = rng.normal(size=(nx, 3)) * [1.4, 1.0, 0.6]
    R, t = expm(rng.normal(size=3)), rng.normal(size=3)
    Y = rng.normal(size=(ny, 3))
    Y[:k] = X[:k] @ R.T + t + 0.1 * rng.normal(size=(k, 3))
    return centred(X), centred(Y[rng.permutation(ny)])
