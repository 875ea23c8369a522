import numpy as np
import pytest
import trimesh

from morphoalign.io.meshes import load_mesh
from morphoalign.sampling import (
    farthest_point_sampling,
    normalise,
    sample_specimen,
    sample_surface,
    sample_vertices,
)


def _covering_radius(points, sample):
    d = np.linalg.norm(points[:, None, :] - sample[None, :, :], axis=2)
    return d.min(axis=1).max()


def _uneven_plate():
    """A 2 x 1 plate: the left half meshed with a 60 x 60 grid, the right with 3 x 3."""
    def grid(x0, x1, nx, ny):
        xs, ys = np.linspace(x0, x1, nx + 1), np.linspace(0, 1, ny + 1)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        v = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
        idx = np.arange(v.shape[0]).reshape(nx + 1, ny + 1)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        f = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
        return v, f
    v1, f1 = grid(0.0, 1.0, 60, 60)
    v2, f2 = grid(1.0, 2.0, 3, 3)
    return np.r_[v1, v2], np.r_[f1, f2 + len(v1)]


def test_fps_deterministic_and_distinct():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(2000, 3))
    a = farthest_point_sampling(pts, 100)
    b = farthest_point_sampling(pts.copy(), 100)
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a)) == 100
    # each chosen point was the farthest from those before it
    for i in (1, 10, 99):
        d = np.linalg.norm(pts[:, None] - pts[a[:i]][None], axis=2).min(axis=1)
        assert d[a[i]] == pytest.approx(d.max())


def test_surface_sample_deterministic_and_seeded():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    a = sample_surface(mesh.vertices, mesh.faces, 50, seed=7)
    b = sample_surface(mesh.vertices, mesh.faces, 50, seed=7)
    c = sample_surface(mesh.vertices, mesh.faces, 50, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # points lie on the surface (within the flat-triangle chord error)
    r = np.linalg.norm(a, axis=1)
    assert np.all((r > 0.98) & (r <= 1.0 + 1e-12))


def test_nested_resolutions():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    fine = sample_surface(mesh.vertices, mesh.faces, 120)
    coarse = sample_surface(mesh.vertices, mesh.faces, 30)
    np.testing.assert_array_equal(fine[:30], coarse)
    fine_v = sample_vertices(mesh.vertices, 120)
    np.testing.assert_array_equal(fine_v[:30], sample_vertices(mesh.vertices, 30))


def test_surface_sampling_follows_area_not_vertices():
    v, f = _uneven_plate()
    k = 100
    surf = sample_surface(v, f, k)
    vert = sample_vertices(v, k)
    right_surface = np.count_nonzero(surf[:, 0] > 1.0)
    right_vertex = np.count_nonzero(vert[:, 0] > 1.0 + 1e-9)
    # the two halves have equal area: surface sampling splits roughly evenly
    assert 0.4 * k <= right_surface <= 0.6 * k
    # vertex FPS can only use the 12 vertices inside the coarse half
    assert right_vertex <= 12


@pytest.mark.parametrize("k", [5, 16, 40])
def test_covering_radius_within_twice_optimal(k):
    # 1-D grid of 1,001 points on [0, 1]: the optimal k-centre radius is known exactly
    m = 1001
    pts = np.c_[np.linspace(0.0, 1.0, m), np.zeros(m), np.zeros(m)]
    step = 1.0 / (m - 1)
    optimal = np.ceil((m / k - 1) / 2) * step  # each centre covers at most 2r/step + 1 grid points
    chosen = pts[farthest_point_sampling(pts, k)]
    assert _covering_radius(pts, chosen) <= 2 * optimal + 1e-12


def test_covering_radius_on_square_grid():
    # 2-D 40 x 40 grid, k = 16: a 4 x 4 lattice of centres covers with radius sqrt(2) * 5 steps
    xs = np.arange(40.0)
    X, Y = np.meshgrid(xs, xs)
    pts = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    upper_on_optimal = np.hypot(4.5, 4.5)
    chosen = pts[farthest_point_sampling(pts, 16)]
    assert _covering_radius(pts, chosen) <= 2 * upper_on_optimal


def test_normalise():
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(30, 3)) * 5 + 10
    cloud = normalise(raw)
    np.testing.assert_allclose(cloud.points.mean(axis=0), 0, atol=1e-15)
    assert np.linalg.norm(cloud.points) == pytest.approx(1.0)
    np.testing.assert_allclose(cloud.raw, raw)
    with pytest.raises(ValueError):
        normalise(np.ones((4, 3)))


def test_sample_specimen_real_tooth(shared_data):
    s = load_mesh(shared_data / "teeth15" / "meshes" / "001.off")
    cloud = sample_specimen(s, 200)
    assert cloud.points.shape == (200, 3)
    assert np.linalg.norm(cloud.points) == pytest.approx(1.0)
    # samples are near the mesh surface
    from scipy.spatial import cKDTree

    edges = np.linalg.norm(s.vertices[s.faces] - s.vertices[np.roll(s.faces, 1, axis=1)], axis=2)
    dist, _ = cKDTree(s.vertices).query(cloud.raw)
    assert dist.max() <= edges.max()
    v = sample_specimen(s, 200, mode="vertices")
    assert np.all(np.isin(v.raw.round(9), s.vertices.round(9)).all(axis=1))


def test_bad_arguments():
    pts = np.zeros((5, 3))
    with pytest.raises(ValueError):
        farthest_point_sampling(pts, 6)
    with pytest.raises(ValueError):
        farthest_point_sampling(np.zeros((5, 2)), 2)
