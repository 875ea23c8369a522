"""Dense pseudo-landmarks: rotations certified at --points, correspondences refined on a nested larger sample."""

import numpy as np
import pytest
from click.testing import CliRunner
from collection_fixtures import blob, write_copies

from morphoalign.cli import cli
from morphoalign.collection.run import align_collection, read_results
from morphoalign.collection.store import ResultsStore, store_path
from morphoalign.errors import ParameterError

POINTS, LANDMARKS = 16, 64


@pytest.fixture(scope="module")
def copies(tmp_path_factory):
    folder = tmp_path_factory.mktemp("copies")
    v, f = blob(np.random.default_rng(5))
    truth = write_copies(folder, v, f, 4, mirrored={2}, noise={3: 0.003}, seed=6)
    out = folder.parent / "copies_out"
    summary = align_collection(folder, out, points=POINTS, landmarks=LANDMARKS, workers=1, quiet=True)
    return folder, out, truth, summary


def test_landmarks_come_from_the_nested_dense_sample(copies):
    folder, out, truth, _ = copies
    result = read_results(out)
    for sid in result.specimens:
        dense = result.landmark_clouds[sid]
        assert dense.shape == (LANDMARKS, 3)
        # The first POINTS rows are the search cloud, bit for bit.
        np.testing.assert_array_equal(dense[:POINTS], result.clouds[sid])
        order = result.correspondences[sid]
        assert sorted(order) == list(range(LANDMARKS))
        assert result.landmarks[sid].shape == (LANDMARKS, 3)
    with ResultsStore(store_path(out), read_only=True) as store:
        dense_pairs = store.landmark_pairs(LANDMARKS)
    assert sorted(dense_pairs) == sorted(result.mst_edges)
    for (a, b), alignment in dense_pairs.items():
        assert alignment.method == "local" and alignment.permutation.shape == (LANDMARKS,)
        # Never worse than the exact assignment at the certified rotation it started from.
        start = result.pairs[(a, b)].rotation
        at_start = _assignment_energy(result.landmark_clouds[a], result.landmark_clouds[b], start)
        assert alignment.energy <= at_start + 1e-12


def _assignment_energy(P, Q, R):
    from scipy.optimize import linear_sum_assignment

    P, Q = P - P.mean(0), Q - Q.mean(0)
    cost = ((P @ R.T)[:, None, :] - Q[None, :, :]) ** 2
    rows, cols = linear_sum_assignment(cost.sum(axis=2))
    return float(cost.sum(axis=2)[rows, cols].sum())


def test_exact_copies_get_the_same_dense_landmarks(copies):
    _, out, _, _ = copies
    result = read_results(out)
    exact = [s for s in result.specimens if s != "c03"]  # c03 has vertex noise
    reference = result.landmarks[exact[0]]
    spacing = np.median(np.sort(np.linalg.norm(reference[:, None] - reference[None], axis=2), axis=1)[:, 1])
    for sid in exact[1:]:
        assert np.max(np.linalg.norm(result.landmarks[sid] - reference, axis=1)) < 1e-6
    # The noisy copy is sampled anew (its triangles' areas changed), so its
    # points are not the reference's; its landmarks still sit on the same
    # places, to within their spacing.
    noisy = np.linalg.norm(result.landmarks["c03"] - reference, axis=1)
    assert np.median(noisy) < 0.75 * spacing


def test_exports_hold_the_dense_landmarks_and_a_rerun_computes_nothing(copies):
    from morphoalign.collection.export import read_tps

    folder, out, _, _ = copies
    ids, landmarks = read_tps(out / "landmarks.tps")
    assert landmarks.shape == (4, LANDMARKS, 3)
    again = align_collection(folder, out, points=POINTS, landmarks=LANDMARKS, workers=1, quiet=True)
    assert again.pairs_computed == 0


def test_fewer_landmarks_than_points_is_refused(tmp_path, copies):
    folder = copies[0]
    with pytest.raises(ParameterError, match="landmarks"):
        align_collection(folder, tmp_path / "o", points=POINTS, landmarks=POINTS - 1, quiet=True)
    result = CliRunner().invoke(cli, ["align", str(folder), "--out", str(tmp_path / "o2"), "--points", "16",
                                      "--landmarks", "8", "--no-report", "-q"])
    assert result.exit_code == 2 and "--landmarks" in result.output and "Traceback" not in result.output


def test_certified_dense_correspondences(tmp_path):
    v, f = blob(np.random.default_rng(7))
    folder = tmp_path / "in"
    write_copies(folder, v, f, 3, noise=0.003, seed=8)
    out = tmp_path / "out"
    align_collection(folder, out, points=12, landmarks=32, certify_landmarks=True, workers=1, quiet=True)
    with ResultsStore(store_path(out), read_only=True) as store:
        dense_pairs = store.landmark_pairs(32)
    assert len(dense_pairs) == 2 and all(p.certified and p.method == "qbnb" for p in dense_pairs.values())
    # Switching the certificate off again recomputes the dense correspondences only.
    summary = align_collection(folder, out, points=12, landmarks=32, workers=1, quiet=True)
    assert summary.pairs_computed == 0
    with ResultsStore(store_path(out), read_only=True) as store:
        assert all(p.method == "local" for p in store.landmark_pairs(32).values())
