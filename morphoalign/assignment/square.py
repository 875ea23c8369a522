r"""Exact and bounded-precision linear assignment for the qBnB evaluation.

The quasi branch-and-bound solver evaluates, at the centre rotation ``R`` of
every cube,

.. math:: F(R) = \min_\pi \sum_i \| R p_i - q_{\pi(i)} \|^2
               = \|P\|^2 + \|Q\|^2 - 2 \max_\pi \sum_i \langle x_i, y_{\pi(i)} \rangle,

with ``x_i = R p_i`` and ``y_j = q_j``: a maximum-benefit assignment on the
rank-3 benefit matrix ``B_ij = <x_i, y_j>``.  This module solves it with a
forward (Gauss-Seidel) auction with epsilon-scaling on integer benefits.

Integer scaling
---------------
A real benefit matrix ``B`` (``n x n``, entries in ``[lo, hi]``) is replaced by

.. math:: A_{ij} = (n + 1)\, K_{ij}, \qquad
          K_{ij} = \operatorname{round}((B_{ij} - lo) / \Delta),
          \qquad \Delta = (hi - lo) / L,

with ``L = min(ceil(n / 1e-9), floor(2^60 / (n (n + 1))))`` levels (the
second term keeps every integer sum of the algorithm inside int64; it binds
only for ``n > ~1100``, where the relative resolution degrades gracefully to
``n^2 (n + 1) / 2^60``).  ``Delta`` is the *quantum*.  The auction keeps
integer prices ``v`` and, at every moment of a phase with step ``eps``, the
eps-complementary-slackness condition

.. math:: A_{i\pi(i)} - v_{\pi(i)} \ge \max_j (A_{ij} - v_j) - \varepsilon .

Because ``A`` is a multiple of ``n + 1``, a complete assignment with total
slack ``sum_i [max_j (A_ij - v_j) - (A_i,pi(i) - v_pi(i))] < n + 1`` (in
particular every assignment ending a phase with ``eps = 1``) is optimal for
``K``; rounding moves every permutation's real benefit by at most
``n Delta / 2``, so the returned permutation is within ``n Delta`` of the real
optimum, i.e. within about ``1e-9 (hi - lo)``: the *exactness* promised here.

Certified bounds
----------------
For any prices the dual value ``D(v) = sum_j v_j + sum_i max_j (A_ij - v_j)``
bounds every assignment's benefit from above (weak duality), and with a
complete assignment ``D(v) - sum_i A_i,pi(i)`` equals the total slack ``S``.
Hence, in real units,

.. math:: \max_\sigma \sum_i B_{i\sigma(i)} \le n\,lo
          + \Delta \left( K_\pi + \lfloor S / (n+1) \rfloor + n/2 \right)
          =: \text{upper},

which is a true upper bound (floating-point rounding of ``O(n u)`` relative is
added on top).  The permutation's real benefit ``value`` is a lower bound on
the maximum, so every phase of the auction brackets the maximum benefit and a
solve can stop at the coarsest phase that answers the caller's question.
Real prices are ``v_real = v Delta / (n + 1)``; they are what a warm start
passes to a child cube and what :func:`dual_upper_bound` evaluates:

.. math:: \max_\sigma \sum_i B_{i\sigma(i)} \le \sum_j v_j
          + \sum_i \max_j (B_{ij} - v_j) \quad\text{for every } v \in \mathbb{R}^n.

Two precisions
--------------
Everything above holds for any integer scale ``s >= 1`` in ``A = s K``
(``floor(S / s)`` bounds the integer gap because ``sum K`` is an integer).
The *64-bit* kernels use ``s = n + 1`` and ``L`` as above, so a complete
phase at step 1 solves the integer problem exactly.  The *32-bit* kernels
use ``s = 1`` and :data:`LEVELS_32` ``= 2^27`` levels: benefits, prices
(kept below about ``2.3 L``) and their differences fit in int32, and a
complete phase at step 1 leaves a total slack ``S <= n``, so
``upper - value <= 2 n Delta_32`` plus rounding, with ``Delta_32 = (hi - lo)
/ 2^27``, about ``1.5e-8`` of ``n max|x| max|y|``.  Their passes run in
32-bit vector lanes: twice as many per instruction and half the memory
traffic (1.3x per solve measured at n = 200, 1.5x at n = 1,000).  A solve
asked for a gap of at least :data:`GAP_FACTOR_32` times that resolution uses
them (every decision stays certified; it is conservative by at most the
resolution); exact solves use the 64-bit kernels.

Complexity
----------
Quantisation is ``O(n^2)``; each scaling phase costs one ``O(n^2)`` slack pass
plus ``O(n)`` per bid.  The step is divided by :data:`SCALING_FACTOR` per
phase, jumps directly below the largest slack left (so nearly optimal warm
starts need one or two phases), and once it is below ``max(A) / FINAL_JUMP``
the remaining phases are merged into one at step 1 (abandoned for the regular
schedule after ``JUMP_BUDGET * n`` bids, which bounds the price wars that ties
cause).  Cold solves take 5-8 phases at ``n = 50..500``.

Numba use
---------
All kernels are ``@njit(cache=True)`` (the entry points also ``nogil``, so
threads can run solves in parallel) and compiled for one signature each:
C-contiguous ``float64`` arrays and ``int64`` permutations.  The ``*_nb``
functions can be called from other jitted code and return the named tuples
:class:`AssignmentRecord` / :class:`InnerAssignmentRecord`; the Python
functions wrap them, validate input and return dataclasses.
"""

from __future__ import annotations

from collections import namedtuple
from dataclasses import dataclass

import numpy as np
from numba import njit, types
from numba.extending import overload

__all__ = [
    "RELATIVE_RESOLUTION",
    "SCALING_FACTOR",
    "STOP_EXACT",
    "STOP_GAP",
    "STOP_DISCARD",
    "STOP_KEEP",
    "LEVELS_32",
    "PRECISIONS",
    "AssignmentResult",
    "InnerAssignment",
    "AssignmentRecord",
    "InnerAssignmentRecord",
    "linear_assignment",
    "assign_inner_product",
    "dual_upper_bound",
    "linear_assignment_nb",
    "assign_inner_product_nb",
    "dual_upper_bound_nb",
    "dual_bounds_nb",
    "subsample_prices_nb",
]

#: Target of ``n * quantum / (hi - lo)``: the real sub-optimality of an exact
#: solve relative to the spread of the matrix entries.
RELATIVE_RESOLUTION = 1e-9
#: Division of the auction step between scaling phases.
SCALING_FACTOR = 8
#: Once the auction step falls below ``max(A) / FINAL_JUMP`` the next phase
#: is the final one (step 1).
FINAL_JUMP = 1 << 14
#: Bids per person allowed to that merged final phase before it falls back
#: to the regular step.
JUMP_BUDGET = 8
#: Largest integer magnitude the 64-bit kernels are allowed to form (2**60).
_INT_LIMIT = 1 << 60
#: Quantisation levels of the 32-bit kernels (2**27): benefits, prices (kept
#: below about 2.3 times the levels) and their differences stay well inside
#: int32.
LEVELS_32 = 1 << 27
#: The 32-bit kernels are used when the requested gap is at least this many
#: times their resolution ``2 n quantum`` (see :func:`assign_inner_product_nb`).
GAP_FACTOR_32 = 16.0
#: ``precision`` codes of :func:`assign_inner_product_nb`.
PRECISION_AUTO = 0
PRECISION_32 = 32
PRECISION_64 = 64
#: Unit roundoff of float64.
_U = 2.0**-53

#: Stop codes of :func:`assign_inner_product` (field ``stop``).
STOP_EXACT = 0  #: integer problem solved to optimality (gap <= n * quantum)
STOP_GAP = 1  #: ``upper - value <= target_gap``
STOP_DISCARD = 2  #: ``upper < decide_below``: the caller discards the cube
STOP_KEEP = 3  #: ``value >= decide_above``: the cube cannot be discarded

STOP_NAMES = {STOP_EXACT: "exact", STOP_GAP: "gap", STOP_DISCARD: "discard", STOP_KEEP: "keep"}

#: Record returned by :func:`linear_assignment_nb` (usable inside numba code).
AssignmentRecord = namedtuple("AssignmentRecord", ["permutation", "cost"])
#: Record returned by :func:`assign_inner_product_nb` (usable inside numba code);
#: fields as in :class:`InnerAssignment`, ``stop`` an int code.
InnerAssignmentRecord = namedtuple(
    "InnerAssignmentRecord", ["permutation", "value", "upper", "prices", "phases", "stop"]
)


@dataclass
class AssignmentResult:
    """Minimum-cost assignment of a square cost matrix.

    Attributes
    ----------
    permutation : ndarray of int64, shape (n,)
        Row ``i`` is assigned column ``permutation[i]``.
    cost : float
        ``sum_i C[i, permutation[i]]`` in the matrix's units; within
        ``n * quantum ~ 1e-9 (max C - min C)`` of the true minimum.
    """

    permutation: np.ndarray
    cost: float


@dataclass
class InnerAssignment:
    """Bracketed maximum of ``sum_i <x_i, y_pi(i)>`` over permutations.

    Attributes
    ----------
    permutation : ndarray of int64, shape (n,)
        A feasible assignment: ``x_i`` is matched to ``y_{permutation[i]}``.
    value : float
        Its benefit ``sum_i <x_i, y_permutation[i]>``: a lower bound on the
        maximum benefit (up to float64 rounding of the sum).
    upper : float
        Certified upper bound on the maximum benefit (real units; integer
        rounding and float64 rounding accounted for).
    prices : ndarray of float64, shape (n,)
        Column prices in real units, for warm starts and
        :func:`dual_upper_bound`.
    phases : int
        Auction phases run (0 when the warm start already decided).
    stop : int
        Why the solve stopped: ``STOP_EXACT``, ``STOP_GAP``, ``STOP_DISCARD``
        or ``STOP_KEEP``.
    """

    permutation: np.ndarray
    value: float
    upper: float
    prices: np.ndarray
    phases: int
    stop: int

    @property
    def gap(self) -> float:
        """``upper - value`` (non-negative)."""
        return self.upper - self.value

    @property
    def stop_name(self) -> str:
        """``"exact"``, ``"gap"``, ``"discard"`` or ``"keep"``."""
        return STOP_NAMES[self.stop]


# ---------------------------------------------------------------------------
# integer auction kernels
# ---------------------------------------------------------------------------


def _narrow(value, like):
    """``value`` in the integer type of ``like`` (jitted code only).

    Numba widens ``int32 - int32`` to ``int64``; casting the difference back
    lets LLVM keep the loops in 32-bit lanes (twice as many per vector).
    """
    return value


@overload(_narrow)
def _narrow_overload(value, like):
    if like == types.int32:
        return lambda value, like: np.int32(value)
    return lambda value, like: value


def _lowest(values):
    """A sentinel below every value difference the kernels form, in the dtype of ``values``."""
    return values[0]


@overload(_lowest)
def _lowest_overload(values):
    if values.dtype == types.int32:
        return lambda values: np.int32(-(1 << 31) + 1)
    return lambda values: np.int64(-_INT_LIMIT * 4)



@njit(cache=True)
def _levels(n):
    """Number of quantisation levels ``L`` for an ``n x n`` problem."""
    wanted = np.ceil(n / RELATIVE_RESOLUTION)
    cap = _INT_LIMIT // (n * (n + 1))
    if wanted < cap:
        return np.int64(wanted)
    return np.int64(max(cap, 1))


@njit(cache=True)
def _auction_phase(A, prices, obj_of_person, person_of_obj, eps, queue, count, budget):
    """Forward Gauss-Seidel auction until every person holds an object.

    ``queue[:count]`` lists the unassigned persons; it is used as a circular
    buffer of length ``n`` (never more than ``n`` persons are waiting).  Each
    bid costs ``O(n)``: person ``i`` takes its best object ``j`` and raises
    ``v_j`` by ``(best - second best) + eps``, preserving eps-CS.  Gives up
    after ``budget`` bids (``budget < 0``: no limit) and returns whether every
    person is assigned; an abandoned phase leaves a valid partial state.
    """
    n = A.shape[0]
    neg = _lowest(prices)
    head = 0
    tail = count % n
    while count > 0:
        if budget == 0:
            return False
        budget -= 1
        i = queue[head]
        head += 1
        if head == n:
            head = 0
        count -= 1
        # Best and second-best value in three branch-free passes that the
        # compiler vectorises (a single pass tracking both with branches
        # does not vectorise).  Same result as the single pass: the first
        # maximiser, and the largest value among the other objects.
        best = neg
        for j in range(n):
            val = _narrow(A[i, j] - prices[j], neg)
            best = max(best, val)
        best_j = 0
        while _narrow(A[i, best_j] - prices[best_j], neg) != best:
            best_j += 1
        second = neg
        for j in range(n):
            val = _narrow(A[i, j] - prices[j], neg)
            if j == best_j:
                val = neg
            second = max(second, val)
        prices[best_j] += best - second + eps
        previous = person_of_obj[best_j]
        person_of_obj[best_j] = i
        obj_of_person[i] = best_j
        if previous >= 0:
            obj_of_person[previous] = -1
            queue[tail] = previous
            tail += 1
            if tail == n:
                tail = 0
            count += 1
    return True


@njit(cache=True)
def _slack_pass(A, prices, obj_of_person, slack):
    """Per-person slack of a complete assignment; ``O(n^2)``.

    ``slack[i] = max_j (A_ij - v_j) - (A_i,pi(i) - v_pi(i)) >= 0``.  Returns
    ``(max slack, total slack, sum_i A_i,pi(i))``; the total slack is
    ``D(v) - primal`` exactly.
    """
    n = A.shape[0]
    neg = _lowest(prices)
    slack_max = np.int64(0)
    slack_sum = np.int64(0)
    primal = np.int64(0)
    for i in range(n):
        best = neg
        for j in range(n):
            val = _narrow(A[i, j] - prices[j], neg)
            best = max(best, val)
        j0 = obj_of_person[i]
        s = np.int64(best) - (A[i, j0] - prices[j0])
        slack[i] = s
        slack_sum += s
        if s > slack_max:
            slack_max = s
        primal += A[i, j0]
    return slack_max, slack_sum, primal


@njit(cache=True)
def _bracket(n, scale, lo, quantum, margin, slack_sum, primal):
    """Real-unit ``(lower, upper)`` on the maximum benefit from integer data.

    ``A = scale * K``; ``lower <= value of the current permutation``;
    ``upper`` is certified (``max_sigma sum K <= K_pi + floor(S / scale)``
    because the left side is an integer).
    """
    k_pi = primal // scale
    gap_levels = slack_sum // scale
    lower = n * lo + quantum * (k_pi - 0.5 * n) - margin
    upper = n * lo + quantum * (k_pi + gap_levels + 0.5 * n) + margin
    return lower, upper


@njit(cache=True)
def _scaled_auction(A, prices, obj_of_person, eps, fallback, warm, scale, lo, quantum, margin,
                    target_gap, decide_below, decide_above):
    """Epsilon-scaled auction on the integer matrix ``A`` (``n >= 2``).

    Parameters
    ----------
    A : int64 or int32 (n, n)
        Integer benefits, multiples of ``scale``.
    prices : int (n,), the dtype of ``A``
        Initial prices, updated in place.
    obj_of_person : int64 (n,)
        Initial assignment (``-1`` = unassigned), updated in place; when
        ``warm`` is true it must be a complete permutation.
    eps : int
        Step of the first phase (ignored when ``warm``: the step then starts
        at ``max slack // SCALING_FACTOR``).
    fallback : int
        With ``eps == 1``, a first phase that is abandoned after
        ``JUMP_BUDGET * n`` bids for the step ``fallback`` (``1``: never).
    scale : int
        ``n + 1`` (64-bit kernels: a phase at step 1 ends exactly optimal)
        or ``1`` (32-bit kernels: it ends within ``n`` levels).
    lo, quantum, margin : float
        Real-unit conversion of ``A`` (see module docstring).
    target_gap, decide_below, decide_above : float
        Stopping rules (``0``, ``-inf``, ``inf`` disable them).
    Returns
    -------
    phases, stop, slack_sum, primal : int
    """
    n = A.shape[0]
    person_of_obj = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        if obj_of_person[i] >= 0:
            person_of_obj[obj_of_person[i]] = i
    slack = np.zeros(n, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    final_step = A.max() // FINAL_JUMP
    fallback_eps = np.int64(fallback)
    phases = 0
    slack_sum = np.int64(0)
    primal = np.int64(0)
    if warm:
        slack_max, slack_sum, primal = _slack_pass(A, prices, obj_of_person, slack)
        eps = max(np.int64(1), min(eps, slack_max // SCALING_FACTOR))
        fallback_eps = eps
        if eps < final_step:
            eps = np.int64(1)
        checked = True
    else:
        checked = False
    while True:
        if checked:
            stop = _decision(n, scale, lo, quantum, margin, slack_sum, primal,
                             target_gap, decide_below, decide_above)
            if stop >= 0:
                return phases, stop, slack_sum, primal
        # Prices matter only up to a common shift; keeping min(v) = 0 bounds
        # them by a few times max(A) and rules out overflow.
        pmin = prices.min()
        for j in range(n):
            prices[j] -= pmin
        # Keep the pairs that already satisfy eps-CS for the new step.
        count = 0
        for i in range(n):
            j = obj_of_person[i]
            if j < 0 or slack[i] > eps:
                if j >= 0:
                    person_of_obj[j] = -1
                    obj_of_person[i] = -1
                queue[count] = i
                count += 1
        if count > 0:
            if eps == 1 and fallback_eps > 1:
                # A merged final phase is abandoned after a few bids per
                # person: ties (integer or repeated costs) can start a price
                # war whose length grows with the skipped step ratio.  The
                # partial state is then finished at the regular step.
                if not _auction_phase(A, prices, obj_of_person, person_of_obj, eps,
                                      queue, count, JUMP_BUDGET * n):
                    eps = fallback_eps
                    count = 0
                    for i in range(n):
                        if obj_of_person[i] < 0:
                            queue[count] = i
                            count += 1
                    _auction_phase(A, prices, obj_of_person, person_of_obj, eps,
                                   queue, count, -1)
            else:
                _auction_phase(A, prices, obj_of_person, person_of_obj, eps, queue, count, -1)
            phases += 1
        slack_max, slack_sum, primal = _slack_pass(A, prices, obj_of_person, slack)
        checked = True
        # The step jumps straight below the largest remaining slack: phases
        # that could not unassign anybody are skipped.
        eps = max(np.int64(1), min(eps // SCALING_FACTOR, slack_max // SCALING_FACTOR))
        fallback_eps = eps
        # Below ~6e-5 of the benefit range the phases mostly refine prices
        # and each costs about as many bids whatever its step (measured on
        # molar clouds), so the last ones are merged into one phase at step 1.
        if eps < final_step:
            eps = np.int64(1)


@njit(cache=True)
def _decision(n, scale, lo, quantum, margin, slack_sum, primal, target_gap,
              decide_below, decide_above):
    """Stop code for the current phase, or ``-1`` to continue.

    ``slack_sum <= n`` holds after every complete phase at step 1 (each
    person's slack is at most the step), so the schedule always ends; with
    ``scale = n + 1`` it means ``floor(S / scale) = 0``: the integer
    problem is solved.
    """
    if slack_sum <= n:
        return STOP_EXACT
    lower, upper = _bracket(n, scale, lo, quantum, margin, slack_sum, primal)
    if upper - lower <= target_gap:
        return STOP_GAP
    if upper < decide_below:
        return STOP_DISCARD
    if lower >= decide_above:
        return STOP_KEEP
    return -1


@njit(cache=True)
def _warm_prices(prices_real, prices, scale, quantum, levels):
    """Real prices -> integer ``prices`` (filled in place, their dtype) of the current quantisation."""
    n = prices.shape[0]
    prices[:] = 0
    if prices_real.shape[0] != n or quantum <= 0.0:
        return
    vmin = prices_real.min()
    # Spread of equilibrium prices never exceeds the benefit range; clipping
    # at twice that keeps integer arithmetic bounded for arbitrary input.
    cap = 2.0 * scale * levels
    factor = scale / quantum
    for j in range(n):
        p = (prices_real[j] - vmin) * factor
        if p > cap:
            p = cap
        prices[j] = np.int64(np.floor(p + 0.5))


@njit(cache=True)
def _greedy_partial(A, prices, obj_of_person):
    """Give each person its best object under ``prices`` when that is free.

    Those pairs have zero slack, so a warm start from prices alone begins
    with as many persons assigned as the prices support.
    """
    n = A.shape[0]
    taken = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        best = A[i, 0] - prices[0]
        best_j = 0
        for j in range(1, n):
            val = A[i, j] - prices[j]
            if val > best:
                best = val
                best_j = j
        if not taken[best_j]:
            taken[best_j] = True
            obj_of_person[i] = best_j


# ---------------------------------------------------------------------------
# public jitted entry points
# ---------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def linear_assignment_nb(cost):
    """Jitted :func:`linear_assignment`: ``cost`` float64 C-contiguous (n, n).

    Returns an :data:`AssignmentRecord` ``(permutation, cost)``.  Finite
    entries are assumed (the Python wrapper checks).
    """
    n = cost.shape[0]
    perm = np.arange(n).astype(np.int64)
    if n <= 1:
        total = 0.0
        for i in range(n):
            total += cost[i, i]
        return AssignmentRecord(perm, total)
    cmin = cost[0, 0]
    cmax = cost[0, 0]
    for i in range(n):
        for j in range(n):
            c = cost[i, j]
            if c < cmin:
                cmin = c
            if c > cmax:
                cmax = c
    if cmax > cmin:
        levels = _levels(n)
        quantum = (cmax - cmin) / levels
        scale = n + 1
        A = np.empty((n, n), dtype=np.int64)
        inv = 1.0 / quantum
        for i in range(n):
            for j in range(n):
                A[i, j] = scale * np.int64(np.floor((cmax - cost[i, j]) * inv + 0.5))
        prices = np.zeros(n, dtype=np.int64)
        eps0 = max(np.int64(1), (scale * levels) // SCALING_FACTOR)
        obj = np.full(n, -1, dtype=np.int64)
        _scaled_auction(A, prices, obj, eps0, np.int64(1), False, scale, -cmax, quantum, 0.0,
                        0.0, -np.inf, np.inf)
        perm = obj
    total = 0.0
    for i in range(n):
        total += cost[i, perm[i]]
    return AssignmentRecord(perm, total)


@njit(cache=True, nogil=True)
def _max_row_norms(X, Y):
    """``(max_i ||x_i||, max_j ||y_j||)`` of two ``(n, 3)`` arrays; ``O(n)``."""
    xmax = 0.0
    ymax = 0.0
    for i in range(X.shape[0]):
        xn = np.sqrt(X[i, 0] ** 2 + X[i, 1] ** 2 + X[i, 2] ** 2)
        yn = np.sqrt(Y[i, 0] ** 2 + Y[i, 1] ** 2 + Y[i, 2] ** 2)
        if xn > xmax:
            xmax = xn
        if yn > ymax:
            ymax = yn
    return xmax, ymax


@njit(cache=True, nogil=True)
def _coordinate_columns(X):
    """The three columns of an ``(n, 3)`` array as contiguous arrays of its dtype (struct of arrays)."""
    n = X.shape[0]
    c0 = np.empty(n, dtype=X.dtype)
    c1 = np.empty(n, dtype=X.dtype)
    c2 = np.empty(n, dtype=X.dtype)
    for i in range(n):
        c0[i] = X[i, 0]
        c1[i] = X[i, 1]
        c2[i] = X[i, 2]
    return c0, c1, c2


@njit(cache=True, nogil=True)
def _offset_maxima(A, B, offsets, out):
    """``out[i] = max_k (<a_i, b_k> - offsets[k])`` for ``(n, 3)`` arrays ``A``, ``B``; ``O(n m)``.

    Works in the dtype of ``A`` (float64 or float32; ``B``, ``offsets`` and
    ``out`` of the same dtype).  Outer loop over ``k`` on a struct-of-arrays
    copy of ``A``: the inner loop updates independent maxima (no
    loop-carried dependency) and vectorises; a per-row max reduction over
    floats does not without fastmath.  About 5x faster at n = 200 than the
    row-wise loop (benchmarks/results/assignment.txt).
    """
    a0, a1, a2 = _coordinate_columns(A)
    out[:] = -np.inf
    for k in range(B.shape[0]):
        b0 = B[k, 0]
        b1 = B[k, 1]
        b2 = B[k, 2]
        off = offsets[k]
        for i in range(A.shape[0]):
            val = a0[i] * b0 + a1[i] * b1 + a2[i] * b2 - off
            if val > out[i]:
                out[i] = val


@njit(cache=True, nogil=True)
def _sum_and_size(values):
    """``(sum, sum of |.|, max |.|)`` in float64."""
    total = 0.0
    size = 0.0
    vmax = 0.0
    for k in range(values.shape[0]):
        v = np.float64(values[k])
        total += v
        size += abs(v)
        vmax = max(vmax, abs(v))
    return total, size, vmax


@njit(cache=True, nogil=True)
def dual_bounds_nb(X, Y, prices, sweep_from, single):
    """Weak-duality bounds on ``max_pi sum_i <x_i, y_pi(i)>`` from column prices ``v``.

    ``first = sum_j v_j + sum_i u_i`` with ``u_i = max_j (<x_i, y_j> - v_j)``
    (:func:`dual_upper_bound`); when ``first >= sweep_from`` (pass ``inf``
    for never) also ``second = sum_i u_i + sum_j v'_j``, ``v'_j = max_i
    (<x_i, y_j> - u_i)``: the pair ``(u, v')`` is feasible and ``v' <= v``,
    so ``second <= first`` up to rounding (one step of block coordinate
    descent on the dual; ``inf`` when not computed).  Returns ``(first,
    second)``, both certified upper bounds; ``second`` costs one more pass.

    Rounding.  With unit roundoff ``u_p`` of the working precision (float32
    when ``single``: inputs rounded to it, half the memory and twice the
    vector lanes; else float64), every computed ``<x_i, y_j> - w`` is within
    ``e = 8 u_p (sqrt(3) max|x| max|y| + max|w|)`` of the exact value.  The
    computed ``u`` are used as they are (any row values are dual variables);
    each computed maximum is at most ``e`` below the exact one, so adding
    ``n e`` to each sum, plus float64 summation error, keeps both bounds
    certified.  Prices are shifted to a zero mid-range first (the bounds are
    shift-invariant) to keep ``|w|`` small.  ``O(n^2)`` per pass.
    """
    n = X.shape[0]
    if n == 0:
        return 0.0, 0.0
    xmax, ymax = _max_row_norms(X, Y)
    centre = 0.5 * (prices.min() + prices.max())
    if single:
        return _dual_bounds(X.astype(np.float32), Y.astype(np.float32), (prices - centre).astype(np.float32),
                            centre, 2.0**-24, xmax, ymax, sweep_from)
    return _dual_bounds(X, Y, prices - centre, centre, _U, xmax, ymax, sweep_from)


@njit(cache=True, nogil=True)
def _dual_bounds(X, Y, v, centre, unit, xmax, ymax, sweep_from):
    """:func:`dual_bounds_nb` in the dtype of the (shifted) inputs; ``unit`` its roundoff."""
    n = X.shape[0]
    u = np.empty(n, dtype=v.dtype)
    scale = np.sqrt(3.0) * xmax * ymax
    v_total, v_size, v_max = _sum_and_size(v)
    _offset_maxima(X, Y, v, u)
    u_total, u_size, u_max = _sum_and_size(u)
    summation = 4.0 * (n + 2) * _U
    first = (v_total + u_total + 8.0 * n * unit * (scale + v_max)
             + summation * (v_size + u_size) + 4.0 * n * _U * abs(centre))
    if not first >= sweep_from:
        return first, np.inf
    w = np.empty_like(u)
    _offset_maxima(Y, X, u, w)
    w_total, w_size, _ = _sum_and_size(w)
    second = u_total + w_total + 8.0 * n * unit * (scale + u_max) + summation * (u_size + w_size)
    return first, second


@njit(cache=True, nogil=True)
def dual_upper_bound_nb(X, Y, prices):
    """Jitted :func:`dual_upper_bound` (float64 C-contiguous inputs)."""
    return dual_bounds_nb(X, Y, prices, np.inf, False)[0]


@njit(cache=True)
def _quantise(X, Y, lo, quantum, scale, A):
    """``A_ij = scale * round((<x_i, y_j> - lo) / quantum)`` into ``A`` (its dtype); ``O(n^2)``."""
    n = X.shape[0]
    inv = 1.0 / quantum
    # Struct-of-arrays copy of Y: unit-stride inner loop, which the
    # compiler vectorises (about 3x faster at n = 200 than reading Y[j, k]).
    y0, y1, y2 = _coordinate_columns(Y)
    for i in range(n):
        x0 = X[i, 0]
        x1 = X[i, 1]
        x2 = X[i, 2]
        for j in range(n):
            b = x0 * y0[j] + x1 * y1[j] + x2 * y2[j]
            A[i, j] = scale * np.int64(np.floor((b - lo) * inv + 0.5))


@njit(cache=True)
def _solve_quantised(X, Y, A, iprices, prices, perm, have_perm, have_prices, scale, levels, lo, quantum,
                     margin, target_gap, decide_below, decide_above):
    """Quantise into ``A``, warm-start and run the scaled auction; ``(perm, phases, stop, upper, prices)``.

    ``A`` (n, n) and ``iprices`` (n,) are work arrays of one integer dtype
    (int64 with ``scale = n + 1``, or int32 with ``scale = 1``).
    """
    n = X.shape[0]
    _quantise(X, Y, lo, quantum, scale, A)
    eps0 = max(np.int64(1), (scale * levels) // SCALING_FACTOR)
    if have_prices:
        _warm_prices(prices, iprices, scale, quantum, levels)
    else:
        iprices[:] = 0
    obj = np.full(n, -1, dtype=np.int64)
    warm = False
    if have_perm:
        obj[:] = perm
        warm = True
    fallback = np.int64(1)
    if not have_perm and have_prices:
        _greedy_partial(A, iprices, obj)
        # Try to finish at step 1 directly (prices of a very close
        # rotation); failing that, continue at a step matched to prices
        # accurate to ~1/512 of the benefit range.
        fallback = max(np.int64(1), eps0 // (SCALING_FACTOR * SCALING_FACTOR))
        eps0 = np.int64(1)
    phases, stop, slack_sum, primal = _scaled_auction(
        A, iprices, obj, eps0, fallback, warm, scale, lo, quantum, margin,
        target_gap, decide_below, decide_above)
    _, upper = _bracket(n, scale, lo, quantum, margin, slack_sum, primal)
    out_prices = np.empty(n)
    factor = quantum / scale
    for j in range(n):
        out_prices[j] = iprices[j] * factor
    return obj, phases, stop, upper, out_prices


@njit(cache=True, nogil=True)
def assign_inner_product_nb(X, Y, prices, permutation, target_gap, decide_below, decide_above,
                            precision=PRECISION_AUTO):
    """Jitted :func:`assign_inner_product`.

    Parameters are as in the Python function with these encodings: ``prices``
    and ``permutation`` of length 0 mean "none"; ``decide_below = -inf`` and
    ``decide_above = +inf`` disable those rules (no defaulting of
    ``decide_above`` to ``decide_below`` happens here).  ``X``, ``Y``:
    float64 C-contiguous (n, 3); ``prices`` float64 (n,) or (0,);
    ``permutation`` int64 (n,) or (0,), a valid permutation when given.
    ``precision``: :data:`PRECISION_AUTO`, :data:`PRECISION_32` or
    :data:`PRECISION_64` (see :func:`assign_inner_product`).

    Returns
    -------
    InnerAssignmentRecord
        ``(permutation, value, upper, prices, phases, stop)``.
    """
    n = X.shape[0]
    have_perm = permutation.shape[0] == n and n > 0
    have_prices = prices.shape[0] == n and n > 0
    xmax, ymax = _max_row_norms(X, Y)
    # float64 rounding in forming B, quantising it and summing n terms.
    margin = 32.0 * (n + 2) * _U * xmax * ymax

    # |<x_i, y_j>| <= max|x| max|y| (Cauchy-Schwarz): an O(n) range for the
    # quantisation instead of an O(n^2) pass over B.  Entries rounded just
    # outside it are harmless (the integer matrix may hold -1 or L + 1).
    hi = xmax * ymax
    lo = -hi

    if have_perm:
        perm = permutation.copy()
    else:
        perm = np.arange(n).astype(np.int64)
    out_prices = np.zeros(n, dtype=np.float64)
    phases = 0
    stop = STOP_EXACT
    upper = 0.0
    if n >= 2 and hi > lo:
        # 32-bit lanes halve the memory traffic and double the vector width
        # of every pass; their resolution 2 n quantum (about 5e-8 of the
        # benefit scale n max|x| max|y|) suffices for all but the finest gaps.
        quantum32 = (hi - lo) / LEVELS_32
        if precision == PRECISION_32 or (
                precision == PRECISION_AUTO and target_gap >= GAP_FACTOR_32 * 2.0 * n * quantum32):
            perm, phases, stop, upper, out_prices = _solve_quantised(
                X, Y, np.empty((n, n), dtype=np.int32), np.zeros(n, dtype=np.int32), prices, perm,
                have_perm, have_prices, np.int64(1), np.int64(LEVELS_32), lo, quantum32, margin,
                target_gap, decide_below, decide_above)
        else:
            levels = _levels(n)
            perm, phases, stop, upper, out_prices = _solve_quantised(
                X, Y, np.empty((n, n), dtype=np.int64), np.zeros(n, dtype=np.int64), prices, perm,
                have_perm, have_prices, np.int64(n + 1), levels, lo, (hi - lo) / levels, margin,
                target_gap, decide_below, decide_above)
    value = 0.0
    for i in range(n):
        j = perm[i]
        value += X[i, 0] * Y[j, 0] + X[i, 1] * Y[j, 1] + X[i, 2] * Y[j, 2]
    if n < 2 or hi <= lo:
        # Every permutation has the same benefit (or n <= 1).
        upper = value + margin
    if upper < value:
        upper = value
    return InnerAssignmentRecord(perm, value, upper, out_prices, phases, stop)


@njit(cache=True, nogil=True)
def subsample_prices_nb(X, Y, rows, cols, target_gap):
    """Column prices for all of ``Y`` from a solve on subsamples; ``O(m^2)`` auction plus ``O(n m)``.

    The ``m x m`` problem on the rows ``rows`` of ``X`` and ``cols`` of
    ``Y`` is solved to ``target_gap``; with its prices ``w`` and row values
    ``u_a = max_b (<x_rows[a], y_cols[b]> - w_b)``, every column of the full
    problem gets ``v_j = max_a (<x_rows[a], y_j> - u_a)`` (the c-transform):
    the subsample's potential extended to all of ``Y``.  Any prices give a
    certified bound through :func:`dual_bounds_nb`; these give a good one
    when both subsamples cover their clouds evenly (farthest-point samples):
    about ``1.1 / m`` of ``||P||^2 + ||Q||^2`` in ``F`` on the molars,
    whatever ``n``.  Returns ``(v, auction phases)``.
    """
    m = rows.shape[0]
    sub_x = np.empty((m, 3))
    sub_y = np.empty((m, 3))
    for a in range(m):
        for c in range(3):
            sub_x[a, c] = X[rows[a], c]
            sub_y[a, c] = Y[cols[a], c]
    sub = assign_inner_product_nb(sub_x, sub_y, np.zeros(0), np.zeros(0, dtype=np.int64),
                                  target_gap, -np.inf, np.inf)
    u = np.empty(m)
    _offset_maxima(sub_x, sub_y, sub.prices, u)
    v = np.empty(Y.shape[0])
    _offset_maxima(Y, sub_x, u, v)
    return v, sub.phases


# ---------------------------------------------------------------------------
# Python API
# ---------------------------------------------------------------------------


@njit(cache=True)
def _all_finite(values):
    """True when every entry of the 1-D float64 array is finite; ``O(n)``."""
    for k in range(values.shape[0]):
        if not np.isfinite(values[k]):
            return False
    return True


@njit(cache=True)
def _is_permutation(perm):
    """True when the int64 array is a permutation of ``0..n-1``; ``O(n)``."""
    n = perm.shape[0]
    seen = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        j = perm[k]
        if j < 0 or j >= n or seen[j]:
            return False
        seen[j] = True
    return True


# The checks run in jitted code: at n = 50 a warm-started solve takes a few
# microseconds and numpy-level validation would cost more than the solve.
def _square_matrix(cost, name):
    C = np.ascontiguousarray(cost, dtype=np.float64)
    if C.ndim != 2 or C.shape[0] != C.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {C.shape}")
    if not _all_finite(C.reshape(-1)):
        raise ValueError(f"{name} has non-finite entries")
    return C


def _cloud(points, name):
    X = np.ascontiguousarray(points, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {X.shape}")
    if not _all_finite(X.reshape(-1)):
        raise ValueError(f"{name} has non-finite entries")
    return X


def linear_assignment(cost) -> AssignmentResult:
    """Exact minimum-cost assignment of a real square matrix.

    Minimises ``sum_i C[i, pi(i)]`` over permutations ``pi`` with the
    epsilon-scaled integer auction (see the module docstring).

    Parameters
    ----------
    cost : array_like, shape (n, n)
        Finite real costs, any units.

    Returns
    -------
    AssignmentResult
        ``permutation`` (int64, (n,)) and its real ``cost``.  The cost is
        within ``n * quantum`` of the minimum, ``quantum = (max C - min C) /
        L``, ``L ~ n / 1e-9`` levels: about ``1e-9 (max C - min C)`` for
        ``n <= 1100`` (see :data:`RELATIVE_RESOLUTION`).  Deterministic: ties
        are broken by the lowest index in a fixed bidding order.

    Notes
    -----
    ``O(n^2)`` per scaling phase plus ``O(n)`` per bid; timings against
    :func:`scipy.optimize.linear_sum_assignment` are in
    ``benchmarks/results/assignment.txt``.
    """
    C = _square_matrix(cost, "cost")
    record = linear_assignment_nb(C)
    return AssignmentResult(permutation=record.permutation, cost=float(record.cost))


#: ``precision`` names of :func:`assign_inner_product` and their codes.
PRECISIONS = {"auto": PRECISION_AUTO, "int32": PRECISION_32, "int64": PRECISION_64}


def assign_inner_product(X, Y, *, prices=None, permutation=None, target_gap=0.0,
                         decide_below=None, decide_above=None, precision="auto") -> InnerAssignment:
    r"""Bracket ``max_pi sum_i <x_i, y_pi(i)>``, stopping once it is decided.

    The qBnB evaluation of ``F(R)``: with ``X = P R^T`` and ``Y = Q``,
    ``F(R) = |P|^2 + |Q|^2 - 2 max_pi sum_i <x_i, y_pi(i)>``.  After every
    auction phase the maximum benefit ``M`` is bracketed by
    ``value <= M <= upper`` (module docstring), and the solve stops at the
    first phase where one of these holds, checked in this order:

    1. ``stop == STOP_EXACT``: the integer problem is solved, so
       ``upper - value <= n * quantum + rounding ~ 2e-9 max|x| max|y|``
       (here the quantised range is ``[-M, M]``, ``M = max|x| max|y|``,
       which bounds every ``B_ij`` by Cauchy-Schwarz);
    2. ``STOP_GAP``: ``upper - value <= target_gap``;
    3. ``STOP_DISCARD``: ``upper < decide_below``;
    4. ``STOP_KEEP``: ``value >= decide_above``.

    Contract for a BnB solver: with ``lb(R) = |P|^2 + |Q|^2 - 2 upper - Delta``
    the cube's (quasi-)lower bound and ``ub`` the incumbent, "discard if
    ``lb > ub``" is exactly ``upper < decide_below`` with ``decide_below =
    (|P|^2 + |Q|^2 - Delta - ub) / 2``.  Once ``value >= decide_below`` no
    finer solve can discard the cube, hence ``decide_above`` defaults to
    ``decide_below``; pass ``decide_above=np.inf`` to keep refining (under
    ``target_gap``) for a better incumbent ``|P|^2 + |Q|^2 - 2 value``.  The
    bounds are computed from the integer data at every phase, so the
    decisions are conservative by at most ``n * quantum``.

    Parameters
    ----------
    X, Y : array_like, shape (n, 3)
        Rotated source cloud and target cloud.
    prices : array_like, shape (n,), optional
        Real column prices (e.g. ``parent.prices``) to warm-start from.
        Alone, the persons whose best object under them is free keep it,
        a phase at step 1 is tried with a budget of ``JUMP_BUDGET * n`` bids,
        and failing that the auction continues at 1/512 of the benefit
        range: as good as passing ``permutation`` too for rotations within
        ~0.01 rad, worse beyond (see the benchmark).
    permutation : array_like of int, shape (n,), optional
        Assignment to warm-start from (e.g. ``parent.permutation``); with
        ``prices`` the first step is set by the pair's largest slack, and a
        warm start that already decides returns with ``phases == 0``.
        Warm starts change the work, never the guarantees.
    target_gap : float
        Stop once ``upper - value <= target_gap`` (benefit units; ``F``'s
        gap is twice this).  ``0`` solves exactly.
    decide_below, decide_above : float, optional
        Decision thresholds (benefit units), see above.
    precision : {"auto", "int32", "int64"}
        Integer type of the quantised benefits.  ``"int64"``: ``L ~ n / 1e-9``
        levels scaled by ``n + 1`` (the integer problem is solved exactly:
        ``upper - value <= n * quantum``).  ``"int32"``: :data:`LEVELS_32`
        levels, unscaled; a phase at step 1 ends with ``upper - value <=
        2 n quantum32 + rounding`` (``quantum32 = 2 max|x| max|y| / 2^27``,
        about ``1.5e-8`` of ``n max|x| max|y|``), and the passes run in
        32-bit vector lanes (about 1.3x faster).  ``"auto"`` takes int32
        when ``target_gap >= GAP_FACTOR_32 * 2 n quantum32``.  Either way
        ``value <= max <= upper`` is certified.

    Returns
    -------
    InnerAssignment

    Notes
    -----
    ``O(n^2)`` to form the integer matrix plus ``O(n^2)`` per phase and
    ``O(n)`` per bid.  Deterministic for given inputs.
    """
    X = _cloud(X, "X")
    Y = _cloud(Y, "Y")
    n = X.shape[0]
    if Y.shape[0] != n:
        raise ValueError(f"X and Y must have the same number of points, got {n} and {Y.shape[0]}")
    if prices is None:
        p = np.zeros(0, dtype=np.float64)
    else:
        p = np.ascontiguousarray(prices, dtype=np.float64)
        if p.shape != (n,) or not _all_finite(p):
            raise ValueError(f"prices must be {n} finite numbers")
    if permutation is None:
        perm = np.zeros(0, dtype=np.int64)
    else:
        perm = np.ascontiguousarray(permutation, dtype=np.int64)
        if perm.shape != (n,) or not _is_permutation(perm):
            raise ValueError(f"permutation must be a permutation of 0..{n - 1}")
    target_gap = float(target_gap)
    if not target_gap >= 0.0:
        raise ValueError("target_gap must be >= 0")
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
    below = -np.inf if decide_below is None else float(decide_below)
    if decide_above is None:
        above = np.inf if decide_below is None else below
    else:
        above = float(decide_above)
    record = assign_inner_product_nb(X, Y, p, perm, target_gap, below, above, PRECISIONS[precision])
    return InnerAssignment(
        permutation=record.permutation,
        value=float(record.value),
        upper=float(record.upper),
        prices=record.prices,
        phases=int(record.phases),
        stop=int(record.stop),
    )


def dual_upper_bound(X, Y, prices) -> float:
    r"""Upper bound on ``max_pi sum_i <x_i, y_pi(i)>`` from prices, without solving.

    .. math:: \max_\pi \sum_i \langle x_i, y_{\pi(i)} \rangle \le
              \sum_j v_j + \sum_i \max_j (\langle x_i, y_j \rangle - v_j)

    holds for every real ``v`` (weak LP duality); float64 rounding is added
    on top, so the result is a certified bound.  With a parent cube's prices
    it is a lower bound ``|P|^2 + |Q|^2 - 2 bound`` on the child's ``F``
    that may discard the child without an assignment solve.

    Parameters
    ----------
    X, Y : array_like, shape (n, 3)
    prices : array_like, shape (n,)
        Real column prices (any offset: the bound is shift-invariant).

    Returns
    -------
    float

    Notes
    -----
    ``O(n^2)`` (about ``3 n^2`` multiply-adds), no allocation of ``B``.
    """
    X = _cloud(X, "X")
    Y = _cloud(Y, "Y")
    n = X.shape[0]
    if Y.shape[0] != n:
        raise ValueError(f"X and Y must have the same number of points, got {n} and {Y.shape[0]}")
    v = np.ascontiguousarray(prices, dtype=np.float64)
    if v.shape != (n,) or not _all_finite(v):
        raise ValueError(f"prices must be {n} finite numbers")
    return float(dual_upper_bound_nb(X, Y, v))
