"""Plane (2D) studies end to end: point files in, O(2) alignment and synchronisation, 2D exports and report."""

import itertools
import json

import networkx as nx
import numpy as np
import pytest
from click.testing import CliRunner
from plane_fixtures import orthogonal, plane_collection, write_plane_study

from morphoalign.cli import cli
from morphoalign.collection.export import read_landmarks_csv, read_tps, read_transforms_json
from morphoalign.collection.run import read_results
from morphoalign.collection.sync import synchronise
from morphoalign.io.pointfiles import read_tps as read_tps_specimens
from morphoalign.io.pointfiles import write_tps
from morphoalign.sampling import farthest_point_sampling

N_POINTS = 24


def _invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Five outlines (two reflected) of 24 points, four in one TPS file and one in a CSV, aligned with all their
    points (as given), with the report."""
    root = tmp_path_factory.mktemp("plane")
    specimens = plane_collection(5, N_POINTS, seed=3)
    folder = write_plane_study(root / "leaves", specimens)
    out = root / "out"
    run = _invoke("align", folder, "--out", out, "--points", N_POINTS, "--workers", 1, "--correspondence", "search")
    assert run.exit_code == 0, run.output
    return specimens, folder, out, run.output


def test_align_recovers_the_known_rotations_and_reflections(study):
    specimens, _, out, output = study
    doc = read_transforms_json(out / "transforms.json")
    truth = {s.id: s.orthogonal for s in specimens}
    reference = doc["reference"]
    assert sorted(doc["specimens"]) == sorted(truth)
    for sid, q in truth.items():
        entry = doc["specimens"][sid]
        # x_ref = T_i x_i for x_i = Q_i t: T_i = Q_ref Q_i^T, up to the small variation between specimens.
        np.testing.assert_allclose(entry["rotation"], truth[reference] @ q.T, atol=2e-3)
        assert entry["mirrored"] == (np.linalg.det(q) * np.linalg.det(truth[reference]) < 0)
    assert "10 of 10 pairs certified" in output
    assert "3D Slicer" not in output


def test_plane_exports_read_back(study):
    specimens, _, out, _ = study
    result = read_results(out)
    ids = result.specimens
    doc = read_transforms_json(out / "transforms.json")
    given = {s.id: s.points for s in specimens}
    # aligned.tps: every given point, R (x - centroid), one LM= block per specimen named by its ID.
    text = (out / "aligned.tps").read_text()
    assert text.count("LM=") == len(ids) and "LM3=" not in text
    aligned = {s.id: s.points for s in read_tps_specimens(out / "aligned.tps")}
    assert list(aligned) == ids
    for sid in ids:
        entry = doc["specimens"][sid]
        expected = (given[sid] - entry["centroid"]) @ entry["rotation"].T
        np.testing.assert_array_equal(aligned[sid], expected)
        # The homogeneous matrix is the same map at unit centroid size.
        homogeneous = np.column_stack([given[sid], np.ones(N_POINTS)]) @ entry["matrix"].T
        np.testing.assert_allclose(homogeneous[:, :2], expected / entry["scale"], atol=1e-12)
        np.testing.assert_array_equal(homogeneous[:, 2], 1.0)
    # The pseudo-landmarks: TPS and CSV hold the same 2D points, exactly.
    tps_ids, tps = read_tps(out / "landmarks.tps")
    csv_ids, wide = read_landmarks_csv(out / "landmarks.csv")
    assert tps_ids == csv_ids == ids and tps.shape == (len(ids), N_POINTS, 2)
    np.testing.assert_array_equal(tps, wide)
    assert not (out / "landmarks").exists() and not (out / "aligned").exists()
    # Writing the landmarks again gives the same bytes.
    before = (out / "landmarks.tps").read_bytes()
    assert _invoke("export", out, "--format", "landmarks").exit_code == 0
    assert (out / "landmarks.tps").read_bytes() == before


def test_plane_report_draws_the_specimens_without_rendering(study):
    _, _, out, output = study
    report = out / "report"
    names = {p.name for p in report.glob("*.png")}
    assert {"outlines.png", "distances.png", "mds.png", "landmarks.png"} <= names
    assert any(n.startswith("pair_") for n in names)
    assert "gallery.png" not in names and "overlay.png" not in names
    for name in names:
        assert (report / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "not rendered" not in output
    assert "outlines.png" in (report / "index.html").read_text()


def test_align_keeps_exactly_points_as_given(study):
    specimens, _, out, _ = study
    result = read_results(out)
    for s in specimens:
        raw = result.clouds[s.id] * result.scales[s.id] + result.centroids[s.id]
        np.testing.assert_allclose(raw, s.points, atol=1e-12)  # every point, in the file's order


def test_align_thins_larger_point_sets_by_farthest_point_sampling(tmp_path):
    specimens = plane_collection(3, 30, seed=5)
    folder = write_plane_study(tmp_path / "leaves", specimens)
    out = tmp_path / "out"
    run = _invoke("align", folder, "--out", out, "--points", 12, "--workers", 1, "--no-report")
    assert run.exit_code == 0, run.output
    result = read_results(out)
    for s in specimens:
        raw = result.clouds[s.id] * result.scales[s.id] + result.centroids[s.id]
        chosen = farthest_point_sampling(np.column_stack([s.points, np.zeros(30)]), 12)
        np.testing.assert_allclose(raw, s.points[chosen], atol=1e-12)


def test_pair_on_tps_and_csv_finds_the_mirror_image_and_the_correspondence(tmp_path):
    (a,) = plane_collection(1, 10, seed=7, shift=False)
    shift = 3
    q = orthogonal(1.1, True)
    b_points = np.roll(a.points @ q.T + [2.0, -1.0], -shift, axis=0)  # b[i] = Q a[i + shift]
    write_tps(tmp_path / "a.tps", ["a"], [a.points])
    (tmp_path / "b.csv").write_text("".join(f"{float(x)!r},{float(y)!r}\n" for x, y in b_points))
    run = _invoke("pair", tmp_path / "a.tps", tmp_path / "b.csv", "--points", 10, "--correspondence", "search",
                  "--json", tmp_path / "ab.json")
    assert run.exit_code == 0, run.output
    assert "certified   yes" in run.output and "reflection  yes" in run.output
    doc = json.loads((tmp_path / "ab.json").read_text())
    assert doc["energy"] < 1e-12
    # Points kept as given: a's point i is b's point i - shift.
    np.testing.assert_array_equal(doc["alignment"]["permutation"], (np.arange(10) - shift) % 10)
    np.testing.assert_allclose(doc["alignment"]["rotation"], q, atol=1e-8)


def test_pair_refuses_what_it_cannot_use(tmp_path):
    specimens = plane_collection(2, 10, seed=1)
    write_tps(tmp_path / "two.tps", [s.id for s in specimens], [s.points for s in specimens])
    write_tps(tmp_path / "one.tps", ["one"], [specimens[0].points])
    (tmp_path / "solid.csv").write_text("".join(f"{i},{i * i % 7},{i % 3}\n" for i in range(10)))
    cases = [
        (("two.tps", "one.tps", "--points", 10), "two.tps: holds 2 specimens"),
        (("one.tps", "one.tps", "--points", 12), "has only 10 points, fewer than the requested 12"),
        (("one.tps", "solid.csv", "--points", 10), "mixed 2D and 3D specimens"),
    ]
    for args, message in cases:
        run = _invoke("pair", *[tmp_path / a if str(a).endswith((".tps", ".csv")) else a for a in args])
        assert run.exit_code == 1 and message in run.output, run.output
        assert "Traceback" not in run.output and len(run.output.strip().splitlines()) == 1


def test_mixed_2d_and_3d_folder_is_one_clear_error(tmp_path):
    folder = write_plane_study(tmp_path / "mixed", plane_collection(3, 10, seed=2))
    (folder / "solid.csv").write_text("".join(f"{i},{i * i % 7},{i % 3}\n" for i in range(10)))
    run = _invoke("align", folder, "--out", tmp_path / "out", "--points", 10, "--no-report")
    assert run.exit_code == 1 and "mixed 2D and 3D specimens" in run.output and "solid.csv" in run.output
    assert len(run.output.strip().splitlines()) == 1


def test_meshes_beside_tps_files_are_refused(tmp_path):
    import trimesh

    folder = write_plane_study(tmp_path / "mixed", plane_collection(2, 10, seed=2), csv_last=False)
    trimesh.creation.icosphere(1).export(folder / "ball.ply")
    run = _invoke("align", folder, "--out", tmp_path / "out", "--points", 10, "--no-report")
    assert run.exit_code == 1 and "mixed meshes and point files" in run.output, run.output


@pytest.mark.parametrize("method", ["spectral", "mst"])
def test_o2_synchronisation_recovers_consistent_frames(method):
    rng = np.random.default_rng(4)
    frames = {f"s{k}": orthogonal(rng.uniform(0, 2 * np.pi), k % 3 == 0) for k in range(7)}
    graph = nx.Graph()
    for a, b in itertools.combinations(sorted(frames), 2):
        # T_a = T_b R_ab, the edge's map from a onto b.
        graph.add_edge(a, b, source=a, rotation=frames[b].T @ frames[a], permutation=np.arange(3), energy=0.01,
                       distance=float(rng.uniform(0.05, 0.2)), certified=True)
    result = synchronise(graph, "s1", method)
    for sid, frame in frames.items():
        np.testing.assert_allclose(result.transforms[sid], frames["s1"].T @ frame, atol=1e-9)
        assert result.mirrored[sid] == (np.linalg.det(frames["s1"].T @ frame) < 0)
    assert max(result.residuals.values()) < 1e-5


def test_a_study_of_3d_point_files_is_aligned_over_o3(tmp_path):
    rng = np.random.default_rng(6)
    base = rng.normal(size=(12, 3)) * [3.0, 2.0, 1.0]
    folder = tmp_path / "points3d"
    folder.mkdir()
    for k in range(3):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        points = (base + rng.normal(0, 0.01, base.shape)) @ q.T + k
        (folder / f"s{k}.txt").write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in points))
    out = tmp_path / "out"
    run = _invoke("align", folder, "--out", out, "--points", 12, "--workers", 1, "--correspondence", "search", "--no-report")
    assert run.exit_code == 0, run.output
    assert "3 of 3 pairs certified" in run.output
    text = (out / "aligned.tps").read_text()
    assert text.count("LM3=12") == 3
    assert sorted(p.name for p in (out / "landmarks").iterdir()) == ["s0.mrk.json", "s1.mrk.json", "s2.mrk.json"]
    assert "matrix" not in read_transforms_json(out / "transforms.json")["specimens"]["s0"]
    assert read_results(out).energies.max() < 1e-3
    # the OUT of a point study is not resumed from meshes
    from morphoalign.io.meshes import write_ply

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for k in range(3):
        write_ply(meshes / f"s{k}.ply", base @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T, np.arange(12).reshape(4, 3))
    again = _invoke("align", meshes, "--out", out, "--points", 12, "--sampling", "vertices", "--workers", 1,
                    "--no-report")
    assert again.exit_code == 1 and "Traceback" not in again.output
    assert "point" in again.output and str(out) in again.output and len(again.output.strip().splitlines()) == 1


def test_a_changed_point_file_is_named_by_export_and_drawn_from_the_samples_by_report(tmp_path):
    specimens = plane_collection(3, 10, seed=8)
    folder = write_plane_study(tmp_path / "leaves", specimens)
    out = tmp_path / "out"
    assert _invoke("align", folder, "--out", out, "--points", 10, "--workers", 1, "--no-report").exit_code == 0
    last = specimens[-1]
    (folder / f"{last.id}.csv").write_text("".join(f"{float(x) + 1.0!r},{float(y)!r}\n" for x, y in last.points))
    run = _invoke("export", out, "--format", "aligned")
    assert run.exit_code == 1 and f"{last.id}.csv: points of specimen {last.id} changed" in run.output
    run = _invoke("report", out)
    assert run.exit_code == 0, run.output
    assert (out / "report" / "outlines.png").is_file()
    assert "sampled points drawn" in (out / "report" / "index.html").read_text()


def test_one_tps_file_is_a_study_and_its_folder_is_no_output_folder(tmp_path):
    folder = write_plane_study(tmp_path / "leaves", plane_collection(3, 10, seed=9), csv_last=False)
    out = tmp_path / "out"
    run = _invoke("align", folder / "leaves.tps", "--out", out, "--points", 10, "--workers", 1, "--no-report")
    assert run.exit_code == 0, run.output
    assert read_results(out).specimens == ["leaf0", "leaf1", "leaf2"]
    assert _invoke("export", out, "--format", "aligned").exit_code == 0  # the file is found again
    run = _invoke("align", folder, "--out", folder, "--points", 10, "--no-report")
    assert run.exit_code == 2 and "is the folder whose point files are read" in run.output


def test_the_fish_outline_placed_four_ways_is_put_back_exactly(shared_data, tmp_path):
    from scipy.io import loadmat

    model = np.asarray(loadmat(shared_data / "rpm2d_prgls" / "save_fish_rot_1_1.mat")["x1"], dtype=float)
    rng = np.random.default_rng(10)
    placements = {"fish_a": orthogonal(0.0, False), "fish_b": orthogonal(np.radians(30), True),
                  "fish_c": orthogonal(np.radians(120), False), "fish_d": orthogonal(np.radians(200), True)}
    points = {sid: (model @ q.T * (1 + k) + [k, -k])[rng.permutation(len(model))]
              for k, (sid, q) in enumerate(placements.items())}
    write_tps(tmp_path / "fish.tps", list(points), list(points.values()))
    out = tmp_path / "out"
    run = _invoke("align", tmp_path / "fish.tps", "--out", out, "--points", len(model), "--workers", 1,
                  "--correspondence", "search", "--no-report")
    assert run.exit_code == 0, run.output
    result = read_results(out)
    reference = result.sync.reference
    assert result.energies.max() < 1e-12
    for sid, q in placements.items():
        np.testing.assert_allclose(result.sync.transforms[sid], placements[reference] @ q.T, atol=1e-9)
        # Every pseudo-landmark sits on the reference's, exactly.
        np.testing.assert_allclose(result.landmarks[sid], result.landmarks[reference], atol=1e-9)
