"""Known-answer test of the whole pipeline on the committed synthetic collection.

``sample_meshes/truth.json`` records how each specimen was placed:
``vertex_on_disk = scale * (M_i @ vertex_template) + t``. A normalised
sample of specimen ``i`` is then ``M_i`` times a sample of its template,
so correct synchronised transforms ``T_i`` (into the reference frame)
satisfy ``T_i M_i = C`` for one common orthogonal ``C``, and specimen ``i``
is mirrored relative to the reference exactly when ``det M_i != det M_ref``.

The truth is exact within a species. Between species the optimal rigid
alignment of two different shapes is not defined by the placement (the
mirror image of one species can fit another better), so the test aligns
each species on its own.
"""

import shutil
from pathlib import Path

import numpy as np
import pytest

from morphoalign.collection.run import align_collection, read_results
from morphoalign.synthetic.crowns import load_truth

SAMPLES = Path(__file__).resolve().parents[1] / "sample_meshes"
#: Largest allowed angle between T_i M_i and their common value, degrees. Within-species shape
#: variation and 64-point sampling move the optimum by several degrees.
TOLERANCE_DEGREES = 20.0


def _angle_degrees(a, b):
    cos = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


@pytest.mark.parametrize("species", ["alpha", "beta", "gamma"])
@pytest.mark.parametrize("sync", ["spectral", "mst"])
def test_sample_meshes_recover_the_known_transforms(tmp_path, species, sync):
    truth = {t.id: t for t in load_truth(SAMPLES) if t.species == species}
    folder = tmp_path / species
    folder.mkdir()
    for t in truth.values():
        shutil.copy(SAMPLES / t.file, folder / t.file)
    align_collection(folder, tmp_path / "out", points=64, method="qbnb", workers=1, quiet=True, sync=sync)
    result = read_results(tmp_path / "out")
    assert all(p.certified for p in result.pairs.values())
    reference = result.sync.reference
    common = [result.sync.transforms[i] @ truth[i].orthogonal for i in result.specimens]
    for c in common:
        # a mirrored specimen's T_i carries the reflection that undoes M_i's
        assert np.sign(np.linalg.det(c)) == np.sign(np.linalg.det(common[0]))
    for i, c in zip(result.specimens, common):
        assert _angle_degrees(c, common[0]) < TOLERANCE_DEGREES, i
        expected_mirror = truth[i].reflected != truth[reference].reflected
        assert result.sync.mirrored[i] == expected_mirror, i
    assert any(t.reflected for t in truth.values())  # each species holds a mirrored specimen
