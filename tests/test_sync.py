"""Synchronisation of pairwise O(3) transforms (mst and spectral) against known ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from collection_fixtures import random_orthogonal
from scipy.spatial.transform import Rotation

from morphoalign.collection.landmarks import (
    graph_at_poses,
    landmarks_in_common_frame,
    matching_at_pose,
    tree_correspondences,
)
from morphoalign.collection.sync import (
    MIN_CONNECTIVITY,
    MIN_RELIABILITY,
    NEAR_EQUAL_POSE,
    OUTLIER_FLOOR_DEGREES,
    SynchronisationWarning,
    algebraic_connectivity,
    alignment_graph,
    consistency_residuals,
    edge_permutation,
    edge_poses,
    edge_reliability,
    edge_residuals,
    edge_rotation,
    edge_weights,
    flag_outliers,
    minimum_spanning_tree,
    outlier_threshold,
    project_orthogonal,
    rotation_angle,
    synchronise,
)
from morphoalign.errors import MorphoalignError
from morphoalign.registration.result import OtherPose, PairAlignment


def _alignment(rotation: np.ndarray, permutation: np.ndarray, energy: float) -> PairAlignment:
    return PairAlignment(
        rotation=rotation, translation=np.zeros(3), permutation=permutation, energy=energy,
        lower_bound=energy, gap=0.0, certified=True, is_reflection=bool(np.linalg.det(rotation) < 0),
        evaluations=1, evaluations_per_depth=[1], seconds=0.0, method="local", bound="none",
    )


def _noisy(rotation: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    return project_orthogonal(rotation + rng.normal(scale=noise, size=(3, 3)), proper=np.linalg.det(rotation) > 0)


def synthetic_pairs(n: int, *, seed: int = 0, noise: float = 0.0, mirrored=(), k: int = 6):
    """Pairs from known world orientations ``W_i`` (``R_ij = W_j^T W_i``) and point orders.

    Specimen ``i``'s cloud is ``base[order_i]`` in its own pose, so the
    true bijection from ``i`` to ``j`` is ``inverse(order_j)[order_i]``.
    """
    rng = np.random.default_rng(seed)
    ids = [f"x{t:02d}" for t in range(n)]
    world = {i: random_orthogonal(rng, mirrored=t in mirrored) for t, i in enumerate(ids)}
    orders = {i: rng.permutation(k) for i in ids}
    energies = {}
    pairs = {}
    for a_pos, a in enumerate(ids):
        for b in ids[a_pos + 1:]:
            inverse_b = np.argsort(orders[b])
            energy = float(rng.uniform(0.01, 0.05))
            pairs[(a, b)] = _alignment(_noisy(world[b].T @ world[a], rng, noise), inverse_b[orders[a]], energy)
            energies[(a, b)] = energy
    return ids, world, orders, pairs


def _frame_errors(transforms, world, reference):
    """``||T_i - W_ref^T W_i||_F`` for each specimen (the truth expressed in the reference frame)."""
    return {i: float(np.linalg.norm(transforms[i] - world[reference].T @ world[i])) for i in transforms}


@pytest.mark.parametrize("method", ["spectral", "mst"])
def test_exact_pairs_give_exact_frames(method):
    ids, world, _, pairs = synthetic_pairs(7, mirrored={2, 5})
    result = synchronise(alignment_graph(ids, pairs), "x03", method)
    errors = _frame_errors(result.transforms, world, "x03")
    assert max(errors.values()) < 1e-9
    assert np.allclose(result.transforms["x03"], np.eye(3))
    expected_mirrored = {i: bool(np.linalg.det(world["x03"].T @ world[i]) < 0) for i in ids}
    assert result.mirrored == expected_mirrored
    assert sum(result.mirrored.values()) == 2
    assert max(result.residuals.values()) < 1e-9
    assert result.outliers == []


@pytest.mark.parametrize("method", ["spectral", "mst"])
def test_reference_transform_is_exactly_the_identity(method):
    ids, _, _, pairs = synthetic_pairs(8, seed=4, noise=0.05, mirrored={1, 6})
    for reference in ("x00", "x06"):
        result = synchronise(alignment_graph(ids, pairs), reference, method)
        assert np.array_equal(result.transforms[reference], np.eye(3))
        assert result.mirrored[reference] is False


@pytest.mark.parametrize("method, tolerance", [("spectral", 0.06), ("mst", 0.25)])
def test_noisy_pairs_stay_close(method, tolerance):
    """Noise of 0.02 per matrix entry on every edge (about 0.04 Frobenius after projection).

    The tree composes the noise of up to a few edges; the spectral method
    averages all 45 edges, so its frames are tighter.
    """
    ids, world, _, pairs = synthetic_pairs(10, seed=1, noise=0.02, mirrored={4})
    result = synchronise(alignment_graph(ids, pairs), "x00", method)
    errors = _frame_errors(result.transforms, world, "x00")
    assert max(errors.values()) < tolerance
    for t in result.transforms.values():
        assert np.allclose(t @ t.T, np.eye(3), atol=1e-12)


def test_spectral_survives_corrupted_edges_that_break_the_tree():
    """Three wrong edges, made the closest pairs so the MST must use them."""
    ids, world, _, pairs = synthetic_pairs(12, seed=2, noise=0.01, mirrored={3, 8})
    rng = np.random.default_rng(7)
    corrupted = [("x01", "x05"), ("x02", "x09"), ("x04", "x10")]
    for key in corrupted:
        good = pairs[key]
        pairs[key] = _alignment(random_orthogonal(rng, mirrored=True) @ good.rotation, good.permutation, 1e-4)
    graph = alignment_graph(ids, pairs)
    tree_edges = {tuple(sorted(e)) for e in minimum_spanning_tree(graph).edges}
    assert set(corrupted) <= tree_edges

    with pytest.warns(SynchronisationWarning, match="placed against"):  # the composed bad edges show
        mst = synchronise(graph, "x00", "mst")
    spectral = synchronise(graph, "x00", "spectral")
    mst_errors = _frame_errors(mst.transforms, world, "x00")
    spectral_errors = _frame_errors(spectral.transforms, world, "x00")
    assert max(mst_errors.values()) > 0.5  # the tree composes the bad edges
    assert max(spectral_errors.values()) < 0.1
    truth_mirrored = {i: bool(np.linalg.det(world["x00"].T @ world[i]) < 0) for i in ids}
    assert spectral.mirrored == truth_mirrored
    assert mst.mirrored != truth_mirrored


def test_residuals_and_outliers_point_at_a_bad_specimen():
    ids, world, _, pairs = synthetic_pairs(10, seed=3, noise=0.005)
    rng = np.random.default_rng(0)
    for key in list(pairs):
        if "x06" in key:  # every alignment of x06 is wrong
            pairs[key] = _alignment(random_orthogonal(rng), pairs[key].permutation, 0.03)
    with pytest.warns(SynchronisationWarning, match="x06"):
        result = synchronise(alignment_graph(ids, pairs), "x00", "spectral")
    assert result.outliers == ["x06"]
    assert result.residuals["x06"] == max(result.residuals.values())


def test_flag_outliers_robust_threshold_and_floor():
    assert flag_outliers({"a": 3.0, "b": 3.3, "c": 2.7, "d": 3.0, "e": 40.0}) == ["e"]
    # Far above the others in relative terms but under the absolute floor (degrees).
    assert flag_outliers({"a": 0.01, "b": 0.011, "c": 0.009, "d": 0.01, "e": 5.0}) == []
    assert flag_outliers({"a": 20.0, "b": 20.0, "c": 20.0}) == []
    assert outlier_threshold({"a": 0.0, "b": 0.0, "c": 0.0}) == OUTLIER_FLOOR_DEGREES


def test_residuals_are_degrees_and_blame_the_misplaced_specimen():
    ids, world, _, pairs = synthetic_pairs(4, seed=4)
    graph = alignment_graph(ids, pairs)
    transforms = {i: world["x00"].T @ world[i] for i in ids}
    turn = Rotation.from_rotvec([0.0, 0.0, np.radians(30.0)]).as_matrix()
    transforms["x02"] = transforms["x02"] @ turn  # x02 placed 30 degrees off its three edges
    per_edge = edge_residuals(graph, transforms)
    for (a, b), angle in per_edge.items():
        assert angle == pytest.approx(30.0 if "x02" in (a, b) else 0.0, abs=1e-9)
    residuals = consistency_residuals(graph, transforms)
    # the median over each specimen's own edges: x02 disagrees with all of its edges,
    # the others with one of three
    assert residuals["x02"] == pytest.approx(30.0)
    assert all(residuals[i] == pytest.approx(0.0, abs=1e-9) for i in ("x00", "x01", "x03"))
    transforms["x02"] = -transforms["x02"]  # now mirrored against its edges: no rotation reaches it
    assert consistency_residuals(graph, transforms)["x02"] == 180.0


def test_rotation_angle_against_scipy():
    rng = np.random.default_rng(11)
    for _ in range(20):
        r = Rotation.random(random_state=rng)
        assert rotation_angle(r.as_matrix()) == pytest.approx(np.degrees(r.magnitude()), abs=1e-9)
    assert rotation_angle(np.eye(3)) == 0.0
    assert rotation_angle(np.diag([1.0, 1.0, -1.0])) == 180.0
    tiny = Rotation.from_rotvec([1e-9, 0.0, 0.0]).as_matrix()
    assert rotation_angle(tiny) == pytest.approx(np.degrees(1e-9), rel=1e-6)  # no arccos precision loss


def test_weights_keep_every_tree_edge_in_play():
    """Distances spread over twelve orders of magnitude: no weight vanishes, tree edges keep >= 1/2."""
    ids, _, _, pairs = synthetic_pairs(6, seed=9)
    for (a, b), p in pairs.items():
        p.energy = 3e-5 if "x05" in (a, b) else 1e-12
    graph = alignment_graph(ids, pairs)
    weights = edge_weights(graph)
    assert min(weights.values()) > 0
    for u, v in minimum_spanning_tree(graph).edges:
        assert weights.get((u, v), weights.get((v, u))) >= 0.5


def _uneven(pairs, groups, inside=1e-12, between=3e-5):
    for (a, b), p in pairs.items():
        p.energy = inside if groups(a) == groups(b) else between
    return pairs


@pytest.mark.parametrize("odd", [{"x05"}, {"x05", "x06"}])
def test_uneven_distances_lose_no_specimen(odd):
    """Copies sampled alike (energies ~1e-12) beside one or two sampled apart (energies ~3e-5): the
    Gaussian distance kernel gave the odd ones zero weight, and their frames were arbitrary."""
    ids, world, _, pairs = synthetic_pairs(7, seed=10, mirrored={2, 5})
    pairs = _uneven(pairs, lambda i: i in odd)
    result = synchronise(alignment_graph(ids, pairs), "x00", "spectral")
    assert max(_frame_errors(result.transforms, world, "x00").values()) < 1e-9
    assert result.outliers == [] and result.warnings == []
    assert max(result.edge_residuals.values()) < 1e-6


def test_algebraic_connectivity():
    nodes = ["a", "b", "c", "d"]
    complete = [(u, v) for k, u in enumerate(nodes) for v in nodes[k + 1:]]
    assert algebraic_connectivity(nodes, complete, np.ones(6)) == pytest.approx(4 / 3)
    assert algebraic_connectivity(nodes, complete[:3], np.ones(3)) > 0  # a star is connected
    assert algebraic_connectivity(nodes, [("a", "b"), ("c", "d")], np.ones(2)) == pytest.approx(0.0, abs=1e-12)
    weak = [1.0, 1e-9, 1e-9, 1e-9, 1e-9, 1.0]  # {a, b} and {c, d} joined by tiny weights
    assert algebraic_connectivity(nodes, complete, np.array(weak)) < 1e-8


def test_weak_connectivity_warns_and_starts_from_the_tree():
    ids, world, _, pairs = synthetic_pairs(8, seed=12, mirrored={3}, noise=0.01)
    graph = alignment_graph(ids, pairs)
    with pytest.warns(SynchronisationWarning, match="weakly connected"):
        forced = synchronise(graph, "x00", "spectral", min_connectivity=2.0)  # above any graph's value
    assert len(forced.warnings) == 1 and "minimum spanning tree" in forced.warnings[0]
    normal = synchronise(graph, "x00", "spectral")
    assert normal.warnings == [] and normal.connectivity >= MIN_CONNECTIVITY
    # both end at the same refined optimum of the weighted agreement
    for i in ids:
        assert np.linalg.norm(forced.transforms[i] - normal.transforms[i]) < 1e-6


def test_edge_direction_helpers():
    ids, world, _, pairs = synthetic_pairs(3, seed=5)
    graph = alignment_graph(ids, pairs)
    assert np.array_equal(edge_rotation(graph, "x00", "x01"), pairs[("x00", "x01")].rotation)
    assert np.array_equal(edge_rotation(graph, "x01", "x00"), pairs[("x00", "x01")].rotation.T)
    forward = edge_permutation(graph, "x00", "x01")
    backward = edge_permutation(graph, "x01", "x00")
    assert np.array_equal(backward[forward], np.arange(len(forward)))


def test_tree_correspondences_give_one_landmark_order():
    ids, world, orders, pairs = synthetic_pairs(6, seed=6, k=9, mirrored={1})
    base = np.random.default_rng(1).normal(size=(9, 3))
    clouds = {i: base[orders[i]] @ world[i] for i in ids}  # world[i] maps own pose -> world: own = world^T x
    graph = alignment_graph(ids, pairs)
    corr = tree_correspondences(graph, "x02")
    assert np.array_equal(corr.order["x02"], np.arange(9))
    for i in ids:
        # Landmark l of every specimen is the same base point as the reference's landmark l.
        assert np.array_equal(orders[i][corr.order[i]], orders["x02"])
    sync = synchronise(graph, "x02", "mst")
    marks = landmarks_in_common_frame(clouds, sync.transforms, corr.order)
    for i in ids:
        assert np.allclose(marks[i], marks["x02"], atol=1e-12)
    assert len(corr.tree_edges) == len(ids) - 1


def test_unknown_reference_and_disconnected_graph_are_user_errors():
    ids, _, _, pairs = synthetic_pairs(4, seed=7)
    with pytest.raises(MorphoalignError, match="reference: 'nope' is not a specimen"):
        synchronise(alignment_graph(ids, pairs), "nope", "spectral")
    partial = {k: v for k, v in pairs.items() if "x03" not in k}
    with pytest.raises(MorphoalignError, match="not connected"):
        synchronise(alignment_graph(ids, partial), "x00", "spectral")
    with pytest.raises(MorphoalignError, match="method: must be one of spectral, mst"):
        synchronise(alignment_graph(ids, pairs), "x00", "svd")


def test_project_orthogonal_determinants():
    rng = np.random.default_rng(8)
    m = rng.normal(size=(3, 3))
    for proper, det in ((True, 1.0), (False, -1.0)):
        q = project_orthogonal(m, proper=proper)
        assert np.allclose(q @ q.T, np.eye(3))
        assert np.linalg.det(q) == pytest.approx(det)
    # The projection of an orthogonal matrix is itself.
    r = random_orthogonal(rng, mirrored=True)
    assert np.allclose(project_orthogonal(r), r)


def test_minimum_spanning_tree_matches_brute_force():
    import itertools

    import networkx as nx

    ids, _, _, pairs = synthetic_pairs(6, seed=13)
    graph = alignment_graph(ids, pairs)
    tree = minimum_spanning_tree(graph)
    weight = sum(graph.edges[e]["distance"] for e in tree.edges)
    best = np.inf
    for subset in itertools.combinations(graph.edges, 5):
        candidate = nx.Graph(subset)
        if candidate.number_of_nodes() == 6 and nx.is_tree(candidate):
            best = min(best, sum(graph.edges[e]["distance"] for e in subset))
    assert tree.number_of_edges() == 5 and weight == pytest.approx(best)
    # identical specimens (zero distances) stay edges of the tree
    for p in pairs.values():
        p.energy = 0.0
    assert minimum_spanning_tree(alignment_graph(ids, pairs)).number_of_edges() == 5


def _flip(rotation: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``rotation`` composed with a half turn about ``axis`` of the source's frame: the other pose of a
    shape symmetric under that half turn."""
    return rotation @ Rotation.from_rotvec(np.pi * axis / np.linalg.norm(axis)).as_matrix()


def _ambiguous_specimen(with_alternatives: bool):
    """Seven specimens; four of x03's six pairs return a half-turned pose as their best, the true one 3% worse."""
    ids, world, _, pairs = synthetic_pairs(7, seed=21, mirrored={4})
    rng = np.random.default_rng(3)
    wrong = [("x00", "x03"), ("x01", "x03"), ("x02", "x03"), ("x03", "x04")]
    for key in wrong:
        p = pairs[key]
        true = p.rotation
        p.rotation = _flip(true, rng.normal(size=3))
        if with_alternatives:
            p.alternatives = [OtherPose(rotation=true, translation=np.zeros(3), energy=1.03 * p.energy, angle=180.0)]
    return ids, world, pairs, wrong


def test_edge_reliability():
    base = {"energy": 2.0, "certified": True, "lower_bound": 2.0, "alternatives": []}
    pose = (np.eye(3), np.zeros(3))
    assert edge_reliability(base) == 1.0
    assert edge_reliability({**base, "certified": False, "lower_bound": 1.0}) == pytest.approx(0.5)
    assert edge_reliability({**base, "certified": False, "lower_bound": 0.0}) == MIN_RELIABILITY
    # an other pose 5% above the best: half of the margin at which it stops counting against the pair
    near = 2.0 * (1.0 + NEAR_EQUAL_POSE / 2)
    assert edge_reliability({**base, "alternatives": [(*pose, near)]}) == pytest.approx(0.5)
    assert edge_reliability({**base, "alternatives": [(*pose, 2.0)]}) == MIN_RELIABILITY
    assert edge_reliability({**base, "alternatives": [(*pose, 2.0 * (1 + 2 * NEAR_EQUAL_POSE))]}) == 1.0
    both = {**base, "certified": False, "lower_bound": 1.0, "alternatives": [(*pose, near)]}
    assert edge_reliability(both) == pytest.approx(0.25)


def test_near_equal_poses_are_chosen_by_the_collection():
    """A specimen whose pairs mostly return the wrong one of two near-equal poses: the frames take the other
    pose, which agrees with its unambiguous pairs, and say so."""
    ids, world, pairs, wrong = _ambiguous_specimen(with_alternatives=True)
    graph = alignment_graph(ids, pairs)
    for a, b in wrong:
        forward, backward = edge_poses(graph, a, b), edge_poses(graph, b, a)
        assert len(forward) == 2 and np.array_equal(backward[1][0], forward[1][0].T)
    with pytest.warns(SynchronisationWarning, match="near-equal other pose"):
        result = synchronise(graph, "x00", "spectral")
    assert max(_frame_errors(result.transforms, world, "x00").values()) < 1e-9
    assert result.other_poses == {key: 1 for key in wrong}
    assert max(result.edge_residuals.values()) < 1e-6  # the residuals are those of the poses used
    assert result.outliers == [] and len(result.warnings) == 1


def test_without_the_other_poses_the_majority_of_wrong_pairs_wins():
    """The control of the test above: the same pairs without their other poses place x03 half-turned."""
    ids, world, pairs, _ = _ambiguous_specimen(with_alternatives=False)
    with pytest.warns(SynchronisationWarning, match="x03"):
        result = synchronise(alignment_graph(ids, pairs), "x00", "spectral")
    assert _frame_errors(result.transforms, world, "x00")["x03"] > 1.0
    assert result.other_poses == {}


def test_an_outlier_whose_pairs_are_all_unproven_is_said_to_be_so():
    """The flag reads differently when none of the specimen's pairs is certified: the pairs may be the wrong ones."""
    ids, world, pairs, _ = _ambiguous_specimen(with_alternatives=False)
    for (a, b), p in pairs.items():
        if "x03" in (a, b):
            p.certified, p.lower_bound, p.gap = False, 0.0, p.energy
    with pytest.warns(SynchronisationWarning, match="x03"):
        result = synchronise(alignment_graph(ids, pairs), "x00", "spectral")
    assert result.outliers == ["x03"]
    assert "x03 (180 degrees; none of its pairs is proven" in result.warnings[-1]
    ids, world, pairs, _ = _ambiguous_specimen(with_alternatives=False)
    with pytest.warns(SynchronisationWarning, match="x03"):
        certified = synchronise(alignment_graph(ids, pairs), "x00", "spectral")
    assert "none of its pairs" not in certified.warnings[-1]


def test_far_other_poses_are_not_candidates():
    ids, world, pairs, wrong = _ambiguous_specimen(with_alternatives=True)
    for key in wrong:
        other = pairs[key].alternatives[0]
        other.energy = (1.0 + 2 * NEAR_EQUAL_POSE) * pairs[key].energy
    graph = alignment_graph(ids, pairs)
    assert all(len(edge_poses(graph, a, b)) == 1 for a, b in wrong)
    with pytest.warns(SynchronisationWarning, match="x03"):
        assert synchronise(graph, "x00", "spectral").other_poses == {}


def test_landmarks_cross_a_pair_at_the_pose_the_frames_gave_it():
    """A pair whose best pose is wrong and whose matching belongs to it: at the other pose the frames chose, the
    matching is recomputed there (the true one), so landmarks composed across the pair are the same points."""
    rng = np.random.default_rng(4)
    base = rng.normal(size=(12, 3))
    truth = random_orthogonal(rng)
    order = rng.permutation(12)
    clouds = {"a": base, "b": (base @ truth.T + [0.5, 0.0, 0.0])[order]}
    true_permutation = np.argsort(order)  # a's point i is b's point true_permutation[i]
    found = matching_at_pose(clouds["a"], clouds["b"], truth, np.array([0.5, 0.0, 0.0]), 10)
    matched = found >= 0
    assert matched.sum() == 10 and np.array_equal(found[matched], true_permutation[matched])
    wrong = PairAlignment(
        rotation=_flip(truth, rng.normal(size=3)), translation=np.zeros(3), permutation=rng.permutation(12),
        energy=1.0, lower_bound=1.0, gap=0.0, certified=True, is_reflection=False, evaluations=1,
        evaluations_per_depth=[1], seconds=0.0, method="qbnb", bound="none",
        alternatives=[OtherPose(rotation=truth, translation=np.array([0.5, 0.0, 0.0]), energy=1.01, angle=180.0)])
    posed = graph_at_poses(alignment_graph(["a", "b"], {("a", "b"): wrong}), {("a", "b"): 1}, clouds)
    assert np.array_equal(edge_rotation(posed, "a", "b"), truth)
    assert np.array_equal(edge_permutation(posed, "a", "b"), true_permutation)
