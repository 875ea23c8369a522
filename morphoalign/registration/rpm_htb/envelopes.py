r"""Affine minorants of bilinear and trilinear monomials over boxes (RPM-HTB, Lian & Zuo, Section 3).

A *monomial* here is ``f(x) = s x_1 x_2 ... x_d`` (``d = 2`` bilinear, ``d = 3``
trilinear, a real ``scale`` ``s``) on a box ``lo <= x <= hi``.  RPM-HTB
replaces each such term of its energy by one affine function ``g <= f``
on the box, so that the relaxed energy separates into a linear assignment
and small convex problems.  This module computes that affine function.

Vertex polyhedrality
--------------------
``f - g`` is multilinear for every affine ``g`` (affine in each variable
when the others are fixed), so its minimum over the box is attained at a
vertex: *an affine ``g`` is below ``f`` on the whole box if and only if it
is below ``f`` at the ``2^d`` vertices.*  Consequently the convex envelope
of ``f`` is the lower convex hull of the lifted vertices ``(v, f(v))``
(Rikun 1997), and its facets are the affine functions that interpolate
``f`` at ``d + 1`` affinely independent vertices and lie below it at the
others.

Construction
------------
:func:`monomial_facets` enumerates every ``(d + 1)``-subset of vertices,
interpolates, keeps the functions below ``f`` at all vertices and removes
duplicates: these are the facets of the envelope (solved in the box's unit
coordinates, so that thin boxes are as well conditioned as wide ones).  For ``d = 2`` they are
the two McCormick inequalities

.. math:: xy \ge \underline{x} y + x \underline{y} - \underline{x}\,\underline{y},
          \qquad xy \ge \overline{x} y + x \overline{y} - \overline{x}\,\overline{y};

for ``d = 3`` they are Meyer and Floudas' facets, whose number (five or
six) depends on the signs of the bounds.  Following the paper (Eqs. 1-2),
the minorant is their *average*: an affine function (so that the relaxed
energy stays separable) below ``f`` because each facet is.  For ``d = 2``
the average is the paper's (A.1),

.. math:: (xy)_l = \tfrac12 (\underline{x} + \overline{x}) y
          + \tfrac12 (\underline{y} + \overline{y}) x
          - \tfrac12 (\underline{x}\,\underline{y} + \overline{x}\,\overline{y}),

with ``0 <= xy - (xy)_l <= (xbar - xlo)(ybar - ylo)`` on the box
(Appendix A: it converges when *one* range shrinks); for ``d = 3`` the
average converges when two of the three ranges shrink (Proposition 4).
A variable whose range is a single value is a constant factor: the
monomial is then handled in the remaining dimensions (coefficient 0 for the
fixed variable).

Certification
-------------
After averaging, ``g`` is evaluated at every vertex and lowered by the
largest excess ``g(v) - f(v)`` (float64 rounding of the interpolation) plus
a rounding margin, so the returned minorant is below ``f`` at every vertex
and hence, by the argument above, on the whole box.

Complexity
----------
``C(2^d, d + 1)`` candidate facets per monomial (at most 70 for trilinear,
4 for bilinear), each a precomputed ``(d + 1)``-square inverse applied to
vertex values and checked at ``2^d`` vertices: about a microsecond per
trilinear monomial.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
from numba import njit

__all__ = [
    "Minorants",
    "monomial_minorants",
    "monomial_facets",
    "minorant_nb",
    "bilinear_average",
]

#: Unit roundoff of float64.
_U = 2.0**-53
#: Largest number of variables of a monomial.
MAX_DEGREE = 3


@dataclass
class Minorants:
    """Affine minorants ``g_k(x) = coefficients[k] . x + constants[k] <= s_k prod_a x_a`` on boxes.

    Attributes
    ----------
    coefficients : ndarray, shape (m, d)
    constants : ndarray, shape (m,)
    """

    coefficients: np.ndarray
    constants: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``g_k(x_k)`` for points ``x`` of shape (m, d) (or (d,) broadcast)."""
        return np.sum(self.coefficients * np.asarray(x, dtype=np.float64), axis=-1) + self.constants


def _interpolation_tables(dimension: int) -> tuple[np.ndarray, np.ndarray]:
    """Every affinely independent ``(d + 1)``-subset of the unit cube's vertices, with its inverse.

    Vertex ``m`` of ``{0, 1}^d`` has coordinates ``u_q = (m >> q) & 1``.  For a
    subset ``S`` (rows of ``subsets``) the affine function through the values
    ``f(v), v in S`` has coefficients ``inverses[s] @ f[S]`` (``u``
    coefficients, then the constant).  Precomputed once: the interpolation
    systems of every box are these, in unit coordinates.
    """
    vertices = np.array([[(m >> q) & 1 for q in range(dimension)] for m in range(1 << dimension)], dtype=float)
    subsets, inverses = [], []
    for subset in combinations(range(1 << dimension), dimension + 1):
        A = np.c_[vertices[list(subset)], np.ones(dimension + 1)]
        if abs(np.linalg.det(A)) > 0.5:  # 0/1 matrices: determinants are integers
            subsets.append(subset)
            inverses.append(np.linalg.inv(A))
    return np.array(subsets, dtype=np.int64), np.array(inverses)


_SUBSETS_1, _INVERSES_1 = _interpolation_tables(1)
_SUBSETS_2, _INVERSES_2 = _interpolation_tables(2)
_SUBSETS_3, _INVERSES_3 = _interpolation_tables(3)


@njit(cache=True, nogil=True)
def _tables(na):
    if na == 1:
        return _SUBSETS_1, _INVERSES_1
    if na == 2:
        return _SUBSETS_2, _INVERSES_2
    return _SUBSETS_3, _INVERSES_3


@njit(cache=True, nogil=True)
def _facets(lo, hi, scale):
    """Facets of the lower hull of ``scale * prod x`` over the box, in the box's varying variables.

    Computed in unit coordinates ``u_a = (x_a - lo_a) / (hi_a - lo_a)`` (vertices
    in ``{0, 1}^d'``, so the interpolation systems are well conditioned
    whatever the widths).  Returns ``(active, facets, count, vertices,
    values)``: ``active`` lists the variables whose range is not a single
    value (``d'`` of them), ``facets`` (``count`` rows) holds ``(coefficients
    of the active variables, constant)`` *in x*, and ``vertices`` (``2^d'``
    rows, full coordinates) with ``values = f(v)``.
    """
    d = lo.shape[0]
    active = np.empty(d, dtype=np.int64)
    na = 0
    for a in range(d):
        if hi[a] > lo[a]:
            active[na] = a
            na += 1
    active = active[:na]
    nv = 1 << na
    vertices = np.empty((nv, d))
    values = np.empty(nv)
    vmax = 0.0
    for m in range(nv):
        val = scale
        for a in range(d):
            vertices[m, a] = lo[a]
        for q in range(na):
            if (m >> q) & 1:
                vertices[m, active[q]] = hi[active[q]]
        for a in range(d):
            val *= vertices[m, a]
        values[m] = val
        vmax = max(vmax, abs(val))
    tol = 1e-12 * max(vmax, 1e-300)
    # At most C(nv, na + 1) candidate facets (70 for na = 3).
    facets = np.empty((70, na + 1))
    count = 0
    if na == 0:
        facets[0, 0] = values[0]
        return active, facets, 1, vertices, values
    subsets, inverses = _tables(na)
    c = np.empty(na + 1)
    for s in range(subsets.shape[0]):
        for r in range(na + 1):
            acc = 0.0
            for q in range(na + 1):
                acc += inverses[s, r, q] * values[subsets[s, q]]
            c[r] = acc
        below = True
        for m in range(nv):
            g = c[na]
            for q in range(na):
                if (m >> q) & 1:
                    g += c[q]
            if g > values[m] + tol:
                below = False
                break
        if not below:
            continue
        new = True
        for f in range(count):
            same = True
            for q in range(na + 1):
                if abs(facets[f, q] - c[q]) > 1e-9 * (vmax + abs(c[q])):
                    same = False
                    break
            if same:
                new = False
                break
        if new:
            facets[count] = c
            count += 1
    # back to x: g = sum_q c_q (x_q - lo_q) / w_q + c_0
    for f in range(count):
        for q in range(na):
            a = active[q]
            coef = facets[f, q] / (hi[a] - lo[a])
            facets[f, na] -= coef * lo[a]
            facets[f, q] = coef
    return active, facets, count, vertices, values


@njit(cache=True, nogil=True)
def minorant_nb(lo, hi, scale, coefficients):
    """Average of the envelope facets of ``scale * prod_a x_a`` on ``[lo, hi]``, certified below it.

    Parameters
    ----------
    lo, hi : float64 (d,), ``d <= 3``, ``lo <= hi``
    scale : float
    coefficients : float64 (d,)
        Output: the minorant's coefficients (0 for variables of zero range).

    Returns
    -------
    float
        The minorant's constant term.
    """
    d = lo.shape[0]
    active, facets, count, vertices, values = _facets(lo, hi, scale)
    na = active.shape[0]
    for a in range(d):
        coefficients[a] = 0.0
    constant = 0.0
    if count == 0:
        # Not reached (the lifted vertices always have a lower hull); the
        # smallest vertex value is a valid constant minorant.
        return values.min() - 8.0 * _U * np.abs(values).max()
    for f in range(count):
        for q in range(na):
            coefficients[active[q]] += facets[f, q]
        constant += facets[f, na]
    for a in range(d):
        coefficients[a] /= count
    constant /= count
    # Lower by the largest excess at a vertex (float64 rounding), plus a margin
    # for evaluating g at a point of the box: |g| <= sum |c_a| |x_a| + |constant|.
    excess = 0.0
    size = abs(constant)
    for a in range(d):
        size += abs(coefficients[a]) * max(abs(lo[a]), abs(hi[a]))
    vmax = 0.0
    for m in range(vertices.shape[0]):
        g = constant
        for a in range(d):
            g += coefficients[a] * vertices[m, a]
        excess = max(excess, g - values[m])
        vmax = max(vmax, abs(values[m]))
    return constant - excess - 8.0 * (d + 2) * _U * (size + vmax)


@njit(cache=True, nogil=True)
def _minorants_nb(lower, upper, scales, coefficients, constants):
    for k in range(lower.shape[0]):
        constants[k] = minorant_nb(lower[k], upper[k], scales[k], coefficients[k])


def _boxes(lower, upper):
    lo = np.ascontiguousarray(np.atleast_2d(lower), dtype=np.float64)
    hi = np.ascontiguousarray(np.atleast_2d(upper), dtype=np.float64)
    if lo.shape != hi.shape or lo.shape[1] < 1 or lo.shape[1] > MAX_DEGREE:
        raise ValueError(f"lower and upper must have the same shape (m, d) with 1 <= d <= {MAX_DEGREE}, "
                         f"got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("lower and upper must be finite")
    if np.any(hi < lo):
        raise ValueError("lower must not exceed upper")
    return lo, hi


def monomial_minorants(lower, upper, scale=1.0) -> Minorants:
    """Averaged-envelope affine minorants of ``scale * prod_a x_a`` on ``m`` boxes.

    Parameters
    ----------
    lower, upper : array_like, shape (m, d) or (d,)
        Box bounds per monomial, ``d = 2`` (bilinear) or ``3`` (trilinear).
    scale : float or array_like, shape (m,)
        Coefficient ``s`` of each monomial (any sign).

    Returns
    -------
    Minorants
        ``g_k(x) <= s_k prod_a x_a`` for every ``x`` in box ``k`` (certified,
        module docstring).

    Notes
    -----
    ``O(m C(2^d, d + 1) d^3)``.
    """
    lo, hi = _boxes(lower, upper)
    m, d = lo.shape
    scales = np.ascontiguousarray(np.broadcast_to(np.asarray(scale, dtype=np.float64), (m,)))
    coefficients = np.zeros((m, d))
    constants = np.zeros(m)
    _minorants_nb(lo, hi, scales, coefficients, constants)
    return Minorants(coefficients=coefficients, constants=constants)


def monomial_facets(lower, upper, scale: float = 1.0) -> np.ndarray:
    """Facets of the convex envelope of ``scale * prod_a x_a`` on one box.

    Returns
    -------
    ndarray, shape (f, d + 1)
        Rows ``(c_1, ..., c_d, c_0)``: the envelope is ``max_rows c . x + c_0``
        on the box.  Variables of zero range get coefficient 0.
    """
    lo, hi = _boxes(lower, upper)
    if lo.shape[0] != 1:
        raise ValueError("monomial_facets takes a single box")
    active, facets, count, _, _ = _facets(lo[0], hi[0], float(scale))
    d = lo.shape[1]
    out = np.zeros((count, d + 1))
    out[:, active] = facets[:count, : len(active)]
    out[:, d] = facets[:count, len(active)]
    return out


def bilinear_average(x_lower, x_upper, y_lower, y_upper):
    """Closed form (A.1) of the averaged McCormick minorant of ``x y``: ``(a, b, c)`` with ``xy >= a x + b y + c``.

    ``a = (ylo + yhi) / 2``, ``b = (xlo + xhi) / 2``, ``c = -(xlo ylo + xhi yhi) / 2``
    (exact in real arithmetic; :func:`monomial_minorants` also certifies float rounding).
    """
    a = 0.5 * (np.asarray(y_lower) + np.asarray(y_upper))
    b = 0.5 * (np.asarray(x_lower) + np.asarray(x_upper))
    c = -0.5 * (np.asarray(x_lower) * np.asarray(y_lower) + np.asarray(x_upper) * np.asarray(y_upper))
    return a, b, c
