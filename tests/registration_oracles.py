"""Independent oracles for the registration tests: brute force over permutations, test clouds."""

from __future__ import annotations

from itertools import permutations

import numpy as np


def brute_force_minimum(P: np.ndarray, Q: np.ndarray, *, reflection: bool = True) -> float:
    """``min_{R, pi} sum_i ||R p_i - q_pi(i)||^2`` by enumerating all ``n!`` permutations.

    For each permutation the optimal orthogonal map has the closed form of the
    SVD ``K = sum_i q_pi(i) p_i^T = U diag(k) V^T`` (``d x d``, ``d`` = 2 or
    3): the best rotation reaches ``tr(R^T K) = k_1 + ... + k_(d-1) +
    sign(det K) k_d`` and the best reflection ``... - sign(det K) k_d``
    (Kabsch with either determinant).
    """
    n = len(P)
    perms = np.array(list(permutations(range(n))))
    K = np.einsum("mia,ib->mab", Q[perms], P)
    k = np.linalg.svd(K, compute_uv=False)
    sign = np.sign(np.linalg.det(K))
    sign[sign == 0] = 1.0
    head = np.sum(k[:, :-1], axis=1)
    trace = head + sign * k[:, -1]
    if reflection:
        trace = np.maximum(trace, head - sign * k[:, -1])
    const = float(np.sum(P * P) + np.sum(Q * Q))
    return float(max(const - 2.0 * trace.max(), 0.0))


def brute_force_optimum(P: np.ndarray, Q: np.ndarray) -> tuple[float, np.ndarray, int]:
    """``(energy, permutation, determinant)`` of a global optimum over ``O(3)`` (all ``n!``)."""
    n = len(P)
    perms = np.array(list(permutations(range(n))))
    K = np.einsum("mia,ib->mab", Q[perms], P)
    k = np.linalg.svd(K, compute_uv=False)
    sign = np.sign(np.linalg.det(K))
    sign[sign == 0] = 1.0
    traces = np.stack([k[:, 0] + k[:, 1] + sign * k[:, 2], k[:, 0] + k[:, 1] - sign * k[:, 2]])
    which, m = np.unravel_index(np.argmax(traces), traces.shape)
    const = float(np.sum(P * P) + np.sum(Q * Q))
    return max(const - 2.0 * float(traces[which, m]), 0.0), perms[m], (1 if which == 0 else -1)


def normalised(X: np.ndarray) -> np.ndarray:
    """Centred, unit Frobenius norm copy."""
    X = np.asarray(X, dtype=np.float64) - np.mean(X, axis=0)
    return X / np.linalg.norm(X)


def random_rotation(rng: np.random.Generator, d: int = 3) -> np.ndarray:
    """Haar-random rotation of ``R^d`` (QR of a Gaussian matrix, signs fixed)."""
    A = rng.normal(size=(d, d))
    U, R = np.linalg.qr(A)
    U = U * np.sign(np.diag(R))
    if np.linalg.det(U) < 0:
        U[:, 0] = -U[:, 0]
    return U


def symmetric_configurations() -> dict[str, np.ndarray]:
    """Point sets with many optimal alignments (regular polytopes, planar polygons)."""
    t = (1.0 + np.sqrt(5.0)) / 2.0
    angles5 = 2 * np.pi * np.arange(5) / 5
    angles6 = 2 * np.pi * np.arange(6) / 6
    prism = np.r_[np.c_[np.cos(angles6[::2]), np.sin(angles6[::2]), np.full(3, 0.7)],
                  np.c_[np.cos(angles6[::2]), np.sin(angles6[::2]), np.full(3, -0.7)]]
    return {
        "tetrahedron": normalised(np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)),
        "octahedron": normalised(np.r_[np.eye(3), -np.eye(3)]),
        "pentagon": normalised(np.c_[np.cos(angles5), np.sin(angles5), np.zeros(5)]),
        "hexagon": normalised(np.c_[np.cos(angles6), np.sin(angles6), np.zeros(6)]),
        "prism": normalised(prism),
        "icosahedron_part": normalised(np.array([[0, 1, t], [0, -1, t], [0, 1, -t], [0, -1, -t],
                                                 [1, t, 0], [-1, t, 0], [1, -t, 0]], float)),
    }


#: Machine epsilon of float64 (twice the unit roundoff ``u``).
EPS = float(np.finfo(np.float64).eps)


def energy_rounding_bound(energy: float, P: np.ndarray, Q: np.ndarray, linear_norm: float = 1.0) -> float:
    """Largest ``|E_1 - E_2|`` rounding allows between two float64 evaluations of one energy.

    ``E = sum_i ||r_i||^2`` with ``r_i = A p_i + t - q_i`` (``n`` residuals in
    ``R^d``), evaluated once by a solver (centred, normalised, scaled back)
    and once directly; the two differ in summation order, in the SIMD width
    of the CPU and in how ``t`` is formed, so no relative tolerance on ``E``
    holds when ``E`` is far below the size of the points.  What rounding
    does allow:

    * each residual is ``A (p_i - c_p) - (q_i - c_q)`` or ``A p_i + t - q_i``
      with ``t = c_q - A c_p``, a handful (at most ``k = 2 d + 4``) of
      products and sums per coordinate, so the computed ``r_i + delta_i``
      has ``||delta_i|| <= gamma_k m_i`` with ``gamma_k <= k eps`` and ``m_i
      = ||A|| (||p_i|| + ||c_p||) + ||q_i|| + ||c_q||`` (the centroids count
      because ``t`` or the centring carries them); the scaling by the
      normalising factor and back adds relative ``eps`` each, absorbed by
      taking ``k = 2 d + 6``;
    * then ``| ||r_i + delta_i||^2 - ||r_i||^2 | <= 2 ||r_i|| ||delta_i|| +
      ||delta_i||^2``, and by Cauchy-Schwarz the sum over ``i`` is at most
      ``2 sqrt(E D) + D`` with ``D = sum_i ||delta_i||^2 <= (k eps)^2 sum_i
      m_i^2``;
    * summing ``n d`` non-negative squares adds at most ``gamma_(n d) E <=
      n d eps E`` (a little more than ``E`` itself, hence the factor 2 on it).

    Each evaluation is within this of the exact ``E``, the two within twice
    it.  For ``E`` near zero this is ``O(eps sqrt(E) ||P||)``, still far
    below ``eps ||P||^2``, the error of ``||P||^2 + ||Q||^2 - 2 tr(...)``,
    so it still catches an energy computed with cancellation.

    Parameters
    ----------
    energy : float
        Either evaluation (the bound is symmetric up to ``O(eps^2)``).
    P, Q : ndarray, shape (n, d)
        The moved points and the points they are matched to (passing more
        points, e.g. the whole clouds, only loosens the bound).
    linear_norm : float
        ``||A||_2``, 1 for an orthogonal map.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    n, d = P.shape
    k = 2 * d + 6
    m = (linear_norm * (np.linalg.norm(P, axis=1) + np.linalg.norm(P.mean(axis=0)))
         + np.linalg.norm(Q, axis=1) + np.linalg.norm(Q.mean(axis=0)))
    D = (k * EPS) ** 2 * float(np.sum(m * m))
    one = 2.0 * np.sqrt(abs(energy) * D) + D + 2.0 * n * d * EPS * abs(energy)
    return 2.0 * one


def inner_product_rounding_bound(X: np.ndarray, Y: np.ndarray) -> float:
    """Largest ``|S_1 - S_2|`` between two float64 evaluations of ``S = sum_i <x_i, y_pi(i)>``, any ``pi``.

    ``S`` sums ``n d`` products; summed in any order (any tree, with or
    without fused multiply-adds) the result is within ``gamma_(n d) sum
    |x_ia y_pi(i)a| <= n d eps n max ||x_i|| max ||y_j||`` of the exact sum
    (Higham, *Accuracy and Stability*, 4.2), so two evaluations (a kernel's
    and numpy's) are within twice that of each other, for every permutation.
    """
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    n, d = X.shape
    if n == 0:
        return 0.0
    largest = float(np.max(np.linalg.norm(X, axis=1)) * np.max(np.linalg.norm(Y, axis=1)))
    return 2.0 * n * d * EPS * n * largest


def distance_rounding_bound(distance, power: int = 1):
    """Largest difference rounding allows between two float64 evaluations of a distance in ``R^3``.

    ``d = ||y - m||`` as ``sqrt`` of a sum of three squared differences, in
    any order (a k-d tree, ``cKDTree``, numpy): the differences round by
    ``eps / 2`` relative each, their squares double that and add ``eps / 2``,
    two additions add ``eps / 2`` each and the square root halves the
    relative error and adds ``eps / 2``: each evaluation is within ``2 eps
    d`` of the exact value, so two are within ``4 eps d``.  For ``d^2``
    (``power=2``, squared again or never rooted) double it: ``8 eps d^2``.
    Elementwise on arrays.
    """
    return 4.0 * power * EPS * np.asarray(distance, dtype=np.float64)


def map_rounding_bound(points, centroid, translation, scale: float = 1.0) -> float:
    """Largest coordinate difference rounding allows between two float64 evaluations of ``R (x - c) / s + u``.

    ``R`` orthogonal (``|R_ab| <= 1``) in ``R^d``, evaluated as written or as
    one homogeneous matrix ``[R / s, u - R c / s]`` applied to ``[x; 1]``
    (its last column itself rounded): each coordinate is a sum of at most
    ``2 d + 2`` terms, each at most ``M = d (max|x| + max|c|) / s + max|u|``,
    so each evaluation is within ``(2 d + 2) eps M`` of the exact value and
    the matrix's column adds as much again: two evaluations are within
    ``4 (2 d + 2) eps M`` of each other.
    """
    points = np.asarray(points, dtype=np.float64)
    d = points.shape[1]
    size = d * (float(np.max(np.abs(points))) + float(np.max(np.abs(centroid)))) / scale \
        + float(np.max(np.abs(translation)))
    return 4.0 * (2 * d + 2) * EPS * size
