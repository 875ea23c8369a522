"""Evaluation of ``F(R) = min_pi E(R, pi)``: the bijective search's one way to its assignment kernel.

For centred clouds ``P`` and ``Q`` (``n`` points each) and an orthogonal ``R``,

.. math::

    E(R, \\pi) = \\|P\\|_F^2 + \\|Q\\|_F^2 - 2 \\sum_i \\langle R p_i, q_{\\pi(i)} \\rangle ,

so minimising ``E`` over permutations is maximising the benefit
``sum_i <x_i, y_pi(i)>`` with ``x_i = R p_i`` and ``y_j = q_j``: a linear
assignment problem on the ``n x n`` benefit matrix ``X Y^T``.

The bijective solvers of :mod:`morphoalign.registration.bijective` go through
this module (:func:`max_inner_assignment` for single solves,
:func:`evaluate_cubes` for the cubes of one qBnB depth), so their choice of
kernel is made here only: the integer auction of
:mod:`morphoalign.assignment.square`, with
``scipy.optimize.linear_sum_assignment`` kept as an independent reference.
Every solver reaches an assignment kernel through :mod:`morphoalign.assignment`
alone (square, partial, and the choice among them,
:func:`morphoalign.assignment.matching.best_partial_matching`).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment

from morphoalign.assignment import DISCARDED, SCREENED, SOLVED
from morphoalign.assignment.square import (
    PRECISIONS,
    STOP_DISCARD,
    assign_inner_product,
    assign_inner_product_nb,
    dual_bounds_nb,
    subsample_prices_nb,
)
from morphoalign.sampling import farthest_point_sampling


@dataclass
class InnerMatch:
    """A feasible assignment maximising ``sum_i <x_i, y_pi(i)>``, with a certified upper bound.

    Attributes
    ----------
    permutation : ndarray of int64, shape (n,)
        ``permutation[i]`` is the index of the ``y`` matched to ``x_i``.
    value : float
        Benefit ``sum_i <x_i, y_pi(i)>`` of ``permutation`` (a lower bound on the maximum).
    upper : float
        Certified upper bound on the maximum benefit; for an exact solve
        ``upper - value`` is at most the kernel's resolution (``n`` quanta plus
        rounding, about ``2e-9 max|x| max|y|``), not zero.
    prices : ndarray of float64, shape (n,) or None
        Dual prices on ``y`` for warm starts, when the kernel provides them.
    """

    permutation: np.ndarray
    value: float
    upper: float
    prices: np.ndarray | None = None


def _scipy_inner_assignment(X: np.ndarray, Y: np.ndarray) -> InnerMatch:
    benefit = X @ Y.T
    rows, cols = linear_sum_assignment(benefit, maximize=True)
    permutation = np.empty(len(rows), dtype=np.int64)
    permutation[rows] = cols
    value = float(benefit[rows, cols].sum())
    return InnerMatch(permutation=permutation, value=value, upper=value, prices=None)


def scipy_inner_assignment(X: np.ndarray, Y: np.ndarray) -> InnerMatch:
    """Reference solve with ``scipy.optimize.linear_sum_assignment`` (dense benefit matrix)."""
    return _scipy_inner_assignment(np.ascontiguousarray(X, dtype=np.float64),
                                   np.ascontiguousarray(Y, dtype=np.float64))


def max_inner_assignment(X: np.ndarray, Y: np.ndarray, *, warm: InnerMatch | None = None) -> InnerMatch:
    """Exact maximum-benefit assignment of the rows of ``X`` to the rows of ``Y``.

    Parameters
    ----------
    X, Y : ndarray, shape (n, 3)
        Point sets (``X`` typically the rotated ``P``).
    warm : InnerMatch, optional
        The solve of a nearby problem (e.g. the previous rotation of an
        alternating refinement): its prices and permutation warm-start the
        auction, which changes the work, not the guarantee.

    Returns
    -------
    InnerMatch
        Permutation optimal to the kernel's resolution: ``value <= max <=
        upper`` with ``upper - value`` about ``2e-9 max|x| max|y|``.

    Notes
    -----
    Integer auction with epsilon scaling; the permutation is optimal to
    about ``1e-9 (max B - min B)`` in benefit (see :mod:`morphoalign.assignment.square`),
    and ``upper`` is a certified upper bound.  ``O(n^2)`` per scaling phase.
    """
    if warm is not None and warm.prices is not None:
        match = assign_inner_product(X, Y, prices=warm.prices, permutation=warm.permutation)
    else:
        match = assign_inner_product(X, Y)
    return InnerMatch(permutation=match.permutation, value=match.value, upper=match.upper,
                      prices=match.prices)


# ---------------------------------------------------------------------------
# batch evaluation of the cubes of one qBnB depth
# ---------------------------------------------------------------------------


#: Bit flags of :func:`evaluate_cubes` (what a cube evaluation may use).
SCREEN = 1  #: try the parent's dual bound before solving
WARM = 2  #: warm-start the auction from the parent's prices and permutation
DECIDE = 4  #: stop a solve as soon as its bounds decide the discard test
STOP_WHEN_KEPT = 8  #: also stop once the feasible value shows the cube is kept
ALL_SPEEDUPS = SCREEN | WARM | DECIDE


@njit(cache=True, nogil=True)
def _evaluate_cube(i, P, Q, rotations, signs, parent_of, parent_prices, parent_perms,
                   sum_sq, deltas, incumbent, target_gap, flags, single, rows, cols, precision,
                   status, lower, value, prices, perms, phases):
    n = P.shape[0]
    R = rotations[i]
    s = signs[i]
    X = np.empty((n, 3))
    for a in range(n):
        for b in range(3):
            X[a, b] = s * (R[b, 0] * P[a, 0] + R[b, 1] * P[a, 1] + R[b, 2] * P[a, 2])
    # Discard iff F(c) - delta_i > incumbent, i.e. max benefit < decide_below.
    decide_below = 0.5 * (sum_sq - deltas[i] - incumbent)
    k = parent_of[i]
    if k >= 0 and flags & SCREEN:
        # The parent's prices bound the child's benefit; when that fails,
        # one dual sweep (the best column prices for the rows' maxima) often
        # still discards the cube for a pass more instead of a solve.
        first, second = dual_bounds_nb(X, Q, parent_prices[k], decide_below, single)
        upper = min(first, second)
        if upper < decide_below:
            status[i] = SCREENED
            lower[i] = sum_sq - 2.0 * upper
            value[i] = np.inf
            phases[i] = 0
            return
    else:
        upper = np.inf
    m = rows.shape[0]
    if m > 0:
        # Coarse evaluation: prices of the subsample problem at this very
        # rotation, extended to every column, bound F(c) from below; no
        # feasible value, no permutation (row marked -1) for the children.
        v, sub_phases = subsample_prices_nb(X, Q, rows, cols, target_gap * m / n)
        upper = min(upper, dual_bounds_nb(X, Q, v, np.inf, single)[0])
        status[i] = DISCARDED if upper < decide_below else SOLVED
        lower[i] = sum_sq - 2.0 * upper
        value[i] = np.inf
        prices[i] = v
        perms[i, :] = -1
        phases[i] = sub_phases
        return
    if k >= 0 and flags & WARM and parent_perms[k, 0] >= 0:
        warm_prices = parent_prices[k]
        warm_perm = parent_perms[k]
    else:
        warm_prices = np.zeros(0)
        warm_perm = np.zeros(0, dtype=np.int64)
    if not flags & DECIDE:
        decide_below = -np.inf
    decide_above = decide_below if flags & STOP_WHEN_KEPT else np.inf
    rec = assign_inner_product_nb(X, Q, warm_prices, warm_perm, target_gap,
                                  decide_below, decide_above, precision)
    status[i] = DISCARDED if rec.stop == STOP_DISCARD else SOLVED
    # (an early-stopped solve's bracket can be wider than the failed screen)
    lower[i] = sum_sq - 2.0 * min(rec.upper, upper)
    value[i] = max(sum_sq - 2.0 * rec.value, 0.0)
    prices[i] = rec.prices
    perms[i] = rec.permutation
    phases[i] = rec.phases


@njit(cache=True, nogil=True)
def _evaluate_cubes_serial(order, P, Q, rotations, signs, parent_of, parent_prices, parent_perms,
                           sum_sq, deltas, incumbent, target_gap, flags, single, rows, cols, precision,
                           status, lower, value, prices, perms, phases):
    """Evaluate the cubes ``order`` (indices into the batch), writing their rows of the outputs."""
    for i in order:
        _evaluate_cube(i, P, Q, rotations, signs, parent_of, parent_prices, parent_perms,
                       sum_sq, deltas, incumbent, target_gap, flags, single, rows, cols, precision,
                       status, lower, value, prices, perms, phases)


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(workers: int) -> ThreadPoolExecutor:
    """A process-wide thread pool per worker count (the kernels release the GIL)."""
    if workers not in _POOLS:
        _POOLS[workers] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="morphoalign-cubes")
    return _POOLS[workers]


@dataclass
class CubeEvaluations:
    """What :func:`evaluate_cubes` learnt about ``m`` cubes.

    Attributes
    ----------
    status : ndarray of int8, shape (m,)
        :data:`SCREENED`, :data:`DISCARDED` or :data:`SOLVED`.
    lower : ndarray, shape (m,)
        Certified lower bound on ``F`` at each centre (energy units).
    value : ndarray, shape (m,)
        ``E`` of the feasible permutation found (``inf`` when screened).
    prices : ndarray, shape (m, n)
        Dual prices (warm starts for the children; zeros when screened).
    permutations : ndarray of int64, shape (m, n)
        Feasible permutations (undefined when screened).
    phases : ndarray of int64, shape (m,)
        Auction phases run per cube.
    """

    status: np.ndarray
    lower: np.ndarray
    value: np.ndarray
    prices: np.ndarray
    permutations: np.ndarray
    phases: np.ndarray


def evaluate_cubes(P: np.ndarray, Q: np.ndarray, rotations: np.ndarray, signs: np.ndarray,
                   parent_of: np.ndarray, parent_prices: np.ndarray, parent_perms: np.ndarray,
                   *, delta: "float | np.ndarray", incumbent: float, target_gap: float,
                   flags: int = ALL_SPEEDUPS, workers: int = 1, subsample: bool = True,
                   precision: str = "auto") -> CubeEvaluations:
    """Bound ``F`` at the centres of ``m`` cubes of one depth, stopping each solve once decided.

    For cube ``i`` with centre rotation ``R_i`` and copy sign ``s_i`` (``-1``
    for the reflected component), ``X = s_i P R_i^T`` and
    ``F = ||P||^2 + ||Q||^2 - 2 max_pi sum <x_k, q_pi(k)>``.  The cube is
    discarded when ``F - delta_i > incumbent`` is certain:

    1. first (flag :data:`SCREEN`), without solving, from the dual bound of
       the parent's prices and, when that fails, of one dual sweep
       (``O(n^2)`` each; :func:`morphoalign.assignment.square.dual_bounds_nb`, in
       float32 when :func:`screen_in_single` allows);
    2. with ``subsample`` (the default) and a cube bound large enough for
       ``n`` (:func:`subsample_size`: the coarse depths at ``n >= 200``), by the dual bound of prices solved on ``m``
       farthest-point samples of ``P`` and ``Q`` at the cube's own rotation
       and extended to all columns
       (:func:`morphoalign.assignment.square.subsample_prices_nb`): ``O(m^2)``
       auction plus ``O(n m + n^2)``, no feasible value (``value = inf``)
       and no permutation (its row is ``-1``) for the children, who then
       solve cold;
    3. otherwise by an auction, warm-started (flag :data:`WARM`) from the
       parent's prices and permutation, stopped as soon as its gap is at most
       ``target_gap`` (benefit units), its certified upper bound decides the
       cube (flag :data:`DECIDE`), or (flag :data:`STOP_WHEN_KEPT`) its
       feasible value shows that the cube cannot be discarded.

    Every discard compares a certified upper bound on the maximum benefit
    with ``decide_below = (||P||^2 + ||Q||^2 - delta_i - incumbent) / 2``, so
    reduced precision changes how often a cube is discarded, never whether
    a discard is right.  The float32 dual bounds add their own rounding
    allowance, ``8 n 2^-24 (sqrt(3) max|x| max|y| + max|v - centre|)`` per
    pass plus the float64 summation error; the 32-bit auctions bracket the
    maximum by ``[value, upper]`` with ``upper - value <= 2 n (hi - lo) /
    2^27`` plus float64 rounding after a complete phase at step 1, ``upper``
    certified at any stop.  ``value`` (and so the incumbent built from it)
    is always the float64 benefit of the returned permutation, whatever the
    kernel's precision.

    Parameters
    ----------
    P, Q : ndarray, shape (n, 3)
    rotations : ndarray, shape (m, 3, 3)
    signs : ndarray, shape (m,)
        ``+1`` or ``-1`` per cube.
    parent_of : ndarray of int64, shape (m,)
        Row of ``parent_prices`` / ``parent_perms`` to warm-start from, or ``-1``.
    parent_prices : ndarray, shape (k, n)
    parent_perms : ndarray of int64, shape (k, n)
    delta : float or ndarray, shape (m,)
        The cube bound (energy units): one ``Delta(h)`` for every cube, or
        each cube's own ``Delta_i``.  The heuristics that depend on the
        bound's size (coarse evaluations, float32 screening) take the largest
        and the smallest of them.
    incumbent : float
        Current upper bound on ``min F`` (energy units).
    flags : int
        Bitwise or of :data:`SCREEN`, :data:`WARM`, :data:`DECIDE`,
        :data:`STOP_WHEN_KEPT`; without them every cube is solved cold to
        ``target_gap``.
    workers : int
        Threads, each running the GIL-free kernel on every ``workers``-th cube.
    subsample : bool
        Allow the coarse evaluations of step 2 (off: every kept cube is
        solved).  On the 55-molar collection they cut a certified pair's CPU
        time by about 1.04x at n = 200, 1.5x at n = 500 and 1.6-2x at
        n = 1,000 (benchmarks/results/versus.txt), despite about 20% more
        solves (children of coarse cubes start cold).
    precision : {"auto", "int32", "int64"}
        Integer kernels of the auctions of step 3
        (:func:`morphoalign.assignment.square.assign_inner_product`): ``"auto"``
        takes the 32-bit ones when ``target_gap`` is at least 16 times their
        resolution.

    Returns
    -------
    CubeEvaluations
        Independent of ``workers``: every cube is decided from the same inputs.
    """
    m, n = rotations.shape[0], P.shape[0]
    status = np.zeros(m, dtype=np.int8)
    lower = np.empty(m)
    value = np.empty(m)
    prices = np.zeros((m, n))
    perms = np.zeros((m, n), dtype=np.int64)
    phases = np.zeros(m, dtype=np.int64)
    P = np.ascontiguousarray(P, dtype=np.float64)
    Q = np.ascontiguousarray(Q, dtype=np.float64)
    rotations = np.ascontiguousarray(rotations, dtype=np.float64)
    signs = np.ascontiguousarray(signs, dtype=np.float64)
    parent_of = np.ascontiguousarray(parent_of, dtype=np.int64)
    parent_prices = np.ascontiguousarray(parent_prices, dtype=np.float64)
    parent_perms = np.ascontiguousarray(parent_perms, dtype=np.int64)
    sum_sq = float(sum_sq_of(P, Q))
    deltas = np.ascontiguousarray(np.broadcast_to(np.asarray(delta, dtype=np.float64), (m,)))
    largest = float(np.max(deltas)) if m else 0.0
    smallest = float(np.min(deltas)) if m else 0.0
    size = subsample_size(n, largest, sum_sq) if subsample else 0
    rows = farthest_point_sampling(P, size) if size else np.zeros(0, dtype=np.int64)
    cols = farthest_point_sampling(Q, size) if size else np.zeros(0, dtype=np.int64)
    scalars = (sum_sq, deltas, float(incumbent), float(target_gap), int(flags),
               bool(screen_in_single(P, Q, parent_prices, smallest)), rows, cols, PRECISIONS[precision])

    def run(order: np.ndarray) -> None:
        # Each thread writes only the rows of its own cubes.
        _evaluate_cubes_serial(order, P, Q, rotations, signs, parent_of, parent_prices, parent_perms,
                               *scalars, status, lower, value, prices, perms, phases)

    workers = max(1, min(workers, m))
    if workers == 1:
        run(np.arange(m, dtype=np.int64))
    else:
        # Threads over the GIL-free serial kernel rather than an OpenMP
        # prange: no spinning threads on a machine shared with other work.
        # Cubes are dealt out in turn: neighbours in a batch cost alike (a
        # run of screened cubes, then a run of solves), so contiguous blocks
        # leave one thread idle while the other finishes the expensive run.
        orders = [np.arange(k, m, workers, dtype=np.int64) for k in range(workers)]
        for future in [_pool(workers).submit(run, order) for order in orders]:
            future.result()
    return CubeEvaluations(status=status, lower=lower, value=value, prices=prices,
                           permutations=perms, phases=phases)


#: Coarse evaluations use at least this many points ...
SUBSAMPLE_MIN = 64
#: ... and at most this fraction of ``n`` (beyond it a full solve costs little more; 0.45
#: rather than 0.35 makes the fifth depth coarse at n = 200: 1.05x side by side).
SUBSAMPLE_MAX_FRACTION = 0.45
#: ``m`` is chosen so that the extended prices' gap, about ``1.1 / m`` of
#: ``||P||^2 + ||Q||^2``, is a quarter of the cube bound: ``m = 4.4 sum_sq / delta``.
SUBSAMPLE_GAP_SCALE = 4.4


def subsample_size(n: int, delta: float, sum_sq: float) -> int:
    """Points ``m`` of a coarse evaluation for cube bound ``delta``, or 0 for a full solve.

    The gap of subsample prices (measured on the molars, any ``n``) is about
    ``1.1 sum_sq / m``; a quarter of ``delta`` needs ``m = 4.4 sum_sq / delta``
    (at least :data:`SUBSAMPLE_MIN`).  Above :data:`SUBSAMPLE_MAX_FRACTION`
    of ``n`` the full solve is preferred: it also gives the children a
    permutation to warm-start from and a feasible value.
    """
    if not delta > 0.0:
        return 0
    m = max(SUBSAMPLE_MIN, int(np.ceil(SUBSAMPLE_GAP_SCALE * sum_sq / delta)))
    return m if m <= SUBSAMPLE_MAX_FRACTION * n else 0


#: float32 screening is used when its rounding allowance is below this fraction of ``delta``.
SINGLE_SCREEN_FRACTION = 1e-3


def screen_in_single(P: np.ndarray, Q: np.ndarray, parent_prices: np.ndarray, delta: float) -> bool:
    """Whether float32 dual bounds are accurate enough to screen cubes with bound ``delta``.

    Their rounding allowance (:func:`morphoalign.assignment.square.dual_bounds_nb`)
    is about ``8 n 2^-24 (sqrt(3) max|p| max|q| + max|v|)`` per bound, with
    prices of spread at most about twice the benefit range; next to a
    cube bound ``delta`` at least 1,000 times larger it costs nothing
    measurable, and the passes run twice as wide.
    """
    n = P.shape[0]
    if n == 0 or parent_prices.size == 0:
        return False
    scale = float(np.sqrt(np.max(np.sum(P * P, axis=1)) * np.max(np.sum(Q * Q, axis=1))))
    allowance = 2.0 * 8.0 * n * 2.0**-24 * (np.sqrt(3.0) * scale + 4.0 * scale)
    return allowance <= SINGLE_SCREEN_FRACTION * delta


def sum_sq_of(P: np.ndarray, Q: np.ndarray) -> float:
    """``||P||_F^2 + ||Q||_F^2``: the constant part of ``E`` (energy units)."""
    return float(np.sum(np.square(P)) + np.sum(np.square(Q)))
