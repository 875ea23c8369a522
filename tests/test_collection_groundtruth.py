"""Ground truth: copies of one shape under known O(3) transforms come back in one frame.

Copy ``i`` is ``G_i (v - c) + t_i`` plus light vertex noise, so the true
transform of copy ``i`` into the frame of copy ``ref`` is ``G_ref G_i^T``
(the reference is fixed to ``c00``, which removes the one common orthogonal
matrix of the synchronisation).

Tolerance: Frobenius error below ``FRAME_TOLERANCE`` = 0.3 (about 12
degrees). The noise changes each copy's surface sample, so two copies' clouds
are different samples of one surface (energy up to ~0.06 at the true
rotation) and their optimal alignment sits a few degrees off the truth
(errors up to ~0.2 measured); a wrong frame is far outside the tolerance: a
mirror errs by at least 2, a symmetric flip by ~2.8.
"""

from __future__ import annotations

import numpy as np
import pytest
from collection_fixtures import blob, write_copies
from scipy.spatial.transform import Rotation

from morphoalign.collection.run import align_collection, read_results
from morphoalign.io.meshes import load_mesh

FRAME_TOLERANCE = 0.3
MIRRORED = {2, 4}


def _check_frames(out, truth, sync):
    result = read_results(out, sync=sync)
    assert result.sync.reference == "c00"
    for name, g in truth.items():
        expected = truth["c00"] @ g.T
        error = np.linalg.norm(result.sync.transforms[name] - expected)
        assert error < FRAME_TOLERANCE, (sync, name, error)
        assert result.sync.mirrored[name] == (np.linalg.det(expected) < 0)
    assert {n for n, m in result.sync.mirrored.items() if m} == {f"c{k:02d}" for k in MIRRORED}
    assert result.sync.outliers == []
    # Copies of one shape: every pair nearly coincides after alignment
    # (distance 0.3 is energy 0.09, against up to 4 for unrelated clouds).
    assert result.distances.max() < 0.3


@pytest.mark.parametrize("sync", ["spectral", "mst"])
def test_synthetic_copies(tmp_path, sync):
    vertices, faces = blob(np.random.default_rng(3), wobble=0.1)
    truth = write_copies(tmp_path / "in", vertices, faces, 6, mirrored=MIRRORED, seed=1)
    align_collection(tmp_path / "in", tmp_path / "out", points=40, method="local", workers=1, quiet=True,
                     reference="c00", sync=sync)
    _check_frames(tmp_path / "out", truth, sync)


def test_real_tooth_copies(tmp_path, shared_data):
    tooth = load_mesh(shared_data / "teeth15" / "meshes" / "001.off")
    truth = write_copies(tmp_path / "in", tooth.vertices, tooth.faces, 6, mirrored=MIRRORED, seed=2)
    align_collection(tmp_path / "in", tmp_path / "out", points=50, method="local", workers=1, quiet=True,
                     reference="c00")
    for sync in ("spectral", "mst"):
        _check_frames(tmp_path / "out", truth, sync)


# -- synchronisation never drops a specimen (issue 8) ---------------------------------------------------------------
#
# Near-duplicate copies of one shape: every copy but one is sampled identically (pair energies ~1e-14), the
# last one a little differently (energies ~1e-4 against each of the others). The distance-weighted graph of
# such a collection is extremely uneven; the last copy must still come out in its true frame, to the
# precision of its own pairwise alignments.


def _angle(m: np.ndarray) -> float:
    """Geodesic angle in degrees of an orthogonal matrix (180 for a reflection: no rotation reaches it)."""
    if np.linalg.det(m) < 0:
        return 180.0
    return float(np.degrees(Rotation.from_matrix(m).magnitude()))


def _pairwise_errors(result, truth):
    """Angle in degrees between each pair's alignment R_ab and the true G_b G_a^T, keyed by both ends."""
    errors = {}
    for (a, b), p in result.pairs.items():
        errors[(a, b)] = errors[(b, a)] = _angle(p.rotation.T @ (truth[b] @ truth[a].T))
    return errors


def _check_recovered(result, truth, groups):
    """Every specimen's frame is its truth (up to one orthogonal matrix per group) to the precision of its
    alignment with the group's first member, and every pair agrees with the synchronised frames."""
    pairwise = _pairwise_errors(result, truth)
    for group in groups:
        first = group[0]
        common = result.sync.transforms[first] @ truth[first]
        for name in group:
            error = _angle((result.sync.transforms[name] @ truth[name]).T @ common)
            allowed = 0.0 if name == first else pairwise[(name, first)]
            assert error <= allowed + 1e-3, (name, error, allowed)
    for (a, b), p in result.pairs.items():
        # x_ref = T_a x_a = T_b R_ab x_a
        disagreement = _angle(result.sync.transforms[a].T @ result.sync.transforms[b] @ p.rotation)
        assert disagreement < 0.05, (a, b, disagreement)
    assert result.sync.outliers == []


def _near_copies(folder, vertices, faces):
    return write_copies(folder, vertices, faces, 6, mirrored={2, 4}, noise={**dict.fromkeys(range(5), 1e-7), 5: 1e-4},
                        seed=0)


def _two_groups(folder, first, second):
    truth = write_copies(folder, *first, 5, mirrored={1, 3}, noise=1e-7, seed=0, prefix="a")
    truth.update(write_copies(folder, *second, 2, mirrored={1}, noise=1e-7, seed=1, prefix="b"))
    return truth


def _align_copies(tmp_path, truth, points=40):
    align_collection(tmp_path / "in", tmp_path / "out", points=points, method="local", workers=1, quiet=True,
                     reference=sorted(truth)[0])
    return read_results(tmp_path / "out")


def test_near_duplicate_copies_one_sampled_differently(tmp_path):
    truth = _near_copies(tmp_path / "in", *blob(np.random.default_rng(3), wobble=0.1))
    result = _align_copies(tmp_path, truth)
    energies = sorted(p.energy for p in result.pairs.values())
    assert energies[9] < 1e-10 < 1e-6 < energies[10]  # five copies sampled alike, one apart
    _check_recovered(result, truth, [sorted(truth)])
    assert {n for n, m in result.sync.mirrored.items() if m} == {"c02", "c04"}


def test_real_molar_near_duplicate_copies(tmp_path, shared_data):
    tooth = load_mesh(shared_data / "teeth15" / "meshes" / "001.off")
    truth = _near_copies(tmp_path / "in", tooth.vertices, tooth.faces)
    result = _align_copies(tmp_path, truth, points=50)
    _check_recovered(result, truth, [sorted(truth)])


def test_two_groups_of_copies(tmp_path):
    shapes = [blob(np.random.default_rng(3), wobble=0.1), blob(np.random.default_rng(8), wobble=0.3)]
    truth = _two_groups(tmp_path / "in", *shapes)
    result = _align_copies(tmp_path, truth)
    _check_recovered(result, truth, [[n for n in sorted(truth) if n[0] == g] for g in "ab"])


def test_real_molars_two_groups_of_copies(tmp_path, shared_data):
    teeth = [load_mesh(shared_data / "teeth15" / "meshes" / f"{i}.off") for i in ("001", "002")]
    truth = _two_groups(tmp_path / "in", *[(t.vertices, t.faces) for t in teeth])
    result = _align_copies(tmp_path, truth, points=50)
    _check_recovered(result, truth, [[n for n in sorted(truth) if n[0] == g] for g in "ab"])
