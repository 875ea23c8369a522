r"""Exact k-cardinality assignment: the cheapest ``k`` one-to-one matches in a rectangular matrix.

Problem
-------
For a real cost matrix ``C`` (``n_x x n_y``) and a number of matches
``0 <= k <= min(n_x, n_y)``, find a *partial matching* ``M`` (a set of ``k``
pairs ``(i, j)`` using every row and every column at most once) minimising

.. math:: \operatorname{cost}(M) = \sum_{(i, j) \in M} C_{ij}.

This is the correspondence step of partial registration (Lian & Zuo,
RPM-HTB): ``C_ij = ||R x_i + t - y_j||^2`` for a fixed rigid motion, or the
linear part of a relaxed energy.  ``k = n_x = n_y`` is the ordinary (square)
assignment problem.

Equivalent square problem
-------------------------
:func:`padded_cost_matrix` builds the ``N x N`` matrix, ``N = n_x + n_y - k``,

.. math:: \begin{pmatrix} C - c_0 & 0_{n_x \times (n_x - k)} \\
                          0_{(n_y - k) \times n_y} & \mu \, 1 \end{pmatrix},
          \qquad c_0 = \min C, \ \mu = \max(C - c_0, 1) ,

whose optimal assignments restricted to the top-left block are exactly the
optimal ``k``-matchings.  Counting rows and columns, a perfect matching
that uses ``q`` entries of the bottom-right block matches ``k + q`` real
pairs; the shifted costs are non-negative, so its cost is at least that of
the best ``k``-matching plus ``q mu``: with ``mu > 0`` the optimum has
``q = 0`` and exactly ``k`` real pairs.  This is the reference the tests and
the benchmark solve with ``scipy.optimize.linear_sum_assignment``
(:func:`scipy_partial_assignment`).

Algorithm
---------
Successive shortest augmenting paths on the bipartite flow network
``source -> rows -> columns -> sink`` (unit capacities), ``k`` augmentations,
each a dense Dijkstra over the columns with reduced costs (Jonker-Volgenant
style, ``O(n_y)`` per scanned row).  Dual variables: a potential ``u_i`` per
matched row, a common value ``lambda`` for the free rows, column prices
``v_j <= 0`` with ``v_j = 0`` on free columns, and at every moment

.. math:: C_{ij} \ge u_i + v_j \quad (\text{all } i, j), \qquad
          C_{ij} = u_i + v_j \quad ((i, j) \text{ matched}), \qquad
          u_i \le \lambda \ (i \text{ matched}).

The free rows enter each Dijkstra together through the column minima
``m_j = min_{i free} C_ij`` (kept up to date as rows leave the free set), so
an augmentation costs ``O(n_y)`` plus ``O(n_y)`` per matched row it scans.
After ``l`` augmentations the matching is an optimal ``l``-matching and
``lambda_l`` is the cost of the ``l``-th augmentation; augmentation costs
of a min-cost flow never decrease (its cost is convex in the flow value), so

.. math:: \operatorname{opt}_k \ge \operatorname{opt}_l + (k - l) \lambda_l

at every stage: a solve can stop early once this exceeds a threshold
(``decide_above``), which is how a branch and bound discards a box without
finishing the matching.

Certified bounds
----------------
For *any* column prices ``v`` let ``u_i(v) = min_j (C_ij - v_j)``.  Every
``k``-matching ``M`` then costs

.. math:: \sum_{(i,j) \in M} C_{ij} \ge \sum_{i \in \mathrm{rows}(M)} u_i(v)
          + \sum_{j \in \mathrm{cols}(M)} v_j \ge
          \underbrace{\textstyle\sum_{k \text{ smallest}} u(v)
          + \sum_{k \text{ smallest}} v}_{\text{dual bound}(v)}

(weak duality of the matching LP, whose vertices are integral).  At the
end of the solve the potentials make this bound equal to the optimum, so
:func:`partial_dual_bound` with a nearby problem's ``prices`` bounds a new
cost matrix in ``O(n_x n_y)`` without solving it.  The ``lower`` field of a
result is this bound evaluated on the solve's own prices with a float64
rounding margin added, hence a certified lower bound on the minimum; the
``cost`` of the returned matching is an upper bound.  Their difference is a
few units in the last place of ``k max|C|`` for a completed solve.

Complexity
----------
``O(k n_y)`` plus ``O(n_y)`` per scanned row; at most ``O(k n_x n_y)``.
Forming the dual bound costs ``O(n_x n_y + (n_x + n_y) log(n_x + n_y))``.
The :func:`scipy_partial_assignment` reference solves the
``(n_x + n_y - k)``-square padded problem (``benchmarks/bench_partial_assignment.py``).

Deadline
--------
A solve given a ``deadline`` (a ``time.perf_counter()`` value) reads the
clock after every ``2^16`` cost-matrix entries scanned and stops
(``stop == STOP_TIME``) once it has passed, so a time limit is kept to
within that much work even inside one large solve.  Its ``lower`` is then
the dual bound of the prices reached, still a certified lower bound (the
bound holds for *any* prices), and there is no complete matching.

Numba use
---------
The ``*_nb`` kernels are ``@njit(cache=True, nogil=True)`` for C-contiguous
``float64`` matrices and can be called from other jitted code; they return
the named tuple :data:`PartialAssignmentRecord` or a float.  The Python
functions validate their inputs and return :class:`PartialAssignment`.
Deterministic: ties are broken by the lowest index.
"""

from __future__ import annotations

import time
from collections import namedtuple
from dataclasses import dataclass

import numpy as np
from numba import njit, objmode

__all__ = [
    "STOP_OPTIMAL",
    "STOP_ABOVE",
    "STOP_TIME",
    "PartialAssignment",
    "PartialAssignmentRecord",
    "partial_assignment",
    "partial_assignment_nb",
    "partial_dual_bound",
    "partial_dual_bound_nb",
    "padded_cost_matrix",
    "scipy_partial_assignment",
]

#: Stop codes (field ``stop``).
STOP_OPTIMAL = 0  #: ``k`` matches found, optimal
STOP_ABOVE = 1  #: stopped early: ``lower > decide_above`` was certified; no complete matching

STOP_TIME = 2  #: stopped at the deadline; ``lower`` is still certified; no complete matching

STOP_NAMES = {STOP_OPTIMAL: "optimal", STOP_ABOVE: "above", STOP_TIME: "time"}

#: Cost-matrix entries scanned between two readings of the clock (one reading costs about a microsecond).
CLOCK_EVERY = 2**16

#: Unit roundoff of float64.
_U = 2.0**-53

#: Record returned by :func:`partial_assignment_nb`; fields as in :class:`PartialAssignment`.
PartialAssignmentRecord = namedtuple(
    "PartialAssignmentRecord",
    ["row_to_col", "col_to_row", "cost", "lower", "prices", "augmentations", "stop"],
)


@dataclass
class PartialAssignment:
    """The cheapest ``k`` one-to-one matches of a cost matrix.

    Attributes
    ----------
    row_to_col : ndarray of int64, shape (n_x,)
        ``row_to_col[i]`` is the column matched to row ``i``, ``-1`` when row
        ``i`` is unmatched.  Exactly ``k`` entries are ``>= 0`` when
        ``stop == STOP_OPTIMAL``.
    col_to_row : ndarray of int64, shape (n_y,)
        The inverse map (``-1`` for unmatched columns).
    cost : float
        ``sum_i C[i, row_to_col[i]]`` over the matched rows: an upper bound on
        the minimum (``inf`` when the solve stopped early).
    lower : float
        Certified lower bound on the minimum over all ``k``-matchings
        (float64 rounding included); equal to ``cost`` up to a few ulps of
        ``k max|C|`` for a completed solve.
    prices : ndarray of float64, shape (n_y,)
        Column prices ``v`` (``<= 0``, zero on unmatched columns): pass them
        to :func:`partial_dual_bound` to bound a nearby cost matrix.
    augmentations : int
        Augmenting paths found (``k`` for a completed solve).
    stop : int
        ``STOP_OPTIMAL``, ``STOP_ABOVE`` or ``STOP_TIME``.
    """

    row_to_col: np.ndarray
    col_to_row: np.ndarray
    cost: float
    lower: float
    prices: np.ndarray
    augmentations: int
    stop: int

    def __post_init__(self):
        # Records from the jitted kernel carry numpy scalars.
        self.cost = float(self.cost)
        self.lower = float(self.lower)
        self.augmentations = int(self.augmentations)
        self.stop = int(self.stop)

    @property
    def matches(self) -> int:
        """Number of matched pairs."""
        return int(np.count_nonzero(self.row_to_col >= 0))

    @property
    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, cols)`` of the matched pairs, rows increasing."""
        rows = np.flatnonzero(self.row_to_col >= 0)
        return rows, self.row_to_col[rows]

    @property
    def stop_name(self) -> str:
        """``"optimal"`` or ``"above"``."""
        return STOP_NAMES[self.stop]


# ---------------------------------------------------------------------------
# kernels
# ---------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def sum_smallest_nb(values, k):
    """Sum of the ``k`` smallest entries (``O(m log m)``)."""
    if k == 0:
        return 0.0
    s = np.sort(values)
    total = 0.0
    for a in range(k):
        total += s[a]
    return total


@njit(cache=True, nogil=True)
def partial_dual_bound_nb(cost, k, prices):
    """Jitted :func:`partial_dual_bound` (``cost`` float64 C-contiguous, ``prices`` float64 (n_y,))."""
    nx, ny = cost.shape
    if k == 0:
        return 0.0
    # u_i(v) = min_j (C_ij - v_j), column-outer so that the inner loop over
    # rows has no loop-carried dependency (vectorised).
    u = np.full(nx, np.inf)
    cmax = 0.0
    for i in range(nx):
        for j in range(ny):
            val = cost[i, j] - prices[j]
            if val < u[i]:
                u[i] = val
            a = abs(cost[i, j])
            if a > cmax:
                cmax = a
    vmax = 0.0
    for j in range(ny):
        a = abs(prices[j])
        if a > vmax:
            vmax = a
    total = sum_smallest_nb(u, k) + sum_smallest_nb(prices.copy(), k)
    # Each u_i is one rounded subtraction; the 2k-term sum adds 2k roundings
    # of partial sums bounded by 2 k (cmax + vmax).
    margin = 4.0 * (k + 2) * _U * k * (cmax + 2.0 * vmax)
    return total - margin


@njit(cache=True)
def clock_nb():
    """``time.perf_counter()`` from jitted code (a short object-mode block, holding the GIL for it alone).

    Not ``nogil`` itself: the object-mode block takes the GIL wherever it is
    called from, and the kernels calling it still run without it otherwise.
    """
    with objmode(now="float64"):
        now = time.perf_counter()
    return now


@njit(cache=True, nogil=True)
def partial_assignment_nb(cost, k, decide_above, deadline=np.inf):
    """Jitted :func:`partial_assignment`.

    Parameters
    ----------
    cost : float64 C-contiguous (n_x, n_y)
        Finite costs (the wrapper checks).
    k : int
        Matches, ``0 <= k <= min(n_x, n_y)``.
    decide_above : float
        Stop as soon as the running lower bound exceeds it (``inf``: never).
    deadline : float
        ``time.perf_counter()`` value at which to stop (``STOP_TIME``; ``inf``: never).

    Returns
    -------
    PartialAssignmentRecord
    """
    nx, ny = cost.shape
    row_to_col = np.full(nx, -1, dtype=np.int64)
    col_to_row = np.full(ny, -1, dtype=np.int64)
    v = np.zeros(ny)
    if k == 0:
        return PartialAssignmentRecord(row_to_col, col_to_row, 0.0, 0.0, v, 0, STOP_OPTIMAL)

    u = np.zeros(nx)
    # Free rows as a compact list (position of each row in it, -1 once matched).
    free_rows = np.arange(nx).astype(np.int64)
    free_pos = np.arange(nx).astype(np.int64)
    n_free = nx
    # Column minima over the free rows and their (lowest-index) argmin.
    col_min = np.empty(ny)
    col_arg = np.empty(ny, dtype=np.int64)
    for j in range(ny):
        col_min[j] = cost[0, j]
        col_arg[j] = 0
    for i in range(1, nx):
        for j in range(ny):
            if cost[i, j] < col_min[j]:
                col_min[j] = cost[i, j]
                col_arg[j] = i
    lam = col_min.min()

    dist = np.empty(ny)
    pred = np.empty(ny, dtype=np.int64)  # row that set dist[j]; -1: a free row (col_arg[j])
    todo = np.empty(ny, dtype=np.int64)  # unpopped columns in todo[:n_todo]
    popped = np.empty(ny, dtype=np.int64)  # popped columns in order
    row_dist = np.empty(nx)
    scanned = np.empty(nx, dtype=np.int64)

    matched_cost = 0.0
    augmentations = 0
    stop = STOP_OPTIMAL
    timed = deadline < np.inf
    work = 0
    for _ in range(k):
        if timed and work >= CLOCK_EVERY:
            work = 0
            if clock_nb() > deadline:
                return PartialAssignmentRecord(row_to_col, col_to_row, np.inf, partial_dual_bound_nb(cost, k, v), v,
                                               augmentations, STOP_TIME)
        # Dijkstra from all free rows at once (reduced cost of source -> free row is 0).
        best = np.inf
        best_pos = 0
        for j in range(ny):
            d = col_min[j] - lam - v[j]
            dist[j] = d
            pred[j] = -1
            todo[j] = j
            if d < best:
                best = d
                best_pos = j
        n_todo = ny
        n_popped = 0
        n_scanned = 0
        while True:
            # Pop the unpopped column of smallest distance (lowest index on ties:
            # todo keeps increasing order until the first swap, and ties after
            # that are broken by position, which is still deterministic).
            j = todo[best_pos]
            dj = dist[j]
            n_todo -= 1
            todo[best_pos] = todo[n_todo]
            popped[n_popped] = j
            n_popped += 1
            i = col_to_row[j]
            if i < 0:
                end = j
                total = dj
                break
            row_dist[i] = dj
            scanned[n_scanned] = i
            n_scanned += 1
            work += n_todo
            shift = dj - u[i]
            best = np.inf
            best_pos = 0
            for pos in range(n_todo):
                jj = todo[pos]
                d = shift + cost[i, jj] - v[jj]
                if d < dist[jj]:
                    dist[jj] = d
                    pred[jj] = i
                else:
                    d = dist[jj]
                if d < best:
                    best = d
                    best_pos = pos
        work += ny
        # Potentials: popped columns fall by (total - dist), scanned rows rise.
        for a in range(n_popped):
            jj = popped[a]
            v[jj] -= total - dist[jj]
        for a in range(n_scanned):
            ii = scanned[a]
            u[ii] += total - row_dist[ii]
        lam += total
        # Augment along the predecessor chain back to a free row.
        j = end
        while True:
            i = pred[j]
            if i < 0:
                i = col_arg[j]
            previous = row_to_col[i]
            row_to_col[i] = j
            col_to_row[j] = i
            if previous < 0:
                start_row = i
                break
            j = previous
        u[start_row] = lam
        augmentations += 1
        # The starting row leaves the free set; columns whose minimum it held
        # are rescanned over the remaining free rows.
        p = free_pos[start_row]
        n_free -= 1
        last = free_rows[n_free]
        free_rows[p] = last
        free_pos[last] = p
        free_pos[start_row] = -1
        for jj in range(ny):
            if col_arg[jj] == start_row:
                m = np.inf
                arg = -1
                for a in range(n_free):
                    ii = free_rows[a]
                    c = cost[ii, jj]
                    if c < m or (c == m and ii < arg):
                        m = c
                        arg = ii
                col_min[jj] = m
                col_arg[jj] = arg
        # lam is the cost of this augmentation; later ones cost at least as much.
        matched_cost += lam
        if augmentations < k and matched_cost + (k - augmentations) * lam > decide_above:
            lower = partial_dual_bound_nb(cost, k, v)
            if lower > decide_above:
                stop = STOP_ABOVE
                return PartialAssignmentRecord(row_to_col, col_to_row, np.inf, lower, v,
                                               augmentations, stop)
    total_cost = 0.0
    for i in range(nx):
        if row_to_col[i] >= 0:
            total_cost += cost[i, row_to_col[i]]
    lower = partial_dual_bound_nb(cost, k, v)
    if lower > total_cost:
        lower = total_cost
    return PartialAssignmentRecord(row_to_col, col_to_row, total_cost, lower, v, augmentations, stop)


# ---------------------------------------------------------------------------
# Python API
# ---------------------------------------------------------------------------


def _cost_matrix(cost, name="cost"):
    C = np.ascontiguousarray(cost, dtype=np.float64)
    if C.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ValueError(f"{name} has non-finite entries")
    return C


def _check_matches(matches, shape):
    k = int(matches)
    if k != matches or not 0 <= k <= min(shape):
        raise ValueError(f"matches must be an integer in [0, {min(shape)}] for a {shape[0]} x {shape[1]} cost, got {matches!r}")
    return k


def partial_assignment(cost, matches, *, decide_above=None, deadline=None) -> PartialAssignment:
    """Cheapest ``matches`` one-to-one pairs of a rectangular cost matrix (exact).

    Parameters
    ----------
    cost : array_like, shape (n_x, n_y)
        Finite real costs, any units; rectangular allowed.
    matches : int
        ``k``, with ``0 <= k <= min(n_x, n_y)``.
    decide_above : float, optional
        Stop as soon as the minimum is certified to exceed this value
        (``stop == STOP_ABOVE``, ``cost == inf``, ``lower > decide_above``);
        a branch and bound passes its discard threshold.
    deadline : float, optional
        ``time.perf_counter()`` value at which to give up (``stop ==
        STOP_TIME``, ``cost == inf``, ``lower`` still a certified bound).

    Returns
    -------
    PartialAssignment

    Notes
    -----
    ``k`` successive shortest augmenting paths (module docstring); at most
    ``O(k n_x n_y)``, in practice ``O(n_y)`` per scanned row.  Equal to
    ``scipy.optimize.linear_sum_assignment`` on :func:`padded_cost_matrix`
    up to float64 rounding; deterministic.
    """
    C = _cost_matrix(cost)
    k = _check_matches(matches, C.shape)
    above = np.inf if decide_above is None else float(decide_above)
    if np.isnan(above):
        raise ValueError("decide_above must be a number")
    until = np.inf if deadline is None else float(deadline)
    if np.isnan(until):
        raise ValueError("deadline must be a number")
    return PartialAssignment(*partial_assignment_nb(C, k, above, until))


def partial_dual_bound(cost, matches, prices) -> float:
    r"""Certified lower bound on the cheapest ``k``-matching from column prices, without solving.

    .. math:: \min_M \sum_{(i,j) \in M} C_{ij} \ge
              \sum_{k \text{ smallest}} \min_j (C_{ij} - v_j) + \sum_{k \text{ smallest}} v_j

    for every real ``v`` (module docstring); float64 rounding is subtracted.

    Parameters
    ----------
    cost : array_like, shape (n_x, n_y)
    matches : int
    prices : array_like, shape (n_y,)
        Any real column prices, typically ``PartialAssignment.prices`` of a
        nearby problem (exact for the problem they solved).

    Returns
    -------
    float

    Notes
    -----
    ``O(n_x n_y)`` plus two sorts.
    """
    C = _cost_matrix(cost)
    k = _check_matches(matches, C.shape)
    v = np.ascontiguousarray(prices, dtype=np.float64)
    if v.shape != (C.shape[1],) or not np.all(np.isfinite(v)):
        raise ValueError(f"prices must be {C.shape[1]} finite numbers")
    return float(partial_dual_bound_nb(C, k, v))


def padded_cost_matrix(cost, matches) -> np.ndarray:
    """The ``(n_x + n_y - k)``-square assignment problem equivalent to the ``k``-matching (module docstring).

    Rows ``n_x..`` and columns ``n_y..`` are dummies; an optimal permutation
    of the returned matrix, restricted to the real block, is an optimal
    ``k``-matching of ``cost``.
    """
    C = _cost_matrix(cost)
    k = _check_matches(matches, C.shape)
    nx, ny = C.shape
    size = nx + ny - k
    shifted = C - (C.min() if C.size else 0.0)
    padded = np.zeros((size, size))
    padded[:nx, :ny] = shifted
    padded[nx:, ny:] = max(float(shifted.max()) if shifted.size else 0.0, 1.0)
    return padded


def scipy_partial_assignment(cost, matches) -> tuple[np.ndarray, float]:
    """Reference: ``scipy.optimize.linear_sum_assignment`` on :func:`padded_cost_matrix`.

    Returns
    -------
    row_to_col : ndarray of int64, shape (n_x,)
        ``-1`` for unmatched rows.
    cost : float
        The matching's cost in ``cost``'s units.
    """
    from scipy.optimize import linear_sum_assignment

    C = _cost_matrix(cost)
    nx, ny = C.shape
    rows, cols = linear_sum_assignment(padded_cost_matrix(C, matches))
    row_to_col = np.full(nx, -1, dtype=np.int64)
    real = (rows < nx) & (cols < ny)
    row_to_col[rows[real]] = cols[real]
    return row_to_col, float(C[rows[real], cols[real]].sum())
