"""Closest points: the k-d tree against scipy's cKDTree, and the distance grid's bracket by sampling."""

import numpy as np
import pytest
from registration_oracles import distance_rounding_bound

from morphoalign.registration.fragment.closest import (
    build_distance_grid,
    build_kdtree,
    build_model_index,
    exact_distances,
    grid_brackets,
    reference_distances,
)


def _model(rng, m=400):
    # A curved sheet with a few duplicated points (ties) and an outlier.
    u, v = rng.uniform(-1, 1, (2, m))
    X = np.c_[u, v, 0.3 * np.sin(2 * u) * v]
    return np.r_[X, X[:5], [[2.0, -1.5, 0.7]]]


def _queries(rng, k=2000):
    near = rng.uniform(-1.1, 1.1, (k, 3)) * [1, 1, 0.3]
    far = rng.normal(size=(k // 4, 3)) * 4.0
    return np.r_[near, far]


def test_kdtree_matches_ckdtree():
    rng = np.random.default_rng(0)
    M = _model(rng)
    Y = _queries(rng)
    index = build_model_index(M, grid_size=None)
    d2, which = exact_distances(index, Y)
    reference = reference_distances(M, Y)
    assert np.all(np.abs(d2 - reference) <= distance_rounding_bound(reference, power=2))
    # the index returned realises the distance
    assert np.all(np.abs(np.sum((M[which] - Y) ** 2, axis=1) - d2) <= distance_rounding_bound(d2, power=2))


def test_seeds_do_not_change_exact_distances():
    rng = np.random.default_rng(1)
    M = _model(rng)
    Y = _queries(rng, 500)
    index = build_model_index(M, grid_size=None)
    plain, _ = exact_distances(index, Y)
    seeded, _ = exact_distances(index, Y, rng.integers(0, len(M), len(Y)))
    assert np.array_equal(plain, seeded)


@pytest.mark.parametrize("leaf_size", [1, 3, 8, 64])
def test_tree_structure(leaf_size):
    rng = np.random.default_rng(2)
    M = _model(rng, 100)
    tree = build_kdtree(M, leaf_size)
    assert sorted(tree.index.tolist()) == list(range(len(M)))
    assert np.array_equal(tree.points, M[tree.index])
    leaves = tree.left < 0
    assert np.all(tree.end[leaves] - tree.start[leaves] <= leaf_size)
    for node in np.flatnonzero(~leaves):
        block = tree.points[tree.start[node]:tree.end[node]]
        assert np.allclose(tree.box[node], np.r_[block.min(0), block.max(0)])


@pytest.mark.parametrize("size", [2, 9, 32])
def test_grid_bracket_holds_everywhere(size):
    rng = np.random.default_rng(3)
    M = _model(rng)
    index = build_model_index(M, grid_size=size)
    Y = _queries(rng)
    exact = np.sqrt(reference_distances(M, Y))
    lower, upper, candidate = grid_brackets(index, Y)
    assert np.all(lower <= exact)
    assert np.all(exact <= upper + distance_rounding_bound(exact))
    direct = np.linalg.norm(Y - M[candidate], axis=1)
    assert np.all(np.abs(upper - direct) <= distance_rounding_bound(direct))
    if size >= 9:
        # the grid really is used: many brackets are far from trivial
        assert np.mean(lower > 0) > 0.3


def test_grid_nodes_round_down_and_error_bound():
    rng = np.random.default_rng(4)
    M = _model(rng)
    index = build_model_index(M, grid_size=24)
    grid = index.grid
    a = np.arange(grid.size)
    nodes = grid.origin + grid.spacing * np.stack(np.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)
    exact_nodes = np.sqrt(reference_distances(M, nodes))
    assert np.all(grid.distance.reshape(-1).astype(np.float64) <= exact_nodes)
    assert np.allclose(grid.distance.reshape(-1), exact_nodes, rtol=1e-6, atol=1e-12)
    # inside the grid the bracket is within s sqrt(3) of the exact distance on both sides
    inside = grid.origin + rng.uniform(0, grid.spacing * (grid.size - 1), (3000, 3))
    exact = np.sqrt(reference_distances(M, inside))
    lower, upper, _ = grid_brackets(index, inside)
    reach = grid.spacing * np.sqrt(3.0) * (1 + 1e-9)
    assert np.all(exact - lower <= reach)
    assert np.all(upper - exact <= reach)


def test_bad_grid_options():
    rng = np.random.default_rng(5)
    M = _model(rng, 20)
    tree = build_kdtree(M)
    with pytest.raises(ValueError, match="size"):
        build_distance_grid(M, tree, size=1)
    with pytest.raises(ValueError, match="margin"):
        build_distance_grid(M, tree, margin=-1.0)
    with pytest.raises(ValueError, match="model"):
        build_model_index(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="grid"):
        grid_brackets(build_model_index(M, grid_size=None), M)


@pytest.mark.parametrize("size", [8, 33])
def test_cells_find_the_exact_closest_point_within_the_candidates_ball(size):
    """Scanning the grid's cells from the grid's candidate gives the exact distance, near and far from the model."""
    from morphoalign.registration.fragment.closest import nearest_in_cells_nb

    rng = np.random.default_rng(3)
    M = _model(rng)
    Y = _queries(rng, 800)
    index = build_model_index(M, grid_size=size)
    lower, upper, candidate = grid_brackets(index, Y)
    reference = reference_distances(M, Y)
    grid = index.grid
    assert np.array_equal(np.sort(grid.cell_index), np.arange(len(M)))
    for y, up, j, d2_true in zip(Y, upper, candidate, reference):
        d2, k = nearest_in_cells_nb(*grid.cells, grid.origin, grid.spacing, grid.size, y[0], y[1], y[2], up * up, j)
        assert abs(d2 - d2_true) <= distance_rounding_bound(d2_true, power=2)
        assert abs(np.sum((M[k] - y) ** 2) - d2) <= distance_rounding_bound(d2, power=2)
