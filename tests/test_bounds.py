"""Sampling tests: no bound of morphoalign.registration.bijective.bounds is ever violated."""

from dataclasses import replace

import numpy as np
import pytest
from registration_oracles import (
    EPS,
    brute_force_optimum,
    normalised,
    random_rotation,
    symmetric_configurations,
)
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from morphoalign.registration.bijective.bounds import (
    SQRT3,
    cube_angle,
    make_anisotropic_bound,
    make_bound,
    pair_norm_bound,
    psi2,
    singular_value_bound,
    sorted_norm_bound,
    tight_remainder,
)
from morphoalign.registration.bijective.qbnb import rotations_from_exponential
from morphoalign.registration.procrustes import alignment_energy, procrustes_rotation


def F(P, Q, R):
    """min over permutations of E(R, pi), by scipy's Hungarian solver (independent oracle)."""
    rows, cols = linear_sum_assignment(-(P @ R.T) @ Q.T)
    return alignment_energy(P, Q, R, cols)


def expm(r):
    return Rotation.from_rotvec(r).as_matrix()


def angle(R):
    return np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))


def _clouds(rng, n):
    return normalised(rng.normal(size=(n, 3)) * [1.5, 1.0, 0.6]), normalised(rng.normal(size=(n, 3)))


def test_angle_lemma_by_sampling():
    rng = np.random.default_rng(0)
    for _ in range(1000):
        r1 = rng.uniform(-np.pi, np.pi, 3)
        r2 = r1 + rng.normal(size=3) * rng.choice([0.01, 0.3, 2.0])
        assert angle(expm(r1).T @ expm(r2)) <= np.linalg.norm(r1 - r2) + 1e-12


@pytest.mark.parametrize("determinant", [1, -1])
def test_tight_remainder_identity(determinant):
    """E(R* S) - E(R*) = 2 (1 - cos theta) B_w exactly when R* is optimal for the correspondence."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        P, Q = _clouds(rng, 20)
        Qp = Q[rng.permutation(20)]
        R = procrustes_rotation(P, Qp, determinant)
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        theta = rng.uniform(0, np.pi)
        S = expm(theta * w)
        lhs = alignment_energy(P, Qp, R @ S) - alignment_energy(P, Qp, R)
        rhs = 2.0 * (1.0 - np.cos(theta)) * tight_remainder(P, Qp, R, w)
        assert lhs == pytest.approx(rhs, abs=1e-12)


def test_identity_fails_away_from_the_optimum():
    """The first-order term vanishes only at the optimum: the identity is not a tautology."""
    rng = np.random.default_rng(2)
    P, Q = _clouds(rng, 20)
    R = random_rotation(rng)
    w = np.array([0.0, 0.0, 1.0])
    lhs = alignment_energy(P, Q, R @ expm(0.3 * w)) - alignment_energy(P, Q, R)
    assert abs(lhs - 2.0 * (1.0 - np.cos(0.3)) * tight_remainder(P, Q, R, w)) > 1e-6


def test_pair_norm_bound_dominates_remainders():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = rng.integers(4, 40)
        P, Q = _clouds(rng, n)
        B = pair_norm_bound(P, Q)
        assert B <= np.linalg.norm(P) * np.linalg.norm(Q) + 1e-12
        assert B == min(sorted_norm_bound(P, Q), singular_value_bound(P, Q))
        Qp = Q[rng.permutation(n)]
        assert np.sum(np.linalg.norm(P, axis=1) * np.linalg.norm(Qp, axis=1)) <= sorted_norm_bound(P, Q) + 1e-12
        for R in (random_rotation(rng), procrustes_rotation(P, Qp, 1), procrustes_rotation(P, Qp, -1)):
            assert tight_remainder(P, Qp, R, rng.normal(size=3)) <= B + 1e-12


@pytest.mark.parametrize("name", ["tight", "paper"])
def test_quasi_bound_at_correspondence_optima_by_sampling(name):
    """E(R S, pi) - E(R, pi) <= Delta for R optimal for pi, S within the cube angle."""
    rng = np.random.default_rng(4)
    worst = 0.0
    for _ in range(200):
        n = rng.integers(5, 60)
        P, Q = _clouds(rng, n)
        Qp = Q[rng.permutation(n)]
        bound = make_bound(name, P, Q)
        R = procrustes_rotation(P, Qp, rng.choice([1, -1]))
        h = rng.choice([0.01, 0.1, 0.5, 1.0, np.pi])
        # A rotation of angle up to the cube's reach, biased to the far end.
        theta = min(SQRT3 * h, np.pi) * rng.uniform(0.7, 1.0)
        w = rng.normal(size=3)
        S = expm(theta * w / np.linalg.norm(w))
        excess = alignment_energy(P, Qp, R @ S) - alignment_energy(P, Qp, R)
        assert excess <= bound.delta(h) + 1e-12
        worst = max(worst, excess / bound.delta(h))
    assert worst > 0.05  # the samples come close enough to the bound to test it


@pytest.mark.parametrize("name", ["tight", "paper", "lipschitz"])
def test_cube_containing_global_minimiser_is_never_cut(name):
    """F(c) - Delta(h) <= F* for every cube (c, h) holding the global minimiser r*."""
    rng = np.random.default_rng(5)
    for _ in range(25):
        P, Q = _clouds(rng, 6)
        f_star, perm, determinant = brute_force_optimum(P, Q)
        R_star = procrustes_rotation(P, Q[perm], determinant)
        assert F(P, Q, R_star) == pytest.approx(f_star, abs=1e-12)
        Ps = determinant * P  # the copy of P in whose rotation group R* lies
        r_star = Rotation.from_matrix(determinant * R_star).as_rotvec()
        bound = make_bound(name, Ps, Q)
        for h in (0.02, 0.2, 0.6, 1.5):
            for _ in range(10):
                c = r_star + rng.uniform(-h, h, 3)
                assert F(Ps, Q, expm(c)) - bound.delta(h) <= f_star + 1e-12


def test_lipschitz_is_a_true_lower_bound_on_the_whole_cube():
    rng = np.random.default_rng(6)
    bound_hits = 0.0
    for _ in range(150):
        n = rng.integers(5, 40)
        P, Q = _clouds(rng, n)
        bound = make_bound("lipschitz", P, Q)
        h = rng.choice([0.01, 0.1, 0.5, 1.0])
        c = rng.uniform(-np.pi, np.pi, 3)
        fc = F(P, Q, expm(c))
        for _ in range(5):
            x = c + rng.uniform(-h, h, 3)
            drop = fc - F(P, Q, expm(x))
            assert drop <= bound.delta(h) + 1e-12
            bound_hits = max(bound_hits, drop / bound.delta(h))
    assert bound_hits > 0.05


def test_tight_is_the_smallest():
    rng = np.random.default_rng(7)
    P, Q = _clouds(rng, 30)
    tight, paper, lipschitz = (make_bound(n, P, Q) for n in ("tight", "paper", "lipschitz"))
    h = np.geomspace(1e-6, np.pi, 200)
    assert np.all(tight.delta(h) <= paper.delta(h))
    assert np.all(tight.delta(h) <= lipschitz.delta(h))
    assert tight.delta(h)[0] > 0 and not tight.is_true_lower_bound and lipschitz.is_true_lower_bound


def test_closed_forms():
    assert psi2(1.0) == pytest.approx(np.e - 2.0)
    assert psi2(1e-8) == pytest.approx(0.5e-16, rel=1e-6)
    assert cube_angle(10.0) == pytest.approx(np.pi)
    rng = np.random.default_rng(8)
    P, Q = _clouds(rng, 10)
    paper = make_bound("paper", P, Q)
    assert paper.delta(0.1) == pytest.approx(2 * np.linalg.norm(P) * np.linalg.norm(Q) * psi2(SQRT3 * 0.1))
    with pytest.raises(ValueError, match="unknown bound"):
        make_bound("loose", P, Q)


@pytest.mark.parametrize("theta", [0.01, 0.05, 0.2])
def test_tight_and_paper_bounds_are_attained_and_not_exceeded(theta):
    """A planar cloud matched to itself, turned about its normal: ``F(theta) = 2 (1 - cos theta)``.

    For a cloud in the plane normal to ``w`` matched to itself, ``F* = 0`` at
    ``R = I``, and after a turn by a small ``theta`` about ``w`` the identity
    stays the optimal correspondence, so ``F = sum_i ||R p_i - p_i||^2 =
    2 (1 - cos theta) sum_i ||p_i||^2`` and every ``B`` of the tight bound
    equals 1. The tight bound is then attained exactly, so any smaller
    bound would be violated here; the paper's bound is within
    ``psi_2(theta) / (1 - cos theta)`` of it.
    """
    rng = np.random.default_rng(40)
    P = normalised(np.c_[rng.normal(size=(8, 2)) * [1.4, 0.7], np.zeros(8)])
    turned = expm([0.0, 0.0, theta])
    excess = F(P, P, turned)  # F* = F(I) = 0
    assert excess == pytest.approx(2.0 * (1.0 - np.cos(theta)), rel=1e-9)
    half_edge = theta / SQRT3  # a cube whose corner is exactly theta away
    tight = make_bound("tight", P, P).delta(half_edge)
    paper = make_bound("paper", P, P).delta(half_edge)
    assert excess <= tight * (1 + 1e-9)
    assert excess >= tight * (1 - 1e-9)
    assert excess <= paper
    assert excess >= paper * (1.0 - np.cos(theta)) / psi2(theta) * (1 - 1e-9)


def _audit_clouds(rng):
    """Cloud pairs of the audit families: anisotropic and isotropic gaussians, a grid, symmetric and flat
    configurations, a collinear cloud, repeated points, extreme scales."""
    grid = np.stack(np.meshgrid(*[np.arange(3.0)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    line = np.c_[np.linspace(-1, 1, 9), np.zeros(9), np.zeros(9)]
    families = {
        "gaussian": _clouds(rng, 40),
        "grid": (normalised(grid), normalised(grid + rng.normal(scale=0.05, size=grid.shape))),
        "flat": (normalised(rng.normal(size=(30, 3)) * [2.0, 1.0, 0.0]), normalised(rng.normal(size=(30, 3)))),
        "collinear": (normalised(line), normalised(rng.normal(size=(9, 3)))),
        "repeated": (normalised(np.repeat(rng.normal(size=(5, 3)), 4, axis=0)), normalised(rng.normal(size=(20, 3)))),
        "tiny": tuple(1e-4 * X for X in _clouds(rng, 25)),
        "huge": tuple(1e4 * X for X in _clouds(rng, 25)),
    }
    for name, X in symmetric_configurations().items():
        families[name] = (X, X[rng.permutation(len(X))] @ random_rotation(rng).T)
    return families


def _cube_of(rng, r_star, h):
    """A cube of half-edge h that holds r_star, its centre uniform (corners included)."""
    offset = rng.uniform(-h, h, 3)
    offset[rng.random(3) < 0.3] = h * rng.choice([-1.0, 1.0])  # push to faces and corners
    return r_star + offset


def test_anisotropic_quasi_bound_at_correspondence_optima_by_sampling():
    """E(R_c, pi) - E(R*, pi) <= Delta(c, h) for R* optimal for pi (over its component) in the cube (c, h):
    every audit family, both components, every depth from the root's children down."""
    rng = np.random.default_rng(40)
    worst, tighter, count = 0.0, 0, 0
    for name, (P, Q) in _audit_clouds(rng).items():
        n = len(P)
        anisotropic = make_anisotropic_bound(P, Q)
        tight = make_bound("tight", P, Q)
        scale = float(np.sum(P * P) + np.sum(Q * Q))
        for _ in range(60):
            Qp = Q[rng.permutation(n)]
            determinant = rng.choice([1, -1])
            R_star = procrustes_rotation(P, Qp, determinant)
            r_star = Rotation.from_matrix(determinant * R_star).as_rotvec()
            h = rng.choice([np.pi / 2, np.pi / 4, np.pi / 8, np.pi / 16, np.pi / 64, 1e-3])
            c = _cube_of(rng, r_star, h)
            R_c = determinant * rotations_from_exponential(c[None])[0]
            delta = float(anisotropic.deltas(c[None], R_c[None], h)[0])
            excess = alignment_energy(P, Qp, R_c) - alignment_energy(P, Qp, R_star)
            # both energies are sums of n terms of size ||p||^2 + ||q||^2
            assert excess <= delta + 8 * n * EPS * scale, (name, h)
            worst = max(worst, excess / delta)
            tighter += delta < tight.delta(h)
            count += 1
    assert worst > 0.3  # the samples come close enough to the bound to test it
    assert tighter > count / 2  # and the bound is tighter than the isotropic one on most cubes


@pytest.mark.parametrize("subdivisions", [1, 2])
def test_anisotropic_bound_holds_over_the_whole_cube_by_sampling(subdivisions):
    """4 nu^T H nu (the quantity bounded) at points throughout cubes, corners included, never exceeds the
    cube's Delta(c, h); on the coarsest grid the supremum lies above the grid's own maximum in some cubes,
    so the remainder term is what keeps the bound."""
    rng = np.random.default_rng(41)
    P, Q = _clouds(rng, 50)
    bound = make_anisotropic_bound(P, Q, subdivisions=subdivisions)
    grid_only = replace(bound, largest=0.0)  # no remainder: 4 times the grid's maximum
    above_grid = 0
    for h in (np.pi, np.pi / 2, np.pi / 8, np.pi / 32):
        centres = rng.uniform(-np.pi, np.pi, size=(100, 3))
        sign = rng.choice([1.0, -1.0], size=100)
        R_c = sign[:, None, None] * rotations_from_exponential(centres)
        deltas = bound.deltas(centres, R_c, h)
        grid_maxima = grid_only.deltas(centres, R_c, h)
        for c, R, delta, grid_max in zip(centres, R_c, deltas, grid_maxima):
            H = bound.source + R.T @ bound.target @ R
            points = c + rng.uniform(-h, h, size=(1000, 3))
            points[:8] = c + h * np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
            # vector part of the quaternion of exp(-[x]) exp([c]), sign-free in the quadratic form
            nu = (Rotation.from_rotvec(points).inv() * Rotation.from_rotvec(c)).as_quat()[:, :3]
            sampled = np.max(4.0 * np.einsum("ij,jk,ik->i", nu, H, nu))
            assert sampled <= delta * (1 + 1e-9)
            above_grid += sampled > grid_max * (1 + 1e-9)
    if subdivisions == 1:
        assert above_grid > 0  # the grid alone would not bound the supremum


def test_anisotropic_bound_semiconvexity_constant_by_sampling():
    """The lemma behind the grid: D^2 psi[u, u] >= -mu, mu = Lambda sin(theta(h)/2) / 2, in any cube
    (second differences of psi along random unit directions, at random points of random cubes)."""
    rng = np.random.default_rng(42)
    P, Q = _clouds(rng, 30)
    bound = make_anisotropic_bound(P, Q)
    step = 1e-4
    lowest = np.inf
    for h in (np.pi / 2, np.pi / 4, np.pi / 8, np.pi / 16):
        mu = 0.5 * bound.largest * np.sin(0.5 * min(SQRT3 * h, np.pi))
        for _ in range(300):
            c = rng.uniform(-np.pi, np.pi, 3)
            R = rotations_from_exponential(c[None])[0]
            H = bound.source + R.T @ bound.target @ R
            x = c + rng.uniform(-h, h, 3)
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)

            def psi(y):
                nu = (Rotation.from_rotvec(y).inv() * Rotation.from_rotvec(c)).as_quat()[:3]
                return nu @ H @ nu

            second = (psi(x + step * u) - 2.0 * psi(x) + psi(x - step * u)) / step**2
            # second differences err by O(step^2) and by rounding, 4 eps psi / step^2
            assert second >= -mu - 1e-6 - 4 * EPS * bound.largest / step**2
            lowest = min(lowest, second / mu)
    assert lowest < -0.02  # psi is not convex: the constant is needed


def test_quaternion_curvature_lemma():
    """phi^2 + 2 phi'^2 <= 1 for phi = sin(rho)/rho, on which |D^2 q[u, u]| <= 1/4 rests."""
    rho = np.linspace(1e-6, 60.0, 600001)
    phi = np.sin(rho) / rho
    dphi = (rho * np.cos(rho) - np.sin(rho)) / rho**2
    assert np.max(phi**2 + 2.0 * dphi**2) <= 1.0


def test_anisotropic_cube_containing_global_minimiser_is_never_cut():
    """F(c) - Delta(c, h) <= F* for every cube holding the brute-force global minimiser r*."""
    rng = np.random.default_rng(43)
    for _ in range(25):
        P, Q = _clouds(rng, 6)
        f_star, perm, determinant = brute_force_optimum(P, Q)
        R_star = procrustes_rotation(P, Q[perm], determinant)
        r_star = Rotation.from_matrix(determinant * R_star).as_rotvec()
        bound = make_anisotropic_bound(P, Q)
        for h in (0.02, 0.2, 0.6, 1.5):
            for _ in range(10):
                c = _cube_of(rng, r_star, h)
                R_c = determinant * expm(c)
                delta = bound.deltas(c[None], R_c[None], h)[0]
                assert F(P, Q, R_c) - delta <= f_star + 1e-12
