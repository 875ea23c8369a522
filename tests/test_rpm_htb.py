"""RPM-HTB (morphoalign.registration.rpm_htb.rigid): bounds checked by sampling and against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from partial_oracles import all_matchings, brute_force_partial, centred, reports_its_energy
from registration_oracles import energy_rounding_bound
from scipy.spatial.transform import Rotation

from morphoalign.assignment.partial import scipy_partial_assignment
from morphoalign.errors import ParameterError
from morphoalign.registration.pair import align_pair
from morphoalign.registration.rpm_htb.rigid import RotationRangeGrid, align_rpm_htb, correspondence_ranges, htb_bounds, unit_scale


def expm(r):
    return Rotation.from_rotvec(r).as_matrix()


def F(X, Y, k, R, t):
    C = (((X @ R.T + t)[:, None, :] - Y[None, :, :]) ** 2).sum(-1)
    return scipy_partial_assignment(C, k)[1]


def small_problem(rng, nx=6, ny=5, k=4):
    X = rng.normal(size=(nx, 3)) * [1.4, 1.0, 0.6]
    Y = rng.normal(size=(ny, 3))
    Y[:k] = X[:k] @ expm(rng.normal(size=3)).T + 0.1 * rng.normal(size=(k, 3)) + rng.normal(size=3)
    X, Y = centred(X), centred(Y[rng.permutation(ny)])
    s = unit_scale(X, Y)
    return X / s, Y / s


def test_grid_ranges_are_certified():
    """Every entry of exp([r]) for r in a box lies in the grid range, boxes of every size and offset."""
    rng = np.random.default_rng(0)
    grid = RotationRangeGrid([-2.0, -1.0, -3.0], [1.0, 2.5, 0.5], points=25)
    for _ in range(300):
        width = rng.choice([1e-4, 0.05, 0.3, 1.5]) * rng.random(3)
        lo = rng.uniform([-2.0, -1.0, -3.0], [1.0, 2.5, 0.5] - width)
        hi = lo + width
        R_lo, R_hi = grid.ranges(lo, hi)
        assert np.all(R_lo <= R_hi)
        r = lo + rng.random((50, 3)) * (hi - lo)
        R = Rotation.from_rotvec(r).as_matrix()
        assert np.all(R >= R_lo - 1e-12) and np.all(R <= R_hi + 1e-12)


def test_grid_ranges_shrink_with_the_box():
    grid = RotationRangeGrid([-np.pi] * 3, [np.pi] * 3, points=40)
    centre = np.array([0.4, -0.2, 1.0])
    widths = [float(np.max(np.subtract(*grid.ranges(centre + h, centre - h)[::-1]))) for h in (0.5, 0.05, 0.005)]
    assert widths[0] > widths[1] > widths[2]
    assert widths[2] < 0.03


def test_uncertified_grid_minimum_misses_the_true_range():
    """Why the margin is needed: the paper's plain grid min/max is not a bound."""
    grid = RotationRangeGrid([-np.pi] * 3, [np.pi] * 3, points=12)
    lo, hi = np.array([0.1, 0.1, 0.1]), np.array([1.3, 1.3, 1.3])
    inside = [g for g in np.linspace(-np.pi, np.pi, 12) if 0.1 <= g <= 1.3]
    pts = np.array(np.meshgrid(inside, inside, inside)).reshape(3, -1).T
    plain = Rotation.from_rotvec(pts).as_matrix()
    dense = Rotation.from_rotvec(lo + np.random.default_rng(1).random((20000, 3)) * (hi - lo)).as_matrix()
    assert np.any(dense.min(axis=0) < plain.min(axis=0) - 1e-3)  # the plain grid range is violated
    R_lo, R_hi = grid.ranges(lo, hi)
    assert np.all(dense.min(axis=0) >= R_lo) and np.all(dense.max(axis=0) <= R_hi)


def test_correspondence_ranges_match_enumeration():
    rng = np.random.default_rng(2)
    X, Y = small_problem(rng)
    for k in (1, 3, 5):
        ranges = correspondence_ranges(X, Y, k)
        M = all_matchings(len(X), len(Y), k)
        Z = -2 * np.einsum("mib,mia->mab", X[M[:, 0]], Y[M[:, 1]])
        U = -2 * Y[M[:, 1]].sum(axis=1)
        V = 2 * X[M[:, 0]].sum(axis=1)
        for values, lo, hi in ((Z, ranges.z_lower, ranges.z_upper), (U, ranges.u_lower, ranges.u_upper),
                               (V, ranges.v_lower, ranges.v_upper)):
            assert np.all(values.min(axis=0) >= lo) and np.all(values.max(axis=0) <= hi)
            assert np.allclose(values.min(axis=0), lo, atol=1e-9) and np.allclose(values.max(axis=0), hi, atol=1e-9)


@pytest.mark.parametrize("determinant", [1, -1])
def test_lower_bound_is_below_the_energy_everywhere_in_the_box(determinant):
    rng = np.random.default_rng(3 + determinant)
    grid = RotationRangeGrid([-np.pi] * 3, [np.pi] * 3, points=30)
    for _ in range(4):
        X, Y = small_problem(rng)
        k = int(rng.integers(2, 6))
        Xs = determinant * X
        ranges = correspondence_ranges(Xs, Y, k)
        for _ in range(15):
            h_r = rng.choice([0.01, 0.2, 1.0]) * rng.random(3)
            h_t = rng.choice([0.01, 0.2, 1.0]) * rng.random(3)
            c_r = rng.uniform(-2.0, 2.0, 3)
            c_t = rng.normal(size=3) * 0.5
            b = htb_bounds(Xs, Y, k, ranges, grid, c_r - h_r, c_r + h_r, c_t - h_t, c_t + h_t, determinant)
            # (upper is the energy of a motion that may lie outside the box: no order with lower)
            for _ in range(8):
                r = c_r + rng.uniform(-1, 1, 3) * h_r
                t = c_t + rng.uniform(-1, 1, 3) * h_t
                assert b.lower <= F(Xs, Y, k, expm(r), t) + 1e-12
            # the upper bound is the energy of its own motion and matching
            rows = b.row_to_col >= 0
            diff = X[rows] @ b.rotation.T + b.translation - Y[b.row_to_col[rows]]
            assert np.linalg.det(b.rotation) == pytest.approx(determinant)
            direct = float(np.sum(diff * diff))
            assert abs(b.upper - direct) <= energy_rounding_bound(direct, X[rows], Y[b.row_to_col[rows]])


def test_lower_bound_is_exact_on_a_point_box_and_below_the_optimum_around_it():
    rng = np.random.default_rng(5)
    grid = RotationRangeGrid([-np.pi] * 3, [np.pi] * 3, points=30)
    X, Y = small_problem(rng)
    k = 4
    opt = brute_force_partial(X, Y, k, reflection=False)
    ranges = correspondence_ranges(X, Y, k)
    r_star = Rotation.from_matrix(opt.rotation).as_rotvec()
    point = htb_bounds(X, Y, k, ranges, grid, r_star, r_star, opt.translation, opt.translation)
    assert point.lower == pytest.approx(opt.energy, abs=1e-9)
    assert point.upper == pytest.approx(opt.energy, abs=1e-12)
    lowers = []
    for half in (1.0, 0.1, 0.01, 0.001):
        b = htb_bounds(X, Y, k, ranges, grid, r_star - half, r_star + half,
                       opt.translation - half, opt.translation + half)
        assert b.lower <= opt.energy + 1e-12
        lowers.append(b.lower)
    # converging (Appendix A), though slowly: linearly in the box size
    assert lowers == sorted(lowers)
    assert opt.energy - lowers[-1] < 0.1 * (opt.energy - lowers[1])


def test_a_time_limit_before_the_first_box_gives_the_seed_uncertified():
    rng = np.random.default_rng(11)
    X, Y = small_problem(rng, nx=7, ny=6, k=4)
    result = align_pair(X, Y, matches=4, method="rpm-htb", time_limit=1e-9)
    assert result.stop_reason == "time limit" and not result.certified
    assert result.lower_bound == 0.0 and result.matches == 4
    assert result.energy >= brute_force_partial(X, Y, 4, reflection=False).energy - 1e-12
    assert reports_its_energy(result, X, Y)


def test_nonsensical_depth_is_refused_naming_the_parameter():
    rng = np.random.default_rng(12)
    X, Y = small_problem(rng)
    for value in (-1, 2.5, float("nan")):
        with pytest.raises(ParameterError) as info:
            align_pair(X, Y, matches=4, method="rpm-htb", max_depth=value)
        assert info.value.parameter == "max_depth"


def test_ranges_that_may_miss_every_optimum_bound_nothing():
    """The default ranges hold every optimum (module docstring); ranges away from it leave only E >= 0.

    Over small ranges far from the optimum the search closes its gap there, at an energy far above the
    optimum: that is no certificate for the problem.
    """
    rng = np.random.default_rng(13)
    X, Y = small_problem(rng, nx=6, ny=5, k=4)
    optimum = brute_force_partial(X, Y, 4, reflection=False).energy
    away = align_rpm_htb(X, Y, matches=4, grid_points=20, max_depth=8,
                         rotation_box=(np.full(3, -0.01), np.full(3, 0.01)),
                         translation_box=(np.full(3, 1.49), np.full(3, 1.51)))
    assert away.energy > 100 * optimum
    assert away.lower_bound == 0.0 and not away.certified
    full = align_rpm_htb(X, Y, matches=4, grid_points=20, max_depth=6)
    assert 0.0 <= full.lower_bound <= optimum + 1e-12 <= full.energy + 2e-12
