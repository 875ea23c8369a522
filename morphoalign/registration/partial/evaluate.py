"""Evaluating batches of (rotation, translation) boxes: one ``k``-cardinality assignment at each centre,
screened first with the dual bound of the parent's prices, stopped once it certifies a discard.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from morphoalign.assignment import DISCARDED, SCREENED, SOLVED, TIMED
from morphoalign.assignment.partial import (
    CLOCK_EVERY,
    STOP_ABOVE,
    STOP_TIME,
    clock_nb,
    partial_assignment_nb,
    partial_dual_bound_nb,
    sum_smallest_nb,
)

#: Unit roundoff of float64.
from morphoalign.registration.partial.fit import _U, matched_fit_nb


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
def _screened_nb(b, bound, delta, p, parent_prices, status, lower, value, prices, centre_lower):
    """Record box ``b`` as decided without a solve by ``bound`` (on the exact ``F`` at its centre)."""
    status[b] = SCREENED
    centre_lower[b] = bound
    lower[b] = max(bound - delta, 0.0)
    value[b] = np.inf
    if p >= 0 and parent_prices.shape[0] > 0:
        # its parent's prices, for whatever evaluates it next
        for j in range(prices.shape[1]):
            prices[b, j] = parent_prices[p, j]


@njit(cache=True, nogil=True)
def evaluate_boxes_nb(X, Y, k, rotations, translations, deltas, incumbent, parent_of, parent_prices,
                      screen, inherited, fit_below, status, lower, value, row_to_col, prices, fit_rotation,
                      fit_translation, centre_lower, centre_value, deadline=np.inf):
    """Bound ``F`` at ``m`` box centres (outputs written in place, see :func:`evaluate_boxes`)."""
    nx, ny = X.shape[0], Y.shape[0]
    C = np.empty((nx, ny))
    row_min = np.empty(nx)
    col_min = np.empty(ny)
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
        centre_value[b] = np.inf
        p = parent_of[b]
        if inherited[b] - deltas[b] > incumbent[b]:
            # A bound carried from a nearby evaluation (a bound on the exact F)
            # decides the box before any cost is computed.
            _screened_nb(b, inherited[b], deltas[b], p, parent_prices, status, lower, value, prices, centre_lower)
            continue
        R = rotations[b]
        cmax = _cost_matrix_nb(X, Y, R, translations[b], C)
        # float64 rounding of the costs (relative ~4u each) over k terms.
        rounding = 16.0 * (k + 4) * _U * k * cmax
        margin = deltas[b] + rounding
        # Discard iff F(c) - margin > incumbent.
        threshold = incumbent[b] + margin
        # Each matched pair costs at least its row's (and its column's) minimum:
        # a bound from the cost matrix alone, which decides most far boxes.
        for i in range(nx):
            m = C[i, 0]
            for j in range(1, ny):
                m = min(m, C[i, j])
            row_min[i] = m
        for j in range(ny):
            col_min[j] = C[0, j]
        for i in range(1, nx):
            for j in range(ny):
                col_min[j] = min(col_min[j], C[i, j])
        minima = max(sum_smallest_nb(row_min, k), sum_smallest_nb(col_min, k))
        if minima > threshold:
            _screened_nb(b, max(minima - rounding, inherited[b]), deltas[b], p, parent_prices, status, lower, value,
                         prices, centre_lower)
            continue
        if screen and p >= 0:
            bound = partial_dual_bound_nb(C, k, parent_prices[p])
            if bound > threshold:
                _screened_nb(b, max(bound - rounding, inherited[b]), deltas[b], p, parent_prices, status, lower, value,
                             prices, centre_lower)
                continue
        rec = partial_assignment_nb(C, k, threshold, deadline)
        centre_lower[b] = max(rec.lower - rounding, inherited[b])
        lower[b] = max(centre_lower[b] - deltas[b], 0.0)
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
        centre_value[b] = rec.cost
        for i in range(nx):
            row_to_col[b, i] = rec.row_to_col[i]
        if lower[b] > incumbent[b] or rec.cost > fit_below[b]:
            # discarded after all, or too far from the best for its fit to be worth one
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
    centre_lower : ndarray, shape (m,)
        A certified lower bound on the exact ``F(R_b, t_b)`` (rounding of the
        costs taken out): the solve's, the screening dual bound's or the
        ``inherited`` one, whichever decided.
    centre_value : ndarray, shape (m,)
        ``F(R_b, t_b)`` itself for a solved box (the optimal matching's cost), ``inf`` otherwise.
    """

    status: np.ndarray
    lower: np.ndarray
    value: np.ndarray
    row_to_col: np.ndarray
    prices: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    centre_lower: np.ndarray
    centre_value: np.ndarray


def evaluate_boxes(X, Y, k, rotations, translations, deltas, incumbent, parent_of, parent_prices, *,
                   screen: bool = True, inherited=None, fit_below=np.inf,
                   deadline: float | None = None) -> BoxEvaluations:
    """Certified lower bounds of ``F(R, t) = min_M E(R, t, M)`` minus each box's ``delta``, and feasible values.

    For box ``b`` with centre motion ``(R_b, t_b)`` the cost matrix is
    ``C_ij = ||R_b x_i + t_b - y_j||^2``.  The box is discarded (its bound
    exceeds ``incumbent``) without a solve when the dual bound ``L`` of its
    parent's prices (:func:`morphoalign.assignment.partial.partial_dual_bound`)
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
    incumbent : float or ndarray, shape (m,)
        Discard level, one for all boxes or one per box.
    parent_of : ndarray of int64, shape (m,)
        Row of ``parent_prices`` for screening, ``-1`` for none.
    parent_prices : ndarray, shape (p, n_y)
    screen : bool
    inherited : ndarray, shape (m,), optional
        A lower bound on the exact ``F(R_b, t_b)`` already known (carried from
        a nearby centre); a box it decides costs no cost matrix.
    fit_below : float or ndarray, shape (m,)
        Fit a solved matching's own motion only when its cost is at most this
        (the fit is what offers incumbents; default: always).
    deadline : float, optional
        ``time.perf_counter()`` value: the clock is read every
        :data:`~morphoalign.assignment.partial.CLOCK_EVERY` cost entries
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
                         rotation=np.zeros((m, 3, 3)), translation=np.zeros((m, 3)),
                         centre_lower=np.zeros(m), centre_value=np.full(m, np.inf))
    inherited = np.full(m, -np.inf) if inherited is None else np.asarray(inherited, dtype=np.float64)
    evaluate_boxes_nb(X, Y, int(k), np.ascontiguousarray(rotations, dtype=np.float64),
                      np.ascontiguousarray(translations, dtype=np.float64),
                      np.ascontiguousarray(deltas, dtype=np.float64),
                      np.ascontiguousarray(np.broadcast_to(np.asarray(incumbent, dtype=np.float64), (m,))),
                      np.ascontiguousarray(parent_of, dtype=np.int64),
                      np.ascontiguousarray(parent_prices, dtype=np.float64), bool(screen),
                      np.ascontiguousarray(np.broadcast_to(inherited, (m,))),
                      np.ascontiguousarray(np.broadcast_to(np.asarray(fit_below, dtype=np.float64), (m,))),
                      out.status, out.lower, out.value, out.row_to_col, out.prices, out.rotation, out.translation,
                      out.centre_lower, out.centre_value, np.inf if deadline is None else float(deadline))
    return out
