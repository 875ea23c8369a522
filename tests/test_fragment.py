"""fit_fragment: certified rigid closest-point fits against an independent oracle and known transforms."""

import time

import numpy as np
import pytest
from registration_oracles import random_rotation
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from morphoalign import FragmentFit, fit_fragment
from morphoalign.errors import ParameterError
from morphoalign.io.meshes import load_mesh
from morphoalign.registration.fragment.closest import build_model_index
from morphoalign.registration.geometry import DISTINCT_ANGLE, distinct_poses
from morphoalign.registration.result import NO_BOUND
from morphoalign.sampling import farthest_point_sampling


def _energy(P, tree, R, t, k):
    d, _ = tree.query(P @ R.T + t)
    return float(np.sum(np.sort(d * d)[:k]))


def _icp(P, Q, tree, R, t, k, iterations=60):
    """Trimmed ICP with scipy's k-d tree and Kabsch (independent of the package)."""
    det = np.sign(np.linalg.det(R))
    best = (_energy(P, tree, R, t, k), R, t)
    for _ in range(iterations):
        d, j = tree.query(P @ R.T + t)
        rows = np.argsort(d)[:k]
        A, B = P[rows], Q[j[rows]]
        ca, cb = A.mean(0), B.mean(0)
        U, _, Vt = np.linalg.svd((B - cb).T @ (A - ca))
        D = np.diag([1.0, 1.0, det * np.sign(np.linalg.det(U @ Vt))])
        R = U @ D @ Vt
        t = cb - R @ ca
        e = _energy(P, tree, R, t, k)
        if e >= best[0] - 1e-15:
            break
        best = (e, R, t)
    return best


def _inner_translation(P, tree, R, lo, hi, k, per_axis=7):
    """Best translation for a fixed rotation: a translation grid over the box, refined by translation-only ICP."""
    axes = [np.linspace(lo[a], hi[a], per_axis) for a in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    X = P @ R.T
    d, _ = tree.query((X[None] + grid[:, None]).reshape(-1, 3))
    e = np.sort((d * d).reshape(len(grid), -1), axis=1)[:, :k].sum(1)
    t = grid[np.argmin(e)]
    for _ in range(50):
        d, j = tree.query(X + t)
        rows = np.argsort(d)[:k]
        t_new = (tree.data[j[rows]] - X[rows]).mean(0)
        if np.allclose(t_new, t, atol=1e-14):
            break
        t = t_new
    return t


def oracle_minimum(P, Q, k, *, reflection, per_axis=9):
    """Dense grid of rotations (both components if asked), best translation for each, ICP from every one."""
    tree = cKDTree(Q)
    lo, hi = Q.min(0), Q.max(0)
    a = np.linspace(-np.pi, np.pi, per_axis)
    r = np.stack(np.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)
    r = r[np.linalg.norm(r, axis=1) <= np.pi]
    best = np.inf
    for sign in (1.0, -1.0) if reflection else (1.0,):
        for R in sign * Rotation.from_rotvec(r).as_matrix():
            t = _inner_translation(P, tree, R, lo, hi, k)
            best = min(best, _icp(P, Q, tree, R, t, k)[0])
    return best


def _surface(rng, m):
    u, v = rng.uniform(-1, 1, (2, m))
    return np.c_[u, v, 0.4 * np.sin(2.5 * u) * np.cos(1.5 * v) + 0.2 * u * v]


@pytest.mark.parametrize("case", [0, 2, 3])
def test_oracle_never_beats_the_certificate(case):
    rng = np.random.default_rng(10 + case)
    Q = _surface(rng, 150)
    n = 8 if case < 3 else 10
    if case == 2:
        P = rng.normal(size=(n, 3)) * 0.5  # a fragment that does not lie on the model
    else:
        P = Q[rng.permutation(len(Q))[:n]] + rng.normal(size=(n, 3)) * 0.03
    P = P @ random_rotation(rng).T + rng.normal(size=3)
    trim = 0.0
    fit = fit_fragment(P, Q, rtol=1e-3, trim=trim, reflection=case == 2)
    k = n - int(trim * n)
    assert fit.certified
    oracle = oracle_minimum(P, Q, k, reflection=case == 2, per_axis=7)
    assert fit.lower_bound <= oracle + 1e-12
    assert fit.energy <= oracle + 1e-3 * fit.energy + 1e-12
    # the reported energy is the exact energy of the reported transform
    assert fit.energy == pytest.approx(_energy(P, cKDTree(Q), fit.rotation, fit.translation, k), rel=1e-9, abs=1e-15)


@pytest.fixture
def molar(shared_data):
    return load_mesh(shared_data / "teeth15" / "meshes" / "003.off").vertices


def _cut(V, fraction, rng):
    """Vertices on one side of a random plane: about ``fraction`` of the (evenly meshed) surface."""
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    side = (V - V.mean(0)) @ u
    return V[side <= np.quantile(side, fraction)]


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.7])
def test_known_transform_is_recovered(molar, fraction):
    rng = np.random.default_rng(int(fraction * 10))
    size = float(np.linalg.norm(np.ptp(molar, axis=0)))
    part = _cut(molar, fraction, rng)
    fragment = part[farthest_point_sampling(part, 30)] + rng.normal(size=(30, 3)) * 1e-3 * size
    R, t = random_rotation(rng), rng.normal(size=3) * size
    moved = fragment @ R.T + t
    fit = fit_fragment(moved, molar, rtol=0.05, reflection=False)
    assert fit.certified and not fit.is_reflection
    placed = fit.apply(moved)
    assert np.max(np.linalg.norm(placed - fragment, axis=1)) < 0.01 * size
    assert np.degrees(Rotation.from_matrix(fit.rotation @ R).magnitude()) < 1.0


def test_mirrored_fragment_is_found_and_flagged(molar):
    rng = np.random.default_rng(7)
    size = float(np.linalg.norm(np.ptp(molar, axis=0)))
    part = _cut(molar, 0.6, rng)
    fragment = part[farthest_point_sampling(part, 30)] + rng.normal(size=(30, 3)) * 1e-3 * size
    mirror = np.diag([-1.0, 1.0, 1.0])
    moved = fragment @ (random_rotation(rng) @ mirror).T + rng.normal(size=3) * size
    fit = fit_fragment(moved, molar, rtol=0.05)  # reflections are allowed by default, as on the command line
    assert fit.certified and fit.is_reflection
    assert np.linalg.det(fit.rotation) < 0
    assert np.max(np.linalg.norm(fit.apply(moved) - fragment, axis=1)) < 0.01 * size
    # without reflections nothing fits: even the best rotation found is far worse
    rigid = fit_fragment(moved, molar, rtol=0.05, reflection=False, max_evaluations=20000)
    assert not rigid.is_reflection and rigid.energy > 10 * fit.energy


def test_result_round_trips_and_applies():
    rng = np.random.default_rng(3)
    Q = _surface(rng, 100)
    P = Q[:6] @ random_rotation(rng).T + 0.5
    fit = fit_fragment(P, Q, rtol=1e-2, max_evaluations=20000)
    again = FragmentFit.from_json(fit.to_json())
    assert np.array_equal(again.rotation, fit.rotation) and again.energy == fit.energy
    assert np.array_equal(again.inliers, fit.inliers)
    assert np.allclose(fit.apply(P), P @ fit.rotation.T + fit.translation)
    assert fit.rmse == pytest.approx(np.sqrt(fit.energy / 6))
    assert fit.gap == pytest.approx(fit.energy - fit.lower_bound)
    assert 0 <= fit.lower_bound <= fit.energy
    assert len(again.alternatives) == len(fit.alternatives)
    for a, b in zip(again.alternatives, fit.alternatives):
        assert np.array_equal(a.rotation, b.rotation) and a.energy == b.energy and a.angle == b.angle


def test_alternatives_are_distinct_poses_no_better_than_the_fit():
    """The other poses: exact energies of their transforms, at least the fit's, sorted, far enough apart."""
    rng = np.random.default_rng(12)
    Q = _surface(rng, 150)
    P = Q[rng.permutation(150)[:10]] @ random_rotation(rng).T + rng.normal(size=3)
    fit = fit_fragment(P, Q, rtol=1e-2, max_evaluations=20000)
    tree = cKDTree(Q)
    assert fit.alternatives
    energies = [a.energy for a in fit.alternatives]
    assert energies == sorted(energies) and energies[0] >= fit.energy
    poses = [(fit.rotation, fit.is_reflection)] + [(a.rotation, a.is_reflection) for a in fit.alternatives]
    for i, a in enumerate(fit.alternatives, start=1):
        assert a.energy == pytest.approx(_energy(P, tree, a.rotation, a.translation, 10), rel=1e-9, abs=1e-15)
        assert a.rmse == pytest.approx(np.sqrt(a.energy / 10))
        assert a.is_reflection == (np.linalg.det(a.rotation) < 0)
        for j, (other, mirrored) in enumerate(poses[:i]):
            if mirrored == a.is_reflection:  # same handedness: more than DISTINCT_ANGLE apart
                M = other.T @ a.rotation
                angle = np.degrees(Rotation.from_matrix(M).magnitude())
                assert angle > DISTINCT_ANGLE
                if j == 0:
                    assert a.angle == pytest.approx(angle, abs=1e-6)


def test_distinct_poses_drops_near_copies():
    R = Rotation.from_rotvec([0.0, 0.0, 0.1]).as_matrix()
    near = Rotation.from_rotvec([0.0, 0.0, np.radians(DISTINCT_ANGLE) + 0.05]).as_matrix()  # 10 - 15 degrees from R
    far = Rotation.from_rotvec([0.0, 0.0, np.radians(DISTINCT_ANGLE) + 0.2]).as_matrix()
    mirrored = R @ np.diag([1.0, 1.0, -1.0])
    t = np.zeros(3)
    kept = distinct_poses((1.0, R, t), [(3.0, far, t), (2.0, near, t), (2.5, mirrored, t), (4.0, far, t)])
    # near is within DISTINCT_ANGLE of R; the mirrored pose is distinct whatever its angle; far once
    assert [k[0] for k in kept] == [2.5, 3.0]
    assert kept[1][3] == pytest.approx(np.degrees(0.2 + np.radians(DISTINCT_ANGLE) - 0.1))


def test_deterministic():
    rng = np.random.default_rng(4)
    Q = _surface(rng, 120)
    P = Q[rng.permutation(120)[:10]] @ random_rotation(rng).T
    a, b, c = (fit_fragment(P, Q, rtol=1e-2, max_evaluations=20000, workers=w) for w in (1, 1, 2))
    for other in (b, c):  # the threads share the boxes; no result depends on them
        assert np.array_equal(a.rotation, other.rotation) and np.array_equal(a.translation, other.translation)
        assert a.lower_bound == other.lower_bound and a.evaluations == other.evaluations
        assert a.evaluations_per_depth == other.evaluations_per_depth


def test_budget_stops_uncertified():
    rng = np.random.default_rng(5)
    Q = _surface(rng, 200)
    P = rng.normal(size=(10, 3))
    fit = fit_fragment(P, Q, rtol=1e-6, max_evaluations=50)
    assert not fit.certified and fit.stop_reason == "evaluation budget"
    assert fit.lower_bound <= fit.energy
    assert fit.lower_bound == 0 and fit.verdict.startswith(NO_BOUND)  # said in words
    lookups = fit_fragment(P, Q, rtol=1e-6, max_lookups=500)  # 500 look-ups of 10 points: the same 50 boxes
    assert lookups.evaluations == fit.evaluations and lookups.stop_reason == "evaluation budget"


def test_time_limit_is_kept():
    """A search that cannot certify stops at its time limit: the search, the seed's ICP and the final evaluation."""
    rng = np.random.default_rng(6)
    Q = _surface(rng, 3000)
    P = rng.normal(size=(200, 3))
    index = build_model_index(Q)  # its build is counted too but cannot be interrupted: built beforehand
    fit_fragment(P[:10], Q, time_limit=0.5, index=index)  # compiled and cached before timing
    for limit in (0.3, 1.5):
        start = time.perf_counter()
        fit = fit_fragment(P, Q, rtol=0.0, time_limit=limit, max_lookups=None, index=index)
        elapsed = time.perf_counter() - start
        assert not fit.certified and fit.stop_reason == "time limit"
        # overrun: one chunk of inner boxes and one ICP iteration (milliseconds here), with slack for a busy machine
        assert elapsed < limit + 0.25 * limit + 0.2, elapsed


@pytest.mark.parametrize("kwargs, word", [
    ({"trim": 1.0}, "trim"), ({"rtol": -1.0}, "rtol"), ({"max_evaluations": 0}, "max_evaluations"),
    ({"max_lookups": 0}, "max_lookups"),
    ({"time_limit": 0.0}, "time_limit"), ({"grid_size": 1}, "grid_size"), ({"workers": 0}, "workers"),
])
def test_bad_options(kwargs, word):
    with pytest.raises(ParameterError, match=word):
        fit_fragment(np.eye(3), np.eye(3), **kwargs)


@pytest.mark.parametrize("fragment, model, problem", [
    (np.zeros((0, 3)), np.eye(3), "fragment: is empty"),
    (np.zeros((4, 2)), np.eye(3), "fragment: must have shape"),
    (np.full((4, 3), np.nan), np.eye(3), "fragment: contains NaN"),
    (np.eye(3)[:2], np.eye(3), "fragment: needs at least 3 points, got 2"),
    (np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), np.eye(3), "fragment: its points lie on one line"),
    (np.ones((5, 3)), np.eye(3), "fragment: its points lie on one line"),
    (np.eye(3), np.ones((50, 3)), "model: all its points coincide"),
    (np.eye(3), np.r_[np.eye(3), [[np.inf, 0, 0]]], "model: contains NaN"),
])
def test_degenerate_input_is_refused_at_once(fragment, model, problem):
    start = time.perf_counter()
    with pytest.raises(ParameterError, match=problem):
        fit_fragment(fragment, model, time_limit=3)
    assert time.perf_counter() - start < 1.0  # refused before any index or search is built


def test_trimming_ignores_outliers():
    """Outliers added to a fragment pull the untrimmed fit away; the trimmed one puts the fragment back."""
    rng = np.random.default_rng(11)
    Q = _surface(rng, 150)
    surface = Q[rng.permutation(len(Q))[:15]]
    outliers = Q.mean(0) + np.array([[0.0, 0.0, 1.5], [0.3, 0.2, 1.8], [-0.2, 0.3, 1.6]])
    fragment = np.vstack([surface + rng.normal(size=surface.shape) * 0.003, outliers])  # the last 3 off the model
    R, t = random_rotation(rng), rng.normal(size=3)
    moved = fragment @ R.T + t
    trimmed = fit_fragment(moved, Q, rtol=1e-2, trim=3 / 18, reflection=False)
    assert trimmed.certified and not trimmed.is_reflection
    assert np.array_equal(trimmed.inliers, np.arange(15))
    assert np.max(np.linalg.norm(trimmed.apply(moved[:15]) - surface, axis=1)) < 0.02
    plain = fit_fragment(moved, Q, rtol=1e-2, reflection=False)
    assert plain.certified and len(plain.inliers) == 18
    # the certified untrimmed optimum is another transform: it moves the surface points far off their places
    assert np.max(np.linalg.norm(plain.apply(moved[:15]) - surface, axis=1)) > 0.3
    assert trimmed.energy < 0.01 * plain.energy


def _fixed_point(P, Q, tree, R, t, k, iterations=300):
    """Exact trimmed ICP until its correspondences repeat: a stationary point of the frozen energy.

    There the quasi-lower bounds hold as at the global minimum (the fragment
    bounds' derivation uses only the vanishing derivatives and ``F <= E``), so
    every ICP fixed point samples the bounds.
    """
    det = np.sign(np.linalg.det(R))
    previous = None
    for _ in range(iterations):
        d, j = tree.query(P @ R.T + t)
        rows = np.sort(np.argsort(d, kind="stable")[:k])
        key = (rows.tobytes(), j[rows].tobytes())
        if key == previous:
            return R, t, True
        previous = key
        A, B = P[rows], Q[j[rows]]
        ca, cb = A.mean(0), B.mean(0)
        U, _, Vt = np.linalg.svd((B - cb).T @ (A - ca))
        R = U @ np.diag([1.0, 1.0, det * np.sign(np.linalg.det(U @ Vt))]) @ Vt
        t = cb - R @ ca
    return R, t, False


@pytest.mark.parametrize("trimmed", [0, 3])
def test_inherited_leaves_bound_every_child_by_sampling(trimmed):
    """A cube's inner leaves, and the children's bounds built on them, never exceed F at a fixed point they hold.

    For ICP fixed points ``(R0, t0)`` of a noisy fragment: a rotation cube
    holding ``R0`` is evaluated, then its children and grandchildren holding
    it from the inherited leaves.  At every generation the leaf holding
    ``t0`` (or the floor of the boxes left out) is at most ``F0``, and so is
    every cube's lower bound; without this a discarded translation box could
    hide the minimiser from a child.
    """
    from morphoalign.registration.fragment.fit import RotationSearch, fit_context
    from morphoalign.registration.search import Boxes, split_boxes

    rng = np.random.default_rng(40 + trimmed)
    Q = _surface(rng, 400)
    n = 24
    P = Q[rng.permutation(len(Q))[:n]] + rng.normal(size=(n, 3)) * 0.02
    P = P - P.mean(0)
    k = n - trimmed
    tree = cKDTree(Q)
    index = build_model_index(Q)
    context = fit_context(P, index, k)
    checked = 0
    for _ in range(12):
        R, t, converged = _fixed_point(P, Q, tree, random_rotation(rng), Q.mean(0) + rng.normal(size=3) * 0.3, k)
        if not converged or np.linalg.det(R) < 0:
            continue
        F0 = _energy(P, tree, R, t, k)
        slack = 1e-9 * (1.0 + F0)  # grid brackets and float64 sums of n squared distances of size ~1
        r0 = Rotation.from_matrix(R).as_rotvec()
        ub = F0 * (1.0 + rng.uniform(0.0, 1.0))
        outer = RotationSearch(context, reflection=False)
        h = rng.choice([0.02, 0.05, np.pi / 16])
        cube = Boxes.roots((r0 + rng.uniform(-0.9, 0.9, 3) * h)[None], h)
        state = {}
        for generation in range(3):
            ev = outer.evaluate(cube, state, np.array([ub]), np.array([1e-3 * ub]))
            assert ev.lower[0] <= F0 + slack
            centres, half, bound, floor = outer._leaves[int(ev.state["leaves"][0])]
            inside = np.all(np.abs(t - centres) <= half * (1 + 1e-12), axis=1)
            assert min(bound[inside].min(initial=np.inf), floor) <= F0 + slack
            checked += 1
            children = split_boxes(cube, "all")
            holding = np.flatnonzero(np.all(np.abs(r0 - children.centres) <= children.half_widths, axis=1))[:1]
            state = ev.state
            cube = children.take(holding)
    assert checked >= 12


def test_inherited_leaves_give_the_same_fit_with_fewer_boxes():
    import morphoalign.registration.fragment.fit as fit_module

    rng = np.random.default_rng(5)
    Q = _surface(rng, 600)
    P = Q[Q[:, 0] < -0.2][::4][:40] + rng.normal(size=(40, 3)) * 0.01
    P = P @ random_rotation(rng).T + rng.normal(size=3)
    fits = {}
    for inherit in (False, True):
        fit_module.INHERIT_LEAVES = inherit
        try:
            fits[inherit] = fit_fragment(P, Q, rtol=1e-4, reflection=False)
        finally:
            fit_module.INHERIT_LEAVES = True
    assert fits[True].certified and fits[False].certified
    tolerance = 1e-4 * fits[True].energy
    assert abs(fits[True].energy - fits[False].energy) <= tolerance
    assert fits[True].lower_bound <= fits[False].energy + 1e-12
    assert fits[True].evaluations < fits[False].evaluations
