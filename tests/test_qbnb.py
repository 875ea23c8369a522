"""qBnB against brute force (all n! permutations with closed-form Procrustes), for every bound."""

import numpy as np
import pytest
from registration_oracles import (
    brute_force_minimum,
    energy_rounding_bound,
    normalised,
    random_rotation,
    symmetric_configurations,
)

from morphoalign.registration.bijective.qbnb import qbnb_search, rotations_from_exponential
from morphoalign.registration.pair import align_pair
from morphoalign.registration.procrustes import alignment_energy

#: Tolerances per bound; Lipschitz BnB needs ~eps^(-3/2) evaluations, so a loose absolute gap.
OPTIONS = {
    "tight": dict(rtol=1e-4, atol=0.0),
    "paper": dict(rtol=1e-4, atol=0.0),
    "lipschitz": dict(rtol=0.0, atol=0.02),
}
#: Certified precision of the assignment kernel (energy units, unit-size clouds).
SLACK = 1e-7


def _check(P, Q, bound, *, reflection=True, loose=1.0):
    exact = brute_force_minimum(P, Q, reflection=reflection)
    options = dict(OPTIONS[bound])
    options["atol"] *= loose
    result = align_pair(P, Q, bound=bound, reflection=reflection, **options)
    tol = max(options["atol"], options["rtol"] * result.energy)
    assert result.certified
    assert result.lower_bound <= exact + 1e-12
    assert exact - 1e-12 <= result.energy <= exact + tol + SLACK
    assert result.gap <= tol + SLACK
    # The reported pair really has the reported energy.
    direct = alignment_energy(P, Q, result.rotation, result.permutation)
    assert abs(result.energy - direct) <= energy_rounding_bound(direct, P, Q[result.permutation])
    if not reflection:
        assert np.linalg.det(result.rotation) > 0
    return result


def _random_cases():
    rng = np.random.default_rng(20)
    cases = []
    for n in (4, 5, 6, 7):
        cases.append((f"random{n}", normalised(rng.normal(size=(n, 3))), normalised(rng.normal(size=(n, 3)))))
    for n, sign in ((5, 1), (6, -1), (7, 1), (7, -1)):
        P = normalised(rng.normal(size=(n, 3)))
        Q = sign * P @ random_rotation(rng).T
        Q = normalised(Q[rng.permutation(n)] + 0.05 * rng.normal(size=(n, 3)))
        cases.append((f"{'reflected' if sign < 0 else 'rotated'}{n}", P, Q))
    for name, X in symmetric_configurations().items():
        Y = X @ random_rotation(rng).T
        Y = normalised(Y[rng.permutation(len(X))] + 0.03 * rng.normal(size=X.shape))
        cases.append((name, X, Y))
    # Different symmetric shapes of the same size: many near-ties.
    shapes = symmetric_configurations()
    cases.append(("hexagon_octahedron", shapes["hexagon"], shapes["octahedron"]))
    cases.append(("prism_octahedron", shapes["prism"], shapes["octahedron"] @ random_rotation(rng).T))
    return cases


CASES = _random_cases()


@pytest.mark.parametrize("bound", list(OPTIONS))
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_against_brute_force(case, bound):
    name, P, Q = case
    # Two different symmetric shapes have large energies with many near-optimal
    # rotations: the Lipschitz bound gets a looser absolute gap there.
    _check(P, Q, bound, loose=5.0 if "_" in name else 1.0)


@pytest.mark.parametrize("reflection", [True, False])
def test_subsample_seed_against_brute_force(monkeypatch, reflection):
    """The search seeded on subsamples (the path large clouds take) still certifies the brute-force optimum."""
    from morphoalign.registration import pair
    from morphoalign.registration.bijective.local import seed_alignment

    calls = []

    def seed(P, Q, **kwargs):
        calls.append(len(P))
        return seed_alignment(P, Q, subsample=3, **kwargs)

    monkeypatch.setattr(pair, "seed_alignment", seed)
    for name, P, Q in CASES:
        if len(P) > 3 and "_" not in name:
            _check(P, Q, "tight", reflection=reflection)
    assert calls and min(calls) > 3


@pytest.mark.parametrize("reflection", [True, False])
@pytest.mark.parametrize("bound", list(OPTIONS))
def test_unseeded_search_against_brute_force(bound, reflection):
    """The search alone, with no local-method incumbent to fall back on.

    ``align_pair`` seeds the search with the local optimum, which on small
    clouds is often already the global one; without it every cube decision
    counts, so an invalid (too small) bound shows up as a missed optimum.
    """
    for name, P, Q in CASES:
        exact = brute_force_minimum(P, Q, reflection=reflection)
        options = dict(OPTIONS[bound])
        options["atol"] *= 5.0 if "_" in name else 1.0
        search = qbnb_search(P, Q, bound=bound, reflection=reflection, incumbent_rotation=None, **options)
        tol = max(options["atol"], options["rtol"] * search.energy)
        assert search.certified, name
        assert search.lower_bound <= exact + 1e-12, name
        assert exact - 1e-12 <= search.energy <= exact + tol + SLACK, name


def test_no_evaluation_is_never_certified():
    rng = np.random.default_rng(24)
    P, Q = normalised(rng.normal(size=(8, 3))), normalised(rng.normal(size=(8, 3)))
    search = qbnb_search(P, Q, incumbent_rotation=None, max_evaluations=0)
    assert not search.certified and search.stop_reason == "evaluation budget"


@pytest.mark.parametrize("bound", list(OPTIONS))
def test_rotations_only_against_brute_force(bound):
    rng = np.random.default_rng(21)
    for _ in range(3):
        P = normalised(rng.normal(size=(6, 3)))
        # A mirror image: the best rotation is clearly worse than the best reflection.
        Q = normalised(-P[rng.permutation(6)] @ random_rotation(rng).T + 0.02 * rng.normal(size=(6, 3)))
        result = _check(P, Q, bound, reflection=False)
        assert result.energy > brute_force_minimum(P, Q) + 1e-3
        assert not result.is_reflection


def test_exact_match_is_certified_with_zero_energy():
    rng = np.random.default_rng(22)
    P = normalised(rng.normal(size=(30, 3)) * [3, 2, 1])
    Q = -P @ random_rotation(rng).T
    result = align_pair(P, Q)
    assert result.certified and result.energy < 1e-12 and result.is_reflection


def test_budget_stops_uncertified_and_reports_gap():
    rng = np.random.default_rng(23)
    P, Q = normalised(rng.normal(size=(40, 3))), normalised(rng.normal(size=(40, 3)))
    result = align_pair(P, Q, max_evaluations=150)
    assert not result.certified
    assert result.gap > 0 and result.gap == pytest.approx(result.energy - result.lower_bound)
    assert result.evaluations <= 150 + 100  # local starts plus at most the budget
    assert sum(result.evaluations_per_depth) <= 150
    search = qbnb_search(P, Q, max_evaluations=1000, rtol=0.0)
    assert search.stop_reason == "evaluation budget" and search.evaluations <= 1000
    P, Q = normalised(rng.normal(size=(150, 3))), normalised(rng.normal(size=(150, 3)))
    timed = align_pair(P, Q, rtol=0.0, time_limit=0.2)
    assert not timed.certified
    assert timed.lower_bound < timed.energy
    timed_search = qbnb_search(P, Q, rtol=0.0, time_limit=0.2)
    assert timed_search.stop_reason == "time limit"


def test_lower_bound_valid_when_stopped_early():
    rng = np.random.default_rng(24)
    for budget in (5, 40, 200, 600):
        P, Q = normalised(rng.normal(size=(6, 3))), normalised(rng.normal(size=(6, 3)))
        result = align_pair(P, Q, max_evaluations=budget)
        assert result.lower_bound <= brute_force_minimum(P, Q) + 1e-12 <= result.energy + 2e-12


def test_history_and_depths_are_consistent():
    rng = np.random.default_rng(25)
    P, Q = normalised(rng.normal(size=(30, 3))), normalised(rng.normal(size=(30, 3)))
    result = align_pair(P, Q)
    evals = [h[0] for h in result.history]
    assert evals == sorted(evals) and evals[-1] == result.evaluations
    assert len(result.history) == len(result.evaluations_per_depth)
    uppers = [h[1] for h in result.history]
    lowers = [h[2] for h in result.history]
    assert all(a >= b for a, b in zip(uppers, uppers[1:]))
    assert all(a <= b for a, b in zip(lowers, lowers[1:]))
    assert uppers[-1] == result.energy and lowers[-1] == pytest.approx(result.lower_bound)


def test_workers_do_not_change_the_result():
    rng = np.random.default_rng(26)
    P, Q = normalised(rng.normal(size=(40, 3))), normalised(rng.normal(size=(40, 3)))
    one = align_pair(P, Q, workers=1)
    two = align_pair(P, Q, workers=2)
    assert one.energy == two.energy and one.lower_bound == two.lower_bound
    np.testing.assert_array_equal(one.permutation, two.permutation)
    np.testing.assert_array_equal(one.rotation, two.rotation)
    assert one.evaluations_per_depth == two.evaluations_per_depth


def test_rodrigues_matches_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(27)
    r = rng.uniform(-np.pi, np.pi, size=(50, 3))
    r[0] = 0.0
    np.testing.assert_allclose(rotations_from_exponential(r), Rotation.from_rotvec(r).as_matrix(),
                               atol=1e-12)


@pytest.mark.parametrize("which", ["P", "Q"])
def test_collinear_cloud_searches_a_plane_and_matches_brute_force(which):
    from morphoalign.registration.bijective.qbnb import search_plane

    rng = np.random.default_rng(28)
    line = normalised(np.outer(rng.normal(size=6), rng.normal(size=3)))
    other = normalised(rng.normal(size=(6, 3)) * [2.0, 1.0, 0.5])
    P, Q = (line, other) if which == "P" else (other, line)
    assert search_plane(P, Q).shape == (2, 3)
    assert search_plane(other, other).shape == (3, 3)
    for bound in ("tight", "paper"):
        _check(P, Q, bound)


def test_inexact_cube_evaluations_bracket_the_exact_value():
    """Screened / early-stopped evaluations: lower <= F(c) <= value, discards only when F(c) - delta > ub."""
    from scipy.optimize import linear_sum_assignment

    from morphoalign.assignment import DISCARDED, SCREENED
    from morphoalign.registration.bijective.evaluate import evaluate_cubes, max_inner_assignment

    rng = np.random.default_rng(29)
    P, Q = normalised(rng.normal(size=(30, 3))), normalised(rng.normal(size=(30, 3)))
    sum_sq = 2.0
    seen = set()
    for trial in range(6):
        parent = rng.uniform(-2, 2, size=3)
        match = max_inner_assignment(P @ rotations_from_exponential(parent[None])[0].T, Q)
        children = parent + rng.uniform(-0.4, 0.4, size=(64, 3))
        R = rotations_from_exponential(children)
        signs = rng.choice([1.0, -1.0], size=64)
        delta = [0.02, 0.1, 0.4][trial % 3]
        incumbent = 0.3 + 0.2 * rng.uniform()
        result = evaluate_cubes(P, Q, R, signs, np.zeros(64, dtype=np.int64), match.prices[None],
                                match.permutation[None], delta=delta, incumbent=incumbent,
                                target_gap=1e-3)
        for i in range(64):
            X = signs[i] * P @ R[i].T
            rows, cols = linear_sum_assignment(-(X @ Q.T))
            exact = sum_sq - 2.0 * float(np.sum(X[rows] * Q[cols]))
            assert result.lower[i] <= exact + 1e-12
            assert np.isinf(result.value[i]) or result.value[i] >= exact - 1e-12
            if result.status[i] in (SCREENED, DISCARDED):
                assert exact - delta > incumbent
            seen.add(int(result.status[i]))
    assert seen == {0, 1, 2}  # every outcome was exercised


def test_assignment_kernel_agrees_with_scipy():
    from morphoalign.registration.bijective.evaluate import max_inner_assignment, scipy_inner_assignment

    rng = np.random.default_rng(30)
    for n in (3, 10, 57, 120):
        X, Y = normalised(rng.normal(size=(n, 3))), normalised(rng.normal(size=(n, 3)))
        ours, ref = max_inner_assignment(X, Y), scipy_inner_assignment(X, Y)
        assert ours.value == pytest.approx(ref.value, abs=1e-9)
        assert ours.upper >= ref.value - 1e-15
        assert sorted(ours.permutation) == list(range(n))
        assert float(np.sum(X * Y[ours.permutation])) == pytest.approx(ours.value, abs=1e-12)


@pytest.mark.parametrize("rtol", [1e-4, 1e-2])
@pytest.mark.parametrize("case", CASES[:8], ids=[c[0] for c in CASES[:8]])
def test_parking_settled_cubes_keeps_the_certificate(case, rtol):
    from morphoalign.registration.bijective.qbnb import SearchOptions

    name, P, Q = case
    exact = brute_force_minimum(P, Q)
    for park in (True, False):
        search = qbnb_search(P, Q, rtol=rtol, options=SearchOptions(park_settled=park))
        tol = rtol * search.energy
        assert search.certified
        assert search.lower_bound <= exact + 1e-12
        assert exact - 1e-12 <= search.energy <= exact + tol + SLACK
        assert search.energy - search.lower_bound <= tol + SLACK


def test_parking_saves_evaluations_on_a_loose_tolerance():
    from morphoalign.registration.bijective.qbnb import SearchOptions

    rng = np.random.default_rng(24)
    P = normalised(rng.normal(size=(30, 3)) * [3, 2, 1])
    Q = normalised(P[rng.permutation(30)] @ random_rotation(rng).T + 0.05 * rng.normal(size=(30, 3)))
    parked = qbnb_search(P, Q, rtol=1e-2)
    split = qbnb_search(P, Q, rtol=1e-2, options=SearchOptions(park_settled=False))
    assert parked.certified and split.certified
    assert abs(parked.energy - split.energy) <= 1e-2 * max(parked.energy, split.energy)
    assert parked.evaluations < split.evaluations
