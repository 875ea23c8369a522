"""Cross-check against the R auto3dgm package on teeth 001-005 (skipped without ../shared/data).

auto3dgm's aligned meshes are the input meshes rotated (possibly mirrored)
about their centre, vertex for vertex, so each one gives its orthogonal
matrix ``U_i`` by a Procrustes fit. If both programs align the collection
consistently, ``T_i U_i^T`` is one common matrix for all ``i``. They need not
agree exactly: auto3dgm uses its local pairwise method at 64 then 128 points
and its own samples, so the tolerance is 0.35 (Frobenius, about 14 degrees;
agreement measured at 128 points is within 0.22); a wrong or mirrored frame
would differ by about 2.
"""

from __future__ import annotations

import numpy as np
import pytest

from morphoalign.collection.run import align_collection, read_results
from morphoalign.collection.sync import project_orthogonal
from morphoalign.io.meshes import load_mesh

TOLERANCE = 0.35


@pytest.mark.slow
def test_frames_agree_with_auto3dgm_up_to_one_orthogonal_matrix(tmp_path, shared_data):
    teeth = shared_data / "teeth15"
    ids = ["001", "002", "003", "004", "005"]
    (tmp_path / "in").mkdir()
    for i in ids:
        (tmp_path / "in" / f"{i}.off").symlink_to(teeth / "meshes" / f"{i}.off")
    align_collection(tmp_path / "in", tmp_path / "out", points=128, method="qbnb", workers=1, quiet=True)
    auto3dgm = {}
    for i in ids:
        original = load_mesh(teeth / "meshes" / f"{i}.off").vertices
        aligned = load_mesh(teeth / "reference_auto3dgm_R_output" / "Aligned_Shapes" / f"{i}.off").vertices
        x, y = original - original.mean(axis=0), aligned - aligned.mean(axis=0)
        u = project_orthogonal(y.T @ x)  # y ~ x U^T
        assert np.allclose(y, x @ u.T, atol=1e-4 * np.abs(x).max())  # really a rigid motion
        auto3dgm[i] = u
    for sync in ("spectral", "mst"):
        result = read_results(tmp_path / "out", sync=sync)
        ref = result.sync.reference
        common = result.sync.transforms[ref] @ auto3dgm[ref].T
        for i in ids:
            error = np.linalg.norm(result.sync.transforms[i] @ auto3dgm[i].T - common)
            assert error < TOLERANCE, (sync, i, error)
            mirrored_in_auto3dgm = np.linalg.det(auto3dgm[i]) * np.linalg.det(auto3dgm[ref]) < 0
            assert result.sync.mirrored[i] == mirrored_in_auto3dgm
