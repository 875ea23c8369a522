import numpy as np
import pytest
import trimesh

from morphoalign.errors import MeshError, MorphoalignError
from morphoalign.io.meshes import (
    load_mesh,
    load_specimens,
    write_clouds_csv,
    write_clouds_npz,
    write_ply,
)


def _box():
    return trimesh.creation.box(extents=(1.0, 2.0, 3.0))


@pytest.mark.parametrize("ext", ["ply", "off", "obj", "stl"])
def test_every_format_loads(tmp_path, ext):
    mesh = _box()
    path = tmp_path / f"specimen.{ext}"
    mesh.export(path)
    s = load_mesh(path)
    assert s.id == "specimen"
    assert s.n_faces == 12
    # STL stores each triangle's corners separately; the others share vertices.
    assert s.n_vertices == (36 if ext == "stl" else 8)
    np.testing.assert_allclose(np.ptp(s.vertices, axis=0), [1.0, 2.0, 3.0])
    assert len(s.sha256) == 64


def test_ascii_and_binary_ply(tmp_path):
    mesh = _box()
    (tmp_path / "a.ply").write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))
    (tmp_path / "b.ply").write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    a, b = load_mesh(tmp_path / "a.ply"), load_mesh(tmp_path / "b.ply")
    assert b"ascii" in (tmp_path / "a.ply").read_bytes()[:60]
    np.testing.assert_allclose(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


def test_written_files_have_ordinary_permissions(tmp_path):
    import os
    import stat

    write_ply(tmp_path / "x.ply", np.eye(3))
    mode = stat.S_IMODE(os.stat(tmp_path / "x.ply").st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask


def test_write_ply_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(10, 3))
    f = rng.integers(0, 10, size=(7, 3))
    write_ply(tmp_path / "x.ply", v, f)
    s = load_mesh(tmp_path / "x.ply")
    np.testing.assert_array_equal(s.vertices, v)
    np.testing.assert_array_equal(s.faces, f)


def test_real_binary_ply(shared_data):
    report = load_specimens(shared_data / "tac_ply8" / "meshes")
    assert len(report.specimens) == 8 and not report.problems
    for s in report.specimens:
        assert s.n_vertices > 5000 and s.n_faces > 9000
        assert s.faces.max() < s.n_vertices
    # one file has an unreferenced vertex: vertices are kept as in the file
    assert any(len(np.setdiff1d(np.arange(s.n_vertices), s.faces)) > 0 for s in report.specimens)


def test_real_ascii_off(shared_data):
    folder = shared_data / "teeth15" / "meshes"
    report = load_specimens(folder)
    assert report.ids == [f"{i:03d}" for i in range(1, 16)]
    first = report.specimens[0]
    header = (folder / "001.off").read_text().split("\n")[1].split()
    assert first.n_vertices == int(header[0]) and first.n_faces == int(header[1])


# --- bad input: each case names the file and the reason -----------------------------------


def _write(path, data):
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


@pytest.mark.parametrize(
    "name, content, reason",
    [
        ("empty.ply", b"", "empty file"),
        ("corrupt.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
                        b"property float y\nproperty float z\nend_header\n\x00\x01", "corrupt"),
        ("garbage.off", "this is not a mesh\n", "corrupt"),
        ("garbage.stl", b"\x00" * 10, "corrupt"),
        ("novert.off", "OFF\n0 0 0\n", "no vertices"),
        ("nofaces.off", "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "no faces"),
        ("nan.off", "OFF\n3 1 0\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n", "non-finite"),
        ("flat.off", "OFF\n3 1 0\n1 1 1\n1 1 1\n1 1 1\n3 0 1 2\n", "zero extent"),
        ("badidx.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "corrupt"),
    ],
)
def test_bad_files_give_clear_errors(tmp_path, name, content, reason):
    path = _write(tmp_path / name, content)
    with pytest.raises(MeshError) as info:
        load_mesh(path)
    message = str(info.value)
    assert name in message
    assert reason in message
    assert "\n" not in message


def test_too_few_vertices(tmp_path):
    path = tmp_path / "box.ply"
    _box().export(path)
    with pytest.raises(MeshError, match="fewer than the requested sample size 50"):
        load_mesh(path, min_vertices=50)


def test_missing_and_unsupported(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        load_mesh(tmp_path / "nothing.ply")
    with pytest.raises(MeshError, match="unsupported format"):
        load_mesh(_write(tmp_path / "notes.txt", "x"))


def test_folder_skips_bad_files_and_reports_them(tmp_path):
    for name in ("a.ply", "b.off", "c.obj"):
        _box().export(tmp_path / name)
    _write(tmp_path / "broken.stl", b"\x00" * 10)
    _write(tmp_path / "README.txt", "not a mesh, ignored")
    with pytest.warns(UserWarning, match="broken.stl"):
        report = load_specimens(tmp_path)
    assert report.ids == ["a", "b", "c"]
    assert len(report.problems) == 1 and "broken.stl" in str(report.problems[0])
    with pytest.raises(MeshError, match="broken.stl"):
        load_specimens(tmp_path, strict=True)


def test_folder_needs_two_specimens(tmp_path):
    _box().export(tmp_path / "a.ply")
    _write(tmp_path / "b.ply", b"")
    with pytest.raises(MorphoalignError, match=r"found 1 usable specimen \(a.ply\) of 2 mesh file\(s\), fewer than two "
                                               r"usable specimens; skipped 1: .*b.ply: empty file"):
        with pytest.warns(UserWarning):
            load_specimens(tmp_path)
    # fewer vertices than points is a reason to skip only where the sample takes vertices
    from morphoalign.sampling import required_vertices

    assert required_vertices(500, "surface") == 0 and required_vertices(500, "vertices") == 500


def test_duplicate_stems_name_both_files(tmp_path):
    _box().export(tmp_path / "x.ply")
    _box().export(tmp_path / "x.off")
    with pytest.raises(MorphoalignError) as info:
        load_specimens(tmp_path)
    assert "x.ply" in str(info.value) and "x.off" in str(info.value)


def test_recursive(tmp_path):
    (tmp_path / "sub").mkdir()
    _box().export(tmp_path / "a.ply")
    _box().export(tmp_path / "sub" / "b.ply")
    with pytest.raises(MorphoalignError, match="fewer than two"):
        load_specimens(tmp_path)
    assert load_specimens(tmp_path, recursive=True).ids == ["a", "b"]


def test_empty_folder(tmp_path):
    with pytest.raises(MorphoalignError, match="no mesh files"):
        load_specimens(tmp_path)


def test_clouds_npz_and_csv(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(2, 5, 3))
    cen = rng.normal(size=(2, 3))
    sc = np.array([1.5, 2.5])
    write_clouds_npz(tmp_path / "c.npz", ["a", "b,c"], pts, cen, sc, metadata={"points": 5})
    data = np.load(tmp_path / "c.npz")
    assert list(data["ids"]) == ["a", "b,c"]
    np.testing.assert_array_equal(data["points"], pts)
    write_clouds_csv(tmp_path / "c.csv", ["a", "b,c"], pts, cen, sc)
    import csv

    rows = list(csv.DictReader(open(tmp_path / "c.csv")))
    assert len(rows) == 10 and rows[5]["specimen"] == "b,c"
    back = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows]).reshape(2, 5, 3)
    np.testing.assert_array_equal(back, pts)
    assert float(rows[7]["scale"]) == 2.5
