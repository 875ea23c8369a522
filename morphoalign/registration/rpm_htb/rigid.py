r"""RPM-HTB for 3D rigid motions (Lian & Zuo, "Hybrid Trilinear and Bilinear Programming", Section 5).

Problem
-------
The partial energy of :mod:`morphoalign.registration.partial.search`, written with
a correspondence matrix ``P`` (``n_x x n_y``, ``0/1``, row and column sums
``<= 1``, ``k`` ones in all; its convex hull ``Omega`` has integral vertices)
and ``R = exp([r])``:

.. math:: E(P, R, t) = \sum_{ij} p_{ij} (\|x_i\|^2 + \|y_j\|^2) + k \|t\|^2
          - 2 \operatorname{tr}(R X^T P Y) - 2 t^T Y^T P^T 1
          + 2 t^T R X^T P 1  \qquad \text{(Eq. 18)} .

Lower bound of a box ``r_lo <= r <= r_hi``, ``t_lo <= t <= t_hi`` (Sec. 5.2)
----------------------------------------------------------------------------
With ``Z_ab = (-2 X^T P Y)_{ba}``, ``U_a = (-2 Y^T P^T 1)_a`` and
``V_b = (2 X^T P 1)_b`` (linear in ``P``) the non-convex terms are the
bilinear monomials ``R_ab Z_ab`` and ``t_a U_a`` and the trilinear monomials
``t_a R_ab V_b``.  Over ``Omega`` the ``Z``, ``U``, ``V`` lie in fixed ranges
(Eqs. 20-22): ``min / max_P Z_ab`` are ``k``-cardinality assignments on the
rank-one costs ``-/+ 2 x_ib y_ja`` (:mod:`morphoalign.assignment.partial`,
their certified bounds), and ``U``, ``V`` are sums of ``k`` distinct
coordinates, whose extremes are the sums of the ``k`` smallest / largest.
Every monomial is replaced by the average of its convex-envelope facets
(:mod:`morphoalign.registration.rpm_htb.envelopes`), an affine function below it on
the box; so ``E >= E_l`` with

.. math:: E_l = k \|t\|^2 + g_0^T t + \operatorname{tr}(G_1^T P)
          + \operatorname{tr}(G_2^T R) + g_3 \qquad \text{(Eq. 24)},

which separates: ``min_P tr(G_1^T P)`` over ``Omega`` is one ``k``-cardinality
assignment; ``min tr(G_2^T R)`` over the entry box ``R_lo <= R <= R_hi``
(the constraint ``R in SO(3)`` dropped, as in the paper) is a linear
program whose only constraints are bounds, solved in closed form (each
entry at the bound its coefficient's sign selects); ``min k ||t||^2 + g_0^T
t`` over the box is separable, ``t_a = clip(-g_0a / 2k, t_lo_a, t_hi_a)``.
The sum is a *true* lower bound of ``E`` over the whole box (not only a
quasi-lower bound), up to the validity of the entry ranges of ``R``.

Range of ``R`` (Sec. 5.4, made certified)
-----------------------------------------
The paper precomputes the entries of ``R`` on a regular grid (150 points a
side) over the initial ``r`` box and takes, for a box, their minimum and
maximum over the grid points inside it.  That is not a bound: the extremes
of ``R_ab`` over the box need not lie on grid points.  Here it is widened
into one.  Every entry is 1-Lipschitz in ``r``: ``|R_ab(r) - R_ab(g)| <=
||R(r) - R(g)||_2 = 2 sin(theta/2) <= ||r - g||`` (``theta`` the angle of
``R(g)^T R(r)``, at most ``||r - g||`` by the angle lemma of
:mod:`morphoalign.registration.bijective.bounds`).  If along axis ``a`` the box
``[lo_a, hi_a]`` holds the grid coordinates ``g_first .. g_last`` with step
``s_a``, each point of the box is within ``e_a = max(g_first - lo_a, hi_a -
g_last, s_a / 2)`` of one of them, hence within ``e = ||(e_1, e_2, e_3)||``
of a grid point inside the box, and

.. math:: \min_{\text{grid} \cap \text{box}} R_{ab} - 2 \sin(e/2) \le R_{ab}(r)
          \le \max_{\text{grid} \cap \text{box}} R_{ab} + 2 \sin(e/2).

The result is also intersected with the centre's entries ``+- 2 sin(rho/2)``
(``rho`` the box's half-diagonal; the only range when no grid point falls
inside) and with ``[-1, 1]``.  The stored entries are float32 (rounding
``<= 2^-24``, added to the margin).

Upper bound (Sec. 5.3)
----------------------
The lower bound's ``P`` with ``R`` and ``t`` eliminated (Eq. 27): the
closed-form fit of that matching (:func:`morphoalign.registration.partial.fit.fit_matched`).

Search (Algorithm 1, Sec. 5.6)
------------------------------
:func:`rpm_htb_search` runs the shared engine best first: the live box of
lowest lower bound is bisected along its longest edge and both halves are
bounded; the search stops when the gap meets the tolerance or no live box
above the depth limit is left.  The paper stops as soon as the box it
selects is at the depth limit; the engine instead splits every other live
box down to that depth first (more boxes, never a worse result: both
bounds can only improve).

Normalisation (Secs. 5.5-5.6)
-----------------------------
Both clouds are centred (``sum_i x_i = 0`` makes the range of ``V`` contain
``0``, which the paper needs for Meyer and Floudas' formulas; the facet
enumeration here does not, but the normalisation is kept) and scaled by one
common factor so that the farthest point is at distance 1 ("unit sized");
the default initial ranges are ``r in [-pi, pi]^3`` and ``t in [-3, 3]^3``
in those units.  Energies are reported in the caller's units.

The default ranges hold every optimum: every rotation is ``exp([r])`` with
``||r|| <= pi``, and the optimal translation for a matching ``M`` is ``t* =
ybar_M - R xbar_M`` (normal equations in ``t``), so ``|t*_c| <= ||ybar_M||
+ ||xbar_M|| <= 2`` for points within distance 1 of the origin.  Ranges that
do not contain ``[-pi, pi]^3`` and ``[-2, 2]^3`` may miss every optimum:
the search's bound then holds for the maps of those ranges alone, and the
reported lower bound is 0 (what holds for every map).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from morphoalign.assignment.partial import partial_assignment_nb
from morphoalign.registration.partial.align import solve_partial
from morphoalign.registration.partial.fit import matched_fit_nb
from morphoalign.registration.partial.search import PartialSearch
from morphoalign.registration.partial.seed import refine_partial
from morphoalign.registration.result import PairAlignment, certify
from morphoalign.registration.rpm_htb.envelopes import minorant_nb
from morphoalign.registration.search import Boxes, Evaluation

__all__ = [
    "GRID_POINTS",
    "RotationRangeGrid",
    "CorrespondenceRanges",
    "HtbBound",
    "correspondence_ranges",
    "htb_bounds",
    "unit_scale",
    "HtbProblem",
    "rpm_htb_search",
]

#: Grid points per axis of the precomputed rotation grid (the paper's choice).
GRID_POINTS = 150
#: float32 rounding of stored entries in [-1, 1], with room to spare.
_STORE_ROUNDING = 2.0**-23
_U = 2.0**-53


#: Every optimal translation lies in ``[-2, 2]^3`` for unit-sized clouds (module docstring).
PROVEN_REACH = 2.0


def unit_scale(X: np.ndarray, Y: np.ndarray) -> float:
    """Common factor that makes the farthest point of the centred clouds lie at distance 1."""
    radius = max(float(np.max(np.linalg.norm(X, axis=1))), float(np.max(np.linalg.norm(Y, axis=1))))
    return radius if radius > 0 else 1.0


# ---------------------------------------------------------------------------
# range of R from the range of r
# ---------------------------------------------------------------------------


@njit(cache=True)
def _rodrigues(r, out):
    """``exp([r])`` into ``out`` (3 x 3)."""
    theta = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if theta < 1e-12:
        # second-order series; exact to rounding for such angles
        K = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
        for a in range(3):
            for b in range(3):
                kk = K[a, 0] * K[0, b] + K[a, 1] * K[1, b] + K[a, 2] * K[2, b]
                out[a, b] = (1.0 if a == b else 0.0) + K[a, b] + 0.5 * kk
        return
    w0, w1, w2 = r[0] / theta, r[1] / theta, r[2] / theta
    s = np.sin(theta)
    c = 1.0 - np.cos(theta)
    out[0, 0] = 1.0 - c * (w1 * w1 + w2 * w2)
    out[0, 1] = -s * w2 + c * w0 * w1
    out[0, 2] = s * w1 + c * w0 * w2
    out[1, 0] = s * w2 + c * w0 * w1
    out[1, 1] = 1.0 - c * (w0 * w0 + w2 * w2)
    out[1, 2] = -s * w0 + c * w1 * w2
    out[2, 0] = -s * w1 + c * w0 * w2
    out[2, 1] = s * w0 + c * w1 * w2
    out[2, 2] = 1.0 - c * (w0 * w0 + w1 * w1)


@njit(cache=True)
def _fill_grid(origin, step, count, values):
    R = np.empty((3, 3))
    r = np.empty(3)
    for i in range(count):
        r[0] = origin[0] + i * step[0]
        for j in range(count):
            r[1] = origin[1] + j * step[1]
            for m in range(count):
                r[2] = origin[2] + m * step[2]
                _rodrigues(r, R)
                for e in range(9):
                    values[i, j, m, e] = R[e // 3, e % 3]


@njit(cache=True, nogil=True)
def grid_ranges_nb(values, origin, step, lo, hi, out_lo, out_hi):
    """Certified entry ranges of ``exp([r])`` over the box ``[lo, hi]`` (see the module docstring).

    ``out_lo``, ``out_hi`` (9,) receive row-major bounds of the 9 entries.
    Cost: one pass over the grid points inside the box.
    """
    count = values.shape[0]
    first = np.empty(3, dtype=np.int64)
    last = np.empty(3, dtype=np.int64)
    reach = 0.0
    inside = True
    for a in range(3):
        f = int(np.ceil((lo[a] - origin[a]) / step[a] - 1e-9))
        g = int(np.floor((hi[a] - origin[a]) / step[a] + 1e-9))
        f = max(f, 0)
        g = min(g, count - 1)
        # The coordinates actually used, guarded against the 1e-9 slack above.
        while f <= g and origin[a] + f * step[a] < lo[a]:
            f += 1
        while g >= f and origin[a] + g * step[a] > hi[a]:
            g -= 1
        first[a] = f
        last[a] = g
        if f > g:
            inside = False
        else:
            e = max(origin[a] + f * step[a] - lo[a], hi[a] - (origin[a] + g * step[a]), 0.5 * step[a])
            reach += e * e
    # centre-based range, always valid
    centre = np.empty(3)
    half = 0.0
    for a in range(3):
        centre[a] = 0.5 * (lo[a] + hi[a])
        half += (0.5 * (hi[a] - lo[a])) ** 2
    Rc = np.empty((3, 3))
    _rodrigues(centre, Rc)
    spread = 2.0 * np.sin(0.5 * min(np.sqrt(half), np.pi)) + 8.0 * _U
    for e in range(9):
        out_lo[e] = max(Rc[e // 3, e % 3] - spread, -1.0)
        out_hi[e] = min(Rc[e // 3, e % 3] + spread, 1.0)
    if not inside:
        return
    vmin = np.full(9, np.inf)
    vmax = np.full(9, -np.inf)
    for i in range(first[0], last[0] + 1):
        for j in range(first[1], last[1] + 1):
            for m in range(first[2], last[2] + 1):
                for e in range(9):
                    val = values[i, j, m, e]
                    if val < vmin[e]:
                        vmin[e] = val
                    if val > vmax[e]:
                        vmax[e] = val
    margin = 2.0 * np.sin(0.5 * min(np.sqrt(reach), np.pi)) + _STORE_ROUNDING + 8.0 * _U
    for e in range(9):
        out_lo[e] = max(out_lo[e], vmin[e] - margin)
        out_hi[e] = min(out_hi[e], vmax[e] + margin)


class RotationRangeGrid:
    """The precomputed grid of rotation matrices over an initial box of exponential coordinates.

    Parameters
    ----------
    lower, upper : array_like, shape (3,)
        The initial box of ``r`` (radians).
    points : int
        Grid points per axis (``points^3`` rotations, stored as float32:
        ``36 points^3`` bytes, 121 MB for the paper's 150).
    """

    def __init__(self, lower, upper, points: int = GRID_POINTS):
        lower = np.asarray(lower, dtype=np.float64)
        upper = np.asarray(upper, dtype=np.float64)
        if lower.shape != (3,) or upper.shape != (3,) or np.any(upper <= lower):
            raise ValueError("the rotation box needs lower < upper, shape (3,)")
        if points < 2:
            raise ValueError(f"points must be at least 2, got {points}")
        self.origin = lower.copy()
        self.step = (upper - lower) / (points - 1)
        self.values = np.empty((points, points, points, 9), dtype=np.float32)
        _fill_grid(self.origin, self.step, points, self.values)

    def ranges(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        """Certified ``(R_lo, R_hi)`` (each 3 x 3) of ``exp([r])`` over the box ``[lower, upper]``."""
        lo = np.zeros(9)
        hi = np.zeros(9)
        grid_ranges_nb(self.values, self.origin, self.step, np.asarray(lower, dtype=np.float64),
                       np.asarray(upper, dtype=np.float64), lo, hi)
        return lo.reshape(3, 3), hi.reshape(3, 3)


# ---------------------------------------------------------------------------
# ranges over the correspondences (Eqs. 20-22)
# ---------------------------------------------------------------------------


@dataclass
class CorrespondenceRanges:
    """Ranges over ``Omega`` of ``Z = (-2 X^T P Y)^T``, ``U = -2 Y^T P^T 1`` and ``V = 2 X^T P 1``.

    Attributes
    ----------
    z_lower, z_upper : ndarray, shape (3, 3)
        ``z[a, b]`` bounds ``Z_ab = -2 sum_ij p_ij x_ib y_ja``.
    u_lower, u_upper : ndarray, shape (3,)
    v_lower, v_upper : ndarray, shape (3,)
    """

    z_lower: np.ndarray
    z_upper: np.ndarray
    u_lower: np.ndarray
    u_upper: np.ndarray
    v_lower: np.ndarray
    v_upper: np.ndarray


def correspondence_ranges(X: np.ndarray, Y: np.ndarray, k: int) -> CorrespondenceRanges:
    """The fixed ranges of Eqs. 20-22: 18 ``k``-cardinality assignments and 6 sorts.

    ``min_P Z_ab`` is the cheapest ``k``-matching for the rank-one cost
    ``-2 x_ib y_ja`` (its certified lower bound is used), ``max_P Z_ab`` minus
    the cheapest for ``+2 x_ib y_ja``; a sum of ``k`` coordinates over
    distinct points is extreme at the ``k`` smallest or largest.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    z_lo = np.zeros((3, 3))
    z_hi = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            cost = np.ascontiguousarray(-2.0 * np.outer(X[:, b], Y[:, a]))
            z_lo[a, b] = partial_assignment_nb(cost, k, np.inf).lower if k else 0.0
            z_hi[a, b] = -partial_assignment_nb(-cost, k, np.inf).lower if k else 0.0
    ys = np.sort(Y, axis=0)
    xs = np.sort(X, axis=0)
    small_y, large_y = ys[:k].sum(axis=0), ys[len(Y) - k:].sum(axis=0)
    small_x, large_x = xs[:k].sum(axis=0), xs[len(X) - k:].sum(axis=0)
    slack = 8.0 * (k + 1) * _U * (np.abs(Y).max() + np.abs(X).max()) * max(k, 1)
    return CorrespondenceRanges(z_lower=z_lo, z_upper=z_hi,
                                u_lower=-2.0 * large_y - slack, u_upper=-2.0 * small_y + slack,
                                v_lower=2.0 * small_x - slack, v_upper=2.0 * large_x + slack)


# ---------------------------------------------------------------------------
# the lower bound of one box
# ---------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def htb_lower_bound_nb(X, Y, k, z_lo, z_hi, u_lo, u_hi, v_lo, v_hi, R_lo, R_hi, t_lo, t_hi):
    """Eq. 24 minimised over one box: ``(lower, row_to_col, R_relaxed, t_relaxed)``.

    ``R_lo``, ``R_hi``: certified (3, 3) entry ranges for the box's ``r``
    range; ``t_lo``, ``t_hi`` (3,).  ``O(n_x n_y)`` plus one ``k``-cardinality
    assignment and 21 monomial minorants.
    """
    nx, ny = X.shape[0], Y.shape[0]
    lo2 = np.empty(2)
    hi2 = np.empty(2)
    c2 = np.empty(2)
    lo3 = np.empty(3)
    hi3 = np.empty(3)
    c3 = np.empty(3)
    beta_z = np.zeros((3, 3))  # coefficient of Z_ab
    beta_u = np.zeros(3)  # coefficient of U_a
    gamma_v = np.zeros(3)  # coefficient of V_b (summed over a)
    g0 = np.zeros(3)
    G2 = np.zeros((3, 3))
    g3 = 0.0
    for a in range(3):
        # t_a U_a
        lo2[0], hi2[0], lo2[1], hi2[1] = t_lo[a], t_hi[a], u_lo[a], u_hi[a]
        g3 += minorant_nb(lo2, hi2, 1.0, c2)
        g0[a] += c2[0]
        beta_u[a] = c2[1]
        for b in range(3):
            # R_ab Z_ab
            lo2[0], hi2[0], lo2[1], hi2[1] = R_lo[a, b], R_hi[a, b], z_lo[a, b], z_hi[a, b]
            g3 += minorant_nb(lo2, hi2, 1.0, c2)
            G2[a, b] += c2[0]
            beta_z[a, b] = c2[1]
            # t_a R_ab V_b
            lo3[0], hi3[0] = t_lo[a], t_hi[a]
            lo3[1], hi3[1] = R_lo[a, b], R_hi[a, b]
            lo3[2], hi3[2] = v_lo[b], v_hi[b]
            g3 += minorant_nb(lo3, hi3, 1.0, c3)
            g0[a] += c3[0]
            G2[a, b] += c3[1]
            gamma_v[b] += c3[2]
    # G1_ij = |x_i|^2 + |y_j|^2 - 2 y_j^T beta_z x_i - 2 beta_u . y_j + 2 gamma_v . x_i
    bx = np.empty((nx, 3))  # beta_z x_i
    row = np.empty(nx)
    for i in range(nx):
        s = 0.0
        for a in range(3):
            s += X[i, a] * X[i, a] + 2.0 * gamma_v[a] * X[i, a]
            bx[i, a] = beta_z[a, 0] * X[i, 0] + beta_z[a, 1] * X[i, 1] + beta_z[a, 2] * X[i, 2]
        row[i] = s
    col = np.empty(ny)
    for j in range(ny):
        s = 0.0
        for a in range(3):
            s += Y[j, a] * Y[j, a] - 2.0 * beta_u[a] * Y[j, a]
        col[j] = s
    G1 = np.empty((nx, ny))
    gmax = 0.0
    for i in range(nx):
        for j in range(ny):
            g = row[i] + col[j] - 2.0 * (Y[j, 0] * bx[i, 0] + Y[j, 1] * bx[i, 1] + Y[j, 2] * bx[i, 2])
            G1[i, j] = g
            gmax = max(gmax, abs(g))
    rec = partial_assignment_nb(G1, k, np.inf)
    # min over the t box of k |t|^2 + g0 . t, and over the R box of tr(G2^T R)
    t = np.empty(3)
    qp = 0.0
    for a in range(3):
        ta = -g0[a] / (2.0 * k) if k > 0 else (t_lo[a] if g0[a] > 0 else t_hi[a])
        ta = min(max(ta, t_lo[a]), t_hi[a])
        t[a] = ta
        qp += k * ta * ta + g0[a] * ta
    R = np.empty((3, 3))
    lp = 0.0
    for a in range(3):
        for b in range(3):
            R[a, b] = R_lo[a, b] if G2[a, b] > 0 else R_hi[a, b]
            lp += G2[a, b] * R[a, b]
    # float64 rounding of forming G1 (covered by the kernel's certified bound
    # only for the matrix as rounded) and of the closed forms.
    margin = 16.0 * _U * (k * gmax + abs(qp) + abs(lp) + abs(g3) + 1.0) * (k + 10)
    lower = rec.lower + qp + lp + g3 - margin
    return lower, rec.row_to_col, R, t


@dataclass
class HtbBound:
    """Lower and upper bound of one box (normalised units).

    Attributes
    ----------
    lower : float
        Lower bound of ``E`` over the box (Eq. 24 minimised).
    upper : float
        ``E`` of the lower bound's matching with ``R``, ``t`` eliminated (Eq. 27).
    row_to_col : ndarray of int64, shape (n_x,)
    rotation, translation : ndarray
        The motion of ``upper``.
    relaxed_rotation, relaxed_translation : ndarray
        The relaxed minimisers (``relaxed_rotation`` is generally not orthogonal).
    """

    lower: float
    upper: float
    row_to_col: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    relaxed_rotation: np.ndarray
    relaxed_translation: np.ndarray


def htb_bounds(X, Y, k, ranges: CorrespondenceRanges, grid: RotationRangeGrid, r_lower, r_upper,
               t_lower, t_upper, determinant: int = 1) -> HtbBound:
    """Lower bound (Eq. 24) and upper bound (Eq. 27) of one box of ``(r, t)``.

    ``X``, ``Y`` are the normalised clouds and ``ranges`` their
    :func:`correspondence_ranges` (for ``determinant = -1`` pass ``-X`` and
    its ranges: the reflected component is the search on ``-X``).
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    R_lo, R_hi = grid.ranges(r_lower, r_upper)
    lower, row_to_col, R, t = htb_lower_bound_nb(
        X, Y, int(k), ranges.z_lower, ranges.z_upper, ranges.u_lower, ranges.u_upper,
        ranges.v_lower, ranges.v_upper, np.ascontiguousarray(R_lo), np.ascontiguousarray(R_hi),
        np.asarray(t_lower, dtype=np.float64), np.asarray(t_upper, dtype=np.float64))
    rotation, translation, energy = matched_fit_nb(X, Y, row_to_col, 1)
    return HtbBound(lower=float(lower), upper=float(energy), row_to_col=row_to_col,
                    rotation=determinant * rotation, translation=translation,
                    relaxed_rotation=R, relaxed_translation=t)


# ---------------------------------------------------------------------------
# the search (Algorithm 1 with the 3D initial box) on the shared engine
# ---------------------------------------------------------------------------

#: The paper's maximum branching depth.
MAX_DEPTH = 10
#: The paper's initial ranges in unit-sized coordinates (Sec. 5.6).
ROTATION_RANGE = (-np.pi, np.pi)
TRANSLATION_RANGE = (-3.0, 3.0)


@njit(cache=True, nogil=True)
def _evaluate_boxes_nb(Xs, Y, k, z_lo, z_hi, u_lo, u_hi, v_lo, v_hi, values, origin, step, lower_r, upper_r,
                       lower_t, upper_t, component, out_lower, out_value, out_matching, out_rotation,
                       out_translation):
    R_lo = np.empty(9)
    R_hi = np.empty(9)
    for b in range(lower_r.shape[0]):
        c = component[b]
        X = Xs[c]
        grid_ranges_nb(values, origin, step, lower_r[b], upper_r[b], R_lo, R_hi)
        lower, matching, _, _ = htb_lower_bound_nb(
            X, Y, k, z_lo[c], z_hi[c], u_lo[c], u_hi[c], v_lo[c], v_hi[c],
            R_lo.reshape(3, 3).copy(), R_hi.reshape(3, 3).copy(), lower_t[b], upper_t[b])
        R, t, energy = matched_fit_nb(X, Y, matching, 1)
        out_lower[b] = lower
        out_value[b] = energy
        out_matching[b] = matching
        sign = 1.0 if c == 0 else -1.0
        for a in range(3):
            out_translation[b, a] = t[a]
            for e in range(3):
                # the fit is for the component's cloud (-X when reflected): the map of X is sign * R
                out_rotation[b, a, e] = sign * R[a, e]


class HtbProblem:
    """RPM-HTB (Sec. 5) as a :mod:`~morphoalign.registration.search` problem over boxes of ``(r, t)``.

    Coordinates: ``r`` (radians) then ``t`` (unit-sized lengths), unscaled,
    so that bisecting the longest edge is the paper's rule.  Component 1
    (reflections, when allowed) is the same search on ``-X``.  A box's
    ``lower`` is Eq. 24 minimised (a true lower bound over the box), its
    ``value`` the energy of Eq. 27 for the lower bound's matching.

    Parameters
    ----------
    X, Y : ndarray
        Centred, unit-sized clouds.
    k : int
    rotation_box, translation_box : (ndarray (3,), ndarray (3,))
        Initial ranges of ``r`` and ``t``.
    grid_points : int
        Points per axis of the rotation grid over ``rotation_box``.
    reflection : bool
    """

    dimension = 6
    groups = 1

    def __init__(self, X, Y, k: int, rotation_box, translation_box, *, grid_points: int = GRID_POINTS,
                 reflection: bool = False):
        self.Y = np.ascontiguousarray(Y, dtype=np.float64)
        X = np.ascontiguousarray(X, dtype=np.float64)
        self.k = int(k)
        signs = (1.0, -1.0) if reflection else (1.0,)
        self.Xs = np.ascontiguousarray(np.stack([s * X for s in signs]))
        ranges = [correspondence_ranges(x, self.Y, self.k) for x in self.Xs]
        self.z_lo = np.stack([r.z_lower for r in ranges])
        self.z_hi = np.stack([r.z_upper for r in ranges])
        self.u_lo = np.stack([r.u_lower for r in ranges])
        self.u_hi = np.stack([r.u_upper for r in ranges])
        self.v_lo = np.stack([r.v_lower for r in ranges])
        self.v_hi = np.stack([r.v_upper for r in ranges])
        self.r_box = tuple(np.asarray(b, dtype=np.float64) for b in rotation_box)
        self.t_box = tuple(np.asarray(b, dtype=np.float64) for b in translation_box)
        self.grid = RotationRangeGrid(self.r_box[0], self.r_box[1], points=grid_points)

    def roots(self) -> Boxes:
        lo = np.r_[self.r_box[0], self.t_box[0]]
        hi = np.r_[self.r_box[1], self.t_box[1]]
        count = len(self.Xs)
        return Boxes.roots(np.tile(0.5 * (lo + hi), (count, 1)), 0.5 * (hi - lo), component=np.arange(count))

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance) -> Evaluation:
        m, n = len(boxes), len(self.Xs[0])
        lo = np.ascontiguousarray(boxes.centres - boxes.half_widths)
        hi = np.ascontiguousarray(boxes.centres + boxes.half_widths)
        lower = np.empty(m)
        value = np.empty(m)
        matching = np.empty((m, n), dtype=np.int64)
        rotation = np.empty((m, 3, 3))
        translation = np.empty((m, 3))
        _evaluate_boxes_nb(self.Xs, self.Y, self.k, self.z_lo, self.z_hi, self.u_lo, self.u_hi, self.v_lo, self.v_hi,
                           self.grid.values, self.grid.origin, self.grid.step,
                           np.ascontiguousarray(lo[:, :3]), np.ascontiguousarray(hi[:, :3]),
                           np.ascontiguousarray(lo[:, 3:]), np.ascontiguousarray(hi[:, 3:]),
                           np.ascontiguousarray(boxes.component), lower, value, matching, rotation, translation)
        return Evaluation(lower=lower, value=value, evaluations=m,
                          state={"row_to_col": matching, "rotation": rotation, "translation": translation})


def rpm_htb_search(X, Y, k: int, *, rotation_box=None, translation_box=None, max_depth: int = MAX_DEPTH,
                   rtol: float = 1e-4, atol: float = 0.0, reflection: bool = False,
                   grid_points: int = GRID_POINTS, max_evaluations: int | None = None,
                   deadline: float | None = None) -> PartialSearch:
    """RPM-HTB's branch and bound (Algorithm 1, Sec. 5.6) for centred clouds ``X``, ``Y``.

    The clouds are scaled to unit size (:func:`unit_scale`); best-first: the
    box of lowest lower bound is bisected along its longest edge, both halves
    bounded, until the gap meets ``max(atol, rtol * upper)`` or no box above
    ``max_depth`` splits is left to split.

    Parameters
    ----------
    X, Y : ndarray, shape (n_x, 3), (n_y, 3)
        Centred clouds (any units).
    k : int
    rotation_box : (array_like (3,), array_like (3,)), optional
        Initial range of ``r`` (default ``[-pi, pi]^3``).
    translation_box : (array_like (3,), array_like (3,)), optional
        Initial range of ``t`` *in unit-sized coordinates* (default ``[-3, 3]^3``).
    max_depth : int
    rtol, atol : float
        ``atol`` in the units of ``E`` (of the input clouds).
    reflection : bool
        Also search ``det R = -1`` (the paper: rotations only).
    grid_points : int
    max_evaluations : int, optional
    deadline : float, optional
        A ``time.perf_counter()`` value.

    Returns
    -------
    PartialSearch
        Motions and energies in the input's units; ``lower_bound`` is the
        smallest lower bound over the boxes left (a true lower bound of the
        minimum over the initial ranges, and of the minimum itself when they
        contain ``[-pi, pi]^3`` and ``[-2, 2]^3``; 0 otherwise); ``certified`` is rare (the paper
        stops by depth); ``evaluations`` counts bounded boxes (one
        assignment each) and ``history`` has one entry per iteration (split).
        A budget that ends before the first box gives the seed's pose
        (the roots' centre motion, refined once), lower bound 0, uncertified.
    """
    from morphoalign.registration.search import search

    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    scale = unit_scale(X, Y)
    rotation_box = (np.full(3, ROTATION_RANGE[0]), np.full(3, ROTATION_RANGE[1])) if rotation_box is None \
        else rotation_box
    translation_box = (np.full(3, TRANSLATION_RANGE[0]), np.full(3, TRANSLATION_RANGE[1])) if translation_box is None \
        else translation_box
    problem = HtbProblem(X / scale, Y / scale, k, rotation_box, translation_box, grid_points=grid_points,
                         reflection=reflection)
    unit = scale * scale
    result = search(problem, rtol=rtol, atol=atol / unit, max_depth=max_depth, selection="best", split="longest",
                    batch=1, chunk=2, max_evaluations=max_evaluations, deadline=deadline)
    best = result.best_state
    energy = float(result.upper[0])
    lower = float(min(result.lower[0], energy))
    proven = bool(np.all(problem.r_box[0] <= -np.pi) and np.all(problem.r_box[1] >= np.pi)
                  and np.all(problem.t_box[0] <= -PROVEN_REACH) and np.all(problem.t_box[1] >= PROVEN_REACH))
    if not proven:
        lower = 0.0  # a bound over ranges that may miss every optimum bounds nothing more than E >= 0
    if not best:
        # The budget ended before the first box was bounded: nothing is proven (lower bound 0, the
        # energy's own floor), and the pose is the seed of the roots' centre motion (no rotation, the
        # translation box's centre) with the best fit of its matching.
        centre = 0.5 * (problem.t_box[0] + problem.t_box[1])
        seed = refine_partial(problem.Xs[0], problem.Y, k, np.eye(3), centre, max_iterations=1)
        best = {"rotation": seed.rotation[None], "translation": seed.translation[None],
                "row_to_col": seed.row_to_col[None]}
        energy, lower = seed.energy, 0.0
    # (the fallback's one refinement is not counted: it is no assignment of the search)
    found = certify(result, energy * unit, lower=lower * unit, rtol=rtol, atol=atol, trust_engine=True)
    return PartialSearch(**found.solver_fields(), rotation=best["rotation"][0].copy(),
                         translation=scale * best["translation"][0], permutation=best["row_to_col"][0].copy(),
                         screened=0,
                         history=[(e, float(u[0]) * unit, float(lo[0]) * unit) for e, u, lo in result.history])


def align_rpm_htb(P, Q, *, matches: int | None = None, overlap: float | None = None, rtol: float = 1e-4,
                  atol: float | None = None, reflection: bool = True, max_evaluations: int | None = None,
                  time_limit: float | None = None, max_depth: int | None = None, grid_points: int | None = None,
                  rotation_box=None, translation_box=None) -> PairAlignment:
    """Rigid partial alignment of two clouds by Lian and Zuo's RPM-HTB (:func:`rpm_htb_search`).

    The problem of :func:`morphoalign.registration.partial.search.align_partial`,
    searched by branch and bound on convex envelopes, stopped at ``max_depth``
    (default :data:`MAX_DEPTH`) or when the gap meets ``max(atol, rtol *
    energy)``; its ``lower_bound`` is a true lower bound over the initial box
    (the default box holds every optimum, see the module docstring).

    Parameters
    ----------
    P, Q, matches, overlap, rtol, atol, reflection, max_evaluations, time_limit
        As :func:`~morphoalign.registration.partial.search.align_partial`.
    max_depth, grid_points, rotation_box, translation_box
        Options of :func:`rpm_htb_search`; ``translation_box`` in unit-sized
        coordinates.

    Returns
    -------
    PairAlignment
    """
    def solver(Pn, Qn, k, atol_n, deadline):
        return rpm_htb_search(Pn, Qn, k, rotation_box=rotation_box, translation_box=translation_box,
                              max_depth=MAX_DEPTH if max_depth is None else max_depth, rtol=rtol, atol=atol_n,
                              reflection=reflection, grid_points=GRID_POINTS if grid_points is None else grid_points,
                              max_evaluations=max_evaluations, deadline=deadline)

    return solve_partial(P, Q, solver, matches=matches, overlap=overlap, rtol=rtol, atol=atol, reflection=reflection,
                         time_limit=time_limit, method="rpm-htb", bound="envelopes", max_evaluations=max_evaluations,
                         max_depth=max_depth)
