"""The nested partial search (morphoalign.registration.partial.nested): its carried bounds by sampling, its
inherited leaves against enumeration, and its optimum against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from partial_oracles import F, G, all_matchings, brute_force_partial, centred, expm, shared_part_problem
from scipy.spatial.transform import Rotation

from morphoalign.registration.bijective.qbnb import rotations_from_exponential
from morphoalign.registration.partial import nested
from morphoalign.registration.partial.bounds import largest_squares
from morphoalign.registration.partial.search import align_partial, partial_search
from morphoalign.registration.partial.seed import seed_partial
from morphoalign.registration.procrustes import procrustes_rotation
from morphoalign.registration.result import PairAlignment

tiny_problem = shared_part_problem


CLOUDS = {
    "gaussian": lambda rng: (rng.normal(size=(9, 3)), rng.normal(size=(8, 3))),
    "flat": lambda rng: (rng.normal(size=(9, 3)) * [3.0, 1.0, 1e-9], rng.normal(size=(8, 3)) * [1.0, 2.0, 0.0]),
    "repeated": lambda rng: (np.repeat(rng.normal(size=(3, 3)), 3, axis=0), rng.normal(size=(8, 3))),
    "large": lambda rng: (1e4 * rng.normal(size=(9, 3)), 1e4 * rng.normal(size=(8, 3))),
    "outlier": lambda rng: (np.r_[rng.normal(size=(8, 3)), [[40.0, 0.0, 0.0]]], rng.normal(size=(8, 3))),
}


@pytest.mark.parametrize("kind", sorted(CLOUDS))
def test_the_carried_bound_never_exceeds_the_partial_energy(kind):
    # sqrt F(R', t') >= sqrt F(R, t) - ||R' - R||_F / sqrt 2 * sqrt(S_k) - sqrt(k) ||t' - t||, for every motion pair.
    rng = np.random.default_rng(sorted(CLOUDS).index(kind))
    X, Y = CLOUDS[kind](rng)
    X, Y = centred(X), centred(Y)
    scale = np.sqrt(np.mean(np.sum(Y * Y, axis=1)))
    tight = 0.0
    for _ in range(150):
        k = int(rng.integers(1, 9))
        sk = np.sqrt(largest_squares(X, k))
        R = expm(rng.normal(size=3)) * rng.choice([1.0, -1.0])
        step = rng.choice([1e-4, 1e-2, 0.3, 2.0]) * rng.normal(size=3)
        R2 = R @ expm(step)
        t = rng.normal(size=3) * scale
        t2 = t + rng.choice([0.0, 1e-3, 0.5]) * scale * rng.normal(size=3)
        carried = (np.sqrt(F(X, Y, k, R, t)) - np.linalg.norm(R2 - R) / np.sqrt(2) * sk
                   - np.sqrt(k) * np.linalg.norm(t2 - t))
        exact = np.sqrt(F(X, Y, k, R2, t2))
        assert carried <= exact * (1 + 1e-12) + 1e-12 * scale
        tight = max(tight, carried / exact if exact > 0 else 0.0)
    assert tight > 0.5  # the samples reach where the carried bound is near the energy


def _leaves_checked(monkeypatch, X, Y, k, reflection):
    """Run the search with every inherited start checked against enumeration; returns the result and the count."""
    matchings = all_matchings(len(X), len(Y), k)
    original = nested.RotationCubes._start
    checked = {"starts": 0, "leaves": 0, "calls": 0}

    def start(self, ids, rotations):
        leaves = original(self, ids, rotations)
        checked["calls"] += 1
        if leaves is None or checked["calls"] % 5 or checked["starts"] >= 40:
            return leaves  # a sample of the starts, from coarse to fine cubes
        for g, R in enumerate(rotations[:4]):
            rows = np.flatnonzero(leaves.boxes.group == g)
            Xg = X if np.linalg.det(R) > 0 else -X  # G(-S; X) = G(S; -X)
            Rs = R * np.sign(np.linalg.det(R))
            g_min, t_min = G(Xg, Y, matchings, Rs)
            centres, half = leaves.boxes.centres[rows], leaves.boxes.half_widths[rows]
            sample = np.random.default_rng(len(rows)).permutation(len(rows))[:40]
            for c, root in zip(centres[sample], leaves.state["root"][rows][sample]):
                # every carried root bounds sqrt F at this cube's centre rotation
                assert max(root, 0.0) ** 2 <= F(X, Y, k, R, c) * (1 + 1e-9) + 1e-12
            inside = np.all(np.abs(t_min - centres) <= half * (1 + 1e-12), axis=1)
            if inside.any():
                # the leaf holding the inner minimiser bounds G(R) from below
                assert leaves.lower[rows][inside].min() <= g_min * (1 + 1e-9) + 1e-12
            else:
                assert leaves.floor[g] <= g_min * (1 + 1e-9) + 1e-12
            checked["leaves"] += len(rows)
        checked["starts"] += 1
        return leaves

    monkeypatch.setattr(nested.RotationCubes, "_start", start)
    seed = seed_partial(X, Y, k, reflection=reflection)
    result, context = nested.nested_search(X, Y, k, seed, rtol=1e-6, atol=0.0, reflection=reflection,
                                           max_evaluations=None, deadline=None)
    return result, checked


@pytest.mark.parametrize("reflection", [False, True])
def test_inherited_leaves_bound_every_child_by_enumeration(monkeypatch, reflection):
    rng = np.random.default_rng(11 + reflection)
    X, Y = tiny_problem(rng, 6, 6, 4)
    result, checked = _leaves_checked(monkeypatch, X, Y, 4, reflection)
    assert checked["starts"] >= 20 and checked["leaves"] > 100
    opt = brute_force_partial(X, Y, 4, reflection=reflection)
    assert result.lower[0] <= opt.energy + 1e-12
    assert result.upper[0] <= opt.energy * (1 + 1e-6) + 1e-12


@pytest.mark.parametrize(("seed", "nx", "ny", "k"), [(0, 5, 4, 3), (1, 4, 6, 4), (2, 6, 5, 4), (3, 5, 6, 4),
                                                   (4, 6, 6, 5), (5, 5, 5, 4)])
@pytest.mark.parametrize("nested_search", [True, False])
def test_both_searches_match_brute_force(seed, nx, ny, k, nested_search):
    # (two matches fit almost any pair of point pairs: a degenerate problem no relative tolerance certifies fast)
    rng = np.random.default_rng(100 + seed)
    X, Y = tiny_problem(rng, nx, ny, k)
    reflection = bool(seed % 2)
    opt = brute_force_partial(X, Y, k, reflection=reflection)
    found = partial_search(X, Y, k, rtol=1e-5, reflection=reflection, nested=nested_search)
    assert found.certified
    assert found.lower_bound <= opt.energy + 1e-12
    assert opt.energy - 1e-12 <= found.energy <= opt.energy * (1 + 1e-5) + 1e-12


def test_inheriting_leaves_gives_the_same_optimum_for_fewer_solves():
    rng = np.random.default_rng(4)
    X, Y = tiny_problem(rng, 9, 8, 6)
    seed = seed_partial(X, Y, 6)
    runs = {}
    for inherit in (False, True):
        context = nested._Context(X, Y, 6, reflection=True, deadline=None, polish_iterations=20)
        outer = nested.RotationCubes(context, inherit=inherit)
        state = outer._state(1)
        state["rotation"][0], state["translation"][0], state["row_to_col"][0] = (seed.rotation, seed.translation,
                                                                                  seed.row_to_col)
        result = nested.search(outer, rtol=1e-4, chunk=nested.OUTER_CHUNK, incumbent=seed.energy,
                               incumbent_state=state)
        runs[inherit] = (result, context)
    (plain, c0), (inherited, c1) = runs[False], runs[True]
    assert plain.stop_reason == inherited.stop_reason == ["certified"]
    tol = 1e-4 * max(plain.upper[0], inherited.upper[0])
    assert abs(plain.upper[0] - inherited.upper[0]) <= tol
    assert inherited.lower[0] <= plain.upper[0] and plain.lower[0] <= inherited.upper[0]
    assert c1.inner_evaluations < c0.inner_evaluations


def test_a_symmetric_specimen_lists_its_other_pose():
    # Two-fold symmetric about z (each point and its half-turn image), moved, noisy, two points lost:
    # the half-turned pose fits as well as the returned one, and the result must say so.
    rng = np.random.default_rng(8)
    half = rng.normal(size=(7, 3)) * [1.5, 1.0, 0.5]
    X = np.r_[half, half * [-1.0, -1.0, 1.0]]
    R, t = expm(rng.normal(size=3)), rng.normal(size=3)
    Y = (X @ R.T + t + 0.01 * rng.normal(size=X.shape))[rng.permutation(14)][:12]
    result = align_partial(X, Y, matches=11, reflection=False, time_limit=60)
    assert result.certified
    assert result.alternatives, "the half-turned pose is not listed"
    other = result.alternatives[0]
    assert other.angle > 150.0 and not other.is_reflection
    assert result.energy * (1 - 1e-4) <= other.energy <= 1.5 * result.energy
    for pose in result.alternatives:
        # each stated energy is that of a matching at its motion: never below the best matching's there
        assert F(X, Y, 11, pose.rotation, pose.translation) <= pose.energy * (1 + 1e-9) + 1e-12
    energies = [pose.energy for pose in result.alternatives]
    assert energies == sorted(energies) and min(pose.angle for pose in result.alternatives) > 15.0
    assert PairAlignment.from_dict(result.to_dict()) == result


@pytest.mark.parametrize("limit", [0.05, 0.3, 0.8, 1.5])
def test_a_deadline_at_any_point_of_the_nested_search_leaves_a_valid_answer(limit):
    # (deadlines falling before, inside and between the inner searches of a round)
    rng = np.random.default_rng(9)
    X, Y = tiny_problem(rng, 40, 36, 16)
    result = align_partial(X, Y, matches=16, time_limit=limit)
    assert 0.0 <= result.lower_bound <= result.energy
    assert result.stop_reason in ("time limit", "certified")
    assert result.seconds <= limit + 1.0


@pytest.mark.parametrize("kind", sorted(CLOUDS))
def test_the_outer_anisotropic_bound_by_sampling(kind):
    # For a matching M and its optimal motion (R*, t*), every cube (c, h) holding r* has
    # E(R_c, ybar_M - R_c xbar_M, M) - E(R*, t*, M) <= Delta(c, h): the outer bound's chain for G(R_c).
    rng = np.random.default_rng(50 + sorted(CLOUDS).index(kind))
    X, Y = CLOUDS[kind](rng)
    X, Y = centred(X), centred(Y)
    context = nested._Context(X, Y, 5, reflection=True, deadline=None, polish_iterations=0)
    scale = float(np.sum(X * X) + np.sum(Y * Y))
    worst = 0.0
    for _ in range(200):
        k = int(rng.integers(2, 9))
        rows, cols = rng.permutation(len(X))[:k], rng.permutation(len(Y))[:k]
        A, B = X[rows], Y[cols]
        determinant = int(rng.choice([1, -1]))
        R = procrustes_rotation(A - A.mean(0), B - B.mean(0), determinant)

        def energy(M):
            d = (A - A.mean(0)) @ M.T - (B - B.mean(0))
            return float(np.sum(d * d))

        r_star = Rotation.from_matrix(determinant * R).as_rotvec()
        h = rng.choice([np.pi / 2, np.pi / 8, np.pi / 32, 1e-3])
        c = r_star + rng.uniform(-h, h, 3)
        R_c = determinant * rotations_from_exponential(c[None])[0]
        delta = float(context.anisotropic.deltas(c[None], R_c[None], h)[0])
        rise = energy(R_c) - energy(R)
        assert rise <= delta + 16 * k * np.finfo(float).eps * scale
        worst = max(worst, rise / delta)
    assert worst > 0.1
