"""The ``n_p``-cardinality assignment by the fastest exact kernel of the package for each shape of problem.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from morphoalign.assignment.partial import partial_assignment
from morphoalign.assignment.square import RELATIVE_RESOLUTION, linear_assignment

# --------------------------------------------------------------------------------------------------
# Transformation families
# --------------------------------------------------------------------------------------------------


#: Largest square assignment given to the auction kernel (its resolution is 1e-9 of the cost spread up to ~1100).
_AUCTION_SIZE = 1000


@dataclass
class PartialMatching:
    """An optimal ``k``-cardinality matching: ``rows[t]`` matched to ``cols[t]``.

    ``value`` is its cost; ``lower`` a certified lower bound on the minimum
    (``value`` itself for an exact solver, less its resolution otherwise).
    """

    rows: np.ndarray
    cols: np.ndarray
    value: float
    lower: float


def best_partial_matching(cost: np.ndarray, matches: int) -> PartialMatching:
    """Minimum-cost matching of exactly ``matches`` pairs in an ``m x n`` cost matrix.

    ``min sum_ij c_ij p_ij`` over 0/1 ``p`` with at most one 1 per row and per
    column and ``sum p = k``, by the fastest exact kernel for the case
    (measured on RPM-HTB's costs, ``benchmarks/results/rpm2d.txt``):

    * ``k = m = n``: the auction of :func:`morphoalign.assignment.square.linear_assignment`
      (exact to ``RELATIVE_RESOLUTION`` of the cost spread, which ``lower`` subtracts);
    * ``k = min(m, n) < max(m, n)``: scipy's rectangular shortest augmenting path;
    * ``k < min(m, n)``: :func:`morphoalign.assignment.partial.partial_assignment`
      (successive shortest paths, certified ``lower``).
    """
    cost = np.asarray(cost, dtype=np.float64)
    m, n = cost.shape
    if not 0 <= matches <= min(m, n):
        raise ValueError(f"matches must lie in [0, {min(m, n)}], got {matches}")
    if matches == 0:
        return PartialMatching(np.zeros(0, np.int64), np.zeros(0, np.int64), 0.0, 0.0)
    if m == n == matches and m <= _AUCTION_SIZE:
        solved = linear_assignment(cost)
        value = float(solved.cost)
        spread = float(cost.max() - cost.min())
        return PartialMatching(np.arange(m, dtype=np.int64), solved.permutation.astype(np.int64), value,
                               value - 2.0 * RELATIVE_RESOLUTION * spread)
    if matches < min(m, n):
        solved = partial_assignment(cost, matches)
        rows = np.flatnonzero(solved.row_to_col >= 0)
        return PartialMatching(rows.astype(np.int64), solved.row_to_col[rows].astype(np.int64), float(solved.cost),
                               min(float(solved.lower), float(solved.cost)))
    rows, cols = linear_sum_assignment(cost)
    value = float(cost[rows, cols].sum())
    return PartialMatching(rows.astype(np.int64), cols.astype(np.int64), value, value)
