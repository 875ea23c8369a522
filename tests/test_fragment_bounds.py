"""Sampling tests: the closest-point quasi-lower bounds of fragment_bounds are never violated."""

import numpy as np
import pytest
from registration_oracles import random_rotation
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from morphoalign.registration.bijective.bounds import make_turning_bound, psi2
from morphoalign.registration.bijective.qbnb import rotations_from_exponential
from morphoalign.registration.fragment.bounds import (
    anisotropic_rotation_delta,
    outlier_norm_sum,
    rotation_constant,
    rotation_delta,
    translation_box,
    translation_delta,
)
from morphoalign.registration.procrustes import procrustes_rotation


def _problem(rng, n=30, m=120, trimmed=0):
    """A centred fragment, a model, and a frozen correspondence (inliers S, matches pi) at its optimum."""
    P = rng.normal(size=(n, 3)) * [0.9, 0.5, 0.3]
    P -= P.mean(axis=0)
    Q = rng.normal(size=(m, 3)) * [1.0, 0.7, 0.4] + rng.normal(size=3)
    k = n - trimmed
    S = np.sort(rng.permutation(n)[:k])
    pi = rng.integers(0, m, k)
    determinant = rng.choice([1, -1])
    A, B = P[S], Q[pi]
    R = procrustes_rotation(A - A.mean(0), B - B.mean(0), determinant)
    t = B.mean(0) - R @ A.mean(0)
    return P, Q, S, pi, R, t, k


def _frozen(P, Q, S, pi, R, t):
    d = P[S] @ R.T + t - Q[pi]
    return float(np.sum(d * d))


def _closest(P, Q, R, t, k):
    d, _ = cKDTree(Q).query(P @ R.T + t)
    return float(np.sum(np.sort(d * d)[:k]))


def _angle_axis(rng, theta):
    w = rng.normal(size=3)
    return Rotation.from_rotvec(theta * w / np.linalg.norm(w)).as_matrix()


@pytest.mark.parametrize("trimmed", [0, 7])
def test_expansion_is_exact(trimmed):
    """E(R* S, t* + u) - E* = 2 (1 - cos) B_w + k |u|^2 + 2 <R* (S - I) sum_S p, u> at a frozen optimum."""
    rng = np.random.default_rng(0)
    for _ in range(40):
        P, Q, S, pi, R, t, k = _problem(rng, trimmed=trimmed)
        E0 = _frozen(P, Q, S, pi, R, t)
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        theta = rng.uniform(0, np.pi)
        Srot = Rotation.from_rotvec(theta * w).as_matrix()
        u = rng.normal(size=3) * rng.choice([0.01, 0.3])
        e = P[S] @ R.T + t - Q[pi]
        proj = P[S] - np.outer(P[S] @ w, w)
        B_w = np.sum(proj * proj) - np.sum((proj @ R.T) * e)
        cross = 2.0 * (R @ (Srot - np.eye(3)) @ P[S].sum(0)) @ u
        lhs = _frozen(P, Q, S, pi, R @ Srot, t + u) - E0
        assert lhs == pytest.approx(2 * (1 - np.cos(theta)) * B_w + k * u @ u + cross, abs=1e-9)
        if trimmed == 0:
            assert abs(cross) < 1e-12  # centred full fragment: the cross term vanishes


@pytest.mark.parametrize("trimmed", [0, 7])
def test_rotation_bound_by_sampling(trimmed):
    """F(R* S, t*) <= E* + Delta_R(h) whenever the angle of S is at most theta(h) (delta_2 = 0)."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(60):
        P, Q, S, pi, R, t, k = _problem(rng, trimmed=trimmed)
        E0 = _frozen(P, Q, S, pi, R, t)
        A = rotation_constant(P)
        for h in (0.01, 0.1, 0.4, 1.0, np.pi):
            delta = rotation_delta(h, A, E0)
            for _ in range(10):
                theta = rng.uniform(0, min(np.sqrt(3) * h, np.pi))
                Srot = _angle_axis(rng, theta)
                rise = _frozen(P, Q, S, pi, R @ Srot, t) - E0
                assert rise <= delta * (1 + 1e-12) + 1e-12
                assert _closest(P, Q, R @ Srot, t, k) - E0 <= delta * (1 + 1e-12) + 1e-12
                worst = max(worst, rise / delta)
    assert worst > 0.1


@pytest.mark.parametrize("trimmed", [0, 7])
def test_anisotropic_rotation_bound_by_sampling(trimmed):
    """F(R_c, t*) <= E* + Delta_R(c, h) for every cube (c, h) holding r* (the optimum's exponential coordinates),
    both components, from the root's children down; tighter than Delta_R(h) on most cubes."""
    rng = np.random.default_rng(11)
    worst, tighter, count = 0.0, 0, 0
    for _ in range(60):
        P, Q, S, pi, R, t, k = _problem(rng, trimmed=trimmed)
        P = P * rng.choice([[1.0, 1.0, 1.0], [1.0, 1.0, 0.05]])  # flat fragments too (a cut's surface)
        P -= P.mean(0)
        A_S, B_S = P[S], Q[pi]
        determinant = int(np.sign(np.linalg.det(R)))
        R = procrustes_rotation(A_S - A_S.mean(0), B_S - B_S.mean(0), determinant)
        t = B_S.mean(0) - R @ A_S.mean(0)
        E0 = _frozen(P, Q, S, pi, R, t)
        turning = make_turning_bound(P)
        r_star = Rotation.from_matrix(determinant * R).as_rotvec()
        for h in (np.pi / 2, np.pi / 8, np.pi / 32, 1e-3):
            for _ in range(5):
                c = r_star + rng.uniform(-h, h, 3)
                R_c = determinant * rotations_from_exponential(c[None])[0]
                delta = float(anisotropic_rotation_delta(turning, c[None], R_c[None], h, E0)[0])
                rise = _frozen(P, Q, S, pi, R_c, t) - E0
                assert rise <= delta * (1 + 1e-12) + 1e-12
                worst = max(worst, rise / delta)
                tighter += delta < rotation_delta(h, rotation_constant(P), E0)
                count += 1
    assert worst > 0.1
    assert tighter > count / 2


def test_rotation_bound_is_attained():
    """A planar fragment fitted exactly, turned about its normal: the rise equals Delta_R(h)."""
    rng = np.random.default_rng(7)
    P = np.c_[rng.normal(size=(25, 2)) * [1.0, 0.6], np.zeros(25)]
    P -= P.mean(0)
    R, t = random_rotation(rng), rng.normal(size=3)
    Q = P @ R.T + t
    S, pi = np.arange(25), np.arange(25)
    for h in (0.01, 0.2, 1.0):
        theta = min(np.sqrt(3) * h, np.pi)
        rise = _frozen(P, Q, S, pi, R @ Rotation.from_rotvec([0, 0, theta]).as_matrix(), t)
        assert rise == pytest.approx(rotation_delta(h, rotation_constant(P), 0.0), rel=1e-9)


@pytest.mark.parametrize("trimmed", [0, 7])
def test_translation_bound_by_sampling(trimmed):
    """F(R* S, t* + u) <= E* + Delta_R(h) + k rho^2 + cross for |u| <= rho (the inner bound)."""
    rng = np.random.default_rng(2)
    for _ in range(60):
        P, Q, S, pi, R, t, k = _problem(rng, trimmed=trimmed)
        E0 = _frozen(P, Q, S, pi, R, t)
        A, C = rotation_constant(P), outlier_norm_sum(P, k)
        for h in (0.0, 0.05, 0.5):
            for rho in (0.01, 0.2, 1.0):
                bound = rotation_delta(h, A, E0) + translation_delta(rho, k, h, C)
                for _ in range(5):
                    Srot = _angle_axis(rng, rng.uniform(0, min(np.sqrt(3) * h, np.pi)))
                    u = rng.normal(size=3)
                    u *= rho * rng.uniform(0, 1) / np.linalg.norm(u)
                    assert _frozen(P, Q, S, pi, R @ Srot, t + u) - E0 <= bound * (1 + 1e-12) + 1e-12


def test_cross_term_is_needed_with_trimming():
    """With trimming the cross term is non-zero and, along its direction, adds to the rise."""
    rng = np.random.default_rng(3)
    largest = 0.0
    for _ in range(50):
        P, Q, S, pi, R, t, k = _problem(rng, n=12, trimmed=6)
        E0 = _frozen(P, Q, S, pi, R, t)
        Srot = _angle_axis(rng, 0.5)
        direction = R @ (Srot - np.eye(3)) @ P[S].sum(0)
        u = 0.3 * direction / np.linalg.norm(direction)
        without_cross = _frozen(P, Q, S, pi, R @ Srot, t) - E0 + k * u @ u
        largest = max(largest, _frozen(P, Q, S, pi, R @ Srot, t + u) - E0 - without_cross)
        assert largest <= translation_delta(0.3, 0, 0.5 / np.sqrt(3), outlier_norm_sum(P, k)) + 1e-12
    assert largest > 0.05


def test_rotation_delta_is_below_the_papers():
    rng = np.random.default_rng(4)
    P = rng.normal(size=(40, 3))
    P -= P.mean(0)
    A, sigma = rotation_constant(P), np.linalg.norm(P)
    for h in (1e-3, 0.1, 0.5, 1.5):
        for f in (0.0, 1.0, 30.0):
            paper = 2 * psi2(np.sqrt(3) * h) * (sigma**2 + sigma * np.sqrt(f))
            assert rotation_delta(h, A, f) <= paper


def test_lipschitz_and_joint_bounds_by_sampling():
    """sum max(d_i(c) - rho - gamma_i, 0)^2 <= F anywhere in (rotation cube) x (translation box)."""
    rng = np.random.default_rng(5)
    for _ in range(30):
        P, Q, S, pi, R, t, k = _problem(rng, trimmed=rng.integers(0, 8))
        tree = cKDTree(Q)
        h, half = rng.choice([0.02, 0.2]), rng.uniform(0.01, 0.5, 3)
        rho = np.linalg.norm(half)
        gamma = 2 * np.sin(min(np.sqrt(3) * h, np.pi) / 2) * np.linalg.norm(P, axis=1)
        d, _ = tree.query(P @ R.T + t)
        bound = np.sum(np.sort(np.maximum(d - rho - gamma, 0.0) ** 2)[:k])
        for _ in range(20):
            R2 = R @ _angle_axis(rng, rng.uniform(0, min(np.sqrt(3) * h, np.pi)))
            t2 = t + rng.uniform(-1, 1, 3) * half
            assert _closest(P, Q, R2, t2, k) >= bound - 1e-12


@pytest.mark.parametrize("trimmed", [0, 5])
def test_translation_box_contains_optimal_translations(trimmed):
    """t* = mean(q) - R* mean(p over the inliers) lies in the box for any inliers and matches."""
    rng = np.random.default_rng(6)
    for _ in range(200):
        n = 20
        P = rng.normal(size=(n, 3)) * rng.uniform(0.2, 2.0, 3)
        P -= P.mean(0)
        Q = rng.normal(size=(50, 3)) + rng.normal(size=3)
        k = n - trimmed
        centre, half = translation_box(Q, P, k)
        S = rng.permutation(n)[:k]
        R = random_rotation(rng) * rng.choice([1, -1])
        t = Q[rng.integers(0, 50, k)].mean(0) - R @ P[S].mean(0)
        assert np.all(np.abs(t - centre) <= half + 1e-12)
