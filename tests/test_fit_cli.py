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
    assert {p.name for p in out.iterdir()} == {FIT_TABLE} | {f"{s}.{e}" for s in "ab" for e in ("ply", "json", "png")}
    table = (out / FIT_TABLE).read_bytes()
    again = CliRunner().invoke(cli, args)
    assert again.exit_code == 0 and "2 already stored" in again.output, again.output
    assert (out / FIT_TABLE).read_bytes() == table
    # another option fits again
    changed = CliRunner().invoke(cli, args[:-2] + ["--rtol", "0.1", "--out", str(out), "-q"])
    assert changed.exit_code == 0 and changed.output == ""
    assert json.loads((out / "a.json").read_text())["options"]["rtol"] == 0.1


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
