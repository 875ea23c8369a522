r"""Quasi-lower bounds of the partial energy over boxes of rotation and translation.

Quadratic quasi-lower bound
---------------------------
Let ``(R*, t*, M*)`` be a global minimiser in the component searched, and a
box of ``(r, t)`` with centre ``(r_c, t_c)`` contain ``(r*, t*)``, with
``||r_c - r*|| <= rho`` and ``||t_c - t*|| <= delta`` (``rho``, ``delta`` the
Euclidean half-diagonals of its rotation and translation faces).  Write
``R_c = R* S``: ``S`` rotates by ``theta <= min(rho, pi)`` (the angle lemma
of :mod:`morphoalign.registration.bijective.bounds`), and ``tau = t_c - t*``.  Since
``F <= E(., ., M*)`` with equality at the minimiser,

.. math:: F(r_c, t_c) - F^* \le E(R_c, t_c, M^*) - E(R^*, t^*, M^*)
     = \big[E_0(R^* S, M^*) - E_0(R^*, M^*)\big]
       + k \| R^* (S - I) \bar x + \tau \|^2 ,

because ``R* xbar + t* - ybar = 0``.  ``R*`` minimises ``E_0(., M*)`` over
its component (otherwise a better rotation with ``t = ybar - R xbar`` would
beat the minimum), so the first bracket is *exactly*
``2 (1 - cos theta) B_w`` with ``B_w = tr(Pi_w M_0)``, ``M_0 = sum_{M*}
x~_i (R*^T y~_j)^T`` (the identity proved for the bijective case in
:mod:`morphoalign.registration.bijective.bounds`, applied to the centred matched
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from morphoalign.registration.bijective.bounds import singular_values

#: Unit roundoff of float64.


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
