"""Tests of morphoalign.assignment.partial against independent oracles.

Oracles: enumeration of every k-matching (tiny cases) and
scipy.optimize.linear_sum_assignment on the equivalent padded square problem.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from numba import njit
from scipy.optimize import linear_sum_assignment

from morphoalign.assignment.partial import (
    STOP_ABOVE,
    STOP_OPTIMAL,
    padded_cost_matrix,
    partial_assignment,
    partial_assignment_nb,
    partial_dual_bound,
    scipy_partial_assignment,
)


def brute_force(C, k):
    """Cheapest k-matching by enumerating row subsets and their ordered column choices."""
    nx, ny = C.shape
    if k == 0:
        return 0.0
    best = np.inf
    for rows in itertools.combinations(range(nx), k):
        for cols in itertools.permutations(range(ny), k):
            best = min(best, float(C[list(rows), list(cols)].sum()))
    return best


def padded_scipy_cost(C, k):
    """Independent of scipy_partial_assignment's bookkeeping: the padded optimum, shifted back."""
    padded = padded_cost_matrix(C, k)
    r, c = linear_sum_assignment(padded)
    return float(padded[r, c].sum()) + k * float(C.min())


def tolerance(C, k):
    return 1e-12 * max(1.0, k) * (1.0 + float(np.abs(C).max()))


def check(C, k, expected=None):
    res = partial_assignment(C, k)
    nx, ny = C.shape
    assert res.stop == STOP_OPTIMAL
    assert res.row_to_col.shape == (nx,) and res.col_to_row.shape == (ny,)
    rows, cols = res.pairs
    assert len(rows) == k == res.matches == res.augmentations
    assert len(set(cols.tolist())) == k
    # the two maps are inverse to each other
    assert np.array_equal(res.col_to_row[cols], rows)
    assert np.count_nonzero(res.col_to_row >= 0) == k
    assert res.cost == pytest.approx(float(C[rows, cols].sum()), abs=tolerance(C, k))
    if expected is None:
        expected = padded_scipy_cost(C, k)
    assert abs(res.cost - expected) <= 1e-9 * (1.0 + k * float(np.abs(C).max()))
    # certified: never above the optimum, and tight for a completed solve
    assert res.lower <= expected + tolerance(C, k)
    assert res.cost - res.lower <= 1e-9 * (1.0 + k * float(np.abs(C).max()))
    return res


@pytest.mark.parametrize("shape", [(1, 1), (1, 5), (5, 1), (3, 3), (4, 6), (6, 4), (5, 5)])
def test_tiny_cases_match_enumeration(shape):
    rng = np.random.default_rng(sum(shape))
    for _ in range(6):
        C = rng.normal(size=shape)
        for k in range(min(shape) + 1):
            check(C, k, brute_force(C, k))


def test_padded_problem_matches_enumeration():
    """The reduction the scipy reference relies on is itself correct."""
    rng = np.random.default_rng(5)
    for shape in [(2, 4), (4, 3), (4, 4)]:
        C = rng.normal(size=shape)
        for k in range(min(shape) + 1):
            assert padded_scipy_cost(C, k) == pytest.approx(brute_force(C, k), abs=1e-12)
            row_to_col, cost = scipy_partial_assignment(C, k)
            assert np.count_nonzero(row_to_col >= 0) == k
            assert cost == pytest.approx(brute_force(C, k), abs=1e-12)


@pytest.mark.parametrize("shape", [(3, 3), (4, 5), (6, 3)])
def test_integer_ties_match_enumeration(shape):
    rng = np.random.default_rng(10 + shape[0])
    for _ in range(15):
        C = rng.integers(0, 3, size=shape).astype(float)
        for k in range(min(shape) + 1):
            assert partial_assignment(C, k).cost == brute_force(C, k)


def test_equal_costs():
    for shape in [(1, 1), (4, 7), (7, 4), (30, 30)]:
        C = np.full(shape, 2.5)
        for k in sorted({0, 1, min(shape) // 2, min(shape)}):
            res = check(C, k)
            assert res.cost == 2.5 * k


def test_zero_matches():
    C = np.random.default_rng(0).normal(size=(4, 6))
    res = partial_assignment(C, 0)
    assert res.matches == 0 and res.cost == 0.0 and res.lower == 0.0
    assert np.all(res.row_to_col == -1) and np.all(res.col_to_row == -1)


def test_one_row_picks_the_cheapest_column():
    C = np.array([[3.0, -1.0, 2.0, -1.0]])
    res = check(C, 1)
    assert res.row_to_col[0] == 1  # lowest index among equal minima
    res = check(C.T.copy(), 1)
    assert res.col_to_row[0] == 1


def test_full_cardinality_is_the_square_assignment():
    rng = np.random.default_rng(2)
    C = rng.random((40, 40))
    res = check(C, 40)
    r, c = linear_sum_assignment(C)
    assert res.cost == pytest.approx(float(C[r, c].sum()), abs=1e-12)


@pytest.mark.parametrize("n", [50, 120])
def test_registration_costs_match_padded_scipy(n):
    """Squared distances between a cloud and a noisy, partly replaced, rotated copy."""
    rng = np.random.default_rng(n)
    X = rng.normal(size=(n, 3))
    Y = X @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T + 0.05 * rng.normal(size=(n, 3))
    Y[: n // 3] = rng.normal(size=(n // 3, 3)) * 2.0
    C = ((X[:, None, :] - Y[None, :, :]) ** 2).sum(-1)
    for k in (1, n // 2, (2 * n) // 3, n):
        check(C, k)
    # rectangular, both ways
    check(np.ascontiguousarray(C[: n // 2]), n // 3)
    check(np.ascontiguousarray(C[:, : n // 2]), n // 2)


def test_offset_and_negative_costs():
    rng = np.random.default_rng(3)
    C = rng.normal(size=(20, 25))
    for offset in (-1e3, 1e6):
        check(C + offset, 12)


def test_duplicated_rows_and_columns():
    rng = np.random.default_rng(11)
    base = rng.random((8, 4))
    C = np.repeat(base, [3, 2, 3, 2], axis=1)
    for k in (3, 6, 8):
        check(C, k)
        check(C.T.copy(), k)


def test_dual_bound_from_any_prices_is_below_the_optimum():
    rng = np.random.default_rng(4)
    for _ in range(30):
        nx, ny = rng.integers(1, 12, size=2)
        C = rng.normal(size=(nx, ny))
        k = int(rng.integers(0, min(nx, ny) + 1))
        best = padded_scipy_cost(C, k)
        for scale in (0.1, 1.0, 10.0):
            prices = scale * rng.normal(size=ny)
            assert partial_dual_bound(C, k, prices) <= best + 1e-12
    # with its own prices the bound is the optimum
    C = rng.normal(size=(30, 40))
    res = partial_assignment(C, 17)
    assert partial_dual_bound(C, 17, res.prices) == pytest.approx(res.cost, abs=1e-10)
    assert np.all(res.prices <= 0.0)
    assert np.all(res.prices[res.col_to_row < 0] == 0.0)


def test_parent_prices_bound_a_perturbed_problem():
    """What a branch and bound does: bound a nearby cost matrix with old prices."""
    rng = np.random.default_rng(6)
    X = rng.normal(size=(60, 3))
    Y = X + 0.05 * rng.normal(size=(60, 3))
    Y[:20] = 3 * rng.normal(size=(20, 3))
    C = ((X[:, None] - Y[None]) ** 2).sum(-1)
    res = partial_assignment(C, 40)
    for step in (1e-3, 1e-2, 1e-1):
        moved = ((X[:, None] + step - Y[None]) ** 2).sum(-1)
        bound = partial_dual_bound(moved, 40, res.prices)
        best = partial_assignment(moved, 40).cost
        assert bound <= best + 1e-12
        assert bound >= best - 40 * 3 * (2 * step * 6 + step**2)  # Lipschitz-close for small moves


def test_decide_above_stops_only_when_certified():
    rng = np.random.default_rng(8)
    C = rng.random((50, 60))
    k = 35
    best = check(C, k).cost
    res = partial_assignment(C, k, decide_above=0.5 * best)
    assert res.stop == STOP_ABOVE
    assert res.stop_name == "above"
    assert 0.5 * best < res.lower <= best + 1e-12
    assert res.cost == np.inf
    assert res.augmentations < k
    res = partial_assignment(C, k, decide_above=best + 1e-6)
    assert res.stop == STOP_OPTIMAL and res.cost == pytest.approx(best, abs=1e-12)


def test_deterministic():
    rng = np.random.default_rng(9)
    C = rng.integers(0, 4, size=(30, 25)).astype(float)
    a = partial_assignment(C, 20)
    b = partial_assignment(C.copy(), 20)
    assert np.array_equal(a.row_to_col, b.row_to_col)
    assert np.array_equal(a.prices, b.prices)


def test_callable_from_numba():
    @njit
    def cost_of(C, k):
        return partial_assignment_nb(C, k, np.inf).cost

    C = np.random.default_rng(1).random((9, 7))
    assert cost_of(C, 5) == pytest.approx(padded_scipy_cost(C, 5), abs=1e-12)


@pytest.mark.parametrize("bad, message", [
    (dict(cost=np.ones((3, 4)), matches=4), "matches"),
    (dict(cost=np.ones((3, 4)), matches=-1), "matches"),
    (dict(cost=np.ones((3, 4)), matches=1.5), "matches"),
    (dict(cost=np.ones(4), matches=1), "cost must be a 2-D"),
    (dict(cost=np.array([[1.0, np.nan]]), matches=1), "non-finite"),
])
def test_bad_input_names_the_parameter(bad, message):
    with pytest.raises(ValueError, match=message):
        partial_assignment(**bad)


def test_bad_prices():
    with pytest.raises(ValueError, match="prices"):
        partial_dual_bound(np.ones((3, 4)), 2, np.zeros(3))
