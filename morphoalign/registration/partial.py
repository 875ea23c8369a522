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

.. math:: B_w \le s_1(X) s_1(Y) + s_2(X) s_2(Y)

for every matching.  With few matches a tighter constant holds: by
Cauchy-Schwarz the right side for the matched points is at most
``sqrt((s_1^2 + s_2^2)(X~) (s_1^2 + s_2^2)(Y~))``, and ``s_1^2 + s_2^2`` of
``k`` centred rows is at most ``S_k``, the sum of the ``k`` largest squared
norms of the cloud (:func:`largest_squares`), so ``B_w <= B``, the smaller
of the two (:func:`make_partial_bound`).  For the second term ``||(S - I) xbar|| = 2 sin(theta/2)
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

Algorithm
---------
:func:`partial_search` runs the shared engine
(:mod:`morphoalign.registration.search`) over :class:`PartialProblem`:
6-dimensional boxes of ``(r, t)`` (the translation in units scaled so that
a unit of it weighs in ``Delta`` about as much as a radian), one copy per
component of ``O(3)``, breadth first, each round bisecting every live box
along its longest edge.  A box costs one ``k``-cardinality assignment at its
centre (:func:`evaluate_boxes`): children are first screened with the dual
bound of their parent's prices, solves stop once they certify a discard,
and a solved box offers its matching's own best motion as an incumbent.
The incumbent is seeded by alternating matching and fit from 24 (48) starts
(:func:`seed_partial`: principal-axis starts and translation votes over a
rotation grid) and polished from each round's best box.  The
search stops when ``upper - lower <= max(atol, rtol * upper)``.

Complexity and what it costs
----------------------------
Each box is ``O(n_x n_y)`` plus its assignment.  As for every qBnB, the
number of boxes per round stays bounded once the boxes are small enough for
the quadratic bound to bite (linear convergence, Dym & Kovalsky Theorem 2),
but before that the six-dimensional frontier grows by up to a factor two
per round: on damaged molars at ``n = 20-30`` the search evaluates a few
hundred thousand boxes, nearly all in that early phase (see
``benchmarks/results/partial.txt``).  A box that holds no minimiser is
never discarded unless ``F(centre) - Delta`` exceeds the incumbent, and the
partial energy is flat over wide ranges of motions (the matching picks the
best ``k`` pairs for each), so the early phase is long.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from itertools import permutations, product

import numpy as np
from numba import njit

from morphoalign.errors import ParameterError
from morphoalign.partial_assignment import (
    CLOCK_EVERY,
    STOP_ABOVE,
    STOP_TIME,
    clock_nb,
    partial_assignment_nb,
    partial_dual_bound_nb,
)
from morphoalign.registration.bounds import singular_values
from morphoalign.registration.local import principal_axes
from morphoalign.registration.qbnb import rotations_from_exponential
from morphoalign.registration.result import PairAlignment
from morphoalign.registration.search import Boxes, Evaluation, check_search_options

#: Unit roundoff of float64.
_U = 2.0**-53

__all__ = [
    "METHODS",
    "align_partial",
    "partial_search",
    "PartialProblem",
    "MatchedFit",
    "PartialBound",
    "fit_matched",
    "partial_energy",
    "make_partial_bound",
    "largest_squares",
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
        ``B``, at most ``s_1(X) s_1(Y) + s_2(X) s_2(Y)`` (:func:`make_partial_bound`).
    mean_bound : float
        ``m``, bound on the norm of the mean of ``k`` points of ``X``.
    matches : int
        ``k``.
    planar_x, planar_y : float
        ``L_X``, ``L_Y``: bounds on ``s_1^2 + s_2^2`` of the centred matched
        points of ``X`` and of ``Y`` (:func:`make_partial_bound`, :meth:`with_incumbent`).
    """

    constant: float
    mean_bound: float
    matches: int
    planar_x: float = np.inf
    planar_y: float = np.inf

    def with_incumbent(self, upper: float) -> "PartialBound":
        """The bound with ``B`` tightened by an upper bound ``upper >= F*`` (module docstring).

        At the minimiser ``y~_j = R* x~_i - e_ij`` with ``sum ||e||^2 = F*``, so
        ``B_w = sum <Pi_w x~_i, x~_i> - sum <Pi_w x~_i, R*^T e_ij> <= L + sqrt(L F*)``
        with ``L = L_X >= max_w sum ||Pi_w x~_i||^2`` (Ky Fan and interlacing
        again, or :func:`largest_squares`); the same holds with the roles of ``X`` and ``Y``
        exchanged.  Only the scatter of one cloud enters, so outliers of the
        other do not inflate it.
        """
        if not np.isfinite(upper):
            return self
        root = np.sqrt(max(float(upper), 0.0))
        tighter = min(self.constant, self.planar_x + np.sqrt(self.planar_x) * root,
                      self.planar_y + np.sqrt(self.planar_y) * root)
        return PartialBound(constant=tighter, mean_bound=self.mean_bound, matches=self.matches,
                            planar_x=self.planar_x, planar_y=self.planar_y)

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


def largest_squares(X, k: int) -> float:
    """``S_k(X)``: the sum of the ``k`` largest ``||x_i||^2`` (``O(n)``).

    For every set ``M`` of ``k`` rows, ``s_1(X~_M)^2 + s_2(X~_M)^2 <= ||X~_M||_F^2
    = sum_M ||x_i - xbar_M||^2 <= sum_M ||x_i||^2 <= S_k(X)`` (the mean minimises
    the sum of squares): with few matches the scatter a matching can use is
    smaller than the whole cloud's.
    """
    squares = np.sum(np.asarray(X, dtype=np.float64) ** 2, axis=1)
    k = min(max(int(k), 0), len(squares))
    return float(np.sum(np.partition(squares, len(squares) - k)[len(squares) - k:])) if k else 0.0


def make_partial_bound(X, Y, k: int) -> PartialBound:
    """:class:`PartialBound` for centred clouds ``X``, ``Y`` and ``k`` matches (``O(n)``).

    ``B = min(s_1(X) s_1(Y) + s_2(X) s_2(Y), sqrt(L_X L_Y))`` with ``L_X =
    min(s_1(X)^2 + s_2(X)^2, S_k(X))`` (:func:`largest_squares`): by Ky Fan
    and Cauchy-Schwarz ``B_w <= s_1(X~_M) s_1(Y~_M) + s_2(X~_M) s_2(Y~_M) <=
    sqrt((s_1^2 + s_2^2)(X~_M) (s_1^2 + s_2^2)(Y~_M))``, and each factor is
    at most ``L``.  ``L_X``, ``L_Y`` are also what :meth:`PartialBound.with_incumbent` uses.
    """
    sx = singular_values(np.asarray(X, dtype=np.float64))
    sy = singular_values(np.asarray(Y, dtype=np.float64))
    planar_x = min(float(sx[0] ** 2 + sx[1] ** 2), largest_squares(X, k))
    planar_y = min(float(sy[0] ** 2 + sy[1] ** 2), largest_squares(Y, k))
    return PartialBound(constant=min(float(sx[0] * sy[0] + sx[1] * sy[1]), float(np.sqrt(planar_x * planar_y))),
                        mean_bound=subset_mean_bound(X, k), matches=int(k), planar_x=planar_x, planar_y=planar_y)


# ---------------------------------------------------------------------------
# evaluation of boxes: one k-cardinality assignment at each centre
# ---------------------------------------------------------------------------

#: Status of a box after :func:`evaluate_boxes`.
SCREENED = 0  #: discarded by the dual bound of the parent's prices, no solve
DISCARDED = 1  #: discarded by an early-stopped solve
SOLVED = 2  #: solved exactly (kept, or discarded after the solve)
TIMED = 3  #: the deadline passed: its bound is what the solve reached (``NaN`` if it never started), not split


@njit(cache=True, nogil=True)
def _cost_matrix_nb(X, Y, R, t, C):
    """``C_ij = ||R x_i + t - y_j||^2`` into ``C``; returns ``max C``."""
    nx, ny = X.shape[0], Y.shape[0]
    # Struct-of-arrays copy of Y: the inner loop is unit-stride and vectorises.
    y0 = np.empty(ny)
    y1 = np.empty(ny)
    y2 = np.empty(ny)
    for j in range(ny):
        y0[j] = Y[j, 0]
        y1[j] = Y[j, 1]
        y2[j] = Y[j, 2]
    cmax = 0.0
    for i in range(nx):
        m0 = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0]
        m1 = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1]
        m2 = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2]
        row = C[i]
        for j in range(ny):
            d0 = m0 - y0[j]
            d1 = m1 - y1[j]
            d2 = m2 - y2[j]
            row[j] = d0 * d0 + d1 * d1 + d2 * d2
        for j in range(ny):
            cmax = max(cmax, row[j])
    return cmax


@njit(cache=True, nogil=True)
def evaluate_boxes_nb(X, Y, k, rotations, translations, deltas, incumbent, parent_of, parent_prices,
                      screen, status, lower, value, row_to_col, prices, fit_rotation,
                      fit_translation, deadline=np.inf):
    """Bound ``F`` at ``m`` box centres (outputs written in place, see :func:`evaluate_boxes`)."""
    nx, ny = X.shape[0], Y.shape[0]
    C = np.empty((nx, ny))
    timed = deadline < np.inf
    work = 0
    for b in range(rotations.shape[0]):
        work += nx * ny
        if timed and work >= CLOCK_EVERY:
            work = 0
            if clock_nb() > deadline:
                for rest in range(b, rotations.shape[0]):
                    status[rest] = TIMED
                    lower[rest] = np.nan
                    value[rest] = np.inf
                return
        R = rotations[b]
        cmax = _cost_matrix_nb(X, Y, R, translations[b], C)
        # float64 rounding of the costs (relative ~4u each) over k terms.
        rounding = 16.0 * (k + 4) * _U * k * cmax
        margin = deltas[b] + rounding
        # Discard iff F(c) - margin > incumbent.
        threshold = incumbent + margin
        p = parent_of[b]
        if screen and p >= 0:
            bound = partial_dual_bound_nb(C, k, parent_prices[p])
            if bound > threshold:
                status[b] = SCREENED
                lower[b] = max(bound - margin, 0.0)
                value[b] = np.inf
                continue
        rec = partial_assignment_nb(C, k, threshold, deadline)
        lower[b] = max(rec.lower - margin, 0.0)
        for j in range(ny):
            prices[b, j] = rec.prices[j]
        if rec.stop == STOP_TIME:
            for rest in range(b, rotations.shape[0]):
                status[rest] = TIMED
                lower[rest] = np.nan if rest > b else lower[b]
                value[rest] = np.inf
            return
        if rec.stop == STOP_ABOVE:
            status[b] = DISCARDED
            value[b] = np.inf
            continue
        status[b] = SOLVED
        for i in range(nx):
            row_to_col[b, i] = rec.row_to_col[i]
        if lower[b] > incumbent:
            # discarded after all: no fit needed, its matching is far from the best
            continue
        # The matching's own best motion (same component) is a feasible point
        # at least as good as the centre.
        Rf, tf, energy = matched_fit_nb(X, Y, rec.row_to_col, 1 if np.linalg.det(R) > 0 else -1)
        value[b] = energy
        for a in range(3):
            fit_translation[b, a] = tf[a]
            for c in range(3):
                fit_rotation[b, a, c] = Rf[a, c]


@dataclass
class BoxEvaluations:
    """What :func:`evaluate_boxes` learnt about ``m`` boxes.

    Attributes
    ----------
    status : ndarray of int8, shape (m,)
        :data:`SCREENED`, :data:`DISCARDED` or :data:`SOLVED`.
    lower : ndarray, shape (m,)
        ``max(L(c) - margin, 0)`` with ``L(c)`` a certified lower bound on
        ``F`` at the centre and ``margin = delta + rounding``.
    value : ndarray, shape (m,)
        Energy of the solved matching with its own best motion (``inf`` unless solved).
    row_to_col : ndarray of int64, shape (m, n_x)
    prices : ndarray, shape (m, n_y)
        The solve's column prices (warm screening for the children).
    rotation : ndarray, shape (m, 3, 3)
        Best orthogonal map for the matching, with the determinant of the box's ``R_b``.
    translation : ndarray, shape (m, 3)
    """

    status: np.ndarray
    lower: np.ndarray
    value: np.ndarray
    row_to_col: np.ndarray
    prices: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray


def evaluate_boxes(X, Y, k, rotations, translations, deltas, incumbent, parent_of, parent_prices, *,
                   screen: bool = True, deadline: float | None = None) -> BoxEvaluations:
    """Certified lower bounds of ``F(R, t) = min_M E(R, t, M)`` minus each box's ``delta``, and feasible values.

    For box ``b`` with centre motion ``(R_b, t_b)`` the cost matrix is
    ``C_ij = ||R_b x_i + t_b - y_j||^2``.  The box is discarded (its bound
    exceeds ``incumbent``) without a solve when the dual bound ``L`` of its
    parent's prices (:func:`morphoalign.partial_assignment.partial_dual_bound`)
    already shows ``F - delta > incumbent``; otherwise the ``k``-cardinality assignment runs, stopped early once it
    certifies the discard.  A solved box reports the energy of its matching
    with the matching's own best motion (:func:`fit_matched`), a feasible
    value ``<= F(R_b, t_b)``.

    Parameters
    ----------
    X, Y : ndarray, shape (n_x, 3), (n_y, 3)
    k : int
    rotations : ndarray, shape (m, 3, 3)
    translations : ndarray, shape (m, 3)
    deltas : ndarray, shape (m,)
        Quasi-lower-bound margins of the boxes (energy units).
    incumbent : float
    parent_of : ndarray of int64, shape (m,)
        Row of ``parent_prices`` for screening, ``-1`` for none.
    parent_prices : ndarray, shape (p, n_y)
    screen : bool
    deadline : float, optional
        ``time.perf_counter()`` value: the clock is read every
        :data:`~morphoalign.partial_assignment.CLOCK_EVERY` cost entries
        (between boxes and inside each solve); once it has passed, the box
        in hand keeps the dual bound its solve reached and the rest are
        left with a ``NaN`` bound (status ``TIMED``, the search keeps their
        parent's bound).

    Returns
    -------
    BoxEvaluations
        ``O(n_x n_y)`` per box plus its assignment, if any.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    m, nx, ny = len(rotations), len(X), len(Y)
    out = BoxEvaluations(status=np.zeros(m, np.int8), lower=np.zeros(m), value=np.full(m, np.inf),
                         row_to_col=np.full((m, nx), -1, np.int64), prices=np.zeros((m, ny)),
                         rotation=np.zeros((m, 3, 3)), translation=np.zeros((m, 3)))
    evaluate_boxes_nb(X, Y, int(k), np.ascontiguousarray(rotations, dtype=np.float64),
                      np.ascontiguousarray(translations, dtype=np.float64),
                      np.ascontiguousarray(deltas, dtype=np.float64), float(incumbent),
                      np.ascontiguousarray(parent_of, dtype=np.int64),
                      np.ascontiguousarray(parent_prices, dtype=np.float64), bool(screen),
                      out.status, out.lower, out.value, out.row_to_col, out.prices, out.rotation, out.translation,
                      np.inf if deadline is None else float(deadline))
    return out


# ---------------------------------------------------------------------------
# the search: boxes of (r, t) on the shared engine
# ---------------------------------------------------------------------------


class PartialProblem:
    """The partial problem as a :mod:`~morphoalign.registration.search` problem over ``(r, t)``.

    Boxes are 6-dimensional: exponential coordinates ``r`` (the first three)
    and a translation ``t`` (the last three); the component label ``k``
    selects ``M_k`` (``I``, or ``-I`` for reflections) and the searched
    motion is ``x -> exp([r]) M_k x + t``.  A box's bound is ``F(centre) -
    Delta(rho, delta)`` (:meth:`PartialBound.joint`, ``rho`` and ``delta``
    the Euclidean norms of its rotation and translation half-widths).  State
    per box: its matching and prices (screening of its children) and the
    matching's own best motion (the incumbent's solution).

    Parameters
    ----------
    X, Y : ndarray
        Centred clouds.
    k : int
    reflection : bool
    screen : bool
        Screen children with their parent's prices before solving.
    translation_scale : float, optional
        Length per unit of the translation search coordinates (default:
        balanced against the rotation, see the constructor's comment).
    polish_iterations : int
        Refine each round's best solution by alternation (0: off).
    deadline : float, optional
        The search's deadline (``time.perf_counter()``), also kept inside
        each batch of boxes (:func:`evaluate_boxes`).
    """

    groups = 1
    dimension = 6

    def __init__(self, X, Y, k: int, *, reflection: bool = True, screen: bool = True, translation_scale=None,
                 polish_iterations: int = 0, deadline: float | None = None):
        self.deadline = deadline
        self.X = np.ascontiguousarray(X, dtype=np.float64)
        self.Y = np.ascontiguousarray(Y, dtype=np.float64)
        self.k = int(k)
        self.bound = make_partial_bound(self.X, self.Y, self.k)
        self.components = np.array([np.eye(3), -np.eye(3)]) if reflection else np.eye(3)[None]
        self.screen = screen
        self.polish_iterations = int(polish_iterations)
        self.t_lower, self.t_upper = translation_box(self.X, self.Y, self.k)
        # Search coordinates u = t / scale: with scale^2 = (B + k m^2) / k a
        # unit of u costs the bound about as much as a radian of rotation,
        # so that splitting the longest edge refines what dominates Delta
        # (measured on damaged molars: within 15% of the best factor tried
        # between 0.5 and 1.5; B tightened by the incumbent did worse).
        if translation_scale is None:
            b = self.bound
            translation_scale = np.sqrt((b.constant + b.matches * b.mean_bound**2) / max(b.matches, 1))
        self.scale = float(translation_scale)
        if not 0.0 < self.scale < np.inf:
            raise ParameterError("X", "every point coincides (no translation scale); a partial match needs points "
                                 "that are not all the same")

    def roots(self) -> Boxes:
        count = len(self.components)
        centre = np.r_[np.zeros(3), 0.5 * (self.t_lower + self.t_upper) / self.scale]
        # A translation range of zero width would be a degenerate box: keep it positive.
        half = np.r_[np.full(3, np.pi), np.maximum(0.5 * (self.t_upper - self.t_lower) / self.scale, 1e-12)]
        return Boxes.roots(np.tile(centre, (count, 1)), half, component=np.arange(count))

    def admissible(self, boxes: Boxes) -> np.ndarray:
        gap = np.maximum(np.abs(boxes.centres[:, :3]) - boxes.half_widths[:, :3], 0.0)
        return np.sum(gap * gap, axis=1) <= np.pi * np.pi

    def motions(self, boxes: Boxes) -> tuple[np.ndarray, np.ndarray]:
        """``(exp([r]) M_k, t)`` at each box centre."""
        return (rotations_from_exponential(boxes.centres[:, :3]) @ self.components[boxes.component],
                boxes.centres[:, 3:] * self.scale)

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance) -> Evaluation:
        rotations, translations = self.motions(boxes)
        rho = np.linalg.norm(boxes.half_widths[:, :3], axis=1)
        reach = self.scale * np.linalg.norm(boxes.half_widths[:, 3:], axis=1)
        deltas = self.bound.with_incumbent(float(incumbent[0])).joint(rho, reach)
        parent_prices = parent_state.get("prices", np.zeros((0, len(self.Y))))
        result = evaluate_boxes(self.X, self.Y, self.k, rotations, translations, deltas, float(incumbent[0]),
                                boxes.parent if len(parent_prices) else np.full(len(boxes), -1),
                                parent_prices, screen=self.screen, deadline=self.deadline)
        return Evaluation(lower=result.lower, value=result.value,
                          evaluations=int(np.count_nonzero(result.status != SCREENED)),
                          screened=int(np.count_nonzero(result.status == SCREENED)), split=result.status == SOLVED,
                          state={"row_to_col": result.row_to_col, "prices": result.prices,
                                 "rotation": result.rotation, "translation": result.translation})

    def polish(self, values, state, groups):
        """Alternate matching and fit from the round's best solution (:func:`refine_partial`)."""
        if self.polish_iterations <= 0:
            return None
        R, t = state["rotation"][0], state["translation"][0]
        local = refine_partial(self.X, self.Y, self.k, R, t, max_iterations=self.polish_iterations)
        return (np.array([local.energy]),
                {"row_to_col": local.row_to_col[None], "prices": np.zeros((1, len(self.Y))),
                 "rotation": local.rotation[None], "translation": local.translation[None]},
                local.evaluations)


# ---------------------------------------------------------------------------
# local refinement (seeds and polish) and the search driver
# ---------------------------------------------------------------------------


@dataclass
class LocalPartial:
    """A local optimum of the partial energy: alternating matching and fit.

    Attributes
    ----------
    rotation, translation : ndarray
    row_to_col : ndarray of int64, shape (n_x,)
    energy : float
    evaluations : int
        ``k``-cardinality assignments solved.
    """

    rotation: np.ndarray
    translation: np.ndarray
    row_to_col: np.ndarray
    energy: float
    evaluations: int


def refine_partial(X, Y, k: int, rotation, translation, *, max_iterations: int = 100,
                   deadline: float | None = None) -> LocalPartial:
    """Alternate ``M <- argmin_M E(R, t, M)`` and ``(R, t) <- argmin E(., ., M)`` (determinant kept).

    Both steps never increase ``E``; the loop stops when a matching repeats,
    after ``max_iterations`` assignments or, after the first, once
    ``deadline`` (``time.perf_counter()``) has passed.  No certificate.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    determinant = 1 if np.linalg.det(R) > 0 else -1
    C = np.empty((len(X), len(Y)))
    seen: set[bytes] = set()
    best = LocalPartial(R, t, np.full(len(X), -1, np.int64), np.inf, 0)
    evaluations = 0
    for _ in range(max(int(max_iterations), 1)):
        if evaluations and _past(deadline):
            break
        _cost_matrix_nb(X, Y, np.ascontiguousarray(R), t, C)
        record = partial_assignment_nb(C, k, np.inf)
        evaluations += 1
        key = record.row_to_col.tobytes()
        R, t, energy = matched_fit_nb(X, Y, record.row_to_col, determinant)
        if energy < best.energy:
            best = LocalPartial(R, t, record.row_to_col, float(energy), 0)
        if key in seen:
            break
        seen.add(key)
    best.evaluations = evaluations
    return best


def _past(deadline: float | None) -> bool:
    """Whether a ``time.perf_counter()`` deadline (``None``: none) has passed."""
    return deadline is not None and time.perf_counter() > deadline


def _octahedral_rotations() -> np.ndarray:
    """The 24 rotations mapping the coordinate axes onto themselves (signed permutation matrices, det +1)."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[np.arange(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return np.array(out)


_OCTAHEDRAL = _octahedral_rotations()


def local_partial(X, Y, k: int, *, reflection: bool = True, deadline: float | None = None) -> LocalPartial:
    """Best of :func:`refine_partial` from 24 (48 with reflections) starts (translation 0 for centred clouds).

    Past ``deadline`` (``time.perf_counter()``) no further start is tried
    (the first always is).

    The starts map the principal axes of ``X`` onto those of ``Y`` in every
    order and orientation (``U_Y g U_X^T`` for the 24 rotations ``g`` of the
    octahedral group, times ``diag(1, 1, -1)`` for the reflected ones):
    with outliers the principal axes of the two clouds need not correspond.
    """
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    UX, UY = principal_axes(X), principal_axes(Y)
    mirrors = [np.eye(3), np.diag([1.0, 1.0, -1.0])] if reflection else [np.eye(3)]
    best = None
    evaluations = 0
    for mirror in mirrors:
        for g in _OCTAHEDRAL:
            R = UY @ g @ mirror @ UX.T
            if np.linalg.det(R) < 0 and not reflection:
                R = R @ np.diag([1.0, 1.0, -1.0])
            if best is not None and _past(deadline):
                break
            local = refine_partial(X, Y, k, R, np.zeros(3), deadline=deadline)
            evaluations += local.evaluations
            if best is None or local.energy < best.energy:
                best = local
    best.evaluations = evaluations
    return best


#: Rotation grids (cubes per axis of ``r``) whose centres start the translation votes of :func:`vote_partial`.
VOTE_GRIDS = (6, 8)
#: Points per cloud the votes use (a farthest-point subsample of larger clouds).
VOTE_POINTS = 100
#: Scored vote starts refined by alternation.
VOTE_REFINED = 32


@njit(cache=True, nogil=True)
def _translation_votes_nb(X, Y, R, h, origin, size, counts):
    """Mode of the translations ``y_j - R x_i`` over all pairs, on a grid of cell ``h``: ``(votes, t)``.

    ``counts`` (``size^3`` zeros) is the histogram; it is left zero.  A
    rotation near a partial match's puts that match's ``k`` pairs in one
    cell; ``t`` is the mean of the votes of the fullest cell.  ``O(n_x n_y)``.
    """
    nx, ny = X.shape[0], Y.shape[0]
    best, best_cell = 0, 0
    for sweep in range(2):
        t = np.zeros(3)
        votes = 0
        for i in range(nx):
            m0 = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2]
            m1 = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2]
            m2 = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2]
            for j in range(ny):
                v0, v1, v2 = Y[j, 0] - m0, Y[j, 1] - m1, Y[j, 2] - m2
                a = min(max(int((v0 - origin[0]) / h), 0), size - 1)
                b = min(max(int((v1 - origin[1]) / h), 0), size - 1)
                c = min(max(int((v2 - origin[2]) / h), 0), size - 1)
                cell = (a * size + b) * size + c
                if sweep == 0:
                    counts[cell] += 1
                    if counts[cell] > best:
                        best, best_cell = counts[cell], cell
                else:
                    counts[cell] = 0
                    if cell == best_cell:
                        t[0] += v0
                        t[1] += v1
                        t[2] += v2
                        votes += 1
        if sweep == 1:
            return best, t / max(votes, 1)
    return best, np.zeros(3)


#: Vote starts refined with every point when the votes used subsamples (the best after refining on them).
VOTE_FULL = 4
#: Rotation steps (radians) of the hill climb on the votes, coarse to fine.
VOTE_STEPS = (0.3, 0.15, 0.075, 0.04)
_AXES = np.concatenate([np.eye(3), -np.eye(3)])


def _climb_votes(X, Y, R, t, h, origin, size, counts):
    """Turn ``R`` by :data:`VOTE_STEPS` about the six signed axes while the fullest vote cell grows.

    A grid rotation is up to half a grid cell from the true one, which
    scatters the true pairs' votes over several cells; climbing gathers
    them again before the alternation, whose basin is narrow with many
    outliers.  Deterministic (first improving step taken).
    """
    from morphoalign.registration.qbnb import rotations_from_exponential

    votes, t = _translation_votes_nb(X, Y, R, h, origin, size, counts)
    for step in VOTE_STEPS:
        turns = rotations_from_exponential(step * _AXES)
        improved = True
        while improved:
            improved = False
            for turn in turns:
                trial = turn @ R
                v, u = _translation_votes_nb(X, Y, trial, h, origin, size, counts)
                if v > votes:
                    R, t, votes, improved = trial, u, v, True
                    break
    return R, t


def vote_partial(X, Y, k: int, *, reflection: bool = True, deadline: float | None = None) -> LocalPartial:
    """A start robust to outliers: translation votes over a rotation grid, scored and refined.

    For every rotation of :func:`~morphoalign.registration.qbnb.grid_rotations`
    (:data:`VOTE_GRIDS`, both components with ``reflection``) the
    translation is the mode of ``y_j - R x_i`` over all pairs (two cell
    sizes: the median nearest-neighbour spacing of ``Y`` and twice it),
    counted on subsamples of at most :data:`VOTE_POINTS` points.  Every
    motion is scored by ``F(R, t)`` on the subsamples; the
    :data:`VOTE_REFINED` best and the :data:`VOTE_REFINED` most voted are
    climbed to more votes (:func:`_climb_votes`) and refined with every
    point (:func:`refine_partial`); with subsamples, refined on them first
    and only the :data:`VOTE_FULL` best then with every point.  Unlike
    principal axes, the mode ignores points that have no partner: a
    rotation near the true one gathers the ``k`` matched pairs in one cell
    whatever the outliers do.  ``O(g n^2)`` for ``g`` rotations
    (``g = 416`` per component); deterministic.  Past ``deadline``
    (``time.perf_counter()``) no further refinement starts; one that
    finds no start returns energy ``inf``.
    """
    from scipy.spatial import cKDTree

    from morphoalign.registration.qbnb import grid_rotations
    from morphoalign.sampling import farthest_point_sampling

    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    Xv = X if len(X) <= VOTE_POINTS else np.ascontiguousarray(X[np.sort(farthest_point_sampling(X, VOTE_POINTS))])
    Yv = Y if len(Y) <= VOTE_POINTS else np.ascontiguousarray(Y[np.sort(farthest_point_sampling(Y, VOTE_POINTS))])
    spacing = float(np.median(cKDTree(Yv).query(Yv, k=2)[0][:, 1])) if len(Yv) > 1 else 0.0
    reach = float(np.max(np.linalg.norm(Xv, axis=1)))
    low, high = Yv.min(axis=0) - reach, Yv.max(axis=0) + reach
    # At most 128 cells per axis (duplicate or very unevenly spread points).
    spacing = max(spacing, float(np.max(high - low)) / 128.0)
    rotations = grid_rotations(VOTE_GRIDS, reflection=reflection)
    candidates = []
    if spacing > 0:
        for h in (spacing, 2.0 * spacing):
            size = int(np.max((high - low) / h)) + 1
            counts = np.zeros(size**3, dtype=np.int32)
            for index, R in enumerate(rotations):
                votes, t = _translation_votes_nb(Xv, Yv, R, h, low, size, counts)
                candidates.append((-votes, index, len(candidates), t))
    # Scored on the subsamples too, with the matches in proportion.
    k_votes = max(1, min(int(round(k * min(len(Xv), len(Yv)) / min(len(X), len(Y)))), len(Xv), len(Yv)))
    C = np.empty((len(Xv), len(Yv)))
    scored = []
    for votes, index, order, t in candidates:
        if scored and _past(deadline):
            break
        _cost_matrix_nb(Xv, Yv, rotations[index], t, C)
        scored.append((partial_assignment_nb(C, k_votes, np.inf).lower, votes, order))
    # The best by energy and the most voted (a cell of many votes may still
    # be a grid cell away from the true rotation), each climbed and refined.
    by_energy = sorted(scored, key=lambda c: (c[0], c[2]))[:VOTE_REFINED]
    by_votes = sorted(scored, key=lambda c: (c[1], c[2]))[:VOTE_REFINED]
    chosen = sorted({c[2] for c in by_energy + by_votes})
    evaluations = len(scored)
    best = None
    size = int(np.max((high - low) / spacing)) + 1
    counts = np.zeros(size**3, dtype=np.int32)
    subsampled = Xv is not X or Yv is not Y
    starts = []
    for order in chosen:
        if starts and _past(deadline):
            break
        _, index, _, t = candidates[order]
        R, t = _climb_votes(Xv, Yv, rotations[index], t, spacing, low, size, counts)
        if subsampled:
            # refined on the subsamples first; only the best few with every point
            local = refine_partial(Xv, Yv, k_votes, R, t, deadline=deadline)
            evaluations += local.evaluations
            starts.append((local.energy, order, local.rotation, local.translation))
        else:
            starts.append((0.0, order, R, t))
    starts.sort(key=lambda c: c[:2])
    for _, _, R, t in starts[:VOTE_FULL] if subsampled else starts:
        if best is not None and _past(deadline):
            break
        local = refine_partial(X, Y, k, R, t, deadline=deadline)
        evaluations += local.evaluations
        if best is None or local.energy < best.energy:
            best = local
    if best is None:
        best = LocalPartial(np.eye(3), np.zeros(3), np.full(len(X), -1, np.int64), np.inf, 0)
    best.evaluations = evaluations
    return best


def seed_partial(X, Y, k: int, *, reflection: bool = True, deadline: float | None = None) -> LocalPartial:
    """The search's first incumbent: the better of :func:`local_partial` and :func:`vote_partial`.

    Both stop starting refinements past ``deadline`` (``time.perf_counter()``).
    """
    axes = local_partial(X, Y, k, reflection=reflection, deadline=deadline)
    votes = vote_partial(X, Y, k, reflection=reflection, deadline=deadline)
    best = votes if votes.energy < axes.energy else axes
    best.evaluations = axes.evaluations + votes.evaluations
    return best


@dataclass
class PartialSearch:
    """Result of :func:`partial_search` and of RPM-HTB's search (units of their input).

    Attributes
    ----------
    rotation, translation : ndarray
        Best motion found, ``x -> R x + t``.
    row_to_col : ndarray of int64, shape (n_x,)
    energy : float
        ``E`` of that solution (upper bound on the minimum).
    lower_bound : float
        Certified lower bound on the minimum (``>= 0``, ``<= energy``).
    certified : bool
    stop_reason : str
    evaluations : int
        Assignments solved (seeding and polish included).
    screened : int
        Boxes discarded by a parent's dual bound without a solve.
    evaluations_per_round : list of int
    history : list of (int, float, float)
        ``(evaluations, upper, lower)`` after each round.
    """

    rotation: np.ndarray
    translation: np.ndarray
    row_to_col: np.ndarray
    energy: float
    lower_bound: float
    certified: bool
    stop_reason: str
    evaluations: int
    screened: int
    evaluations_per_round: list[int]
    history: list[tuple[int, float, float]]


#: Memory allowed for the live boxes' state (bytes); the default ``max_boxes`` follows from it.
FRONTIER_MEMORY = 1 << 30


def check_spread(name: str, X: np.ndarray, centred: np.ndarray) -> None:
    """Refuse a cloud whose points all coincide (to the rounding of its centroid).

    Such a cloud leaves the rotation of a partial match undetermined and
    gives the search no scale to measure translations in (the constant
    ``B`` and the mean bound ``m`` of :class:`PartialBound` are both 0).
    The centroid of ``n`` points rounds by at most ``n eps max|x|`` per
    coordinate, so a spread within ``4 n eps max|x|`` is no spread.

    Raises
    ------
    ParameterError
        Naming ``name``.
    """
    size = float(np.max(np.abs(X))) if len(X) else 0.0
    if float(np.max(np.abs(centred), initial=0.0)) <= 4.0 * len(X) * np.finfo(np.float64).eps * size:
        raise ParameterError(name, "every point coincides; a partial match needs points that are not all the same")


def partial_search(X, Y, k: int, *, rtol: float = 1e-4, atol: float = 0.0, reflection: bool = True,
                   max_evaluations: int | None = None, deadline: float | None = None,
                   max_boxes: int | None = None, polish_iterations: int = 20) -> PartialSearch:
    """Certified minimum of the partial energy by qBnB over ``(r, t)`` (module docstring).

    Seeded with :func:`seed_partial`; the search is
    :func:`morphoalign.registration.search.search` over
    :class:`PartialProblem`, breadth first, splitting the longest edge of
    each box (in coordinates where rotation and translation weigh alike in
    the bound), until ``upper - lower <= max(atol, rtol * upper)``.

    Parameters
    ----------
    X, Y : ndarray, shape (n_x, 3), (n_y, 3)
        Centred clouds.
    k : int
    rtol, atol : float
    reflection : bool
    max_evaluations : int, optional
    deadline : float, optional
        A ``time.perf_counter()`` value.
    max_boxes : int, optional
        Live boxes at most (default: what fits in :data:`FRONTIER_MEMORY`).
    polish_iterations : int
        Alternation steps from each round's best box (0: off).

    Returns
    -------
    PartialSearch
    """
    from morphoalign.registration.search import search

    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    seed = seed_partial(X, Y, k, reflection=reflection, deadline=deadline)
    problem = PartialProblem(X, Y, k, reflection=reflection, polish_iterations=polish_iterations, deadline=deadline)
    if max_boxes is None:
        max_boxes = max(1024, FRONTIER_MEMORY // (8 * (len(X) + len(Y)) + 256))
    state = {"row_to_col": seed.row_to_col[None], "prices": np.zeros((1, len(Y))),
             "rotation": seed.rotation[None], "translation": seed.translation[None]}
    result = search(problem, rtol=rtol, atol=atol, max_evaluations=None if max_evaluations is None else
                    max(max_evaluations - seed.evaluations, 0), deadline=deadline, max_boxes=max_boxes,
                    selection="breadth", split="longest", chunk=256, incumbent=seed.energy, incumbent_state=state)
    best = result.best_state
    energy = float(result.upper[0])
    lower = float(min(max(result.lower[0], 0.0), energy))
    history = [(seed.evaluations + e, float(u[0]), float(lo[0])) for e, u, lo in result.history]
    return PartialSearch(rotation=best["rotation"][0].copy(), translation=best["translation"][0].copy(),
                         row_to_col=best["row_to_col"][0].copy(), energy=energy, lower_bound=lower,
                         certified=bool(result.certified[0]), stop_reason=result.stop_reason[0],
                         evaluations=seed.evaluations + result.evaluations, screened=result.screened,
                         evaluations_per_round=list(result.evaluations_per_round), history=history)


# ---------------------------------------------------------------------------
# the library entry point
# ---------------------------------------------------------------------------

#: Methods of :func:`align_partial`.
METHODS = ("qbnb", "rpm-htb")
#: Smallest certifiable gap relative to ``||X - xbar||^2 + ||Y - ybar||^2`` (the default ``atol``).
RESOLUTION = 1e-8


def matches_for(overlap: float, size: int) -> int:
    """``round(overlap * size)`` matches for an overlap fraction ``overlap`` in ``(0, 1]``."""
    if not 0.0 < overlap <= 1.0:
        raise ValueError(f"overlap must be in (0, 1], got {overlap}")
    return max(1, int(round(overlap * size)))


def align_partial(P, Q, *, matches: int | None = None, overlap: float | None = None, method: str = "qbnb",
                  rtol: float = 1e-4, atol: float | None = None, reflection: bool = True,
                  max_evaluations: int | None = None, time_limit: float | None = None,
                  max_boxes: int | None = None, max_depth: int | None = None, grid_points: int | None = None,
                  rotation_box=None, translation_box=None) -> PairAlignment:
    """Rigid alignment of two clouds with ``matches`` one-to-one correspondences (partial overlap).

    Minimises ``E(R, t, M) = sum_{(i,j) in M} ||R p_i + t - q_j||^2`` over
    orthogonal ``R``, translations ``t`` and partial matchings ``M`` of
    ``matches`` pairs (module docstring).

    Parameters
    ----------
    P, Q : array_like, shape (n, 3), (m, 3)
        The clouds (any sizes; units of length).
    matches : int, optional
        ``k``, with ``1 <= k <= min(n, m)``.
    overlap : float, optional
        Instead of ``matches``: ``k = round(overlap * min(n, m))``, ``0 < overlap <= 1``.
        Exactly one of the two must be given.
    method : {"qbnb", "rpm-htb"}
        ``"qbnb"``: certified quasi branch and bound over ``(r, t)``
        (:func:`partial_search`), to ``max(atol, rtol * energy)``.
        ``"rpm-htb"``: Lian & Zuo's branch and bound
        (:func:`morphoalign.registration.rpm_htb.rpm_htb_search`), stopped at
        ``max_depth`` (default 10) or the same gap; its ``lower_bound`` is a
        true lower bound over its initial box.
    rtol, atol : float
        ``atol`` in the units of ``E``; default ``1e-8 (||P - pbar||^2 + ||Q - qbar||^2)``.
    reflection : bool
        Allow ``det R = -1`` (both methods search both components).
    max_evaluations : int, optional
        Budget in assignment solves.
    time_limit : float, optional
        Seconds for the whole call.
    max_boxes : int, optional
        qBnB: cap on live boxes.
    max_depth, grid_points, rotation_box, translation_box
        RPM-HTB options (:func:`~morphoalign.registration.rpm_htb.rpm_htb_search`);
        ``translation_box`` in unit-sized coordinates.

    Returns
    -------
    PairAlignment
        ``permutation[i]`` is the partner of ``p_i`` in ``Q`` or ``-1``;
        ``target_size`` is ``m``; ``energy`` is recomputed from the returned
        ``(R, t, M)``; ``translation`` and ``matrix`` map ``P`` onto ``Q``.

    Raises
    ------
    ValueError
        Bad shapes, non-finite coordinates or bad options, naming the parameter.
    ParameterError
        A cloud whose points all coincide (:func:`check_spread`), or a
        nonsensical budget or tolerance.
    """
    from morphoalign.registration.pair import normalising_scale
    from morphoalign.registration.rpm_htb import GRID_POINTS, MAX_DEPTH, rpm_htb_search

    start = time.perf_counter()
    deadline = None if time_limit is None else start + time_limit
    P = _cloud(P, "P")
    Q = _cloud(Q, "Q")
    if len(P) < 1 or len(Q) < 1:
        raise ValueError("P and Q must each hold at least one point")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if (matches is None) == (overlap is None):
        raise ValueError("give exactly one of matches and overlap")
    k = matches_for(overlap, min(len(P), len(Q))) if matches is None else int(matches)
    if matches is not None and (k != matches or not 1 <= k <= min(len(P), len(Q))):
        raise ValueError(f"matches must be an integer in [1, {min(len(P), len(Q))}], got {matches!r}")
    check_search_options(rtol=rtol, atol=atol, time_limit=time_limit, max_evaluations=max_evaluations,
                         max_boxes=max_boxes, max_depth=max_depth)

    centroid_p, centroid_q = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - centroid_p, Q - centroid_q
    check_spread("P", P, Pc)
    check_spread("Q", Q, Qc)
    scale = normalising_scale(Pc, Qc) or 1.0
    Pn, Qn = Pc / scale, Qc / scale
    unit = scale * scale
    floor = RESOLUTION * float(np.sum(Pn * Pn) + np.sum(Qn * Qn))
    atol_n = floor if atol is None else atol / unit
    if method == "qbnb":
        found = partial_search(Pn, Qn, k, rtol=rtol, atol=atol_n, reflection=reflection,
                               max_evaluations=max_evaluations, deadline=deadline, max_boxes=max_boxes)
        bound_name = "partial"
    else:
        found = rpm_htb_search(Pn, Qn, k, rotation_box=rotation_box, translation_box=translation_box,
                               max_depth=MAX_DEPTH if max_depth is None else max_depth, rtol=rtol, atol=atol_n,
                               reflection=reflection, grid_points=GRID_POINTS if grid_points is None else grid_points,
                               max_evaluations=max_evaluations, deadline=deadline)
        bound_name = "envelopes"
    rotation, t_n, row_to_col = found.rotation, found.translation, found.row_to_col
    energy_n = partial_energy(Pn, Qn, rotation, t_n, row_to_col)
    lower_n = max(min(found.lower_bound, energy_n), 0.0)
    gap_n = energy_n - lower_n
    tolerance_n = max(atol_n, rtol * energy_n)
    certified = gap_n <= tolerance_n
    stop_reason = "certified" if certified else found.stop_reason
    history = [(int(e), u * unit, lo * unit) for e, u, lo in found.history]
    return PairAlignment(
        rotation=rotation, translation=centroid_q - rotation @ centroid_p + scale * t_n,
        permutation=row_to_col, energy=energy_n * unit, lower_bound=lower_n * unit, gap=gap_n * unit,
        certified=certified, is_reflection=bool(np.linalg.det(rotation) < 0), evaluations=found.evaluations,
        evaluations_per_depth=[int(x) for x in found.evaluations_per_round],
        seconds=time.perf_counter() - start, method=method, bound=bound_name, history=history,
        stop_reason=stop_reason, tolerance=tolerance_n * unit, reflection_allowed=bool(reflection),
        target_size=len(Q))
