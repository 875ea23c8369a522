import numpy as np
import pytest

from morphoalign.errors import MorphoalignError, PointFileError
from morphoalign.io.pointfiles import (
    format_tps,
    load_point_specimens,
    points_digest,
    read_csv_points,
    read_point_file,
    read_text_points,
    read_tps,
    write_tps,
)

# Two specimens the way geomorph's writeland.tps writes them (rows, then ID=, blank line).
GEOMORPH_TPS = """LM=3
0.5 1
2 3.25
-1 4
ID=alpha

LM=3
1 1
2 2
3 5
ID=beta

"""


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def _refusal(tmp_path, name, text, *fragments, reader=read_point_file):
    """The one-line error for a file: it names the file and says each fragment."""
    path = _write(tmp_path, name, text)
    with pytest.raises(PointFileError) as info:
        reader(path)
    message = str(info.value)
    assert message.startswith(str(path) + ":") and "\n" not in message
    for fragment in fragments:
        assert fragment in message, message
    return message


# --- TPS ------------------------------------------------------------------------------------------


def test_tps_many_specimens_as_geomorph_writes_them(tmp_path):
    specimens = read_tps(_write(tmp_path, "set.tps", GEOMORPH_TPS))
    assert [s.id for s in specimens] == ["alpha", "beta"]
    assert [s.index for s in specimens] == [0, 1]
    np.testing.assert_array_equal(specimens[0].points, [[0.5, 1.0], [2.0, 3.25], [-1.0, 4.0]])
    assert specimens[1].dimension == 2 and specimens[1].n_points == 3
    assert all(s.scale is None for s in specimens)


def test_tps_ids_from_id_then_image_then_file(tmp_path):
    text = "LM=2\n0 0\n1 1\nIMAGE=C:\\photos\\wing_07.jpg\nLM=2\n0 0\n1 2\nLM=2\n0 0\n3 1\nID=named\nIMAGE=x.tif\n"
    ids = [s.id for s in read_tps(_write(tmp_path, "wings.tps", text))]
    assert ids == ["wing_07", "wings_2", "named"]
    one = read_tps(_write(tmp_path, "single.tps", "LM=2\n0 0\n1 1\n"))
    assert [s.id for s in one] == ["single"]


def test_tps_scale_is_applied_and_reported(tmp_path):
    text = "LM=2\n10 20\n30 40\nSCALE=0.01\nID=a\nLM=2\n1 2\n3 4\nSCALE=2\nID=b\n"
    notes = []
    a, b = read_tps(_write(tmp_path, "s.tps", text), notes=notes)
    np.testing.assert_allclose(a.points, [[0.1, 0.2], [0.3, 0.4]])
    np.testing.assert_array_equal(b.points, [[2, 4], [6, 8]])
    assert (a.scale, b.scale) == (0.01, 2.0)
    assert len(notes) == 2 and "SCALE=0.01" in notes[0] and "'a'" in notes[0] and "s.tps" in notes[0]


def test_tps_curves_ignored_or_appended(tmp_path):
    text = "LM=2\n0 0\n1 0\nCURVES=2\nPOINTS=2\n5 5\n6 6\nPOINTS=1\n7 7\nID=c\nCOMMENT=x=1\nLM=2\n0 1\n1 1\nID=d\n"
    path = _write(tmp_path, "curves.tps", text)
    notes = []
    ignored = read_tps(path, notes=notes)
    assert ignored[0].n_points == 2 and "3 curve points ignored" in notes[0]
    appended = read_tps(path, curves="append")
    np.testing.assert_array_equal(appended[0].points, [[0, 0], [1, 0], [5, 5], [6, 6], [7, 7]])
    assert appended[1].n_points == 2
    outlines = read_tps(_write(tmp_path, "o.tps", "LM=0\nOUTLINES=1\nPOINTS=3\n0 0\n1 0\n0 1\nID=o\n"),
                        curves="append")
    assert outlines[0].n_points == 3


def test_tps_3d_and_ignored_keywords(tmp_path):
    text = "COMMENT=made by hand\nLM3=2\n0 0 0\n1 2 3\nVARIABLES=length\nRADII=4\nID=z\n"
    (s,) = read_tps(_write(tmp_path, "d3.tps", text))
    assert s.dimension == 3 and s.id == "z"


@pytest.mark.parametrize("text, fragments", [
    ("LM=3\n0 0\n1 1\nID=a\n", ("line 1", "LM=3 but 2 coordinate rows", "ID= at line 4")),
    ("LM=3\n0 0\n1 1\n", ("LM=3 but 2 coordinate rows", "end of the file")),
    ("LM=2\n0 0\n1 1\n2 2\n", ("line 4", "beyond the 2 declared by LM= at line 1")),
    ("LM=2\n0 0 0\n1 1\n", ("line 2", "3 values, expected 2", "LM=, 2D")),
    ("LM3=2\n0 0\n1 1\n", ("line 2", "2 values, expected 3")),
    ("LM=2\n0 0\n1 a\n", ("line 3", "non-numeric value 'a'")),
    ("LM=2\n0 0\nNA 1\n", ("line 3", "missing value 'NA'")),
    ("LM=2\n0 inf\n1 1\n", ("line 2", "non-finite value 'inf'")),
    ("LM=2\n0 0\n1 1\nSCALE=0\n", ("SCALE=0 must be positive",)),
    ("LM=2\n0 0\n1 1\nSCALE=0.5\nLM=2\n0 0\n1 1\n", ("SCALE= given for 1 of 2 specimens", "line 5", "units")),
    ("COMMENT=nothing here\nID=x\n", ("ID= before the first LM=",)),
    ("COMMENT=nothing here\n", ("no LM= (or LM3=) block",)),
    ("0 0\nLM=1\n0 0\n", ("line 1", "coordinates before the first LM=",)),
    ("LM=2\n0 0\n1 1\nPOINTS=1\n2 2\n", ("line 4", "POINTS= outside a CURVES=")),
    ("LM=2\n0 0\n1 1\nCURVES=2\nPOINTS=1\n2 2\nLM=2\n0 0\n1 1\n", ("line 4", "CURVES=2 but 1 POINTS= blocks", "line 7")),
    ("LM=0\nCURVES=1\nPOINTS=2\n0 0\n1 1\n", ("no landmarks (LM=0)", "2 curve points are ignored", "curves='append'")),
    ("LM=x\n", ("line 1", "LM='x' is not a whole number")),
    ("LM=2\n0 0\n0 0\n", ("zero extent",)),
    ("LM=1\n0 0\nID=a\nLM=1\n1 1\nID=a\n", ("two specimens have the ID 'a'", "lines 1 and 4")),
    ("LM=1\n0 0\nID=a/b\n", ("line 3", "path separator")),
    ("", ("empty file",)),
])
def test_tps_refusals(tmp_path, text, fragments):
    _refusal(tmp_path, "bad.tps", text, *fragments)


def test_tps_writer_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    clouds = [rng.normal(size=(7, 2)) * 1e3, rng.normal(size=(5, 2)) * 1e-7]
    path = tmp_path / "out.tps"
    write_tps(path, ["s1", "s 2"], clouds)
    text = path.read_text()
    assert text.startswith("LM=7\n") and "\nID=s 2\n" in text
    back = read_tps(path)
    assert [s.id for s in back] == ["s1", "s 2"]
    for s, X in zip(back, clouds):
        np.testing.assert_array_equal(s.points, X)
        assert s.sha256 == points_digest(X)
    assert format_tps(["a"], [np.zeros((1, 3))]).startswith("LM3=1\n")


@pytest.mark.parametrize("ids, points, fragment", [
    (["a", "b"], [np.zeros((2, 2))], "same length"),
    (["a=b"], [np.zeros((2, 2))], "ids must be non-empty"),
    (["a"], [np.zeros((2, 4))], "shape (n, 2) or (n, 3)"),
    (["a", "b"], [np.zeros((2, 2)), np.zeros((2, 3))], "must all be 2D or all 3D"),
    (["a"], [np.full((2, 2), np.nan)], "NaN or infinite"),
])
def test_tps_writer_refuses_bad_input(ids, points, fragment):
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        format_tps(ids, points)


# --- CSV and text -----------------------------------------------------------------------------------


def test_csv_with_and_without_header(tmp_path):
    a = read_csv_points(_write(tmp_path, "a.csv", "x,y\n1,2\n3, 4.5\n\n"))
    b = read_csv_points(_write(tmp_path, "b.csv", "1,2\n3,4.5\n"))
    c = read_csv_points(_write(tmp_path, "c.csv", '"x";"y";"z"\n1;2;3\n4;5;6\n'))
    np.testing.assert_array_equal(a.points, [[1, 2], [3, 4.5]])
    np.testing.assert_array_equal(a.points, b.points)
    assert a.id == "a" and a.sha256 == b.sha256
    assert c.dimension == 3 and c.n_points == 2


@pytest.mark.parametrize("text, fragments", [
    ("x,y\n1,2\n3,4,5\n", ("line 3", "3 values, but line 2 has 2", "mixed 2D and 3D")),
    ("1,2\n3,b\n", ("line 2", "non-numeric value 'b'")),
    ("1,2\nnan,4\n", ("line 2", "non-finite value 'nan'")),
    ("1\n2\n", ("line 1", "1 values per row; expected 2 (x y) or 3 (x y z)")),
    ("x,y\n", ("no coordinate rows",)),
    ("\n\n", ("empty file",)),
    ("1,1\n1,1\n", ("zero extent (all 2 points coincide)",)),
])
def test_csv_refusals(tmp_path, text, fragments):
    _refusal(tmp_path, "bad.csv", text, *fragments)


def test_text_plain_and_counted(tmp_path):
    plain = read_text_points(_write(tmp_path, "p.txt", "# outline\n0 0\n1\t0  # corner\n0 1\n"))
    counted = read_text_points(_write(tmp_path, "q.txt", "3\n0 0 0\n1 0 0\n0 1 0\n"))
    np.testing.assert_array_equal(plain.points, [[0, 0], [1, 0], [0, 1]])
    assert counted.dimension == 3 and counted.n_points == 3


@pytest.mark.parametrize("text, fragments", [
    ("4\n0 0\n1 1\n", ("line 1", "declares 4 points, the file has 2 rows")),
    ("0 0\n1 1 1\n", ("line 2", "mixed 2D and 3D")),
    ("0 0\n1 -inf\n", ("line 2", "non-finite")),
    ("# nothing\n", ("only comments",)),
    ("0 0 0 0\n1 1 1 1\n", ("4 values per row",)),
])
def test_text_refusals(tmp_path, text, fragments):
    _refusal(tmp_path, "bad.txt", text, *fragments)


def test_unsupported_and_missing_files(tmp_path):
    _refusal(tmp_path, "x.json", "{}", "unsupported format '.json'")
    with pytest.raises(PointFileError, match="no such file"):
        read_point_file(tmp_path / "absent.tps")
    with pytest.raises(ValueError, match="curves must be one of"):
        read_point_file(tmp_path / "absent.tps", curves="keep")


def test_go_icp_point_list(shared_data):
    path = shared_data / "goicp_bunny" / "data_bunny.txt"
    s = read_text_points(path)
    assert s.n_points == int(path.read_text().split("\n", 1)[0]) and s.dimension == 3


# --- folders ------------------------------------------------------------------------------------------


def test_folder_mixes_formats_and_sorts_ids(tmp_path):
    _write(tmp_path, "set.tps", GEOMORPH_TPS)
    _write(tmp_path, "gamma.csv", "x,y\n0,0\n1,1\n2,0\n")
    _write(tmp_path, "delta.txt", "0 0\n1 1\n")
    _write(tmp_path, "notes.md", "ignored")
    report = load_point_specimens(tmp_path)
    assert report.ids == ["alpha", "beta", "delta", "gamma"]
    assert report.dimension == 2 and not report.problems


def test_folder_skips_bad_files_like_mesh_loading(tmp_path):
    _write(tmp_path, "a.csv", "0,0\n1,1\n")
    _write(tmp_path, "b.csv", "0,0\n2,1\n")
    bad = _write(tmp_path, "c.csv", "0,0\n1,x\n")
    with pytest.warns(UserWarning, match="skipping .*c.csv: line 2: non-numeric"):
        report = load_point_specimens(tmp_path)
    assert report.ids == ["a", "b"]
    assert [p.path for p in report.problems] == [str(bad)]
    with pytest.raises(PointFileError, match="c.csv"):
        load_point_specimens(tmp_path, strict=True)
    with pytest.warns(UserWarning):
        with pytest.raises(MorphoalignError, match="fewer than two usable specimens .*3 refused"):
            load_point_specimens(tmp_path, min_points=3)


@pytest.mark.parametrize("files, fragment", [
    ({"a.csv": "0,0\n1,1\n", "b.tps": "LM=2\n0 0\n1 1\nID=a\n"}, "two specimens have the ID 'a'"),
    ({"a.csv": "0,0\n1,1\n", "b.csv": "0,0,0\n1,1,1\n"}, "mixed 2D and 3D specimens: 'a'"),
    ({"a.tps": "LM=2\n0 0\n1 1\nSCALE=2\n", "b.csv": "0,0\n1,1\n"}, "mixed units: 'a'"),
    ({"notes.md": "x"}, "no point files found"),
])
def test_folder_refusals(tmp_path, files, fragment):
    for name, text in files.items():
        _write(tmp_path, name, text)
    with pytest.raises(MorphoalignError, match=fragment) as info:
        load_point_specimens(tmp_path)
    assert "\n" not in str(info.value)


def test_single_file_and_missing_path(tmp_path):
    report = load_point_specimens(_write(tmp_path, "set.tps", GEOMORPH_TPS))
    assert report.ids == ["alpha", "beta"]
    with pytest.raises(MorphoalignError, match="no such file or folder"):
        load_point_specimens(tmp_path / "nowhere")
