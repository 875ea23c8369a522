import numpy as np
import trimesh
from click.testing import CliRunner

from morphoalign.cli import cli


def _folder(tmp_path):
    for i, sub in enumerate((2, 3, 2)):
        m = trimesh.creation.icosphere(subdivisions=sub)
        m.vertices *= [1.0 + i, 1.0, 0.5]
        m.export(tmp_path / f"s{i}.ply")
    return tmp_path


def test_sample_writes_npz_and_csv(tmp_path):
    (tmp_path / "in").mkdir()
    folder = _folder(tmp_path / "in")
    out = tmp_path / "clouds.npz"
    result = CliRunner().invoke(cli, ["sample", str(folder), "--points", "20", "--out", str(out),
                                      "--csv", str(tmp_path / "c.csv")])
    assert result.exit_code == 0, result.output
    data = np.load(out)
    assert list(data["ids"]) == ["s0", "s1", "s2"]
    assert data["points"].shape == (3, 20, 3)
    np.testing.assert_allclose(np.linalg.norm(data["points"], axis=(1, 2)), 1.0)
    assert data["scales"].shape == (3,) and np.all(data["scales"] > 0)
    lines = (tmp_path / "c.csv").read_text().splitlines()
    assert len(lines) == 1 + 60


def test_sample_skips_bad_file_and_names_it(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    _folder(folder)
    (folder / "broken.off").write_text("OFF\n3 1 0\n0 0 0\n")
    result = CliRunner().invoke(cli, ["sample", str(folder), "-k", "10", "-o", str(tmp_path / "x.npz")])
    assert result.exit_code == 0
    assert "warning: skipping" in result.output and "broken.off" in result.output
    assert "skipped 1 file(s)" in result.output
    strict = CliRunner().invoke(cli, ["sample", str(folder), "-k", "10", "-o", str(tmp_path / "y.npz"),
                                      "--strict"])
    assert strict.exit_code == 1
    assert "broken.off" in strict.output and "Traceback" not in strict.output
    assert strict.exception is None or isinstance(strict.exception, SystemExit)


def test_sample_errors_are_one_line(tmp_path):
    result = CliRunner().invoke(cli, ["sample", str(tmp_path / "missing"), "-o", str(tmp_path / "x.npz")])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0 and "no such file or folder" in result.output
    folder = tmp_path / "in"
    folder.mkdir()
    _folder(folder)
    too_many = CliRunner().invoke(cli, ["sample", str(folder), "-k", "100000", "-o", str(tmp_path / "x.npz")])
    assert too_many.exit_code == 2 and "--points: surface sampling takes at most 20000 points" in too_many.output
    too_few = CliRunner().invoke(cli, ["sample", str(folder), "-k", "1000", "--sampling", "vertices",
                                       "-o", str(tmp_path / "x.npz")])
    assert too_few.exit_code == 1 and "fewer than two usable specimens" in too_few.output
    bad_option = CliRunner().invoke(cli, ["sample", str(folder), "-k", "0", "-o", str(tmp_path / "x.npz")])
    assert bad_option.exit_code == 2


def test_help_reads_like_a_manual():
    result = CliRunner().invoke(cli, ["sample", "--help"])
    assert result.exit_code == 0
    assert "--points" in result.output and "Example" in result.output


def test_sample_reads_point_files_in_2d_and_3d(tmp_path):
    """A TPS file of several 2D specimens, and single CSV specimens: their own points, FPS-subsampled."""
    rng = np.random.default_rng(0)
    shapes = [rng.normal(size=(12, 2)) * [3.0, 1.0] + 10.0 for _ in range(3)]
    tps = "".join(f"LM={len(s)}\n" + "".join(f"{x} {y}\n" for x, y in s) + f"ID=f{i}\n" for i, s in enumerate(shapes))
    (tmp_path / "fish.tps").write_text(tps)
    out = tmp_path / "clouds.npz"
    result = CliRunner().invoke(cli, ["sample", str(tmp_path / "fish.tps"), "-k", "8", "-o", str(out),
                                      "--csv", str(tmp_path / "c.csv")])
    assert result.exit_code == 0, result.output
    data = np.load(out)
    assert list(data["ids"]) == ["f0", "f1", "f2"]
    assert data["points"].shape == (3, 8, 2) and data["centroids"].shape == (3, 2)
    np.testing.assert_allclose(np.linalg.norm(data["points"], axis=(1, 2)), 1.0)
    for i, shape in enumerate(shapes):
        # every sampled point is one of the specimen's own landmarks
        original = data["points"][i] * data["scales"][i] + data["centroids"][i]
        assert np.min(np.linalg.norm(original[:, None] - shape[None], axis=2), axis=1).max() < 1e-9
    lines = (tmp_path / "c.csv").read_text().splitlines()
    assert lines[0] == "specimen,point,x,y,centroid_x,centroid_y,scale" and len(lines) == 1 + 24
    # one 3D specimen in a CSV file; a folder of them with a bad one skipped
    folder = tmp_path / "points"
    folder.mkdir()
    for i in range(2):
        np.savetxt(folder / f"p{i}.csv", rng.normal(size=(10, 3)), delimiter=",", header="x,y,z", comments="")
    (folder / "bad.csv").write_text("x,y,z\n1,2\n")
    one = CliRunner().invoke(cli, ["sample", str(folder / "p0.csv"), "-k", "10", "-o", str(tmp_path / "one.npz")])
    assert one.exit_code == 0, one.output
    assert np.load(tmp_path / "one.npz")["points"].shape == (1, 10, 3)
    many = CliRunner().invoke(cli, ["sample", str(folder), "-k", "6", "-o", str(tmp_path / "many.npz")])
    assert many.exit_code == 0, many.output
    assert "warning: skipping" in many.output and "bad.csv" in many.output
    assert list(np.load(tmp_path / "many.npz")["ids"]) == ["p0", "p1"]
