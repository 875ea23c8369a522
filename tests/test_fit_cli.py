"""`morphoalign fit`: a fragment (or a folder of them) fitted to one model, its files, and its refusals."""

import csv
import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from registration_oracles import random_rotation
from scipy.spatial import cKDTree

from morphoalign.cli import cli
from morphoalign.collection.fragments import FIT_TABLE


def _model(rng, m=150):
    u, v = rng.uniform(-1, 1, (2, m))
    return np.c_[u, v, 0.4 * np.sin(2.5 * u) * np.cos(1.5 * v) + 0.2 * u * v]


def _write_goicp(path, points):
    """Go-ICP's point list: the count, then one ``x y z`` per line."""
    path.write_text(f"{len(points)}\n" + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist()))


def _write_csv(path, points):
    path.write_text("x,y,z\n" + "".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in points.tolist()))


def _fragment(rng, Q, n=8):
    """``n`` model points with light noise, moved by a random rigid motion: (moved points, their true places)."""
    placed = Q[rng.permutation(len(Q))[:n]] + rng.normal(size=(n, 3)) * 0.03
    return placed @ random_rotation(rng).T + rng.normal(size=3), placed


def _energy(points, Q):
    d, _ = cKDTree(Q).query(points)
    return float(np.sum(d * d))


@pytest.fixture
def scene(tmp_path):
    rng = np.random.default_rng(10)
    Q = _model(rng)
    moved, placed = _fragment(rng, Q)
    _write_goicp(tmp_path / "model.txt", Q)
    _write_csv(tmp_path / "piece.csv", moved)
    return tmp_path, Q, moved, placed


def test_fit_prints_the_certified_fit_and_writes_its_files(scene):
    folder, Q, moved, placed = scene
    out, report = folder / "out", folder / "fit.json"
    result = CliRunner().invoke(cli, ["fit", str(folder / "piece.csv"), str(folder / "model.txt"), "--points", "8",
                                      "--rtol", "1e-2", "--no-reflection", "--json", str(report), "--out", str(out)])
    assert result.exit_code == 0, result.output
    for key in ("energy", "rmse", "gap", "certified   yes", "reflection  no", "evaluations", "seconds"):
        assert key in result.output
    document = json.loads(report.read_text())
    assert document["certified"] and not document["reflection"]
    assert document == json.loads((out / "piece.json").read_text())
    # never worse than the true placement, and the energy is that of the written points
    assert document["energy"] <= _energy(placed, Q) + 1e-12
    written = trimesh.load(out / "piece.ply", process=False).vertices
    assert written.shape == (8, 3)
    assert document["energy"] == pytest.approx(_energy(written, Q), rel=1e-9)
    # the written points are the fragment's sample (here: all its points) under the reported transform
    expected = moved @ np.array(document["fit"]["rotation"]).T + document["fit"]["translation"]
    assert np.max(cKDTree(expected).query(written)[0]) < 1e-9
    png = (out / "piece.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_folder_of_fragments_gets_a_table_and_resumes(scene):
    folder, Q, moved, placed = scene
    pieces = folder / "pieces"
    pieces.mkdir()
    rng = np.random.default_rng(3)
    _write_csv(pieces / "a.csv", moved)
    _write_goicp(pieces / "b.txt", _fragment(rng, Q)[0])
    out = folder / "out"
    args = ["fit", str(pieces), str(folder / "model.txt"), "--points", "8", "--rtol", "0.05", "--no-reflection",
            "--out", str(out)]
    first = CliRunner().invoke(cli, args)
    assert first.exit_code == 0, first.output
    with open(out / FIT_TABLE, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["fragment"] for r in rows] == ["a", "b"] and all(r["certified"] == "TRUE" for r in rows)
    # point-file fragments: no .aligned.ply (there is no mesh of theirs to move)
    assert {p.name for p in out.iterdir()} == {FIT_TABLE} | {f"{s}.{e}" for s in "ab"
                                                             for e in ("ply", "json", "png", "matrix.txt", "tfm")}
    for row in rows:  # what is proven, and the other poses, are in the table
        assert row["verdict"].startswith("certified") and int(row["alternatives"]) <= 3
        if int(row["alternatives"]):
            assert float(row["alt1_energy"]) >= float(row["energy"]) and float(row["alt1_angle"]) > 0
    table = (out / FIT_TABLE).read_bytes()
    again = CliRunner().invoke(cli, args)
    assert again.exit_code == 0 and "2 already stored" in again.output, again.output
    assert (out / FIT_TABLE).read_bytes() == table
    # another option fits again
    changed = CliRunner().invoke(cli, args[:-2] + ["--rtol", "0.1", "--out", str(out), "-q"])
    assert changed.exit_code == 0 and changed.output == ""
    assert json.loads((out / "a.json").read_text())["options"]["rtol"] == 0.1


def test_a_fragment_that_cannot_lie_on_the_model_is_warned_of(scene):
    """A blob of points fitted to a thin surface: its best pose is still found, and the output, the table and
    the document say that it may not be part of the model."""
    folder, Q, _, _ = scene
    pieces = folder / "pieces"
    pieces.mkdir()
    rng = np.random.default_rng(8)
    _write_csv(pieces / "blob.csv", rng.normal(size=(10, 3)) * 0.6)
    _write_csv(pieces / "piece.csv", _fragment(rng, Q, n=10)[0])
    out = folder / "out"
    single = CliRunner().invoke(cli, ["fit", str(pieces / "blob.csv"), str(folder / "model.txt"), "--points", "10",
                                      "--rtol", "0.05", "--time-limit", "5"])
    assert single.exit_code == 0, single.output
    assert "warning     the fragment lies" in single.output and "another specimen" in single.output
    folder_run = CliRunner().invoke(cli, ["fit", str(pieces), str(folder / "model.txt"), "--points", "10", "--rtol",
                                          "0.05", "--time-limit", "5", "--out", str(out)])
    assert folder_run.exit_code == 0, folder_run.output
    assert "blob: " in folder_run.output and "may not be part of the model" in folder_run.output.split("blob: ")[1].splitlines()[0]
    with open(out / FIT_TABLE, newline="") as fh:
        rows = {r["fragment"]: r for r in csv.DictReader(fh)}
    assert "another specimen" in rows["blob"]["warning"] and rows["piece"]["warning"] == ""
    assert json.loads((out / "blob.json").read_text())["warning"] == rows["blob"]["warning"]


def _one_line_error(result, *fragments, code=1):
    assert result.exit_code == code, result.output
    assert isinstance(result.exception, SystemExit)  # no traceback
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    for fragment in fragments:
        assert fragment in lines[0], result.output


@pytest.mark.parametrize("name, content, reason", [
    ("empty.csv", "", "empty"),
    ("bad.ply", "ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n", "bad.ply"),
    ("few.csv", "x,y,z\n0,0,0\n1,0,0\n0,1,0\n0,0,1\n1,1,1\n", "only 5 points, fewer than the requested sample size 8"),
    ("nan.csv", "x,y,z\n0,0,0\n1,0,nan\n0,1,0\n0,0,1\n1,1,1\n2,1,1\n1,2,1\n1,1,2\n", "non-finite"),
])
def test_bad_fragment_is_one_line_and_writes_nothing(scene, name, content, reason):
    folder = scene[0]
    (folder / name).write_text(content)
    out, report = folder / "out", folder / "fit.json"
    result = CliRunner().invoke(cli, ["fit", str(folder / name), str(folder / "model.txt"), "--points", "8",
                                      "--out", str(out), "--json", str(report)])
    _one_line_error(result, name, reason)
    assert not out.exists() and not report.exists()


def test_bad_model_and_bad_file_in_a_folder_write_nothing(scene):
    folder = scene[0]
    (folder / "model.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")
    result = CliRunner().invoke(cli, ["fit", str(folder / "piece.csv"), str(folder / "model.off"), "--points", "8"])
    _one_line_error(result, "model.off")
    pieces = folder / "pieces"
    pieces.mkdir()
    (pieces / "a.csv").write_text((folder / "piece.csv").read_text())
    (pieces / "b.csv").write_text("x,y,z\n")
    out = folder / "out"
    result = CliRunner().invoke(cli, ["fit", str(pieces), str(folder / "model.txt"), "--points", "8", "--out", str(out)])
    _one_line_error(result, "b.csv")
    assert not out.exists()


def test_folder_needs_out(scene):
    folder = scene[0]
    (folder / "pieces").mkdir()
    result = CliRunner().invoke(cli, ["fit", str(folder / "pieces"), str(folder / "model.txt")])
    _one_line_error(result, "--out", code=2)


def _read_tfm(path):
    """The 4 x 4 matrix of an ITK ``AffineTransform_double_3_3`` text file (``x -> M (x - c) + c + t``)."""
    lines = path.read_text().splitlines()
    assert lines[0] == "#Insight Transform File V1.0"
    fields = dict(line.split(": ", 1) for line in lines if not line.startswith("#"))
    assert fields["Transform"] == "AffineTransform_double_3_3"
    values = np.array(fields["Parameters"].split(), dtype=float)
    centre = np.array(fields["FixedParameters"].split(), dtype=float)
    M = np.eye(4)
    M[:3, :3] = values[:9].reshape(3, 3)
    M[:3, 3] = values[9:] + centre - M[:3, :3] @ centre
    return M


def test_mesh_fragment_gets_its_moved_mesh_matrix_and_slicer_transform(scene):
    """ID.aligned.ply is the fragment's mesh under the fit; ID.matrix.txt and ID.tfm (read back) give the same map."""
    folder, Q, moved, placed = scene
    rng = np.random.default_rng(8)
    vertices = np.vstack([moved, moved.mean(0) + rng.normal(size=(4, 3)) * 0.01])  # 4 vertices more than sampled
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 0], [8, 9, 10], [9, 10, 11]])
    trimesh.Trimesh(vertices, faces, process=False).export(folder / "piece.ply")
    vertices = trimesh.load(folder / "piece.ply", process=False).vertices  # as stored (single precision)
    out = folder / "out"
    result = CliRunner().invoke(cli, ["fit", str(folder / "piece.ply"), str(folder / "model.txt"), "--points", "8",
                                      "--rtol", "1e-2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "aligned.ply" in result.output and "verdict     certified" in result.output
    fit = json.loads((out / "piece.json").read_text())["fit"]
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = fit["rotation"], fit["translation"]
    aligned = trimesh.load(out / "piece.aligned.ply", process=False)
    assert np.array_equal(aligned.faces, faces)
    assert np.allclose(aligned.vertices, vertices @ A[:3, :3].T + A[:3, 3], rtol=0, atol=1e-12)
    assert np.allclose(np.loadtxt(out / "piece.matrix.txt"), A, rtol=0, atol=0)
    # Slicer: the file holds LPS, model -> fragment; undo both to get the RAS fragment -> model map
    C = np.diag([-1.0, -1.0, 1.0, 1.0])
    itk = _read_tfm(out / "piece.tfm")
    ras = C @ np.linalg.inv(itk) @ C
    mapped = np.c_[vertices, np.ones(len(vertices))] @ ras.T  # the fragment's own points ...
    assert np.max(np.abs(mapped[:, :3] - aligned.vertices)) < 1e-9  # ... onto the fitted ones
    fitted = trimesh.load(out / "piece.ply", process=False).vertices  # and the sample, fitted, back onto the model
    assert _energy(fitted, Q) == pytest.approx(json.loads((out / "piece.json").read_text())["energy"], rel=1e-9)
    assert not np.allclose(ras, itk)  # the stored matrix is not the RAS one: a swap would be caught


def test_atol_is_per_point(scene):
    folder = scene[0]
    report = folder / "fit.json"
    result = CliRunner().invoke(cli, ["fit", str(folder / "piece.csv"), str(folder / "model.txt"), "--points", "8",
                                      "--rtol", "0", "--atol", "0.5", "--no-reflection", "--json", str(report)])
    assert result.exit_code == 0, result.output
    document = json.loads(report.read_text())
    assert document["options"]["mse_atol"] == 0.5
    # the library was given the total: 0.5 per point times the 8 points counted
    assert document["fit"]["tolerance"] == 0.5 * 8
    assert document["certified"] and document["gap"] <= 4.0


def test_budget_verdict_and_alternatives_are_printed(scene):
    folder = scene[0]
    report = folder / "fit.json"
    result = CliRunner().invoke(cli, ["fit", str(folder / "piece.csv"), str(folder / "model.txt"), "--points", "8",
                                      "--rtol", "0", "--max-lookups", "8", "--json", str(report)])
    assert result.exit_code == 0, result.output
    document = json.loads(report.read_text())
    assert not document["certified"] and document["fit"]["lower_bound"] == 0
    assert "no bound yet: this pose is the best found, not proven" in result.output
    assert document["verdict"].startswith("no bound yet: this pose is the best found, not proven (stopped by")
    assert len(document["alternatives"]) == result.output.count("other pose ")
    assert document["options"]["max_lookups"] == 8


@pytest.mark.parametrize("name, content, reason", [
    ("flat.csv", "x,y,z\n" + "".join(f"{i},{2 * i},{-i}\n" for i in range(8)), "one line"),
])
def test_degenerate_fragment_is_one_line(scene, name, content, reason):
    folder = scene[0]
    (folder / name).write_text(content)
    result = CliRunner().invoke(cli, ["fit", str(folder / name), str(folder / "model.txt"), "--points", "8"])
    _one_line_error(result, name, reason)


def test_coincident_model_is_one_line(scene):
    folder = scene[0]
    _write_goicp(folder / "dot.txt", np.ones((20, 3)))
    result = CliRunner().invoke(cli, ["fit", str(folder / "piece.csv"), str(folder / "dot.txt"), "--points", "8"])
    _one_line_error(result, "dot.txt", "coincide")
