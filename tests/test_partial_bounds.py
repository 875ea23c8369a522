"""Sampling tests of the partial-overlap quasi-lower bounds (morphoalign.registration.partial.search)."""

from __future__ import annotations

import numpy as np
import pytest
from partial_oracles import F, G, all_matchings, brute_force_partial, centred, expm, shared_part_problem
from registration_oracles import energy_rounding_bound
from scipy.spatial.transform import Rotation

from morphoalign.registration.partial.bounds import largest_squares, make_partial_bound, subset_mean_bound, translation_box
from morphoalign.registration.partial.fit import fit_matched, partial_energy
from morphoalign.registration.procrustes import procrustes_rotation

tiny_problem = shared_part_problem


def test_fit_matched_is_optimal_for_its_matching():
    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(9, 3)), rng.normal(size=(7, 3))
    row_to_col = np.array([3, -1, 0, 6, -1, 1, -1, 2, -1])
    for determinant in (1, -1):
        fit = fit_matched(X, Y, row_to_col, determinant)
        assert np.linalg.det(fit.rotation) == pytest.approx(determinant)
        direct = partial_energy(X, Y, fit.rotation, fit.translation, row_to_col)
        rows = row_to_col >= 0
        assert abs(fit.energy - direct) <= energy_rounding_bound(direct, X[rows], Y[row_to_col[rows]])
        for _ in range(200):
            R = fit.rotation @ expm(0.3 * rng.normal(size=3))
            t = fit.translation + 0.3 * rng.normal(size=3)
            assert partial_energy(X, Y, R, t, row_to_col) >= fit.energy - 1e-12
    # the rotation agrees with scipy's Kabsch on the centred pairs
    rows = np.flatnonzero(row_to_col >= 0)
    a, b = X[rows] - X[rows].mean(0), Y[row_to_col[rows]] - Y[row_to_col[rows]].mean(0)
    kabsch, _ = Rotation.align_vectors(b, a)
    assert np.allclose(kabsch.as_matrix(), fit_matched(X, Y, row_to_col, 1).rotation, atol=1e-9)


def test_subset_mean_bound_by_sampling():
    rng = np.random.default_rng(1)
    for _ in range(30):
        n = int(rng.integers(3, 40))
        X = centred(rng.normal(size=(n, 3)) * [2.0, 1.0, 0.3])
        for k in range(1, n + 1):
            m = subset_mean_bound(X, k)
            # the worst subset along the leading axis, and random ones
            u = np.linalg.svd(X)[2][0]
            order = np.argsort(X @ u)
            worst = max(np.linalg.norm(X[order[:k]].mean(0)), np.linalg.norm(X[order[n - k:]].mean(0)))
            assert worst <= m + 1e-12
            for _ in range(5):
                assert np.linalg.norm(X[rng.choice(n, k, replace=False)].mean(0)) <= m + 1e-12
        assert subset_mean_bound(X, n) == pytest.approx(0.0, abs=1e-12)


def test_matching_constant_bounds_every_matched_remainder():
    """B >= tr(Pi_w M_0) for every matching, rotation and axis (Horn + interlacing)."""
    rng = np.random.default_rng(2)
    for _ in range(200):
        nx, ny = rng.integers(4, 30, size=2)
        X, Y = centred(rng.normal(size=(nx, 3))), centred(rng.normal(size=(ny, 3)) * [1, 2, 0.5])
        k = int(rng.integers(2, min(nx, ny) + 1))
        B = make_partial_bound(X, Y, k).constant
        xs = X[rng.choice(nx, k, replace=False)]
        ys = Y[rng.choice(ny, k, replace=False)]
        xs, ys = xs - xs.mean(0), ys - ys.mean(0)
        R = expm(rng.normal(size=3) * 2)
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        remainder = float(np.sum(((xs - np.outer(xs @ w, w)) @ R.T) * ys))
        assert remainder <= B + 1e-12


@pytest.mark.parametrize("reflection", [False, True])
def test_decomposition_identity_at_the_optimum(reflection):
    """E(R* S, t*+tau, M*) - E* = 2 (1 - cos th) B_w + k ||R* (S - I) xbar + tau||^2 exactly."""
    rng = np.random.default_rng(3)
    for _ in range(10):
        X, Y = tiny_problem(rng, 6, 5, 4)
        opt = brute_force_partial(X, Y, 4, reflection=reflection)
        rows = np.flatnonzero(opt.row_to_col >= 0)
        xbar = X[rows].mean(0)
        xs, ys = X[rows] - xbar, Y[opt.row_to_col[rows]] - Y[opt.row_to_col[rows]].mean(0)
        for _ in range(10):
            w = rng.normal(size=3)
            w /= np.linalg.norm(w)
            theta = rng.uniform(0, np.pi)
            S, tau = expm(theta * w), 0.5 * rng.normal(size=3)
            lhs = partial_energy(X, Y, opt.rotation @ S, opt.translation + tau, opt.row_to_col) - opt.energy
            B_w = float(np.sum(((xs - np.outer(xs @ w, w)) @ opt.rotation.T) * ys))
            shift = opt.rotation @ (S - np.eye(3)) @ xbar + tau
            assert lhs == pytest.approx(2 * (1 - np.cos(theta)) * B_w + 4 * shift @ shift, abs=1e-10)


def test_translation_box_holds_every_optimal_translation():
    rng = np.random.default_rng(4)
    for _ in range(20):
        nx, ny, k = 6, int(rng.integers(4, 7)), int(rng.integers(1, 5))
        X, Y = tiny_problem(rng, nx, ny, k)
        low, high = translation_box(X, Y, k)
        opt = brute_force_partial(X, Y, k)
        assert np.all(low - 1e-12 <= opt.translation) and np.all(opt.translation <= high + 1e-12)
        # and the optimal translation of any matching under any rotation
        for _ in range(20):
            rows = rng.choice(nx, k, replace=False)
            cols = rng.choice(ny, k, replace=False)
            t = Y[cols].mean(0) - expm(rng.normal(size=3) * 2) @ X[rows].mean(0)
            assert np.all(low - 1e-12 <= t) and np.all(t <= high + 1e-12)


def sample_box_centres(rng, r_star, t_star, count):
    """Centres of boxes that contain (r*, t*), with their rotation and translation half-diagonals."""
    h_r = rng.choice([1e-3, 0.05, 0.3, 1.0, 2.5], size=(count, 1)) * rng.random((count, 3))
    h_t = rng.choice([1e-3, 0.05, 0.3, 1.0], size=(count, 1)) * rng.random((count, 3))
    centre_r = r_star + rng.uniform(-1, 1, (count, 3)) * h_r
    centre_t = t_star + rng.uniform(-1, 1, (count, 3)) * h_t
    return centre_r, centre_t, np.linalg.norm(h_r, axis=1), np.linalg.norm(h_t, axis=1)


@pytest.mark.parametrize("reflection", [False, True])
def test_joint_quasi_lower_bound_never_exceeds_the_minimum(reflection):
    rng = np.random.default_rng(5 + reflection)
    for _ in range(6):
        nx, ny, k = 6, 5, int(rng.integers(2, 6))
        X, Y = tiny_problem(rng, nx, ny, k)
        opt = brute_force_partial(X, Y, k, reflection=reflection)
        sign = opt.determinant
        Xs = sign * X  # the reflected component is the search on -X
        bound = make_partial_bound(Xs, Y, k)
        r_star = Rotation.from_matrix(sign * opt.rotation).as_rotvec()
        for cr, ct, rho, delta in zip(*sample_box_centres(rng, r_star, opt.translation, 60)):
            assert F(Xs, Y, k, expm(cr), ct) - bound.joint(rho, delta) <= opt.energy + 1e-10


def test_nested_bounds_never_exceed_their_minima():
    rng = np.random.default_rng(7)
    for _ in range(6):
        X, Y = tiny_problem(rng, 6, 6, 4)
        k = 4
        opt = brute_force_partial(X, Y, k, reflection=False)
        bound = make_partial_bound(X, Y, k)
        r_star = Rotation.from_matrix(opt.rotation).as_rotvec()
        matchings = all_matchings(6, 6, k)
        for cr, _, rho, _ in zip(*sample_box_centres(rng, r_star, opt.translation, 20)):
            R = expm(cr)
            g, best_t = G(X, Y, matchings, R)
            assert g - bound.rotation(rho) <= opt.energy + 1e-10
            # inner: boxes of translations holding the minimiser of F(R, .)
            for _ in range(5):
                h = rng.choice([1e-3, 0.1, 1.0]) * rng.random(3)
                centre = best_t + rng.uniform(-1, 1, 3) * h
                assert F(X, Y, k, R, centre) - bound.translation(np.linalg.norm(h)) <= g + 1e-10


def test_joint_bound_is_quadratic_and_reduces_to_the_bijective_one():
    X, Y = centred(np.random.default_rng(8).normal(size=(10, 3))), centred(np.random.default_rng(9).normal(size=(10, 3)))
    b = make_partial_bound(X, Y, 10)
    assert b.mean_bound == pytest.approx(0.0, abs=1e-12)
    # 4 sin^2(theta/2) B + n delta^2 when all points are matched
    assert b.joint(0.2, 0.1) == pytest.approx(4 * np.sin(0.1) ** 2 * b.constant + 10 * 0.01)
    partial = make_partial_bound(X, Y, 6)
    assert partial.joint(1e-4, 1e-4) / partial.joint(2e-4, 2e-4) == pytest.approx(0.25, rel=1e-3)


def test_few_matches_tighten_the_constant_and_still_bound_the_worst_matching():
    """B <= sqrt(S_k(X) S_k(Y)) with S_k the k largest squared norms, and B >= B_w for the matchings that reach S_k."""
    rng = np.random.default_rng(11)
    for _ in range(100):
        nx, ny = rng.integers(6, 30, size=2)
        X, Y = centred(rng.normal(size=(nx, 3)) * [2, 1, 0.5]), centred(rng.normal(size=(ny, 3)))
        k = int(rng.integers(2, min(nx, ny) + 1))
        bound = make_partial_bound(X, Y, k)
        sk_x = np.sort(np.sum(X * X, axis=1))[::-1][:k].sum()
        sk_y = np.sort(np.sum(Y * Y, axis=1))[::-1][:k].sum()
        assert largest_squares(X, k) == pytest.approx(sk_x)
        assert bound.constant <= np.sqrt(sk_x * sk_y) + 1e-12
        # the k farthest points of each cloud, matched in every order tried: the worst case of S_k
        far_x, far_y = np.argsort(-np.sum(X * X, 1))[:k], np.argsort(-np.sum(Y * Y, 1))[:k]
        for _ in range(5):
            xs, ys = X[far_x], Y[rng.permutation(far_y)]
            xs, ys = xs - xs.mean(0), ys - ys.mean(0)
            R = procrustes_rotation(xs, ys)
            for w in np.eye(3):
                remainder = float(np.sum(((xs - np.outer(xs @ w, w)) @ R.T) * ys))
                assert remainder <= bound.constant + 1e-12
    # points on a sphere: four matches of forty cannot use the whole cloud's scatter
    X = rng.normal(size=(40, 3))
    X = centred(X / np.linalg.norm(X, axis=1, keepdims=True))
    assert make_partial_bound(X, X, 4).constant < 0.25 * make_partial_bound(X, X, 40).constant
