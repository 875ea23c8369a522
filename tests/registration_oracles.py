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
