"""Tests of morphoalign.assignment.square against independent oracles.

Oracles: brute force over all permutations (n <= 6) and
scipy.optimize.linear_sum_assignment (Hungarian / shortest augmenting path).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from numba import njit
from registration_oracles import inner_product_rounding_bound
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from morphoalign.assignment.square import (
    LEVELS_32,
    STOP_DISCARD,
    STOP_EXACT,
    STOP_GAP,
    STOP_KEEP,
    assign_inner_product,
    assign_inner_product_nb,
    dual_bounds_nb,
    dual_upper_bound,
    dual_upper_bound_nb,
    linear_assignment,
    linear_assignment_nb,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def optimal_cost(C):
    r, c = linear_sum_assignment(C)
    return float(C[r, c].sum())


def brute_force_cost(C):
    n = C.shape[0]
    return min(C[np.arange(n), list(p)].sum() for p in itertools.permutations(range(n)))


def exactness_tolerance(C):
    """n * quantum (about 1e-9 of the entry spread) plus float64 summation error."""
    n = C.shape[0]
    spread = float(C.max() - C.min())
    return 2e-9 * spread + 8 * n * np.finfo(float).eps * float(np.abs(C).max())


def assert_permutation(perm, n):
    assert perm.dtype == np.int64
    assert perm.shape == (n,)
    assert np.array_equal(np.sort(perm), np.arange(n))


def check_linear_assignment(C):
    res = linear_assignment(C)
    n = C.shape[0]
    assert_permutation(res.permutation, n)
    # the reported cost is the permutation's real cost
    assert res.cost == pytest.approx(C[np.arange(n), res.permutation].sum(), abs=1e-12 * (1 + np.abs(C).sum()))
    best = optimal_cost(C)
    assert res.cost >= best - exactness_tolerance(C)
    assert res.cost <= best + exactness_tolerance(C)
    return res


def unit_cloud(points):
    c = points - points.mean(axis=0)
    return c / np.linalg.norm(c)


def tooth_like_cloud(n, rng):
    """Bumpy anisotropic closed surface: near-symmetric, like a molar crown."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    theta = np.arctan2(d[:, 1], d[:, 0])
    r = 1.0 + 0.15 * np.cos(4 * theta) * (d[:, 2] > 0) + 0.01 * rng.normal(size=n)
    return unit_cloud(d * r[:, None] * np.array([1.6, 1.2, 0.7]))


def true_max(X, Y):
    B = X @ Y.T
    r, c = linear_sum_assignment(B, maximize=True)
    return float(B[r, c].sum())


def benefit(X, Y, perm):
    return float(np.einsum("ij,ij->", X, Y[perm]))


def random_pair(n, rng, kind):
    if kind == "tooth":
        P, Q = tooth_like_cloud(n, rng), tooth_like_cloud(n, rng)
    else:
        P, Q = unit_cloud(rng.normal(size=(n, 3))), unit_cloud(rng.normal(size=(n, 3)))
    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    return P, Q, R


def rotated(P, R):
    return np.ascontiguousarray(P @ R.T)


def perturbed(R, theta, rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(theta * axis).as_matrix() @ R


# ---------------------------------------------------------------------------
# linear_assignment: exact minimum-cost assignment
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_small_matches_brute_force(n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        C = rng.normal(size=(n, n))
        res = linear_assignment(C)
        assert_permutation(res.permutation, n)
        assert abs(res.cost - brute_force_cost(C)) <= exactness_tolerance(C)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_small_integer_ties_match_brute_force(n):
    rng = np.random.default_rng(100 + n)
    for _ in range(30):
        C = rng.integers(0, 3, size=(n, n)).astype(float)
        assert linear_assignment(C).cost == brute_force_cost(C)


@pytest.mark.parametrize("n", [10, 50, 200])
def test_random_uniform(n):
    rng = np.random.default_rng(n)
    for _ in range(3 if n < 200 else 1):
        check_linear_assignment(rng.random((n, n)))


@pytest.mark.parametrize("n", [3, 50, 200])
def test_rank_three_inner_product_costs(n):
    """The qBnB case: C = -<R p_i, q_j>, nearly degenerate."""
    rng = np.random.default_rng(7 + n)
    for kind in ("gauss", "tooth"):
        P, Q, R = random_pair(n, rng, kind)
        check_linear_assignment(-(rotated(P, R) @ Q.T))
        # squared distances, the cost as the energy states it
        D = ((rotated(P, R)[:, None, :] - Q[None, :, :]) ** 2).sum(-1)
        check_linear_assignment(D)


@pytest.mark.parametrize("n", [20, 100])
def test_integer_costs_are_solved_exactly(n):
    rng = np.random.default_rng(n)
    for high in (2, 10, 1000):
        C = rng.integers(0, high, size=(n, n)).astype(float)
        # integer data: the auction's resolution is far below 1, so exact equality
        assert linear_assignment(C).cost == optimal_cost(C)


def test_all_equal():
    for n in (1, 2, 7, 50):
        C = np.full((n, n), 3.25)
        res = check_linear_assignment(C)
        assert res.cost == 3.25 * n


def test_permutation_matrices():
    rng = np.random.default_rng(3)
    for n in (2, 5, 40):
        sigma = rng.permutation(n)
        Pm = np.zeros((n, n))
        Pm[np.arange(n), sigma] = 1.0
        # minimum cost picks the zeros of 1 - Pm: exactly sigma
        res = linear_assignment(1.0 - Pm)
        assert np.array_equal(res.permutation, sigma)
        assert res.cost == 0.0
        # maximum-cost entries as costs: any permutation avoiding sigma, cost 0
        check_linear_assignment(Pm)


def test_duplicated_rows_and_columns():
    rng = np.random.default_rng(11)
    base = rng.random((10, 4))
    C = np.repeat(np.repeat(base, 1, axis=0), [3, 2, 3, 2], axis=1)  # duplicated columns
    assert C.shape == (10, 10)
    check_linear_assignment(C)
    check_linear_assignment(C.T.copy())  # duplicated rows
    D = rng.random((6, 6))
    D[3] = D[1]
    D[:, 4] = D[:, 0]
    check_linear_assignment(D)


def test_many_ties():
    rng = np.random.default_rng(5)
    C = np.round(rng.random((60, 60)), 1)
    check_linear_assignment(C)
    C2 = np.tile(rng.random(60), (60, 1))  # every row the same
    check_linear_assignment(C2)


def test_offset_and_scale_do_not_matter():
    rng = np.random.default_rng(8)
    C = rng.random((40, 40))
    check_linear_assignment(C * 1e-12)
    check_linear_assignment(C * 1e9 - 5e9)
    check_linear_assignment(C + 1e6)
    # a shift of all costs by a constant leaves the optimal permutation's cost shifted by n c
    a = linear_assignment(C)
    b = linear_assignment(C + 2.0)
    assert b.cost == pytest.approx(a.cost + 80.0, abs=1e-8)


def test_deterministic():
    rng = np.random.default_rng(9)
    C = np.round(rng.random((80, 80)), 2)
    a = linear_assignment(C)
    b = linear_assignment(C.copy())
    assert np.array_equal(a.permutation, b.permutation)
    assert a.cost == b.cost


def test_accepts_non_contiguous_and_integer_input():
    rng = np.random.default_rng(10)
    C = rng.random((30, 30))
    assert linear_assignment(np.asfortranarray(C)).cost == linear_assignment(C).cost
    Ci = rng.integers(0, 5, size=(8, 8))
    assert linear_assignment(Ci).cost == optimal_cost(Ci.astype(float))


def test_large_n_where_the_integer_range_is_capped():
    """n = 1200: L is capped by int64 (2^60 / n(n+1) < n / 1e-9); still within ~2e-9 of the spread."""
    rng = np.random.default_rng(12)
    n = 1200
    C = rng.random((n, n))
    res = linear_assignment(C)
    assert_permutation(res.permutation, n)
    best = optimal_cost(C)
    assert best - 1e-12 <= res.cost <= best + 4e-9 * float(C.max() - C.min())


def test_zero_one_costs_do_not_start_a_price_war():
    """Massive ties: the merged final phase must fall back to the regular step."""
    rng = np.random.default_rng(13)
    for n in (150, 300):
        C = (rng.random((n, n)) < 0.5).astype(float)
        assert linear_assignment(C).cost == optimal_cost(C)


@pytest.mark.parametrize("bad", [np.zeros((3, 4)), np.zeros(5), np.array([[0.0, np.nan], [1.0, 2.0]]),
                                 np.array([[0.0, np.inf], [1.0, 2.0]])])
def test_bad_cost_matrix_rejected(bad):
    with pytest.raises(ValueError):
        linear_assignment(bad)


def test_empty_matrix():
    res = linear_assignment(np.zeros((0, 0)))
    assert res.permutation.shape == (0,)
    assert res.cost == 0.0


# ---------------------------------------------------------------------------
# assign_inner_product: bracketed maximum benefit
# ---------------------------------------------------------------------------


def assert_bracket(res, truth, X, Y):
    n = X.shape[0]
    assert_permutation(res.permutation, n)
    rounding = inner_product_rounding_bound(X, Y)
    assert abs(res.value - benefit(X, Y, res.permutation)) <= rounding
    assert res.value <= truth + rounding
    assert truth <= res.upper
    assert res.prices.shape == (n,)
    assert res.upper >= res.value


@pytest.mark.parametrize("n", [2, 3, 10, 50, 200])
@pytest.mark.parametrize("kind", ["gauss", "tooth"])
def test_exact_solve_brackets_and_is_tight(n, kind):
    rng = np.random.default_rng(n)
    for _ in range(3 if n < 200 else 1):
        P, Q, R = random_pair(n, rng, kind)
        X = rotated(P, R)
        truth = true_max(X, Q)
        res = assign_inner_product(X, Q)
        assert res.stop == STOP_EXACT
        assert_bracket(res, truth, X, Q)
        # n * quantum with quantum = 2 max|x| max|y| / L, L ~ n / 1e-9
        spread = 2 * np.linalg.norm(X, axis=1).max() * np.linalg.norm(Q, axis=1).max()
        assert res.upper - res.value <= 3e-9 * spread
        assert truth - res.value <= 3e-9 * spread


def test_single_point_and_degenerate_clouds():
    X = np.array([[0.3, -0.2, 0.5]])
    res = assign_inner_product(X, X)
    assert np.array_equal(res.permutation, [0])
    assert res.value == pytest.approx(0.38)
    assert res.upper >= res.value
    # all points identical: every permutation has the same benefit
    Xs = np.tile([[1.0, 2.0, 3.0]], (5, 1))
    res = assign_inner_product(Xs, Xs)
    assert_bracket(res, true_max(Xs, Xs), Xs, Xs)
    # the origin cloud
    Z = np.zeros((4, 3))
    res = assign_inner_product(Z, Z)
    assert res.value == 0.0 and res.upper >= 0.0


@pytest.mark.parametrize("kind", ["gauss", "tooth"])
def test_early_stop_by_gap_is_bracketed(kind):
    rng = np.random.default_rng(21)
    n = 80
    for _ in range(4):
        P, Q, R = random_pair(n, rng, kind)
        X = rotated(P, R)
        truth = true_max(X, Q)
        exact = assign_inner_product(X, Q)
        for gap in (1e-1, 1e-2, 1e-3, 1e-5):
            res = assign_inner_product(X, Q, target_gap=gap)
            assert_bracket(res, truth, X, Q)
            assert res.stop in (STOP_GAP, STOP_EXACT)
            assert res.upper - res.value <= gap or res.stop == STOP_EXACT
            assert res.phases <= exact.phases
        coarse = assign_inner_product(X, Q, target_gap=1e-1)
        assert coarse.phases < exact.phases


@pytest.mark.parametrize("kind", ["gauss", "tooth"])
def test_decisions_are_correct(kind):
    """discard only when the true maximum is below the threshold; keep only when above."""
    rng = np.random.default_rng(31)
    n = 60
    seen = set()
    for _ in range(4):
        P, Q, R = random_pair(n, rng, kind)
        X = rotated(P, R)
        truth = true_max(X, Q)
        for offset in (-1e-1, -1e-3, -1e-6, 1e-6, 1e-3, 1e-1):
            threshold = truth + offset
            res = assign_inner_product(X, Q, decide_below=threshold)
            assert_bracket(res, truth, X, Q)
            seen.add(res.stop)
            if res.stop == STOP_DISCARD:
                assert res.upper < threshold and truth < threshold
            elif res.stop == STOP_KEEP:
                assert res.value >= threshold and truth >= threshold
            else:
                assert res.stop == STOP_EXACT
            # far from the truth the decision is reached before the exact solve
            if abs(offset) >= 1e-1:
                assert res.stop == (STOP_DISCARD if offset > 0 else STOP_KEEP)
    assert {STOP_DISCARD, STOP_KEEP} <= seen


def test_bracket_sampled_over_rotations_and_stopping_rules():
    """value <= max <= upper for many random rotations, sizes and stopping rules."""
    rng = np.random.default_rng(33)
    for trial in range(120):
        n = int(rng.integers(2, 40))
        P, Q, R = random_pair(n, rng, "tooth" if trial % 2 else "gauss")
        X = rotated(P, R)
        truth = true_max(X, Q)
        rule = trial % 4
        kwargs = {}
        if rule == 1:
            kwargs["target_gap"] = float(10.0 ** rng.uniform(-8, 0))
        elif rule == 2:
            kwargs["decide_below"] = truth + float(rng.normal()) * 10.0 ** rng.uniform(-6, -1)
        elif rule == 3:
            parent = assign_inner_product(rotated(P, perturbed(R, 10.0 ** rng.uniform(-3, 0), rng)), Q,
                                          target_gap=float(10.0 ** rng.uniform(-6, -1)))
            kwargs.update(prices=parent.prices, permutation=parent.permutation,
                          target_gap=float(10.0 ** rng.uniform(-8, -1)))
        res = assign_inner_product(X, Q, **kwargs)
        assert_bracket(res, truth, X, Q)
        if res.stop == STOP_DISCARD:
            assert truth < kwargs["decide_below"]
        if res.stop == STOP_KEEP:
            assert truth >= kwargs["decide_below"]


def test_decide_above_separately():
    rng = np.random.default_rng(32)
    P, Q, R = random_pair(50, rng, "tooth")
    X = rotated(P, R)
    truth = true_max(X, Q)
    # keep refining although the cube is certainly kept: exact solve
    res = assign_inner_product(X, Q, decide_below=truth - 0.1, decide_above=np.inf)
    assert res.stop == STOP_EXACT
    res = assign_inner_product(X, Q, decide_above=truth - 0.1)
    assert res.stop == STOP_KEEP and res.value >= truth - 0.1
    assert_bracket(res, truth, X, Q)


@pytest.mark.parametrize("theta", [1e-3, 1e-2, 3e-2, 1e-1, 1.0])
@pytest.mark.parametrize("kind", ["gauss", "tooth"])
def test_warm_start_from_other_rotation(theta, kind):
    rng = np.random.default_rng(int(theta * 1e4) + 7)
    n = 70
    for _ in range(3):
        P, Q, R = random_pair(n, rng, kind)
        X = rotated(P, R)
        truth = true_max(X, Q)
        parent = assign_inner_product(rotated(P, perturbed(R, theta, rng)), Q)
        for kwargs in ({"prices": parent.prices, "permutation": parent.permutation},
                       {"prices": parent.prices},
                       {"permutation": parent.permutation}):
            res = assign_inner_product(X, Q, **kwargs)
            assert res.stop == STOP_EXACT
            assert_bracket(res, truth, X, Q)
            assert truth - res.value <= 1e-8
            for gap in (1e-2, 1e-4):
                early = assign_inner_product(X, Q, target_gap=gap, **kwargs)
                assert_bracket(early, truth, X, Q)
                assert early.upper - early.value <= gap or early.stop == STOP_EXACT
            for offset in (-1e-3, 1e-3):
                d = assign_inner_product(X, Q, decide_below=truth + offset, **kwargs)
                assert_bracket(d, truth, X, Q)
                if d.stop == STOP_DISCARD:
                    assert truth < truth + offset
                    assert offset > 0
                if d.stop == STOP_KEEP:
                    assert offset < 0


def test_warm_start_from_own_solution_needs_no_phase():
    rng = np.random.default_rng(41)
    P, Q, R = random_pair(60, rng, "gauss")
    X = rotated(P, R)
    exact = assign_inner_product(X, Q)
    again = assign_inner_product(X, Q, prices=exact.prices, permutation=exact.permutation)
    assert again.phases == 0
    assert np.array_equal(again.permutation, exact.permutation)
    assert again.stop == STOP_EXACT


def test_warm_start_from_unrelated_or_extreme_prices():
    rng = np.random.default_rng(43)
    n = 50
    P, Q, R = random_pair(n, rng, "tooth")
    X = rotated(P, R)
    truth = true_max(X, Q)
    for prices in (rng.normal(size=n), 1e6 * rng.normal(size=n), np.full(n, -3.0),
                   np.where(np.arange(n) % 2 == 0, 1e12, 0.0)):
        res = assign_inner_product(X, Q, prices=prices)
        assert_bracket(res, truth, X, Q)
        assert truth - res.value <= 1e-8
        res = assign_inner_product(X, Q, prices=prices, permutation=rng.permutation(n))
        assert_bracket(res, truth, X, Q)
        assert truth - res.value <= 1e-8


# ---------------------------------------------------------------------------
# the 32-bit kernels
# ---------------------------------------------------------------------------


def resolution_32(X, Y):
    """2 n quantum32 plus float64 rounding: the gap a complete 32-bit step-1 phase leaves."""
    n = X.shape[0]
    spread = 2 * np.linalg.norm(X, axis=1).max() * np.linalg.norm(Y, axis=1).max()
    return 2 * n * spread / LEVELS_32 + 1e-12 * n * spread


def small_clouds(rng, n, count=20):
    """Pairs of small clouds, every other one integer-valued (ties everywhere), none all zero."""
    for trial in range(count):
        if trial % 2:
            X, Y = rng.integers(-2, 3, size=(n, 3)).astype(float), rng.integers(-2, 3, size=(n, 3)).astype(float)
        else:
            X, Y = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        if np.abs(X).max() > 0 and np.abs(Y).max() > 0:
            yield X, Y


@pytest.mark.parametrize("n", [2, 3, 5, 6])
def test_32_bit_exact_solve_against_brute_force(n):
    """Real and integer-valued (tied) clouds: bracket and resolution of the 32-bit kernels."""
    for X, Y in small_clouds(np.random.default_rng(300 + n), n):
        truth = -brute_force_cost(-(X @ Y.T))
        res = assign_inner_product(X, Y, precision="int32")
        assert res.stop == STOP_EXACT
        assert_bracket(res, truth, X, Y)
        assert res.upper - res.value <= resolution_32(X, Y)


@pytest.mark.parametrize("kind", ["gauss", "tooth"])
@pytest.mark.parametrize("n", [40, 200])
def test_32_and_64_bit_kernels_agree_with_scipy(kind, n):
    rng = np.random.default_rng(310 + n)
    for _ in range(3):
        P, Q, R = random_pair(n, rng, kind)
        X = rotated(P, R)
        truth = true_max(X, Q)
        wide = assign_inner_product(X, Q, precision="int64")
        narrow = assign_inner_product(X, Q, precision="int32")
        for res in (wide, narrow):
            assert res.stop == STOP_EXACT
            assert_bracket(res, truth, X, Q)
        assert narrow.upper - narrow.value <= resolution_32(X, Q)
        assert truth - narrow.value <= resolution_32(X, Q)
        # warm starts and decisions in 32 bits
        parent = assign_inner_product(rotated(P, perturbed(R, 0.05, rng)), Q, precision="int32", target_gap=1e-3)
        warm = assign_inner_product(X, Q, prices=parent.prices, permutation=parent.permutation,
                                    precision="int32", target_gap=1e-4)
        assert_bracket(warm, truth, X, Q)
        assert warm.upper - warm.value <= 1e-4 or warm.stop == STOP_EXACT
        for offset in (-1e-3, 1e-3):
            res = assign_inner_product(X, Q, decide_below=truth + offset, precision="int32",
                                       prices=parent.prices, permutation=parent.permutation)
            assert_bracket(res, truth, X, Q)
            # an exact solve decides as well
            assert res.stop in ((STOP_DISCARD if offset > 0 else STOP_KEEP), STOP_EXACT)
            assert (res.upper < truth + offset) if offset > 0 else (res.value >= truth + offset)


def test_32_bit_kernels_on_degenerate_clouds():
    """Repeated points, a collinear cloud and a planar grid: ties everywhere."""
    rng = np.random.default_rng(320)
    line = np.outer(np.linspace(-1, 1, 30), [0.3, -0.5, 0.8])
    grid = np.array([[i, j, 0.0] for i in range(6) for j in range(6)]) - 2.5
    repeated = np.repeat(rng.normal(size=(6, 3)), 5, axis=0)
    for X, Y in ((line, line[::-1].copy()), (grid, grid @ perturbed(np.eye(3), 0.3, rng).T),
                 (repeated, repeated[rng.permutation(30)])):
        truth = true_max(X, Y)
        res = assign_inner_product(X, Y, precision="int32")
        assert_bracket(res, truth, X, Y)
        assert truth - res.value <= resolution_32(X, Y)


def test_automatic_precision_follows_the_target_gap():
    """A coarse target takes the 32-bit kernels (their integer prices), an exact solve the 64-bit ones."""
    rng = np.random.default_rng(330)
    P, Q, R = random_pair(60, rng, "tooth")
    X = rotated(P, R)
    spread = 2 * np.linalg.norm(X, axis=1).max() * np.linalg.norm(Q, axis=1).max()
    coarse = assign_inner_product(X, Q, target_gap=1e-3)
    forced = assign_inner_product(X, Q, target_gap=1e-3, precision="int32")
    assert np.array_equal(coarse.prices, forced.prices)
    exact = assign_inner_product(X, Q)
    assert np.array_equal(exact.prices, assign_inner_product(X, Q, precision="int64").prices)
    # prices are integer multiples of the quantum of the kernel that ran
    assert np.allclose(np.round(forced.prices / (spread / LEVELS_32)), forced.prices / (spread / LEVELS_32),
                       atol=1e-6)
    with pytest.raises(ValueError, match="precision"):
        assign_inner_product(X, Q, precision="float16")


def test_deterministic_inner_product():
    rng = np.random.default_rng(44)
    P, Q, R = random_pair(90, rng, "tooth")
    X = rotated(P, R)
    a = assign_inner_product(X, Q, target_gap=1e-4)
    b = assign_inner_product(X.copy(), Q.copy(), target_gap=1e-4)
    assert np.array_equal(a.permutation, b.permutation)
    assert (a.value, a.upper, a.phases, a.stop) == (b.value, b.upper, b.phases, b.stop)
    assert np.array_equal(a.prices, b.prices)


def test_inner_product_rejects_bad_input():
    X = np.zeros((4, 3))
    with pytest.raises(ValueError):
        assign_inner_product(X, np.zeros((5, 3)))
    with pytest.raises(ValueError):
        assign_inner_product(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError):
        assign_inner_product(X, X, permutation=[0, 0, 1, 2])
    with pytest.raises(ValueError):
        assign_inner_product(X, X, permutation=[0, 1, 2, 4])
    with pytest.raises(ValueError):
        assign_inner_product(X, X, prices=[0.0, 1.0])
    with pytest.raises(ValueError):
        assign_inner_product(X, X, target_gap=-1.0)
    with pytest.raises(ValueError):
        dual_upper_bound(X, X, np.zeros(3))


# ---------------------------------------------------------------------------
# dual_upper_bound
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["gauss", "tooth"])
def test_dual_upper_bound_is_never_violated(kind):
    rng = np.random.default_rng(51)
    n = 60
    for _ in range(5):
        P, Q, R = random_pair(n, rng, kind)
        X = rotated(P, R)
        truth = true_max(X, Q)
        for prices in (np.zeros(n), rng.normal(size=n), 1e-3 * rng.normal(size=n)):
            assert dual_upper_bound(X, Q, prices) >= truth
        for theta in (1e-3, 1e-2, 1e-1, 1.0):
            parent = assign_inner_product(rotated(P, perturbed(R, theta, rng)), Q)
            bound = dual_upper_bound(X, Q, parent.prices)
            assert bound >= truth
        # optimal prices give an (almost) tight bound; any shift gives the same bound
        exact = assign_inner_product(X, Q)
        bound = dual_upper_bound(X, Q, exact.prices)
        assert truth <= bound <= exact.upper + 1e-12
        shifted = dual_upper_bound(X, Q, exact.prices + 5.0)
        assert shifted >= truth
        assert shifted == pytest.approx(bound, abs=1e-9)  # rounding margin grows with |v|


def test_dual_upper_bound_matches_definition():
    rng = np.random.default_rng(52)
    X, Y, v = rng.normal(size=(30, 3)), rng.normal(size=(30, 3)), rng.normal(size=30)
    B = X @ Y.T
    direct = v.sum() + (B - v[None, :]).max(axis=1).sum()
    got = dual_upper_bound(X, Y, v)
    assert direct <= got <= direct + 1e-12 * (abs(direct) + np.abs(v).sum() + 30 * np.abs(B).max())


def test_child_discarded_by_parent_prices_is_really_worse():
    """The BnB use: a parent's prices bound a child's benefit without a solve."""
    rng = np.random.default_rng(53)
    n = 50
    P, Q, R = random_pair(n, rng, "tooth")
    parent = assign_inner_product(rotated(P, R), Q)
    for theta in (1e-3, 1e-2, 1e-1):
        child_X = rotated(P, perturbed(R, theta, rng))
        bound = dual_upper_bound(child_X, Q, parent.prices)
        assert true_max(child_X, Q) <= bound
        # the bound loosens with the perturbation but stays finite and useful
        assert bound - true_max(child_X, Q) <= 4 * theta


@pytest.mark.parametrize("kind", ["gauss", "tooth"])
def test_swept_and_single_precision_bounds_are_never_violated(kind):
    """dual_bounds_nb: both bounds, float64 and float32, never below the true maximum; the sweep helps."""
    rng = np.random.default_rng(54)
    improved = 0
    for trial in range(40):
        n = int(rng.integers(3, 80))
        P, Q, R = random_pair(n, rng, kind)
        X = rotated(P, R)
        truth = true_max(X, Q)
        theta = float(10.0 ** rng.uniform(-3, 0.3))
        parent = assign_inner_product(rotated(P, perturbed(R, theta, rng)), Q,
                                      target_gap=float(10.0 ** rng.uniform(-8, -2)))
        offset = float(rng.normal()) * 10.0 ** rng.uniform(-3, 2)  # bounds are shift-invariant
        for prices in (parent.prices + offset, rng.normal(size=n) * 1e-2, np.zeros(n)):
            for single in (False, True):
                first, second = dual_bounds_nb(X, Q, prices, -np.inf, single)
                assert first >= truth and second >= truth
                # (at a dual optimum the sweep changes nothing and only the rounding allowances differ)
                improved += second < first - 1e-9
                unswept = dual_bounds_nb(X, Q, prices, np.inf, single)
                assert unswept[0] == first and unswept[1] == np.inf
    assert improved > 40


def test_single_precision_bound_is_close_and_swept_prices_are_optimal_at_optimum():
    rng = np.random.default_rng(55)
    P, Q, R = random_pair(120, rng, "tooth")
    X = rotated(P, R)
    exact = assign_inner_product(X, Q)
    first, second = dual_bounds_nb(X, Q, exact.prices, -np.inf, False)
    first32, second32 = dual_bounds_nb(X, Q, exact.prices, -np.inf, True)
    spread = np.linalg.norm(X, axis=1).max() * np.linalg.norm(Q, axis=1).max()
    # the rounding allowance of float32 is about 8 n 2^-24 (sqrt 3 + 1) of the entry scale
    assert first <= first32 <= first + 120 * 8 * 2.0**-24 * 4 * spread
    assert exact.value <= second <= exact.upper + 1e-12


# ---------------------------------------------------------------------------
# jitted entry points, callable from numba code
# ---------------------------------------------------------------------------


@njit(cache=True)
def _inner_loop_caller(X, Y, thresholds):
    """A toy BnB loop: warm-starts each solve from the previous one's prices."""
    empty_p = np.zeros(0)
    empty_perm = np.zeros(0, dtype=np.int64)
    first = assign_inner_product_nb(X, Y, empty_p, empty_perm, 0.0, -np.inf, np.inf)
    stops = np.empty(thresholds.shape[0], dtype=np.int64)
    for k in range(thresholds.shape[0]):
        res = assign_inner_product_nb(X, Y, empty_p, empty_perm, 0.0, thresholds[k], thresholds[k])
        stops[k] = res.stop
    again = assign_inner_product_nb(X, Y, first.prices, first.permutation, 0.0, -np.inf, np.inf)
    bound = dual_upper_bound_nb(X, Y, first.prices)
    lin = linear_assignment_nb(-(X @ Y.T))
    return first.value, first.upper, stops, again.phases, bound, lin.cost, lin.permutation


def test_callable_from_numba():
    rng = np.random.default_rng(61)
    P, Q, R = random_pair(40, rng, "gauss")
    X = rotated(P, R)
    truth = true_max(X, Q)
    thresholds = np.array([truth - 0.01, truth + 0.01])
    value, upper, stops, phases, bound, cost, perm = _inner_loop_caller(X, Q, thresholds)
    assert value <= truth + 1e-13
    assert truth <= upper
    assert truth <= bound
    assert list(stops) == [STOP_KEEP, STOP_DISCARD]
    assert phases == 0
    assert -cost == pytest.approx(truth, abs=1e-8)
    assert_permutation(perm, 40)


# ---------------------------------------------------------------------------
# real molars
# ---------------------------------------------------------------------------


def _read_off_vertices(path):
    with open(path) as fh:
        fh.readline()
        nv = int(fh.readline().split()[0])
        return np.loadtxt(fh, max_rows=nv)[:, :3]


def test_real_teeth_bracket():
    meshes = DATA / "teeth15" / "meshes"
    if not meshes.is_dir():
        pytest.skip("shared molar data not present")
    rng = np.random.default_rng(71)
    files = sorted(meshes.glob("*.off"))[:3]
    clouds = [unit_cloud(_read_off_vertices(f)[rng.choice(5000, 120, replace=False)]) for f in files]
    for P, Q in [(clouds[0], clouds[1]), (clouds[1], clouds[2])]:
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        X = rotated(P, R)
        truth = true_max(X, Q)
        assert_bracket(assign_inner_product(X, Q), truth, X, Q)
        assert_bracket(assign_inner_product(X, Q, target_gap=1e-4), truth, X, Q)
        parent = assign_inner_product(rotated(P, perturbed(R, 0.02, rng)), Q)
        warm = assign_inner_product(X, Q, prices=parent.prices, permutation=parent.permutation)
        assert_bracket(warm, truth, X, Q)
        assert truth - warm.value <= 1e-8
        assert dual_upper_bound(X, Q, parent.prices) >= truth
        check_linear_assignment(-(X @ Q.T))
