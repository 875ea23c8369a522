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

from morphoalign.collection.run import align_collection, read_results
from morphoalign.io import load_mesh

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
