"""Cube evaluations (morphoalign.registration.bijective.evaluate) against exact assignments (scipy), and end to end."""

import numpy as np
import pytest
from registration_oracles import brute_force_minimum, normalised, random_rotation
from scipy.optimize import linear_sum_assignment

from morphoalign.assignment import DISCARDED, SCREENED, SOLVED
from morphoalign.assignment.square import dual_bounds_nb, subsample_prices_nb
from morphoalign.registration.bijective import evaluate, qbnb
from morphoalign.registration.bijective.evaluate import (
    evaluate_cubes,
    max_inner_assignment,
    screen_in_single,
    subsample_size,
    sum_sq_of,
)
from morphoalign.registration.bijective.qbnb import rotations_from_exponential
from morphoalign.registration.geometry import matched_energy
from morphoalign.registration.pair import align_pair
from morphoalign.sampling import farthest_point_sampling


def exact_energy(P, Q, R):
    X = P @ R.T
    rows, cols = linear_sum_assignment(-(X @ Q.T))
    return sum_sq_of(P, Q) - 2.0 * float(np.sum(X[rows] * Q[cols]))


def molar_like(rng, n):
    """A flat, bumpy cloud (three distinct principal spreads), normalised."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return normalised(d * (1.0 + 0.1 * rng.normal(size=(n, 1))) * [1.6, 1.1, 0.5])


def assert_certified_against_brute_force(rng, reflection, trials=3):
    """align_pair on 7-point clouds: certified, bracketing the brute-force minimum over 7! permutations,
    with the reported energy that of the reported map and permutation in float64."""
    for _ in range(trials):
        P = normalised(rng.normal(size=(7, 3)) * [2.0, 1.0, 0.5])
        Q = normalised(P[rng.permutation(7)] @ random_rotation(rng).T + 0.1 * rng.normal(size=(7, 3)))
        exact = brute_force_minimum(P, Q, reflection=reflection)
        result = align_pair(P, Q, reflection=reflection, rtol=1e-4)
        assert result.certified
        assert result.lower_bound <= exact + 1e-12
        assert exact - 1e-12 <= result.energy <= exact + 1e-4 * exact + 1e-7
        direct = matched_energy(P, Q, result.rotation[None], result.permutation[None])[0]
        assert abs(result.energy - direct) <= 1e-12 * max(1.0, direct)


@pytest.fixture
def small_subsamples(monkeypatch):
    """Coarse evaluations on small clouds (the defaults start at 100 points)."""
    monkeypatch.setattr(evaluate, "SUBSAMPLE_MIN", 8)
    monkeypatch.setattr(evaluate, "SUBSAMPLE_MAX_FRACTION", 0.6)


def test_subsample_size_rule():
    assert subsample_size(1000, 0.2, 2.0) == evaluate.SUBSAMPLE_MIN   # the minimum
    assert subsample_size(1000, 0.1, 2.0) == 88                       # 4.4 sum_sq / delta
    assert subsample_size(1000, 0.018, 2.0) == 0                      # 489 points: too many for n = 1000
    assert subsample_size(2000, 0.018, 2.0) == 489
    assert subsample_size(100, 1.0, 2.0) == 0                         # the minimum is most of the cloud
    assert subsample_size(1000, 0.0, 2.0) == 0


def test_subsample_prices_give_certified_bounds():
    rng = np.random.default_rng(60)
    for n, m in ((40, 10), (120, 30), (120, 120)):
        P, Q = molar_like(rng, n), molar_like(rng, n)
        rows, cols = farthest_point_sampling(P, m), farthest_point_sampling(Q, m)
        for _ in range(4):
            X = np.ascontiguousarray(P @ random_rotation(rng).T)
            B = X @ Q.T
            r, c = linear_sum_assignment(-B)
            truth = float(B[r, c].sum())
            v, _ = subsample_prices_nb(X, Q, rows, cols, 0.0)
            bound = dual_bounds_nb(X, Q, v, np.inf, False)[0]
            assert bound >= truth
            if m == n:
                # the full problem's own prices: the bound is tight
                assert bound - truth <= 1e-7
            else:
                assert bound - truth <= 0.5  # loose but useful (about 1.1 / m of sum_sq on molars)


def test_coarse_evaluations_bracket_the_exact_value(small_subsamples):
    """Coarse cubes: lower <= F(c); discarded only when F(c) - delta > incumbent; no permutation."""
    rng = np.random.default_rng(61)
    n = 60
    P, Q = molar_like(rng, n), molar_like(rng, n)
    sum_sq = sum_sq_of(P, Q)
    assert subsample_size(n, 0.3, sum_sq) > 0
    seen = set()
    for trial in range(4):
        centres = rng.uniform(-2, 2, size=(24, 3))
        R = rotations_from_exponential(centres)
        signs = rng.choice([1.0, -1.0], size=24)
        incumbent = 0.15 + 0.2 * rng.uniform()
        result = evaluate_cubes(P, Q, R, signs, np.full(24, -1), np.zeros((0, n)), np.zeros((0, n), dtype=np.int64),
                                delta=0.3, incumbent=incumbent, target_gap=1e-3, subsample=True)
        for i in range(24):
            exact = exact_energy(signs[i] * P, Q, R[i])
            assert result.lower[i] <= exact + 1e-12
            assert np.isinf(result.value[i])
            assert np.all(result.permutations[i] == -1)
            if result.status[i] == DISCARDED:
                assert exact - 0.3 > incumbent
            seen.add(int(result.status[i]))
        # children of coarse parents: screened by the extended prices, solved cold
        children = centres[:4, None, :] + rng.uniform(-0.2, 0.2, size=(4, 6, 3))
        RC = rotations_from_exponential(children.reshape(-1, 3))
        child_signs = np.repeat(signs[:4], 6)
        parent_of = np.repeat(np.arange(4), 6)
        kids = evaluate_cubes(P, Q, RC, child_signs, parent_of, result.prices[:4], result.permutations[:4],
                              delta=0.01, incumbent=incumbent, target_gap=1e-4, subsample=True)
        for i in range(len(RC)):
            exact = exact_energy(child_signs[i] * P, Q, RC[i])
            assert kids.lower[i] <= exact + 1e-12
            assert np.isinf(kids.value[i]) or kids.value[i] >= exact - 1e-12
            if kids.status[i] in (SCREENED, DISCARDED):
                assert exact - 0.01 > incumbent
            if kids.status[i] == SOLVED:
                assert sorted(kids.permutations[i]) == list(range(n))
    assert {DISCARDED, SOLVED} <= seen


@pytest.mark.parametrize("reflection", [True, False])
def test_search_with_coarse_evaluations_against_brute_force(small_subsamples, monkeypatch, reflection):
    """The certificate survives coarse evaluations at every coarse depth (brute force over 7! permutations)."""
    monkeypatch.setattr(evaluate, "SUBSAMPLE_MIN", 3)
    monkeypatch.setattr(evaluate, "SUBSAMPLE_MAX_FRACTION", 0.9)
    coarse = []

    def counting(*args, **kwargs):
        result = evaluate_cubes(*args, **kwargs, subsample=True)
        coarse.append(int(np.sum(result.permutations[:, 0] < 0)))
        return result

    monkeypatch.setattr(qbnb, "evaluate_cubes", counting)
    assert_certified_against_brute_force(np.random.default_rng(62), reflection)
    assert sum(coarse) > 20  # the coarse depths really were evaluated coarsely


def test_interleaved_workers_give_the_same_evaluations():
    rng = np.random.default_rng(63)
    n = 50
    P, Q = molar_like(rng, n), molar_like(rng, n)
    parent = max_inner_assignment(P @ rotations_from_exponential(np.array([[0.3, -0.2, 0.1]]))[0].T, Q)
    centres = np.array([0.3, -0.2, 0.1]) + rng.uniform(-0.3, 0.3, size=(37, 3))
    R = rotations_from_exponential(centres)
    args = (P, Q, R, np.ones(37), np.zeros(37, dtype=np.int64), parent.prices[None], parent.permutation[None])
    kwargs = dict(delta=0.02, incumbent=0.2, target_gap=1e-4)
    one = evaluate_cubes(*args, **kwargs, workers=1)
    for workers in (2, 3):
        many = evaluate_cubes(*args, **kwargs, workers=workers)
        for field in ("status", "lower", "value", "prices", "permutations", "phases"):
            assert np.array_equal(getattr(one, field), getattr(many, field)), field


def test_single_precision_screening_is_chosen_by_the_cube_bound():
    rng = np.random.default_rng(64)
    P, Q = molar_like(rng, 200), molar_like(rng, 200)
    prices = np.zeros((1, 200))
    assert screen_in_single(P, Q, prices, 0.1)
    assert not screen_in_single(P, Q, prices, 1e-7)
    assert not screen_in_single(P, Q, np.zeros((0, 200)), 0.1)


def test_reduced_precision_never_discards_a_cube_that_beats_the_incumbent(monkeypatch):
    """float32 screening and 32-bit auctions at the edge of the discard test: an incumbent just above
    F(c) - delta forbids the discard, one well below it allows it; every decision is checked against scipy."""
    monkeypatch.setattr(evaluate, "screen_in_single", lambda *args: True)
    rng = np.random.default_rng(66)
    n = 80
    P, Q = molar_like(rng, n), molar_like(rng, n)
    centre = rng.uniform(-1, 1, size=3)
    parent = max_inner_assignment(P @ rotations_from_exponential(centre[None])[0].T, Q)
    R = rotations_from_exponential(centre + rng.uniform(-0.05, 0.05, size=(12, 3)))
    exact = np.array([exact_energy(P, Q, r) for r in R])
    delta = 1e-3
    discarded = 0
    for i in range(len(R)):
        # warm from the parent, or from the cube's own optimal prices (a screen as tight as it gets)
        own = max_inner_assignment(P @ R[i].T, Q)
        warm = parent if i % 2 else own
        args = (P, Q, R[i:i + 1], np.ones(1), np.zeros(1, dtype=np.int64), warm.prices[None],
                warm.permutation[None])
        for precision in ("int32", "auto"):
            for margin in (1e-12, 1e-9, 1e-6):
                # F(c) - delta < incumbent: a discard would drop a cube that may hold a better point
                kept = evaluate_cubes(*args, delta=delta, incumbent=exact[i] - delta + margin, target_gap=1e-3,
                                      precision=precision)
                assert kept.status[0] == SOLVED
                assert kept.lower[0] <= exact[i] + 1e-12 and kept.value[0] >= exact[i] - 1e-12
            far = evaluate_cubes(*args, delta=delta, incumbent=exact[i] - delta - 0.05, target_gap=1e-3,
                                 precision=precision)
            assert far.lower[0] <= exact[i] + 1e-12
            discarded += far.status[0] != SOLVED
    assert discarded >= 12  # the far incumbents are decided without a full solve


@pytest.mark.parametrize("reflection", [True, False])
def test_search_in_reduced_precision_against_brute_force(monkeypatch, reflection):
    """Every solve on the 32-bit kernels and every screen in float32: the certificate still holds against
    brute force over 7! permutations, and the reported energy is that of the reported map in float64."""
    monkeypatch.setattr(evaluate, "screen_in_single", lambda *args: True)
    screened = []

    def reduced(*args, **kwargs):
        result = evaluate_cubes(*args, **kwargs, precision="int32")
        screened.append(int(np.sum(result.status == SCREENED)))
        return result

    monkeypatch.setattr(qbnb, "evaluate_cubes", reduced)
    assert_certified_against_brute_force(np.random.default_rng(67), reflection)
    assert sum(screened) > 50


def test_each_cube_is_decided_by_its_own_bound():
    """With one Delta_i per cube, a cube is discarded exactly when F(c) - Delta_i > incumbent is certain:
    the same cubes, at the same incumbent, are kept under a large Delta_i and discarded under a small one,
    and every row agrees with a scalar run at that cube's Delta_i."""
    rng = np.random.default_rng(67)
    n = 40
    P, Q = molar_like(rng, n), molar_like(rng, n)
    R = rotations_from_exponential(rng.uniform(-2.0, 2.0, size=(16, 3)))
    exact = np.array([exact_energy(P, Q, r) for r in R])
    incumbent = float(np.min(exact))
    # cubes well above the incumbent: discarded under a small bound, kept under one past their excess
    excess = exact - incumbent
    deltas = np.where(np.arange(16) % 2 == 0, 0.25 * excess, excess + 0.1)
    args = (P, Q, R, np.ones(16), np.full(16, -1), np.zeros((0, n)), np.zeros((0, n), dtype=np.int64))
    mixed = evaluate_cubes(*args, delta=deltas, incumbent=incumbent, target_gap=1e-4 * excess.max(), subsample=False)
    far = excess > 1e-3
    assert np.count_nonzero(far) >= 10
    assert np.all(mixed.status[(np.arange(16) % 2 == 0) & far] == DISCARDED)
    assert np.all(mixed.status[np.arange(16) % 2 == 1] == SOLVED)
    for i in range(16):
        alone = evaluate_cubes(*[a[i:i + 1] if k in (2, 3, 4) else a for k, a in enumerate(args)],
                               delta=float(deltas[i]), incumbent=incumbent, target_gap=1e-4 * excess.max(),
                               subsample=False)
        assert alone.status[0] == mixed.status[i]
        assert alone.lower[0] == mixed.lower[i]
        assert mixed.lower[i] <= exact[i] + 1e-12
