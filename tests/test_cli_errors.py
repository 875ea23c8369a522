"""Unwritable output paths give a one-line error naming the path, exit code 1, no traceback."""

import os

import pytest
import trimesh
from click.testing import CliRunner

from morphoalign.cli import cli
from morphoalign.errors import MorphoalignError
from morphoalign.io import meshes as io


def _meshes(folder):
    folder.mkdir()
    for i in range(2):
        m = trimesh.creation.icosphere(subdivisions=2)
        m.vertices *= [1.0 + i, 1.0, 0.5]
        m.export(folder / f"s{i}.ply")
    return folder


def _assert_one_line_error(result, *fragments):
    assert result.exit_code == 1, result.output
    # A traceback would surface as an exception other than Click's SystemExit.
    assert isinstance(result.exception, SystemExit)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    for fragment in fragments:
        assert fragment in lines[0], result.output


@pytest.fixture
def blocker(tmp_path):
    """A plain file where the commands below expect a folder."""
    path = tmp_path / "blocker"
    path.write_text("not a folder\n")
    return path


def test_sample_out_below_a_file(tmp_path, blocker):
    folder = _meshes(tmp_path / "in")
    for target in (blocker / "x.npz", blocker / "deeper" / "x.npz"):
        result = CliRunner().invoke(cli, ["sample", str(folder), "-k", "10", "-q", "-o", str(target)])
        _assert_one_line_error(result, str(target), f"{blocker} is a file, not a folder")


def test_sample_csv_below_a_file(tmp_path, blocker):
    folder = _meshes(tmp_path / "in")
    result = CliRunner().invoke(cli, ["sample", str(folder), "-k", "10", "-q", "-o", str(tmp_path / "x.npz"),
                                      "--csv", str(blocker / "x.csv")])
    _assert_one_line_error(result, str(blocker / "x.csv"))


def test_align_out_below_a_file(tmp_path, blocker):
    folder = _meshes(tmp_path / "in")
    out = blocker / "run"
    result = CliRunner().invoke(cli, ["align", str(folder), "--out", str(out), "--method", "local",
                                      "--points", "10", "--workers", "1", "--no-report", "-q"])
    _assert_one_line_error(result, str(out))
    assert blocker.is_file()


def test_make_samples_out_below_a_file(blocker):
    out = blocker / "samples"
    result = CliRunner().invoke(cli, ["make-samples", str(out), "-q"])
    _assert_one_line_error(result, str(out))


def test_failed_atomic_write_names_the_file_and_leaves_nothing(tmp_path, monkeypatch):
    target = tmp_path / "x.bin"

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied", str(dst))

    monkeypatch.setattr(io.os, "replace", refuse)
    with pytest.raises(MorphoalignError, match="x.bin: cannot write \\(Permission denied\\)"):
        io.atomic_write_bytes(target, b"payload")
    assert os.listdir(tmp_path) == []


def test_sample_more_points_than_the_dense_surface_sample(tmp_path):
    """Surface sampling takes at most DENSE_SURFACE_POINTS points whatever the vertex count: refused at once."""
    from morphoalign.sampling import DENSE_SURFACE_POINTS

    folder = _meshes(tmp_path / "in")
    points = DENSE_SURFACE_POINTS + 1
    result = CliRunner().invoke(cli, ["sample", str(folder), "-k", str(points), "-q", "-o", str(tmp_path / "x.npz")])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit)  # a bad option value
    assert result.output.strip() == f"Error: --points: surface sampling takes at most {DENSE_SURFACE_POINTS} points, not {points}"
    assert not (tmp_path / "x.npz").exists()
    # fewer vertices than points is no reason to refuse a mesh under surface sampling
    result = CliRunner().invoke(cli, ["sample", str(folder), "-k", "500", "-q", "-o", str(tmp_path / "x.npz")])
    assert result.exit_code == 0, result.output


def test_pair_json_below_a_file(tmp_path, blocker):
    folder = _meshes(tmp_path / "in")
    target = blocker / "pair.json"
    result = CliRunner().invoke(cli, ["pair", str(folder / "s0.ply"), str(folder / "s1.ply"), "--points", "10",
                                      "--method", "local", "--json", str(target)])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit)
    last = result.output.strip().splitlines()[-1]
    assert last.startswith(f"Error: --json {target}: cannot write") and f"{blocker} is a file" in last


@pytest.mark.parametrize("keep, expected", [
    (0.2, "truncated OFF file (the header declares 42 vertices, the file holds"),
    (0.9, "truncated OFF file (the header declares 80 faces, the file holds"),
])
def test_a_truncated_off_file_is_named_in_one_plain_line(tmp_path, keep, expected):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    vertices = "".join(f"{float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in mesh.vertices)
    faces = "".join(f"3 {a} {b} {c}\n" for a, b, c in mesh.faces)
    text = f"OFF\n{len(mesh.vertices)} {len(mesh.faces)} 0\n" + vertices + faces
    lines = text.splitlines(keepends=True)
    (tmp_path / "broken.off").write_text("".join(lines[:int(keep * len(lines))]))
    mesh.export(tmp_path / "whole.ply")
    result = CliRunner().invoke(cli, ["pair", str(tmp_path / "broken.off"), str(tmp_path / "whole.ply")])
    _assert_one_line_error(result, "broken.off", expected)
    for word in ("array", "shape", "sequence", "dimension"):
        assert word not in result.output
