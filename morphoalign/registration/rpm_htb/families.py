"""The maps of RPM-HTB case one: 2D similarity and affine transforms linear in their parameters,
``T(x) = J(x) theta``, and the patterns of ``J_i^T J_i`` its reformulation needs
(:mod:`morphoalign.registration.rpm_htb.linear`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --------------------------------------------------------------------------------------------------
# Transformation families
# --------------------------------------------------------------------------------------------------


def _unit(n: int, pairs) -> np.ndarray:
    """Symmetric ``n x n`` pattern with ``value`` at ``(a, b)`` and ``(b, a)`` for each ``(a, b, value)``."""
    G = np.zeros((n, n))
    for a, b, value in pairs:
        G[a, b] = value
        G[b, a] = value
    return G


@dataclass(frozen=True)
class LinearFamily:
    """A 2D transformation family linear in its parameters, ``T(x) = J(x) theta``.

    Attributes
    ----------
    name : str
    parameters : tuple of str
        Names of the entries of ``theta``.
    constant : ndarray, shape (m, m)
        ``C_0``, the part of ``J(x)^T J(x)`` that does not depend on ``x``.
    patterns : ndarray, shape (K, m, m)
        ``G_k``: ``J(x)^T J(x) = C_0 + sum_k phi_k(x) G_k``.
    identity : ndarray, shape (m,)
        ``theta`` of the identity map.
    """

    name: str
    parameters: tuple[str, ...]
    constant: np.ndarray
    patterns: np.ndarray
    identity: np.ndarray

    @property
    def size(self) -> int:
        return len(self.parameters)

    def jacobians(self, X: np.ndarray) -> np.ndarray:
        """``J(x_i)`` for each row of ``X`` (``(n, 2)``), shape ``(n, 2, m)``."""
        x1, x2 = X[:, 0], X[:, 1]
        one, zero = np.ones_like(x1), np.zeros_like(x1)
        if self.name == "similarity":
            rows = [[x1, -x2, one, zero], [x2, x1, zero, one]]
        else:
            rows = [[x1, x2, zero, zero, one, zero], [zero, zero, x1, x2, zero, one]]
        return np.moveaxis(np.array(rows), -1, 0)

    def features(self, X: np.ndarray) -> np.ndarray:
        """``phi_k(x_i)``, shape ``(n, K)``."""
        x1, x2 = X[:, 0], X[:, 1]
        if self.name == "similarity":
            return np.column_stack([x1 * x1 + x2 * x2, x1, x2])
        return np.column_stack([x1 * x1, x1 * x2, x2 * x2, x1, x2])

    def linear_part(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, t)`` with ``T(x) = A x + t``; ``theta`` of shape ``(m,)``."""
        theta = np.asarray(theta, dtype=np.float64)
        if self.name == "similarity":
            a, b, t1, t2 = theta
            return np.array([[a, -b], [b, a]]), np.array([t1, t2])
        return theta[:4].reshape(2, 2).copy(), theta[4:6].copy()

    def apply(self, theta: np.ndarray, X: np.ndarray) -> np.ndarray:
        """``T(x_i)`` for each row of ``X``."""
        A, t = self.linear_part(theta)
        return X @ A.T + t


SIMILARITY = LinearFamily(
    name="similarity",
    parameters=("a", "b", "t1", "t2"),
    constant=_unit(4, [(2, 2, 1.0), (3, 3, 1.0)]),
    patterns=np.array([
        _unit(4, [(0, 0, 1.0), (1, 1, 1.0)]),                # |x|^2
        _unit(4, [(0, 2, 1.0), (1, 3, 1.0)]),                # x_1
        _unit(4, [(0, 3, 1.0), (1, 2, -1.0)]),               # x_2
    ]),
    identity=np.array([1.0, 0.0, 0.0, 0.0]),
)


AFFINE = LinearFamily(
    name="affine",
    parameters=("a11", "a12", "a21", "a22", "t1", "t2"),
    constant=_unit(6, [(4, 4, 1.0), (5, 5, 1.0)]),
    patterns=np.array([
        _unit(6, [(0, 0, 1.0), (2, 2, 1.0)]),                # x_1^2
        _unit(6, [(0, 1, 1.0), (2, 3, 1.0)]),                # x_1 x_2
        _unit(6, [(1, 1, 1.0), (3, 3, 1.0)]),                # x_2^2
        _unit(6, [(0, 4, 1.0), (2, 5, 1.0)]),                # x_1
        _unit(6, [(1, 4, 1.0), (3, 5, 1.0)]),                # x_2
    ]),
    identity=np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0]),
)


#: The transformation families, by the name the ``transform`` argument takes.
TRANSFORMS = {"similarity": SIMILARITY, "affine": AFFINE}


def trilinear_terms(family: LinearFamily) -> np.ndarray:
    """Rows ``(k, a, b, c)``: ``sum_k w_k theta^T G_k theta = sum c theta_a theta_b w_k`` (``a <= b``)."""
    rows = []
    for k, G in enumerate(family.patterns):
        for a in range(family.size):
            for b in range(a, family.size):
                c = G[a, a] if a == b else G[a, b] + G[b, a]
                if c != 0.0:
                    rows.append((k, a, b, c))
    return np.array(rows, dtype=np.float64).reshape(-1, 4)
