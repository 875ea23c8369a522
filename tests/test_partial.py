"""align_partial (qBnB and RPM-HTB) against brute force, and on damaged molars with known truth."""

from __future__ import annotations

import time

import numpy as np
import pytest
from partial_oracles import brute_force_partial, reports_its_energy
from scipy.spatial.transform import Rotation

from morphoalign.assignment import SOLVED, TIMED
from morphoalign.assignment.partial import STOP_OPTIMAL, STOP_TIME, partial_assignment
from morphoalign.errors import ParameterError
from morphoalign.registration.pair import align_pair
from morphoalign.registration.partial.evaluate import evaluate_boxes
from morphoalign.registration.partial.search import align_partial
from morphoalign.registration.rpm_htb.rigid import align_rpm_htb
from morphoalign.synthetic.damage import damaged_copy, protocol_pair


def expm(r):
    return Rotation.from_rotvec(r).as_matrix()


def tiny_problem(seed, nx, ny, k, mirror=False):
    """k shared points under a random rigid (or mirrored) motion, noise, unrelated extra points."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(nx, 3)) * [1.4, 1.0, 0.6]
    Y = rng.normal(size=(ny, 3))
    M = expm(rng.normal(size=3)) @ (np.diag([1.0, 1.0, -1.0]) if mirror else np.eye(3))
    Y[:k] = X[:k] @ M.T + 0.1 * rng.normal(size=(k, 3)) + rng.normal(size=3)
    return X, Y[rng.permutation(ny)]


def check_against_brute_force(X, Y, k, reflection, rtol=1e-3):
    opt = brute_force_partial(X, Y, k, reflection=reflection)
    q = align_partial(X, Y, matches=k, reflection=reflection, rtol=rtol, time_limit=60)
    assert q.certified and q.stop_reason == "certified"
    assert q.lower_bound <= opt.energy + 1e-12
    assert opt.energy - 1e-12 <= q.energy <= opt.energy + rtol * opt.energy + 1e-12
    assert q.matches == k and q.target_size == len(Y)
    assert q.is_reflection == (np.linalg.det(q.rotation) < 0)
    # the reported energy is that of the reported motion and matching, in the caller's coordinates
    assert reports_its_energy(q, X, Y)
    h = align_rpm_htb(X, Y, matches=k, reflection=reflection, grid_points=20)
    assert h.lower_bound <= opt.energy + 1e-12
    assert h.energy >= opt.energy - 1e-12
    assert reports_its_energy(h, X, Y)
    return opt, q, h


@pytest.mark.parametrize("shape", [(6, 6, 5), (5, 5, 4), (4, 4, 4)])
def test_rotations_match_brute_force(shape):
    X, Y = tiny_problem(sum(shape), *shape)
    check_against_brute_force(X, Y, shape[2], reflection=False)


def test_reflections_match_brute_force():
    X, Y = tiny_problem(3, 6, 6, 5, mirror=True)
    opt, q, _ = check_against_brute_force(X, Y, 5, reflection=True)
    assert opt.determinant == -1 and q.is_reflection
    rotations_only = brute_force_partial(X, Y, 5, reflection=False)
    assert rotations_only.energy > 2 * opt.energy  # the test is about the reflected optimum


def test_overlap_sets_the_number_of_matches_and_f1_is_the_bijective_energy():
    X, Y = tiny_problem(4, 5, 5, 5)
    full = align_partial(X, Y, overlap=1.0, time_limit=60)
    assert full.matches == 5 and full.certified
    assert full.energy == pytest.approx(align_pair(X, Y).energy, rel=2e-4)
    assert align_partial(X, Y, overlap=0.7, rtol=1e-2, time_limit=60).matches == 4  # round(0.7 * 5)


@pytest.mark.parametrize("bad, message", [
    (dict(matches=0), "matches"),
    (dict(matches=9), "matches"),
    (dict(matches=2, overlap=0.5), "exactly one"),
    (dict(), "exactly one"),
    (dict(overlap=1.5), "overlap"),
    (dict(matches=2, rtol=-1.0), "rtol"),
])
def test_bad_options_name_the_parameter(bad, message):
    X, Y = tiny_problem(5, 5, 4, 3)
    with pytest.raises(ValueError, match=message):
        align_partial(X, Y, **bad)


def test_an_unknown_method_is_named():
    from morphoalign.registration.pair import align_pair

    X, Y = tiny_problem(5, 5, 4, 3)
    with pytest.raises(ValueError, match="method"):
        align_pair(X, Y, matches=2, method="icp")


def test_bad_points():
    with pytest.raises(ValueError, match="P must have shape"):
        align_partial(np.zeros((4, 2)), np.zeros((4, 3)), matches=2)
    with pytest.raises(ValueError, match="Q contains NaN"):
        align_partial(np.zeros((4, 3)), np.full((4, 3), np.nan), matches=2)


@pytest.fixture
def molar(shared_data):
    from morphoalign.io.meshes import load_mesh
    from morphoalign.sampling import normalise, sample_surface

    mesh = load_mesh(shared_data / "teeth15" / "meshes" / "001.off")
    return normalise(sample_surface(mesh.vertices, mesh.faces, 24)).points


@pytest.mark.parametrize("outliers", ["separate", "mixed"])
def test_damaged_molar_is_recovered_at_the_true_overlap_and_not_bijectively(molar, outliers):
    """A molar and a copy with 25% of it replaced by debris, under a known rigid motion.

    At n_p = the true overlap the motion is recovered; forcing all n points to
    match (F = 1, the bijective problem) drags it towards the debris.
    """
    pair = damaged_copy(molar, np.random.default_rng(7), removed=0.25, outliers=outliers, noise=0.005)
    radius = float(np.sqrt(np.mean(np.sum(molar**2, axis=1))))
    partial = align_partial(pair.model, pair.scene, matches=pair.inliers, max_evaluations=20000)
    full = align_pair(pair.model, pair.scene)
    partial_error = pair.registration_error(partial.rotation, partial.translation)
    full_error = pair.registration_error(full.rotation, full.translation)
    assert partial.lower_bound <= partial.energy
    assert np.degrees(pair.rotation_error(partial.rotation)) < 2.0
    assert partial_error < 0.02 * radius
    # F = 1 is visibly worse: by more than an order of magnitude in the paper's error
    assert full_error > 10 * partial_error
    assert full_error > 0.1 * radius


def test_protocol_pairs_know_their_truth():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(40, 3))
    for test, level in (("noise", 0.0), ("deformation", 0.0), ("mixed", 0.5), ("separate", 0.5), ("occlusion", 0.2)):
        pair = protocol_pair(points, rng, test, level)
        assert pair.model.shape == pair.scene.shape == (40, 3)
        # the true motion has zero error on the noiseless, undeformed tests
        assert pair.registration_error(pair.rotation, pair.translation) < 1e-12
    assert protocol_pair(points, rng, "mixed", 1.0).inliers == 20
    with pytest.raises(ValueError, match="unknown test"):
        protocol_pair(points, rng, "shear", 0.1)


@pytest.mark.parametrize(("test", "level"), [("separate", 0.5), ("occlusion", 0.1), ("separate", 0.2)])
def test_translation_votes_find_an_exact_partial_match_among_outliers(test, level):
    """Half the true overlap among outlier clusters: principal axes mislead the start, the votes do not.

    The protocol's inliers match exactly, so the minimum is 0 and the search
    certifies at once when, and only when, its first incumbent is exact.
    """
    from morphoalign.registration.partial.seed import local_partial, seed_partial, vote_partial
    from morphoalign.sampling import normalise, sample_surface
    from morphoalign.synthetic.crowns import species_template

    crown = species_template("alpha")
    points = normalise(sample_surface(crown.vertices, crown.faces, 50)).points
    axes_misled = 0
    for seed in range(4):
        pair = protocol_pair(points, np.random.default_rng(seed), test, level)
        k = pair.inliers // 2
        X, Y = pair.model - pair.model.mean(0), pair.scene - pair.scene.mean(0)
        scale = float(np.sum(X * X))
        votes = vote_partial(X, Y, k, reflection=False)
        assert votes.energy <= 1e-20 * scale
        assert seed_partial(X, Y, k, reflection=False).energy <= votes.energy
        axes_misled += local_partial(X, Y, k, reflection=False).energy > 1e-6 * scale
        result = align_partial(pair.model, pair.scene, matches=k, reflection=False, max_evaluations=5000)
        assert result.certified
        assert pair.registration_error(result.rotation, result.translation) < 1e-9
    assert axes_misled >= 3  # the instances are ones where the principal-axis starts alone fail
    # deterministic
    again = vote_partial(X, Y, k, reflection=False)
    assert np.array_equal(again.row_to_col, votes.row_to_col) and again.energy == votes.energy


@pytest.mark.parametrize("which", ["P", "Q"])
@pytest.mark.parametrize("method", ["qbnb", "rpm-htb"])
def test_a_cloud_of_coincident_points_is_refused(which, method):
    rng = np.random.default_rng(0)
    same, spread = np.full((4, 3), 1.0 / 3.0), rng.normal(size=(6, 3))
    P, Q = (same, spread) if which == "P" else (spread, same)
    with pytest.raises(ParameterError) as info:
        align_pair(P, Q, matches=3, method=method, time_limit=5)
    assert info.value.parameter == which and "every point coincides" in str(info.value)


def test_a_deadline_is_kept_inside_the_assignment_kernel():
    # Past the deadline a solve stops at its next reading of the clock; its bound is still certified.
    rng = np.random.default_rng(1)
    C = rng.random((300, 320))
    exact = partial_assignment(C, 250)
    timed = partial_assignment(C, 250, deadline=time.perf_counter() - 1.0)
    assert exact.stop == STOP_OPTIMAL and timed.stop == STOP_TIME
    assert timed.cost == np.inf and 0 < timed.augmentations < 250
    assert timed.lower <= exact.cost


def test_a_deadline_is_kept_inside_a_batch_of_boxes():
    X, Y = tiny_problem(3, 40, 45, 30)
    X, Y = X - X.mean(0), Y - Y.mean(0)
    rotations, translations = np.tile(np.eye(3), (200, 1, 1)), np.zeros((200, 3))
    args = (X, Y, 30, rotations, translations, np.zeros(200), np.inf, np.full(200, -1), np.zeros((0, len(Y))))
    timed = evaluate_boxes(*args, deadline=time.perf_counter() - 1.0)
    # the clock is read every CLOCK_EVERY cost entries: a few boxes are solved, then every one left is TIMED
    first = int(np.argmax(timed.status == TIMED))
    assert 0 < first < 200 and np.all(timed.status[:first] == SOLVED) and np.all(timed.status[first:] == TIMED)
    assert np.all(np.isnan(timed.lower[first + 1:])) and np.all(timed.value[first:] == np.inf)
    assert np.all(evaluate_boxes(*args).status == SOLVED)


def test_the_partial_search_keeps_a_short_time_limit():
    """The seed and the search both stop at the deadline: a limit far below what the whole search needs."""
    rng = np.random.default_rng(2)
    X = rng.normal(size=(300, 3))
    Y = np.r_[X[:220] @ expm([0.3, -0.2, 0.9]).T, rng.normal(size=(80, 3))]
    align_pair(X[:12], Y[:14], matches=8, time_limit=5)  # compiled beforehand
    start = time.perf_counter()
    result = align_pair(X, Y, matches=220, rtol=0.0, atol=0.0, time_limit=0.2)
    elapsed = time.perf_counter() - start
    assert result.stop_reason == "time limit" and not result.certified
    # one refinement step and one start's worth of work past the limit at most (about 0.1 s here)
    assert elapsed < 2.0
    assert reports_its_energy(result, X, Y)
