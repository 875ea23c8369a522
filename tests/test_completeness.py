"""Damaged specimens of a partial study: coverage, the reference, the landmark tree and missing landmarks."""

import networkx as nx
import numpy as np
from registration_oracles import random_rotation

from morphoalign.collection.completeness import (
    SPACING_FACTOR,
    coverage,
    damaged_specimens,
    prefer_complete,
    preferred_reference,
    sample_spacing,
)
from morphoalign.collection.export import read_landmarks_csv, write_landmarks_csv
from morphoalign.collection.landmarks import tree_correspondences
from morphoalign.collection.sync import minimum_spanning_tree
from morphoalign.sampling import farthest_point_sampling


def _surface(rng, m):
    u, v = rng.uniform(-1, 1, (2, m))
    return np.c_[u, v, 0.3 * np.sin(2.0 * u) * np.cos(1.5 * v)]


def _study(seed=0, n=120, damaged=("d1",), kept=0.7):
    """Five specimens of one surface, each in its own pose; the damaged ones cut by the plane x = const.

    Edges carry the true motions (as a solved partial study's pairs do) and a
    matching of some of the points both have (the rest ``-1``).
    """
    rng = np.random.default_rng(seed)
    dense = _surface(rng, 6000)
    ids = ["c1", "c2", "c3", "d1", "c4"]
    clouds, truth, poses = {}, {}, {}
    for i in ids:
        part = dense[dense[:, 0] <= np.quantile(dense[:, 0], kept)] if i in damaged else dense
        x = part[farthest_point_sampling(part, n)]
        R, t = random_rotation(rng), rng.normal(size=3)
        clouds[i], truth[i], poses[i] = x @ R.T + t, x, (R, t)
    graph = nx.Graph()
    graph.add_nodes_from(ids)
    for a_pos, a in enumerate(ids):
        for b in ids[a_pos + 1:]:
            (Ra, ta), (Rb, tb) = poses[a], poses[b]
            R = Rb @ Ra.T  # x_b = R x_a + t
            t = tb - R @ ta
            # Match a's points to b's nearest true point when it is within two spacings.
            d = np.linalg.norm(truth[a][:, None] - truth[b][None], axis=2)
            nearest = np.argmin(d, axis=1)
            close = d[np.arange(n), nearest] <= SPACING_FACTOR * sample_spacing(truth[b])
            permutation = np.where(close, nearest, -1)
            # A matching of a fixed count leaves points unmatched even where both have surface.
            permutation[rng.random(n) < 0.2] = -1
            graph.add_edge(a, b, rotation=R, translation=t, source=a, permutation=permutation,
                           distance=1.0 + 0.01 * (a_pos + ids.index(b)))
    return ids, graph, clouds, truth


def test_a_cut_specimen_is_covered_less_and_found_damaged():
    ids, graph, clouds, _ = _study()
    covered = coverage(graph, clouds)
    assert all(covered[i] >= 0.9 for i in ids if i != "d1")
    assert covered["d1"] <= 0.8
    assert damaged_specimens(covered) == ["d1"]


def test_an_intact_study_has_no_damaged_specimen():
    ids, graph, clouds, _ = _study(damaged=())
    assert damaged_specimens(coverage(graph, clouds)) == []


def test_the_reference_is_complete_even_when_a_damaged_specimen_is_the_medoid():
    ids = ["a", "b", "c"]
    distances = np.array([[0, 2.0, 2.0], [2.0, 0, 0.5], [2.0, 0.5, 0]])
    assert preferred_reference(ids, distances, []) == "b"
    assert preferred_reference(ids, distances, ["b"]) == "c"
    assert preferred_reference(ids, distances, ids) == "b"  # none complete: the plain medoid


def test_damaged_specimens_are_leaves_of_the_preferred_tree():
    ids, graph, _, _ = _study(damaged=("d1", "c2"))
    # Make the damaged specimens the closest pair of all, so a plain tree would join them.
    graph.edges["c2", "d1"]["distance"] = 0.0
    graph.edges["c1", "d1"]["distance"] = 0.1
    assert minimum_spanning_tree(graph).degree["d1"] >= 2
    tree = minimum_spanning_tree(prefer_complete(graph, ["d1", "c2"]))
    assert tree.degree["d1"] == 1 and tree.degree["c2"] == 1
    assert not tree.has_edge("c2", "d1")


def test_landmarks_a_damaged_specimen_lacks_are_missing_and_the_rest_kept():
    ids, graph, clouds, truth = _study(seed=1)
    tree = prefer_complete(graph, ["d1"])
    found = tree_correspondences(tree, "c1", clouds=clouds, on_surface=True)
    reference = truth["c1"]
    beyond = reference[:, 0] > truth["d1"][:, 0].max() + 2 * sample_spacing(truth["d1"])
    inside = reference[:, 0] < truth["d1"][:, 0].max() - 2 * sample_spacing(truth["d1"])
    # Where d1 has no surface its landmarks are missing; well inside its surface they are kept.
    assert found.filled["d1"][beyond].all()
    assert not found.filled["d1"][inside].any()
    # Complete specimens keep (nearly) every landmark: one hung on d1 would have lost the cut ones.
    for i in ("c2", "c3", "c4"):
        assert found.filled[i].mean() <= 0.05
    # Without the surface test every completed landmark is flagged: many more.
    plain = tree_correspondences(tree, "c1", clouds=clouds)
    assert sum(plain.filled[i].sum() for i in ids) > sum(found.filled[i].sum() for i in ids)


def test_missing_landmarks_are_na_in_the_wide_csv(tmp_path):
    landmarks = {"a": np.arange(6.0).reshape(2, 3), "b": np.arange(6.0, 12.0).reshape(2, 3)}
    missing = {"a": np.array([False, True]), "b": np.array([False, False])}
    write_landmarks_csv(tmp_path / "l.csv", ["a", "b"], landmarks, missing)
    assert "NA,NA,NA" in (tmp_path / "l.csv").read_text()
    ids, values = read_landmarks_csv(tmp_path / "l.csv")
    assert ids == ["a", "b"]
    assert np.isnan(values[0, 1]).all() and np.array_equal(values[0, 0], landmarks["a"][0])
    assert np.array_equal(values[1], landmarks["b"])
