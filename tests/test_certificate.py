"""What a certificate claims is what it proves: tolerances, precision near zero, extreme inputs, budgets."""

import itertools

import numpy as np
import pytest
from registration_oracles import brute_force_minimum, energy_rounding_bound, normalised, random_rotation

from morphoalign.registration.bijective.qbnb import SearchOptions, qbnb_search
from morphoalign.registration.pair import align_pair, invariant_lower_bound

GRID = np.array(list(itertools.product([-1.0, 0.0, 1.0], repeat=3)))


def _planted_copy(rng, X, noise=0.0):
    R = random_rotation(rng)
    perm = rng.permutation(len(X))
    return (X @ R.T)[perm] + noise * rng.normal(size=X.shape), R, perm


def test_zero_optimum_is_certified_only_for_the_tolerance_asked():
    rng = np.random.default_rng(80)
    Q, _, _ = _planted_copy(rng, GRID)
    # The search alone (no local seed) first lands in a near-optimal basin.
    loose = qbnb_search(GRID, Q)
    strict = qbnb_search(GRID, Q, rtol=0.0, atol=1e-20)
    for search in (loose, strict):
        assert search.lower_bound >= 0.0
        assert search.tolerance == max(search.tolerance, 0.0)
        if search.certified:
            assert search.energy - search.lower_bound <= search.tolerance
    # The default tolerance is the kernel's resolution, stated in the result...
    assert loose.tolerance == pytest.approx(1e-8 * 2 * np.sum(GRID**2))
    # ... and a certificate at 1e-20 means an energy at 1e-20: the exact copy is found.
    assert strict.certified and strict.energy <= 1e-20
    via_pair = align_pair(GRID, Q, rtol=0.0, atol=1e-20)
    assert via_pair.certified and via_pair.energy <= 1e-20 and via_pair.tolerance == 1e-20


def test_near_zero_optimum_is_not_certified_beyond_the_resolution():
    rng = np.random.default_rng(81)
    X = rng.normal(size=(30, 3))
    U, _, _ = np.linalg.svd(X - X.mean(0), full_matrices=False)
    whitened = U * np.sqrt(30.0)
    Q, R, perm = _planted_copy(rng, whitened, noise=1e-6)
    planted = float(np.sum((whitened @ R.T - Q[np.argsort(perm)]) ** 2))
    for kwargs in (dict(), dict(atol=0.0), dict(rtol=0.0, atol=1e-14)):
        result = align_pair(whitened, Q, **kwargs)
        assert result.lower_bound <= planted
        # Never worse than the planted solution by more than the tolerance claimed.
        assert result.energy <= planted + (result.tolerance if result.certified else result.gap)
        if result.certified:
            assert result.gap <= result.tolerance
        else:
            assert result.stop_reason == "resolution" and result.gap > result.tolerance
        # Near the optimum the refinement finds its basin: not hundreds of times the optimum.
        assert result.energy <= 2.0 * planted


def test_energy_is_computed_from_the_returned_solution():
    rng = np.random.default_rng(82)
    P = normalised(rng.normal(size=(25, 3)) * [3, 2, 1])
    Q, _, _ = _planted_copy(rng, P, noise=1e-9)
    result = align_pair(P, Q)
    direct = float(np.sum((result.apply(P) - Q[result.permutation]) ** 2))
    # E ~ 1e-16 here, far below ||P||^2 = 1: only a bound in eps sqrt(E) ||P|| holds across CPUs.
    assert abs(result.energy - direct) <= energy_rounding_bound(direct, P, Q[result.permutation])
    assert 0.0 <= result.lower_bound <= result.energy


def test_invariant_bound_has_a_rounding_margin():
    rng = np.random.default_rng(83)
    P = normalised(rng.normal(size=(40, 3)))
    for _ in range(5):
        Q = P @ random_rotation(rng).T
        bound = invariant_lower_bound(P, Q)
        exact = float(np.sum((P @ (Q.T @ P @ np.linalg.inv(P.T @ P)).T - Q) ** 2))
        assert bound <= exact and bound == 0.0


@pytest.mark.parametrize("scale", [1e-160, 1e-150, 1e-100, 1.0, 1e100, 1e150])
def test_extreme_but_finite_scales_give_the_scaled_result(scale):
    rng = np.random.default_rng(84)
    P = normalised(rng.normal(size=(12, 3)))
    Q, _, _ = _planted_copy(rng, P, noise=0.05)
    unit = align_pair(P, Q)
    scaled = align_pair(P * scale, Q * scale, time_limit=30.0)
    assert scaled.certified
    np.testing.assert_array_equal(scaled.permutation, unit.permutation)
    np.testing.assert_allclose(scaled.rotation, unit.rotation, atol=1e-12)
    # The scaled inputs round differently (relative eps per coordinate, within the bound's slack);
    # near 1e-160 the energy ~ 1e-320 is subnormal, each product rounding by half its spacing.
    spacing = float(np.finfo(np.float64).smallest_subnormal)
    bound = scale * scale * energy_rounding_bound(unit.energy, P, Q[unit.permutation]) + 2.0 * spacing * (1.0 + unit.energy)
    assert abs(scaled.energy - unit.energy * scale * scale) <= bound


def test_energies_beyond_float64_are_refused():
    P = np.random.default_rng(85).normal(size=(10, 3)) * 1e160
    with pytest.raises(ValueError, match="beyond float64"):
        align_pair(P, P[::-1])


def test_time_limit_bounds_the_whole_call():
    rng = np.random.default_rng(86)
    P, Q = rng.normal(size=(600, 3)), rng.normal(size=(600, 3))
    result = align_pair(P, Q, time_limit=0.05)
    # The local seed alone takes far longer than this on 600 points; one
    # assignment may overrun the deadline, never the whole seed.
    assert result.seconds < 2.0
    assert not result.certified and result.stop_reason == "time limit"
    assert result.lower_bound <= result.energy


def test_a_default_cap_on_live_cubes_ends_an_exploding_search():
    rng = np.random.default_rng(87)
    Q, _, _ = _planted_copy(rng, GRID, noise=0.01)
    result = align_pair(GRID, Q, bound="lipschitz", rtol=1e-6, max_boxes=20000)
    assert not result.certified and result.stop_reason == "box limit"
    assert 0.0 <= result.lower_bound <= result.energy


OPTION_VARIANTS = {
    "defaults": SearchOptions(),
    "no-screen": SearchOptions(screen=False),
    "cold": SearchOptions(warm_start=False),
    "no-early-decisions": SearchOptions(early_decisions=False),
    "stop-when-kept": SearchOptions(stop_when_kept=True),
    "exact-kept": SearchOptions(gap_fraction=0.0),
    "coarse-kept": SearchOptions(gap_fraction=0.5),
    "polish": SearchOptions(polish_iterations=5),
    "no-parking": SearchOptions(park_settled=False),
    "isotropic": SearchOptions(anisotropic=False),
    "nothing": SearchOptions(screen=False, warm_start=False, early_decisions=False, park_settled=False),
}


def _small_cases():
    rng = np.random.default_rng(88)
    cases = [(normalised(rng.normal(size=(n, 3))), normalised(rng.normal(size=(n, 3)))) for n in (5, 6)]
    P = normalised(rng.normal(size=(7, 3)))
    cases.append((P, normalised(_planted_copy(rng, -P, noise=0.05)[0])))
    hexagon = normalised(np.array([[np.cos(a), np.sin(a), 0.1 * (-1) ** k]
                                   for k, a in enumerate(np.linspace(0, 2 * np.pi, 6, endpoint=False))]))
    cases.append((hexagon, normalised(_planted_copy(rng, hexagon, noise=0.02)[0])))
    # Two-dimensional clouds: one angle per component of O(2).
    cases.append((normalised(rng.normal(size=(6, 2))), normalised(rng.normal(size=(6, 2)))))
    return cases


@pytest.mark.parametrize("name", list(OPTION_VARIANTS))
def test_every_search_option_keeps_the_certificate(name):
    options = OPTION_VARIANTS[name]
    for P, Q in _small_cases():
        for reflection in (True, False):
            exact = brute_force_minimum(P, Q, reflection=reflection)
            search = qbnb_search(P, Q, rtol=1e-6, reflection=reflection, options=options)
            assert search.certified, name
            assert search.lower_bound <= exact + 1e-12, name
            assert exact - 1e-12 <= search.energy <= exact + search.tolerance + 1e-7, name
