"""A given correspondence (homologous landmarks in one order): Procrustes with the permutation fixed, pairwise and
generalised, mirror images found from the determinant; the default for point files of one count."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from plane_fixtures import orthogonal
from scipy.spatial.transform import Rotation

from morphoalign.cli import cli
from morphoalign.collection.export import read_transforms_json
from morphoalign.collection.run import align_collection, read_results
from morphoalign.collection.sync import rotation_angle
from morphoalign.errors import ParameterError
from morphoalign.io.pointfiles import write_tps
from morphoalign.registration.pair import align_pair
from morphoalign.registration.procrustes import generalised_procrustes

EPS = np.finfo(float).eps
SAMPLE_MESHES = Path(__file__).resolve().parent.parent / "sample_meshes"


def _invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _energy(P, Q, R):
    Pc, Qc = P - P.mean(axis=0), Q - Q.mean(axis=0)
    return float(np.sum((Pc @ R.T - Qc) ** 2))


def _random_orthogonal(rng, d, count):
    if d == 2:
        return [orthogonal(a, bool(m)) for a, m in zip(rng.uniform(0, 2 * np.pi, count), rng.integers(0, 2, count))]
    rotations = Rotation.random(count, random_state=rng).as_matrix()
    return [r * np.array([1, 1, -1.0 if k % 2 else 1.0]) for k, r in enumerate(rotations)]


# -- the pairwise fit --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("d", [2, 3])
def test_given_fit_is_never_beaten_by_a_sampled_orthogonal_map(d):
    rng = np.random.default_rng(d)
    for trial in range(5):
        P = rng.normal(size=(12, d))
        Q = P @ _random_orthogonal(rng, d, 1)[0].T + rng.normal(scale=0.3, size=(12, d)) + 5.0
        result = align_pair(P, Q, correspondence="given")
        assert result.certified and result.method == "procrustes" and result.gap == 0.0
        np.testing.assert_array_equal(result.permutation, np.arange(12))
        assert result.energy == pytest.approx(_energy(P, Q, result.rotation), abs=16 * 12 * EPS * np.sum(Q * Q))
        # No orthogonal map of either determinant does better than the closed form, beyond rounding of E.
        sampled = min(_energy(P, Q, R) for R in _random_orthogonal(rng, d, 2000))
        assert sampled >= result.energy - 64 * 12 * EPS * (np.sum(P * P) + np.sum(Q * Q))


@pytest.mark.parametrize("mirrored", [False, True])
def test_given_fit_recovers_a_known_motion_and_its_handedness(mirrored):
    rng = np.random.default_rng(7)
    P = rng.normal(size=(30, 3)) * [3.0, 2.0, 1.0]
    truth = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix() @ np.diag([1, 1, -1.0 if mirrored else 1.0])
    Q = P @ truth.T + [1.0, -4.0, 0.5]
    result = align_pair(P, Q, correspondence="given")
    assert result.is_reflection == mirrored
    # Exact data: the residuals are rounding-sized, so E is far below one ulp of the clouds' squared size.
    assert result.energy <= EPS * (np.sum(P * P) + np.sum(Q * Q))
    np.testing.assert_allclose(result.rotation, truth, atol=1e3 * EPS)
    np.testing.assert_allclose(result.apply(P), Q, atol=1e3 * EPS * np.abs(Q).max())


def test_given_fit_without_reflection_stays_a_rotation():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(20, 3))
    Q = P @ np.diag([1.0, 1.0, -1.0])
    assert align_pair(P, Q, correspondence="given").is_reflection
    rotation_only = align_pair(P, Q, correspondence="given", reflection=False)
    assert not rotation_only.is_reflection and np.linalg.det(rotation_only.rotation) > 0
    assert rotation_only.energy > 1.0


def test_given_refuses_what_it_cannot_mean():
    rng = np.random.default_rng(0)
    P, Q = rng.normal(size=(10, 2)), rng.normal(size=(11, 2))
    with pytest.raises(ParameterError, match="correspondence.*same number of points"):
        align_pair(P, Q, correspondence="given")
    with pytest.raises(ParameterError, match="partial matching"):
        align_pair(P, P, correspondence="given", overlap=0.5)
    with pytest.raises(ParameterError, match="correspondence"):
        align_pair(P, P, correspondence="fixed")


# -- generalised Procrustes --------------------------------------------------------------------------------------

def test_generalised_procrustes_finds_every_frame_and_mirror():
    rng = np.random.default_rng(11)
    template = rng.normal(size=(25, 3)) * [3.0, 2.0, 1.0]
    template -= template.mean(axis=0)
    truths = _random_orthogonal(rng, 3, 6)
    clouds = []
    for q in truths:
        x = (template + rng.normal(scale=0.02, size=template.shape)) @ q.T
        x -= x.mean(axis=0)
        clouds.append(x / np.linalg.norm(x))
    fit = generalised_procrustes(clouds, start=0)
    for k, q in enumerate(truths):
        # R_k takes specimen k onto the consensus, which starts as specimen 0: R_k ~ R_0 Q_0 Q_k^T.
        frame = fit.rotations[0].T @ fit.rotations[k]
        assert np.sign(np.linalg.det(frame)) == np.sign(np.linalg.det(truths[0] @ q.T))
        assert rotation_angle(frame.T @ truths[0] @ q.T) < 1.0
    assert abs(np.linalg.norm(fit.consensus) - 1.0) < 1e3 * EPS


# -- studies of landmark files -----------------------------------------------------------------------------------

def _write_tps_with_scales(path, ids, points, scales):
    """A tpsDig-style file: coordinates divided by SCALE=, which the reader multiplies back."""
    blocks = []
    for sid, pts, scale in zip(ids, points, scales):
        rows = "\n".join(" ".join(repr(float(v)) for v in row) for row in np.asarray(pts) / scale)
        blocks.append(f"LM={len(pts)}\n{rows}\nID={sid}\nSCALE={float(scale)!r}\n")
    path.write_text("".join(blocks))


def _fish_study(shared_data, folder):
    """Eight deformed fish (def levels 1-2, instances 1-4), each placed by a known rotation, one mirrored, with its
    own SCALE=, in one TPS file in the benchmark's homologous point order."""
    from scipy.io import loadmat

    rng = np.random.default_rng(18)
    ids, points, truth = [], [], {}
    for level in (1, 2):
        for instance in (1, 2, 3, 4):
            sid = f"fish_def{level}_{instance}"
            data = loadmat(shared_data / "rpm2d_prgls" / f"save_fish_def_{level}_{instance}.mat")
            model, shape = (np.asarray(data[k], dtype=float) for k in ("x1", "y2a"))
            # The deformation turns the model a little too: the rotation it is closest to, row i to row i.
            u, _, vt = np.linalg.svd((shape - shape.mean(0)).T @ (model - model.mean(0)))
            turn = u @ np.diag([1.0, np.linalg.det(u @ vt)]) @ vt
            q = orthogonal(rng.uniform(0, 2 * np.pi), sid == "fish_def2_4")
            ids.append(sid)
            points.append(shape @ q.T * rng.uniform(50, 200) + rng.uniform(-100, 100, 2))
            truth[sid] = q @ turn
    folder.mkdir(parents=True, exist_ok=True)
    _write_tps_with_scales(folder / "shapes.tps", ids, points, rng.uniform(0.01, 0.1, len(ids)))
    return truth


def test_fish_landmarks_in_one_order_keep_their_handedness(shared_data, tmp_path):
    truth = _fish_study(shared_data, tmp_path / "in")
    out = tmp_path / "out"
    run = _invoke("align", tmp_path / "in" / "shapes.tps", "--out", out, "--workers", 1, "--no-report")
    assert run.exit_code == 0, run.output
    assert "correspondence: given" in run.output and "--correspondence search" in run.output
    doc = read_transforms_json(out / "transforms.json")
    reference = doc["reference"]
    for sid, q in truth.items():
        entry = doc["specimens"][sid]
        assert entry["mirrored"] == (np.linalg.det(q) * np.linalg.det(truth[reference]) < 0), sid
        # x_ref = T_i x_i: T_i = Q_ref Q_i^T (Q_i: placement and turn), up to the non-rigid rest of the
        # deformation.
        assert rotation_angle(np.asarray(entry["rotation"]).T @ truth[reference] @ q.T) < 5.0, sid
    result = read_results(out)
    assert result.parameters["correspondence"] == "given" and result.sync.method == "procrustes"
    assert result.parameters["points"] == 98
    # The landmarks are the specimens' own points in the file's order.
    for sid in truth:
        np.testing.assert_array_equal(result.correspondences[sid], np.arange(98))


def test_a_landmark_file_defaults_to_its_own_count(shared_data, tmp_path):
    from scipy.io import loadmat

    shape = np.asarray(loadmat(shared_data / "rpm2d_prgls" / "save_chinese_def_1_1.mat")["y2a"], dtype=float)
    assert len(shape) == 105
    rng = np.random.default_rng(5)
    write_tps(tmp_path / "chars.tps", ["c0", "c1", "c2"],
              [shape @ orthogonal(a, False).T for a in rng.uniform(0, 6, 3)])
    run = _invoke("align", tmp_path / "chars.tps", "--out", tmp_path / "out", "--workers", 1, "--no-report")
    assert run.exit_code == 0, run.output
    assert read_results(tmp_path / "out").parameters["points"] == 105


def _landmark_folder(tmp_path, n=12, count=4, seed=2):
    rng = np.random.default_rng(seed)
    template = rng.normal(size=(n, 2))
    ids = [f"s{k}" for k in range(count)]
    write_tps(tmp_path / "lm.tps", ids, [template @ orthogonal(rng.uniform(0, 6), k == 1).T + rng.normal(0, .01, (n, 2))
                                         for k in range(count)])
    return tmp_path / "lm.tps"


def test_correspondence_is_fixed_for_a_study_and_kept_on_resume(tmp_path):
    tps = _landmark_folder(tmp_path)
    out = tmp_path / "out"
    assert align_collection(tps, out, workers=1, quiet=True).correspondence == "given"
    again = _invoke("align", tps, "--out", out, "--workers", 1, "--no-report")
    assert again.exit_code == 0 and "0 computed" in again.output, again.output
    changed = _invoke("align", tps, "--out", out, "--correspondence", "search", "--no-report")
    assert changed.exit_code == 1
    assert "--correspondence given, not --correspondence search" in changed.output
    assert "Traceback" not in changed.output


def test_search_stays_available_for_outlines(tmp_path):
    tps = _landmark_folder(tmp_path)
    summary = align_collection(tps, tmp_path / "out", workers=1, quiet=True, correspondence="search")
    assert summary.correspondence == "search"
    assert read_results(tmp_path / "out").sync.method == "spectral"


def test_given_is_refused_where_it_has_no_meaning(tmp_path):
    run = _invoke("align", SAMPLE_MESHES, "--out", tmp_path / "o", "--correspondence", "given", "--no-report")
    assert run.exit_code == 2 and "--correspondence: 'given' needs point files" in run.output, run.output
    assert len(run.output.strip().splitlines()) == 1
    tps = _landmark_folder(tmp_path)
    run = _invoke("align", tps, "--out", tmp_path / "o2", "--correspondence", "given", "--points", 6, "--no-report")
    assert run.exit_code == 2 and "uses all 12 points" in run.output and "not a sample of 6; leave it unset" in run.output
    run = _invoke("align", tps, "--out", tmp_path / "o3", "--overlap", "0.5", "--no-report")
    assert run.exit_code == 2 and "--overlap" in run.output


def test_pair_of_landmark_files_defaults_to_given(tmp_path):
    rng = np.random.default_rng(4)
    template = rng.normal(size=(15, 2))
    write_tps(tmp_path / "a.tps", ["a"], [template])
    write_tps(tmp_path / "b.tps", ["b"], [template @ orthogonal(1.0, True).T * 3 + 2])
    run = _invoke("pair", tmp_path / "a.tps", tmp_path / "b.tps", "--json", tmp_path / "p.json")
    assert run.exit_code == 0, run.output
    assert "correspondence given" in run.output and "reflection  yes" in run.output
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["correspondence"] == "given" and doc["points"] == 15 and doc["energy"] < 1e-20
    searched = _invoke("pair", tmp_path / "a.tps", tmp_path / "b.tps", "--correspondence", "search")
    assert searched.exit_code == 0 and "correspondence search" in searched.output


def test_given_names_the_specimen_whose_count_differs(tmp_path):
    rng = np.random.default_rng(8)
    template = rng.normal(size=(12, 2))
    ids = ["s0", "s1", "s2", "short"]
    write_tps(tmp_path / "lm.tps", ids, [template @ orthogonal(a, False).T for a in rng.uniform(0, 6, 3)]
              + [template[:10]])
    run = _invoke("align", tmp_path / "lm.tps", "--out", tmp_path / "o", "--correspondence", "given", "--no-report")
    assert run.exit_code == 2, run.output
    assert "needs the same number of points: short has 10, the other 3 have 12" in run.output
    # without the option the counts that differ make it a search over the common sample
    summary = align_collection(tmp_path / "lm.tps", tmp_path / "o2", workers=1, quiet=True)
    assert summary.correspondence == "search" and summary.points == 10
