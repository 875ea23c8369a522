"""The first incumbents of a fragment fit: batched ICP against an independent one, and real molar fragments."""

import numpy as np
import pytest
from registration_oracles import random_rotation
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from morphoalign.io.meshes import load_mesh
from morphoalign.registration.fragment.closest import build_model_index
from morphoalign.registration.fragment.icp import coarse_icp
from morphoalign.registration.fragment.seed import distinct_best, seed, seed_placements
from morphoalign.registration.geometry import angle_between
from morphoalign.sampling import farthest_point_sampling


def _energy(P, tree, R, t, k):
    d, _ = tree.query(P @ R.T + t)
    return float(np.sum(np.sort(d * d)[:k]))


def _surface(rng, m):
    u, v = rng.uniform(-1, 1, (2, m))
    return np.c_[u, v, 0.4 * np.sin(2.5 * u) * np.cos(1.5 * v) + 0.2 * u * v]


@pytest.mark.parametrize("grid", [16, None])
@pytest.mark.parametrize("trim", [0, 3])
def test_coarse_icp_reports_the_energy_of_its_pose_and_never_rises(grid, trim):
    rng = np.random.default_rng(3)
    Q = _surface(rng, 400)
    P = Q[rng.permutation(len(Q))[:20]] + rng.normal(size=(20, 3)) * 0.02
    P -= P.mean(0)
    k = len(P) - trim
    index = build_model_index(Q, grid_size=grid)
    tree = cKDTree(Q)
    starts = np.stack([random_rotation(rng) for _ in range(12)])
    starts[6:] *= -1.0  # the reflected component too
    shifts = rng.normal(size=(12, 3)) * 0.3
    R, t, energy = coarse_icp(P, index, k, starts, shifts, iterations=25)
    scale = float(np.sum(P * P) + len(P) * np.max(np.sum(Q * Q, axis=1)))
    for s in range(len(starts)):
        exact = _energy(P, tree, R[s], t[s], k)
        # Exact closest points: the reported energy is the pose's, to the rounding of k sums of squares.
        assert abs(energy[s] - exact) <= 64 * np.finfo(float).eps * scale
        assert energy[s] <= _energy(P, tree, starts[s], shifts[s], k) + 64 * np.finfo(float).eps * scale
        assert np.linalg.det(R[s]) * np.linalg.det(starts[s]) > 0
        assert np.allclose(R[s] @ R[s].T, np.eye(3), atol=1e-12)


def test_grid_candidates_give_upper_bounds_of_the_exact_energy():
    rng = np.random.default_rng(4)
    Q = _surface(rng, 500)
    P = Q[rng.permutation(len(Q))[:16]]
    P = P - P.mean(0)
    index = build_model_index(Q, grid_size=32)
    tree = cKDTree(Q)
    starts = np.stack([random_rotation(rng) for _ in range(8)])
    R, t, energy = coarse_icp(P, index, len(P), starts, rng.normal(size=(8, 3)) * 0.2, exact=False)
    for s in range(8):
        # A grid candidate is a model point, so its distance is at least the closest one's.
        assert energy[s] >= _energy(P, tree, R[s], t[s], len(P)) * (1 - 1e-12)


def test_placements_are_the_centroid_then_model_points():
    Q = _surface(np.random.default_rng(5), 300)
    placements = seed_placements(Q, 5)
    assert np.allclose(placements[0], Q.mean(0))
    assert all(any(np.array_equal(p, q) for q in Q) for p in placements[1:])
    assert len({tuple(p) for p in placements}) == 5


def test_distinct_best_skips_near_copies():
    rng = np.random.default_rng(6)
    R = random_rotation(rng)
    near = R @ Rotation.from_rotvec(np.radians(5.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    rotations = np.stack([R, near, random_rotation(rng), random_rotation(rng)])
    rows = distinct_best(np.array([1.0, 2.0, 3.0, 4.0]), rotations, 3, apart=15.0)
    assert rows[0] == 0 and 1 not in rows and len(rows) == 3


def _cut(V, fraction, rng):
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    side = (V - V.mean(0)) @ u
    return V[side <= np.quantile(side, fraction)]


@pytest.mark.parametrize("tooth", ["001", "005", "010"])
def test_small_fragments_of_real_molars_are_seeded_near_the_truth(shared_data, tooth):
    # Cut to 30% of the crown: ICP started at the model's centroid comes back 90-170 degrees off on these.
    V = np.asarray(load_mesh(shared_data / "teeth15" / "meshes" / f"{tooth}.off").vertices, dtype=float)
    rng = np.random.default_rng(int(tooth))
    size = float(np.max(np.ptp(V, axis=0)))
    part = _cut(V, 0.3, rng)
    fragment = part[farthest_point_sampling(part, 100)] + rng.normal(size=(100, 3)) * 0.002 * size
    R_true = random_rotation(rng)
    P = (fragment - fragment.mean(0)) @ R_true.T
    index = build_model_index(V)
    poses = []
    R, t, energy = seed(P, V, index, len(P), reflection=True, poses=poses)
    assert angle_between(R, R_true.T) < 5.0 and np.linalg.det(R) > 0
    assert energy == min(p[0] for p in poses)
