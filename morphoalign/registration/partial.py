r"""Certified rigid alignment of partially overlapping clouds by quasi branch and bound.

Problem
-------
For clouds ``X`` (``n_x x 3``) and ``Y`` (``n_y x 3``) and a number of matches
``k <= min(n_x, n_y)``, minimise

.. math:: E(R, t, M) = \sum_{(i, j) \in M} \| R x_i + t - y_j \|^2

over orthogonal ``R`` (``SO(3)``, or ``O(3)`` with reflections), translations
``t`` and partial matchings ``M`` (``k`` pairs, every point used at most
once).  With ``k = n_x = n_y`` it is the rigid-bijective problem of
:mod:`morphoalign.registration.qbnb`.  Both clouds are centred on their own
means here (``sum_i x_i = 0``, ``sum_j y_j = 0``); the caller's translation
is recovered from the centroids.

Quasi-optimisability (Dym & Kovalsky 2019, Definition 1).  For fixed
``(R, t)`` the best ``M`` is a ``k``-cardinality assignment on the costs
``C_ij = ||R x_i + t - y_j||^2`` (:mod:`morphoalign.partial_assignment`), and
for fixed ``M`` the energy is a smooth least-squares function of
``(r, t)`` (``R = exp([r])``): the search runs over ``x = (r, t)`` in a box
and ``F(r, t) = min_M E(R_r, t, M)`` is evaluated at box centres.

Decomposition for a fixed matching
----------------------------------
Let ``xbar``, ``ybar`` be the means of the matched ``x_i`` and ``y_j``, and
``x~_i = x_i - xbar``, ``y~_j = y_j - ybar``.  The cross terms vanish
(``sum_M x~_i = 0``), so

.. math:: E(R, t, M) = E_0(R, M) + k \| R \bar x + t - \bar y \|^2, \qquad
          E_0(R, M) = \sum_M \| R \tilde x_i - \tilde y_j \|^2 .

Hence ``t = ybar - R xbar`` is optimal for every ``R``, and ``R`` is the
Procrustes rotation of the centred matched subsets (:func:`fit_matched`).

Quadratic quasi-lower bound
---------------------------
Let ``(R*, t*, M*)`` be a global minimiser in the component searched, and a
box of ``(r, t)`` with centre ``(r_c, t_c)`` contain ``(r*, t*)``, with
``||r_c - r*|| <= rho`` and ``||t_c - t*|| <= delta`` (``rho``, ``delta`` the
Euclidean half-diagonals of its rotation and translation faces).  Write
``R_c = R* S``: ``S`` rotates by ``theta <= min(rho, pi)`` (the angle lemma
of :mod:`morphoalign.registration.bounds`), and ``tau = t_c - t*``.  Since
``F <= E(., ., M*)`` with equality at the minimiser,

.. math:: F(r_c, t_c) - F^* \le E(R_c, t_c, M^*) - E(R^*, t^*, M^*)
     = \big[E_0(R^* S, M^*) - E_0(R^*, M^*)\big]
       + k \| R^* (S - I) \bar x + \tau \|^2 ,

because ``R* xbar + t* - ybar = 0``.  ``R*`` minimises ``E_0(., M*)`` over
its component (otherwise a better rotation with ``t = ybar - R xbar`` would
beat the minimum), so the first bracket is *exactly*
``2 (1 - cos theta) B_w`` with ``B_w = tr(Pi_w M_0)``, ``M_0 = sum_{M*}
x~_i (R*^T y~_j)^T`` (the identity proved for the bijective case in
:mod:`morphoalign.registration.bounds`, applied to the centred matched
subsets).  By Ky Fan and Horn, ``B_w <= s_1(X~) s_1(Y~) + s_2(X~) s_2(Y~)``
for the ``k x 3`` matrices of centred matched points; centring is an
orthogonal projection and a subset of rows has no larger singular values
than all rows (``X_M^T X_M <= X^T X``), so

.. math:: B_w \le B := s_1(X) s_1(Y) + s_2(X) s_2(Y)

for every matching.  For the second term ``||(S - I) xbar|| = 2 sin(theta/2)
||xbar_perp|| <= 2 sin(theta/2) m`` with ``m`` a bound on the norm of the
mean of any ``k`` points of ``X``: ``sum_{i in S} x_i = X^T (1_S - (k/n_x) 1)``
(``X`` is centred) and ``||1_S - (k/n_x) 1||^2 = k (n_x - k) / n_x``, so

.. math:: \|\bar x\| \le m := \min\Big(s_1(X) \sqrt{\tfrac{n_x - k}{k\, n_x}},\
          \max_i \|x_i\|\Big).

Together (:meth:`PartialBound.joint`):

.. math:: F(r_c, t_c) - F^* \le \Delta(\rho, \delta)
          = 4 \sin^2(\theta/2)\, B + k \big(2 \sin(\theta/2)\, m + \delta\big)^2,
          \qquad \theta = \min(\rho, \pi),

a quasi-lower bound ``F(r_c, t_c) - Delta`` that holds for every box that
contains a global minimiser, quadratic in the half-edges.  For ``k = n``
it reduces to the tight bijective bound (``m = 0``) plus ``n delta^2``.

Two refinements used by a nested search (:meth:`PartialBound.rotation`,
:meth:`PartialBound.translation`):

* with ``G(R) = min_t F(R, t)``, choosing ``t' = ybar - R_c xbar`` gives
  ``G(R_c) - F^* <= E(R_c, t', M*) - E* = 2 (1 - cos theta) B_w``: the
  rotation bound alone, ``4 sin^2(theta/2) B``;
* for fixed ``R`` with minimiser ``(t_R, M_R)`` of ``F(R, .)``,
  ``F(R, t_c) - G(R) <= E(R, t_c, M_R) - E(R, t_R, M_R) = k ||t_c - t_R||^2
  <= k delta^2`` (exact, since ``E(R, ., M_R)`` is that quadratic).

Search domain
-------------
Rotations: ``r`` in ``[-pi, pi]^3`` (cubes wholly outside the ball of radius
``pi`` hold no needed rotation); a reflection is ``-S`` with ``S`` a
rotation and ``E(-S, t, M; X, Y) = E(S, t, M; -X, Y)``, so the reflected
component is the same search on ``-X``.  Translations: ``t* = ybar - R*
xbar`` and coordinate ``a`` of the mean of any ``k`` points of ``Y`` lies
between the means of its ``k`` smallest and ``k`` largest values, so
``t*_a`` lies in that interval widened by ``m`` (:func:`translation_box`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from morphoalign.registration.bounds import singular_values

__all__ = [
    "MatchedFit",
    "PartialBound",
    "fit_matched",
    "partial_energy",
    "make_partial_bound",
    "subset_mean_bound",
    "translation_box",
]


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
    sign(det(U V^T))``; the energy is ``sum ||x~||^2 + sum ||y~||^2 - 2 (k_1 +
    k_2 + d k_3)``.  ``O(n_x)``.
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
    sx = 0.0
    sy = 0.0
    for i in range(nx):
        j = row_to_col[i]
        if j >= 0:
            for a in range(3):
                xa = X[i, a] - xbar[a]
                ya = Y[j, a] - ybar[a]
                sx += xa * xa
                sy += ya * ya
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
    energy = sx + sy - 2.0 * (s[0] + s[1] + d * s[2])
    if energy < 0.0:
        energy = 0.0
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


def subset_mean_bound(X, k: int) -> float:
    """``m``: a bound on ``||mean of any k rows of X||`` for a centred ``X`` (module docstring)."""
    X = np.asarray(X, dtype=np.float64)
    n = len(X)
    if k <= 0 or n == 0:
        return 0.0
    largest = float(np.max(np.linalg.norm(X, axis=1)))
    s1 = float(singular_values(X)[0])
    return min(s1 * np.sqrt(max(n - k, 0) / (k * n)), largest)


def translation_box(X, Y, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-coordinate bounds on every optimal translation ``t* = ybar - R* xbar`` (centred clouds).

    ``ybar_a`` lies between the means of the ``k`` smallest and ``k``
    largest ``y_ja``; ``|(R xbar)_a| <= ||xbar|| <= m``
    (:func:`subset_mean_bound`).  ``O(n log n)``.

    Returns
    -------
    lower, upper : ndarray, shape (3,)
    """
    Y = np.asarray(Y, dtype=np.float64)
    m = subset_mean_bound(X, k)
    ys = np.sort(Y, axis=0)
    low = ys[:k].mean(axis=0) if k > 0 else np.zeros(3)
    high = ys[len(Y) - k:].mean(axis=0) if k > 0 else np.zeros(3)
    return low - m, high + m


@dataclass(frozen=True)
class PartialBound:
    """The quadratic quasi-lower bound of the partial energy (module docstring).

    Attributes
    ----------
    constant : float
        ``B = s_1(X) s_1(Y) + s_2(X) s_2(Y)``.
    mean_bound : float
        ``m``, bound on the norm of the mean of ``k`` points of ``X``.
    matches : int
        ``k``.
    """

    constant: float
    mean_bound: float
    matches: int

    def joint(self, rotation_reach, translation_reach):
        """``Delta(rho, delta) = 4 sin^2(theta/2) B + k (2 sin(theta/2) m + delta)^2``, ``theta = min(rho, pi)``.

        ``rotation_reach`` (radians) and ``translation_reach`` (length) are the
        Euclidean half-diagonals of a box's rotation and translation faces;
        scalars or arrays.
        """
        half = 0.5 * np.minimum(np.asarray(rotation_reach, dtype=np.float64), np.pi)
        s = np.sin(half)
        d = np.asarray(translation_reach, dtype=np.float64)
        return 4.0 * self.constant * s * s + self.matches * (2.0 * s * self.mean_bound + d) ** 2

    def rotation(self, rotation_reach):
        """``G(R_c) - F* <= 4 sin^2(theta/2) B`` with ``G(R) = min_t F(R, t)`` (nested outer bound)."""
        s = np.sin(0.5 * np.minimum(np.asarray(rotation_reach, dtype=np.float64), np.pi))
        return 4.0 * self.constant * s * s

    def translation(self, translation_reach):
        """``F(R, t_c) - min_t F(R, t) <= k delta^2`` for fixed ``R`` (nested inner bound)."""
        d = np.asarray(translation_reach, dtype=np.float64)
        return self.matches * d * d


def make_partial_bound(X, Y, k: int) -> PartialBound:
    """:class:`PartialBound` for centred clouds ``X``, ``Y`` and ``k`` matches (``O(n)``)."""
    sx = singular_values(np.asarray(X, dtype=np.float64))
    sy = singular_values(np.asarray(Y, dtype=np.float64))
    return PartialBound(constant=float(sx[0] * sy[0] + sx[1] * sy[1]),
                        mean_bound=subset_mean_bound(X, k), matches=int(k))


@dataclass
class PartialAlignment:
    """Rigid alignment of two clouds with ``matches`` one-to-one correspondences.

    Maps onto :class:`morphoalign.registration.result.PairAlignment`.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Orthogonal; a reflection when ``reflection`` is true.
    translation : ndarray, shape (3,)
        ``R x + t`` takes the first cloud onto the second (caller's coordinates).
    permutation : ndarray of int64, shape (n_x,)
        Partner of ``x_i`` in the second cloud, ``-1`` for unmatched points.
    energy : float
        ``E`` at the returned motion and matching (upper bound on the minimum).
    lower_bound : float
        Lower bound on the minimum (certified for ``"qbnb"``; for
        ``"rpm-htb"`` a true lower bound over its search box).
    gap : float
        ``energy - lower_bound``.
    certified : bool
        The gap met the requested tolerance.
    reflection : bool
    matches : int
    evaluations : int
        Assignment problems solved.
    evaluations_per_depth : list of int
    seconds : float
    method : str
        ``"qbnb"`` or ``"rpm-htb"``.
    stop_reason : str
    history : list of (int, float, float)
        ``(evaluations, upper, lower)`` per round of the search.
    """

    rotation: np.ndarray
    translation: np.ndarray
    permutation: np.ndarray
    energy: float
    lower_bound: float
    gap: float
    certified: bool
    reflection: bool
    matches: int
    evaluations: int
    evaluations_per_depth: list[int]
    seconds: float
    method: str
    stop_reason: str
    history: list[tuple[int, float, float]] = field(default_factory=list)

    @property
    def matrix(self) -> np.ndarray:
        """Homogeneous ``4 x 4`` matrix ``[[R, t], [0, 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.rotation
        M[:3, 3] = self.translation
        return M
