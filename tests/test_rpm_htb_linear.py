"""RPM-HTB case one (2D similarity and affine): kernels, the lower bound, brute force and known truth."""

from itertools import combinations, permutations, product

import numpy as np
import pytest
from registration_oracles import energy_rounding_bound
from scipy.optimize import linear_sum_assignment, minimize

from morphoalign.assignment.matching import best_partial_matching
from morphoalign.registration.pair import align_pair
from morphoalign.registration.rpm_htb.families import AFFINE, SIMILARITY, TRANSFORMS
from morphoalign.registration.rpm_htb.linear import ROOT_HALF_WIDTH, optimum_box, rpm_htb_linear
from morphoalign.registration.rpm_htb.linear_problem import rpm_htb_problem
from morphoalign.registration.rpm_htb.quadratic import BoxQuadratic

# --- independent oracles ------------------------------------------------------------------------------


def similarity_fit(X, Y):
    """Closed-form least squares ``y ~ z x + t`` in complex numbers: ``(energy, theta = (Re z, Im z, t))``."""
    x = X[:, 0] + 1j * X[:, 1]
    y = Y[:, 0] + 1j * Y[:, 1]
    xc, yc = x - x.mean(), y - y.mean()
    z = np.vdot(xc, yc) / np.vdot(xc, xc).real
    t = y.mean() - z * x.mean()
    energy = float(np.sum(np.abs(y - z * x - t) ** 2))
    return energy, np.array([z.real, z.imag, t.real, t.imag])


def affine_fit(X, Y):
    """Least squares ``y ~ A x + t``: ``(energy, theta = (a11, a12, a21, a22, t1, t2))``."""
    design = np.column_stack([X, np.ones(len(X))])
    coef = np.linalg.lstsq(design, Y, rcond=None)[0]                       # (3, 2): rows x1, x2, 1
    energy = float(np.sum((design @ coef - Y) ** 2))
    return energy, np.array([coef[0, 0], coef[1, 0], coef[0, 1], coef[1, 1], coef[2, 0], coef[2, 1]])


FITS = {"similarity": similarity_fit, "affine": affine_fit}


def all_partial_matchings(n_x, n_y, k):
    for rows in combinations(range(n_x), k):
        for cols in permutations(range(n_y), k):
            yield np.array(rows), np.array(cols)


def brute_force(X, Y, k, transform):
    """``(energy, theta, rows, cols)`` of the best ``k``-matching, each fitted in closed form."""
    best = (np.inf, None, None, None)
    for rows, cols in all_partial_matchings(len(X), len(Y), k):
        energy, theta = FITS[transform](X[rows], Y[cols])
        if energy < best[0]:
            best = (energy, theta, rows, cols)
    return best


def normalised(Z):
    Z = Z - Z.mean(axis=0)
    return Z / np.sqrt(np.mean(np.sum(Z * Z, axis=1)))


def tiny_instance(transform, seed, n_x=4, n_y=5):
    """A model and a scene holding a noisy mapped copy of part of it plus clutter."""
    rng = np.random.default_rng(seed)
    X = normalised(rng.normal(size=(n_x, 2)))
    family = TRANSFORMS[transform]
    theta = family.identity + 0.3 * rng.normal(size=family.size)
    inliers = family.apply(theta, X[: n_x - 1]) + 0.05 * rng.normal(size=(n_x - 1, 2))
    Y = np.vstack([inliers, rng.normal(size=(n_y - n_x + 1, 2))])
    return X, normalised(Y)


# --- the transformation families and the kernels ----------------------------------------------------


@pytest.mark.parametrize("family", [SIMILARITY, AFFINE], ids=lambda f: f.name)
def test_family_splits_jtj_into_constant_and_feature_patterns(family):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6, 2))
    J = family.jacobians(X)
    theta = rng.normal(size=family.size)
    np.testing.assert_allclose(np.einsum("nai,i->na", J, theta), family.apply(theta, X), atol=1e-14)
    JtJ = np.einsum("nai,naj->nij", J, J)
    rebuilt = family.constant + np.einsum("nk,kij->nij", family.features(X), family.patterns)
    np.testing.assert_allclose(JtJ, rebuilt, atol=1e-14)
    np.testing.assert_allclose(family.apply(family.identity, X), X)


@pytest.mark.parametrize("shape, k", [((3, 4), 2), ((4, 3), 2), ((4, 4), 3), ((3, 5), 3), ((5, 3), 3), ((4, 4), 4),
                                      ((4, 6), 4)])
def test_best_partial_matching_against_enumeration(shape, k):
    """Each kernel the dispatch uses (square auction, rectangular, k below the smaller size) is exact."""
    rng = np.random.default_rng(sum(shape) + k)
    C = rng.normal(size=shape)
    best = min(C[rows, cols].sum() for rows, cols in all_partial_matchings(*shape, k))
    match = best_partial_matching(C, k)
    assert len(match.rows) == k and len(set(match.rows)) == k and len(set(match.cols)) == k
    assert match.value == pytest.approx(best, abs=1e-12)
    assert match.value == pytest.approx(C[match.rows, match.cols].sum(), abs=1e-12)
    assert match.lower <= best + 1e-12 and match.lower >= best - 1e-8
    with pytest.raises(ValueError, match="matches must lie in"):
        best_partial_matching(C, min(shape) + 1)


@pytest.mark.parametrize("coupled", [False, True])
def test_box_quadratic_matches_a_general_solver(coupled):
    rng = np.random.default_rng(3 + coupled)
    A = rng.normal(size=(4, 4))
    H = A @ A.T if coupled else np.diag(rng.random(4) + 0.1)
    if coupled:
        H[:2, 2:] = H[2:, :2] = 0.0                                          # two 2 x 2 blocks
    solver = BoxQuadratic(H)
    g = rng.normal(size=(20, 4)) * 3
    lo = rng.normal(size=(20, 4)) - 1
    hi = lo + rng.random((20, 4)) * 2
    result = solver.solve(g, lo, hi)
    assert np.all((result.theta >= lo - 1e-12) & (result.theta <= hi + 1e-12))
    for n in range(20):
        def q(x):
            return x @ H @ x + g[n] @ x

        reference = min(minimize(q, lo[n] + rng.random(4) * (hi[n] - lo[n]), jac=lambda x: 2 * H @ x + g[n],
                                 bounds=list(zip(lo[n], hi[n])), method="L-BFGS-B",
                                 options={"ftol": 1e-15, "gtol": 1e-12}).fun for _ in range(4))
        assert result.value[n] <= reference + 1e-9
        assert result.lower[n] <= result.value[n] and result.lower[n] >= reference - 1e-9


# --- the lower bound ------------------------------------------------------------------------------------


@pytest.mark.parametrize("transform, matches", [("similarity", 3), ("similarity", 4), ("affine", 3), ("affine", 4)])
def test_bound_function_never_exceeds_the_energy(transform, matches):
    """``E_l(p, theta) <= E(p, theta)`` on the box, also for fractional ``p`` in the matching polytope."""
    X, Y = tiny_instance(transform, seed=matches)
    family = TRANSFORMS[transform]
    m = family.size
    problem = rpm_htb_problem(X, Y, family, matches, -3 * np.ones(m), 3 * np.ones(m))
    assert (len(problem.terms) > 0) == (matches < len(X))                   # all row sums are 1 when n_p = n_x
    rng = np.random.default_rng(10 + matches)
    worst = -np.inf
    for _ in range(200):
        centre, half = rng.uniform(-2.5, 2.5, m), rng.uniform(0.01, 1.0, m)
        lo, hi = centre - half, centre + half
        m0, cost, m2 = problem.lower_bound_function(lo[None], hi[None])
        P = np.zeros((len(X), len(Y)))
        for weight in rng.dirichlet(np.ones(3)):
            P[rng.choice(len(X), matches, replace=False), rng.choice(len(Y), matches, replace=False)] += weight
        theta = lo + rng.random(m) * (hi - lo)
        residual = Y[None, :, :] - family.apply(theta, X)[:, None, :]
        energy = np.sum(P * np.sum(residual**2, axis=2))
        bound = theta @ problem.H @ theta + m0[0] @ theta + np.sum(cost[0] * P) + m2[0]
        worst = max(worst, bound - energy)
    assert worst <= 1e-10


@pytest.mark.parametrize("transform, matches", [("similarity", 3), ("affine", 4)])
def test_box_bounds_bracket_every_matching_and_parameter_of_the_box(transform, matches):
    X, Y = tiny_instance(transform, seed=20 + matches)
    family = TRANSFORMS[transform]
    m = family.size
    problem = rpm_htb_problem(X, Y, family, matches, -3 * np.ones(m), 3 * np.ones(m))
    rng = np.random.default_rng(30)
    matchings = list(all_partial_matchings(len(X), len(Y), matches))
    rows = np.array([r for r, _ in matchings])
    cols = np.array([c for _, c in matchings])
    centre = rng.uniform(-2, 2, size=(12, m))
    half = rng.uniform(0.05, 1.0, size=(12, m))
    bounds = problem.bound_boxes(centre - half, centre + half)
    for b in range(12):
        for theta in centre[b] + (2 * rng.random((8, m)) - 1) * half[b]:
            energies = problem.energies(rows, cols, np.broadcast_to(theta, (len(rows), m)))
            assert bounds.lower[b] <= energies.min() + 1e-10
        # the upper bound is the energy of a feasible matching and parameter of the root box
        assert np.all((bounds.theta[b] >= -3) & (bounds.theta[b] <= 3))
        assert bounds.upper[b] == pytest.approx(problem.energies(bounds.rows[b:b + 1], bounds.cols[b:b + 1],
                                                                 bounds.theta[b:b + 1])[0])


@pytest.mark.parametrize("transform, matches", [("similarity", 3), ("similarity", 4), ("affine", 4)])
def test_partition_of_the_root_box_brackets_the_brute_force_optimum(transform, matches):
    """Over any partition of the root box: min lower <= optimum <= min upper; the optimum's box is below it."""
    X, Y = tiny_instance(transform, seed=40 + matches)
    family = TRANSFORMS[transform]
    m = family.size
    optimum, theta_star, _, _ = brute_force(X, Y, matches, transform)
    assert np.all(np.abs(theta_star) < 3)                                   # inside the root box: constrained = free
    problem = rpm_htb_problem(X, Y, family, matches, -3 * np.ones(m), 3 * np.ones(m))
    cells = np.array(list(product(range(2), repeat=m)), dtype=float)
    lo, hi = -3 + 3 * cells, 3 * cells
    bounds = problem.bound_boxes(lo, hi)
    assert bounds.lower.min() <= optimum + 1e-10 <= bounds.upper.min() + 2e-10
    home = np.flatnonzero(np.all((theta_star >= lo) & (theta_star <= hi), axis=1))
    assert np.all(bounds.lower[home] <= optimum + 1e-10)


def test_lower_bound_tightens_towards_the_optimum_as_the_box_shrinks():
    X, Y = tiny_instance("similarity", seed=50)
    optimum, theta_star, _, _ = brute_force(X, Y, 3, "similarity")
    problem = rpm_htb_problem(X, Y, SIMILARITY, 3, -3 * np.ones(4), 3 * np.ones(4))
    lows = [problem.bound_boxes((theta_star - h)[None], (theta_star + h)[None]).lower[0]
            for h in (1.0, 1e-1, 1e-2, 1e-3, 1e-4)]
    assert all(b > a for a, b in zip(lows, lows[1:]))
    assert all(low <= optimum + 1e-10 for low in lows)
    assert optimum - lows[-1] < 1e-2 * (1.0 + optimum)
    # and the upper bound of the box around the optimum is the optimum
    assert problem.bound_boxes((theta_star - 1e-4)[None], (theta_star + 1e-4)[None]).upper[0] == \
        pytest.approx(optimum, rel=1e-9, abs=1e-12)


def test_matching_for_fixed_parameters_is_the_nearest_assignment():
    X, Y = tiny_instance("similarity", seed=60, n_x=5, n_y=7)
    problem = rpm_htb_problem(X, Y, SIMILARITY, 5, -3 * np.ones(4), 3 * np.ones(4))
    theta = np.array([0.9, 0.2, 0.1, -0.1])
    match = problem.match(theta)
    cost = np.sum((SIMILARITY.apply(theta, X)[:, None, :] - Y[None]) ** 2, axis=2)
    rows, cols = linear_sum_assignment(cost)
    assert match.value == pytest.approx(cost[rows, cols].sum(), rel=1e-12)


# --- the search (rpm_htb_linear on the shared engine) --------------------------------------------------


def _energy_of(result, X, Y):
    matched = result.permutation >= 0
    diff = Y[result.permutation[matched]] - result.apply(X[matched])
    return float(np.sum(diff * diff))


def _is_its_energy(result, X, Y):
    """The reported energy is the direct one of the returned map, to rounding (:func:`energy_rounding_bound`)."""
    matched = result.permutation >= 0
    direct = _energy_of(result, X, Y)
    bound = energy_rounding_bound(direct, X[matched], Y[result.permutation[matched]],
                                  linear_norm=float(np.linalg.norm(result.matrix[:2, :2], 2)))
    return abs(result.energy - direct) <= bound


@pytest.mark.parametrize("transform, matches, seed", [
    ("similarity", 3, 0), ("similarity", 3, 1), ("similarity", 4, 2), ("affine", 4, 0), ("affine", 4, 1),
])
def test_search_against_brute_force(transform, matches, seed):
    """Lower bound never above the optimum, energy never below it; on these tiny sets it reaches it."""
    X, Y = tiny_instance(transform, seed)
    # input units: a shifted, scaled copy of the normalised sets (the solver normalises internally)
    X, Y = 3.0 * X + [10.0, -4.0], 0.5 * Y - [2.0, 1.0]
    optimum, theta_star, _, _ = brute_force(X, Y, matches, transform)
    result = rpm_htb_linear(X, Y, transform=transform, matches=matches, max_depth=8)
    assert result.lower_bound <= optimum + 1e-9
    assert result.energy >= optimum - 1e-9
    assert result.energy == pytest.approx(optimum, rel=1e-7, abs=1e-10)
    assert _is_its_energy(result, X, Y)
    assert result.gap == pytest.approx(result.energy - result.lower_bound)
    assert np.count_nonzero(result.permutation >= 0) == matches
    matched = result.permutation[result.permutation >= 0]
    assert len(set(matched.tolist())) == matches
    np.testing.assert_allclose(result.matrix[2], [0.0, 0.0, 1.0])
    assert result.stop_reason == "max depth" and not result.certified
    if transform == "similarity":
        A = result.linear
        assert A[0, 0] == pytest.approx(A[1, 1]) and A[0, 1] == pytest.approx(-A[1, 0])


def test_search_history_and_determinism():
    X, Y = tiny_instance("similarity", 3)
    a = rpm_htb_linear(X, Y, matches=3, max_depth=7)
    b = rpm_htb_linear(X, Y, matches=3, max_depth=7)
    np.testing.assert_array_equal(a.matrix, b.matrix)
    np.testing.assert_array_equal(a.permutation, b.permutation)
    assert a.energy == b.energy and a.lower_bound == b.lower_bound and a.evaluations == b.evaluations
    uppers = [u for _, u, _ in a.history]
    lowers = [low for _, _, low in a.history]
    assert all(v >= w for v, w in zip(uppers, uppers[1:])) and all(v <= w for v, w in zip(lowers, lowers[1:]))
    # history counts evaluations (the seed's 2 m first), one entry per round, as PairAlignment documents
    assert len(a.history) == a.iterations == len(a.evaluations_per_round)
    assert [e for e, _, _ in a.history] == list(a.seed_evaluations + np.cumsum(a.evaluations_per_round))
    assert a.seed_evaluations + sum(a.evaluations_per_round) + a.final_evaluations == a.evaluations
    assert a.energy <= uppers[-1] and a.box_lower_bound >= lowers[-1] - 1e-12
    assert a.lower_bound == (a.box_lower_bound if a.box_proven else 0.0)
    pair = align_pair(X, Y, method="rpm-htb", transform="similarity", matches=3, max_depth=7)
    assert len(pair.evaluations_per_depth) == len(pair.history) > 1
    assert pair.seed_evaluations + sum(pair.evaluations_per_depth) + pair.final_evaluations == pair.evaluations
    assert [e for e, _, _ in pair.history] == list(pair.seed_evaluations + np.cumsum(pair.evaluations_per_depth))


@pytest.mark.parametrize("transform", ["similarity", "affine"])
def test_search_recovers_a_map_with_clutter_away_from_the_shape(transform):
    """Known truth: 30 model points mapped exactly into a scene that adds 15 clutter points beside them."""
    rng = np.random.default_rng(7)
    X = rng.normal(size=(30, 2)) * [1.0, 0.5]
    if transform == "similarity":
        angle, scale = 2.3, 1.7
        A = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    else:
        A = np.array([[1.2, 0.4], [-0.3, 0.8]])
    t = np.array([5.0, -2.0])
    clutter = rng.normal(size=(15, 2)) * 0.5 + [12.0, 3.0]
    Y = np.vstack([X @ A.T + t, clutter])[rng.permutation(45)]
    result = rpm_htb_linear(X, Y, transform=transform, matches=30)
    np.testing.assert_allclose(result.linear, A, atol=1e-6)
    np.testing.assert_allclose(result.translation, t, atol=1e-6)
    assert result.energy < 1e-12 * np.sum(Y * Y)
    np.testing.assert_allclose(Y[result.permutation], X @ A.T + t, atol=1e-6)


@pytest.mark.parametrize("kwargs, fragment", [
    ({"transform": "rigid"}, "unknown transform 'rigid'"),
    ({"matches": 0}, "matches must be a whole number in [1, 4]"),
    ({"matches": 5}, "matches must be a whole number in [1, 4]"),
    ({"matches": 2.5}, "matches must be a whole number"),
    ({"max_depth": -1}, "max_depth must be a non-negative whole number"),
    ({"refine": -1}, "refine must be a non-negative whole number"),
    ({"bounds": [1.0, 2.0]}, "bounds must be a number, 4 half-widths"),
    ({"bounds": [[1, 1, 1, 1], [0, 2, 2, 2]]}, "every upper bound above its lower bound"),
    ({"rtol": -1.0}, "rtol: must be a finite non-negative number"),
    ({"atol": float("nan")}, "atol: must be a finite non-negative number"),
    ({"time_limit": 0}, "time_limit: must be a positive number"),
])
def test_search_refuses_bad_parameters(kwargs, fragment):
    X, Y = tiny_instance("similarity", 0)
    with pytest.raises(ValueError) as info:
        rpm_htb_linear(X, Y, **kwargs)
    assert fragment in str(info.value)


@pytest.mark.parametrize("X, name", [(np.zeros((4, 3)), "X must have shape (n, 2)"),
                                     (np.zeros((0, 2)), "X is empty"),
                                     (np.array([[0.0, np.nan], [1, 1]]), "X contains NaN")])
def test_search_refuses_bad_point_sets(X, name):
    with pytest.raises(ValueError, match=name.replace("(", r"\(").replace(")", r"\)")):
        rpm_htb_linear(X, np.zeros((4, 2)) + np.arange(4)[:, None])


# --- known truth: the rpm2d_prgls benchmark (instance 1 of every level) ----------------------------------


def _rpm2d(shared_data, shape, category, level, instance=1):
    import scipy.io

    path = shared_data / "rpm2d_prgls" / f"save_{shape}_{category}_{level}_{instance}.mat"
    if not path.exists():
        pytest.skip(f"{path} is not available")
    mat = scipy.io.loadmat(path)
    return mat["x1"].astype(float), mat["y2a"].astype(float), mat["y2"].astype(float)


def _rms_radius(X):
    return float(np.sqrt(np.mean(np.sum((X - X.mean(axis=0)) ** 2, axis=1))))


# depth 8 (the paper's 10 in the benchmark) keeps these runs to a few seconds each
@pytest.mark.slow
@pytest.mark.parametrize("level", range(1, 7))
def test_occlusion_at_the_true_count_recovers_the_map(shared_data, level):
    """Scene = part of the deformed model: every scene point ends near the mapped model."""
    model, scene, _ = _rpm2d(shared_data, "chinese", "occlusion", level)
    result = rpm_htb_linear(model, scene, matches=len(scene), max_depth=8)
    mapped = result.apply(model)
    nearest = np.min(np.sum((scene[:, None, :] - mapped[None]) ** 2, axis=2), axis=1)
    assert np.sqrt(np.mean(nearest)) < 0.5 * _rms_radius(model)
    # the map is a similarity of about the scene's scale (no collapse onto a few points)
    assert 0.5 < np.sqrt(abs(np.linalg.det(result.linear))) < 2.0


@pytest.mark.slow
@pytest.mark.parametrize("level", range(1, 6))
def test_outlier_tests_at_the_true_count_never_lose_to_the_ground_truth(shared_data, level):
    """At n_p = n_x the result is at least as good as the true matching with its best similarity.

    Where no other matching is better (the outlier-free level), that is the
    ground-truth map itself.  The scene's outliers are spread over the
    shape and the inliers deformed, so at higher levels lower energies exist
    away from the truth (the paper reports RPM-HTB as not robust to such mixed
    outliers); the benchmark counts the recoveries.
    """
    model, scene, inliers = _rpm2d(shared_data, "fish", "outlier", level)
    truth_energy, truth_theta = similarity_fit(model, inliers[: len(model)])
    result = rpm_htb_linear(model, scene, matches=len(model), max_depth=8)
    assert result.energy <= truth_energy * (1 + 1e-9)
    assert result.lower_bound <= result.energy
    if level == 1:
        truth_map = SIMILARITY.apply(truth_theta, model)
        assert np.max(np.abs(result.apply(model) - truth_map)) < 1e-6 * _rms_radius(model)


def test_budgets_end_the_search_with_a_feasible_result():
    X, Y = tiny_instance("similarity", 4)
    optimum = brute_force(X, Y, 3, "similarity")[0]
    for kwargs, reason in (({"time_limit": 1e-9}, "time limit"), ({"max_evaluations": 4}, "evaluation budget")):
        result = rpm_htb_linear(X, Y, matches=3, refine=0, **kwargs)
        assert result.stop_reason == reason and not result.certified
        assert result.lower_bound <= optimum + 1e-12 <= result.energy + 2e-12
        assert _is_its_energy(result, X, Y)


# --- the root box: proven to hold an optimum ----------------------------------------------------------


def spread_apart_instance(seed, shrink):
    """A tight model triangle (spread ``shrink``) mapped by a large similarity beside two spread-out points."""
    rng = np.random.default_rng(seed)
    small = shrink * rng.normal(size=(3, 2))
    X = np.vstack([small, 2.0 * rng.normal(size=(2, 2))])
    angle, scale = rng.uniform(-np.pi, np.pi), rng.uniform(0.5, 2.0) / shrink
    A = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    Y = np.vstack([small @ A.T + rng.normal(size=2), rng.normal(size=(2, 2))])
    return normalised(X), normalised(Y)


@pytest.mark.parametrize("seed", range(12))
def test_the_proven_box_holds_the_brute_force_optimum(seed):
    shrink = [1.0, 0.1, 0.01][seed % 3]
    X, Y = spread_apart_instance(seed, shrink) if seed % 2 else tiny_instance("similarity", seed)
    for k in (2, 3):  # (k = 1: every map through one pair is optimal, A = 0 among them)
        optimum, theta_star, _, _ = brute_force(X, Y, k, "similarity")
        lo, hi = optimum_box(X, Y, SIMILARITY, k)
        assert np.all(lo <= theta_star) and np.all(theta_star <= hi), (k, theta_star, hi)
    assert optimum_box(X, Y, AFFINE, 3) is None  # nothing proven for affine maps


def test_subsets_of_very_different_spread_are_solved_in_the_proven_box():
    """The optimum's parameters reach 8.8, outside the paper's [-3, 3]; brute force finds it exactly."""
    X, Y = spread_apart_instance(3, 0.2)
    optimum, theta_star, _, _ = brute_force(X, Y, 3, "similarity")
    assert optimum < 1e-20 and np.max(np.abs(theta_star)) > 3.0
    result = rpm_htb_linear(X, Y, matches=3)
    assert result.box_proven and result.lower_bound <= optimum + 1e-12
    assert result.energy <= optimum + 1e-12 * float(np.sum(Y * Y))
    # inside the paper's box alone the optimum is out of reach: neither found nor certified
    boxed = rpm_htb_linear(X, Y, matches=3, bounds=ROOT_HALF_WIDTH)
    assert not boxed.box_proven and not boxed.certified and boxed.energy > 1e-6
    # through align_pair: certified (E >= 0 against an energy at the resolution), lower bound not above the optimum
    pair = align_pair(X, Y, matches=3, method="rpm-htb", transform="similarity")
    assert pair.certified and pair.lower_bound <= optimum + 1e-12 and pair.energy <= 1e-12 * float(np.sum(Y * Y))


def test_a_box_not_proven_to_hold_an_optimum_certifies_nothing_beyond_zero():
    X, Y = tiny_instance("affine", 0)
    result = rpm_htb_linear(X, Y, transform="affine", matches=3, max_depth=6)
    assert not result.box_proven and not result.certified
    pair = align_pair(X, Y, matches=3, method="rpm-htb", transform="affine", max_depth=6)
    assert pair.lower_bound == 0.0 and pair.certified == (pair.energy <= pair.tolerance)
