"""The `align` and `export` commands through click's CliRunner, exit codes included."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from click.testing import CliRunner
from collection_fixtures import write_family

from morphoalign.cli import cli
from morphoalign.collection.export import read_matrix_csv, read_pairs_csv, read_transforms_json
from morphoalign.collection.run import read_results
from morphoalign.collection.store import ResultsStore, store_path
from morphoalign.io.meshes import load_mesh, write_ply

FAST = ["--points", "30", "--method", "local", "--workers", "1"]


@pytest.fixture
def folder(tmp_path):
    write_family(tmp_path / "in", 4, seed=5)
    return tmp_path / "in"


def _align(*args, report=False):
    flag = [] if report else ["--no-report"]
    return CliRunner().invoke(cli, ["align", *map(str, args), *flag])


def test_align_writes_everything_and_resumes(folder, tmp_path):
    out = tmp_path / "out"
    first = _align(folder, "--out", out, *FAST, report=True)
    assert first.exit_code == 0, first.output
    assert "aligned 4 specimens, 6 pairs (6 computed, 0 already stored)" in first.stdout
    # the report is written by default and named in the summary
    assert (out / "report" / "index.html").is_file()
    assert f"report: {out / 'report' / 'index.html'}" in first.stdout
    assert "6/6 pairs" in first.stderr  # plain progress lines: stderr is not a terminal
    # the closing summary: the certificate, where the results are, the wall time
    assert "6 pairs aligned by the local method (no certificate" in first.stdout
    assert f"distance matrix: {out / 'distances.csv'}; landmarks: {out / 'landmarks.tps'}" in first.stdout
    assert re.search(r"\(6 computed, 0 already stored\) in \d+\.\d s ->", first.stdout)
    for name in ("distances.csv", "energies.csv", "distances.npy", "specimens.txt", "pairs.csv",
                 "transforms.json", "landmarks.morphologika.txt", "landmarks.tps", "landmarks.csv"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "aligned").iterdir()) == [f"s{k:02d}.ply" for k in range(4)]
    assert len(list((out / "landmarks").glob("*.mrk.json"))) == 4
    before = {n: (out / n).read_bytes() for n in ("distances.csv", "pairs.csv", "transforms.json")}

    second = _align(folder, "--out", out, *FAST)
    assert second.exit_code == 0, second.output
    assert "(0 computed, 6 already stored)" in second.stdout
    assert all((out / n).read_bytes() == b for n, b in before.items())


def test_reference_and_mst_options(folder, tmp_path):
    out = tmp_path / "out"
    result = _align(folder, "--out", out, *FAST, "--reference", "s02", "--sync", "mst")
    assert result.exit_code == 0, result.output
    assert "reference: s02" in result.stdout
    doc = read_transforms_json(out / "transforms.json")
    assert doc["reference"] == "s02" and doc["sync"] == "mst"
    assert np.array_equal(doc["specimens"]["s02"]["rotation"], np.eye(3))
    # Without --reference a later run goes back to the medoid.
    again = _align(folder, "--out", out, *FAST)
    assert again.exit_code == 0
    result = read_results(out)
    assert result.sync.reference == result.specimens[int(np.argmin(result.distances.sum(axis=1)))]


def test_unknown_reference_is_refused(folder, tmp_path):
    result = _align(folder, "--out", tmp_path / "out", *FAST, "--reference", "s99")
    assert result.exit_code == 2  # a bad option value
    assert "--reference: 's99' is not a specimen" in result.output
    assert not store_path(tmp_path / "out").exists()


def test_unreadable_file_is_skipped_and_named(folder, tmp_path):
    (folder / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 9\nend_header\n1 2\n")
    result = _align(folder, "--out", tmp_path / "out", *FAST)
    assert result.exit_code == 0, result.output
    assert "skipped 1 file(s):" in result.stdout
    assert "broken.ply" in result.stdout
    assert read_results(tmp_path / "out").specimens == ["s00", "s01", "s02", "s03"]


def test_strict_stops_at_an_unreadable_file(folder, tmp_path):
    (folder / "broken.off").write_text("OFF\n3 1 0\n0 0 0\n")
    result = _align(folder, "--out", tmp_path / "out", *FAST, "--strict")
    assert result.exit_code == 1
    assert "broken.off" in result.output


@pytest.mark.parametrize("change", [["--points", "31"], ["--method", "qbnb"], ["--no-reflection"],
                                    ["--seed", "3"], ["--sampling", "vertices"], ["--bound", "paper"]])
def test_parameter_change_is_refused_then_overwrite_works(folder, tmp_path, change):
    out = tmp_path / "out"
    assert _align(folder, "--out", out, *FAST).exit_code == 0
    args = FAST + change  # the last of a repeated option wins
    refused = _align(folder, "--out", out, *args)
    assert refused.exit_code == 1
    assert refused.output.startswith("Error: ")
    assert len(refused.output.strip().splitlines()) == 1
    assert "--overwrite" in refused.output
    assert change[0] in refused.output  # the flag as the user typed it
    redone = _align(folder, "--out", out, *args, "--overwrite", "--quiet")
    assert redone.exit_code == 0, redone.output
    assert redone.stdout == ""


def test_changed_specimens_are_refused(folder, tmp_path):
    out = tmp_path / "out"
    assert _align(folder, "--out", out, *FAST).exit_code == 0
    mesh = load_mesh(folder / "s01.ply")
    write_ply(folder / "s01.ply", mesh.vertices * (1 + 1e-9), mesh.faces)  # same name, new content
    result = _align(folder, "--out", out, *FAST)
    assert result.exit_code == 1 and "mesh content changed" in result.output and "s01" in result.output


def test_two_workers_give_the_same_results(folder, tmp_path):
    assert _align(folder, "--out", tmp_path / "one", *FAST).exit_code == 0
    args = ["--points", "30", "--method", "local", "--workers", "2"]
    result = _align(folder, "--out", tmp_path / "two", *args)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "one" / "distances.csv").read_bytes() == (tmp_path / "two" / "distances.csv").read_bytes()
    assert (tmp_path / "one" / "transforms.json").read_bytes() == (tmp_path / "two" / "transforms.json").read_bytes()
    one = read_pairs_csv(tmp_path / "one" / "pairs.csv")
    two = read_pairs_csv(tmp_path / "two" / "pairs.csv")
    assert [dataclasses.replace(r, seconds=0.0) for r in one] == [dataclasses.replace(r, seconds=0.0) for r in two]


def test_qbnb_is_certified_and_never_worse_than_local(folder, tmp_path):
    assert _align(folder, "--out", tmp_path / "local", *FAST[:2], "--method", "local", "--workers", "1",
                  "--points", "12").exit_code == 0
    result = _align(folder, "--out", tmp_path / "qbnb", "--points", "12", "--method", "qbnb", "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "6 of 6 pairs certified to rtol 0.0001" in result.stdout
    rows = read_pairs_csv(tmp_path / "qbnb" / "pairs.csv")
    assert all(r.certified and r.gap <= 1e-4 * r.energy + 1e-12 for r in rows)
    assert all(r.lower_bound <= r.energy for r in rows)
    _, global_e = read_matrix_csv(tmp_path / "qbnb" / "energies.csv")
    _, local_e = read_matrix_csv(tmp_path / "local" / "energies.csv")
    assert np.all(global_e <= local_e + 1e-12)


def test_export_regenerates_without_recomputing(folder, tmp_path):
    out = tmp_path / "out"
    assert _align(folder, "--out", out, *FAST).exit_code == 0
    original = {n: (out / n).read_bytes() for n in ("distances.csv", "pairs.csv", "landmarks.tps")}
    aligned = (out / "aligned" / "s00.ply").read_bytes()
    for n in original:
        (out / n).unlink()
    (out / "aligned" / "s00.ply").unlink()
    with ResultsStore(store_path(out)) as store:
        pairs_before = store.pairs()

    result = CliRunner().invoke(cli, ["export", str(out), "--format", "csv"])
    assert result.exit_code == 0, result.output
    assert (out / "distances.csv").read_bytes() == original["distances.csv"]
    assert (out / "pairs.csv").read_bytes() == original["pairs.csv"]
    assert not (out / "landmarks.tps").exists() and not (out / "aligned" / "s00.ply").exists()

    result = CliRunner().invoke(cli, ["export", str(out)])
    assert result.exit_code == 0, result.output
    assert (out / "landmarks.tps").read_bytes() == original["landmarks.tps"]
    assert (out / "aligned" / "s00.ply").read_bytes() == aligned
    with ResultsStore(store_path(out)) as store:
        assert {k: v.to_json() for k, v in store.pairs().items()} == {k: v.to_json() for k, v in pairs_before.items()}


def test_export_without_results_is_an_error(tmp_path):
    result = CliRunner().invoke(cli, ["export", str(tmp_path)])
    assert result.exit_code == 1
    assert "no results store" in result.output
    bad = CliRunner().invoke(cli, ["export", str(tmp_path), "--format", "pdf"])
    assert bad.exit_code == 2  # click usage error


def test_bad_options_and_input(tmp_path):
    result = _align(tmp_path / "missing", "--out", tmp_path / "out")
    assert result.exit_code == 1 and "no such file or folder" in result.output
    assert _align(tmp_path, "--out", tmp_path / "out", "--points", "2").exit_code == 2
    assert _align(tmp_path, "--out", tmp_path / "out", "--workers", "0").exit_code == 2
    assert CliRunner().invoke(cli, ["align", "--help"]).exit_code == 0
    assert CliRunner().invoke(cli, ["align", str(tmp_path)]).exit_code == 2  # --out is required


def test_out_inside_input_with_recursive_is_refused(folder):
    result = _align(folder, "--out", folder / "results", *FAST, "--recursive")
    assert result.exit_code == 2
    assert "--out: " in result.output and "is inside" in result.output and "sub-folders" in result.output
    # Without --recursive sub-folders are not read, so OUT may live there.
    assert _align(folder, "--out", folder / "results", *FAST).exit_code == 0
    assert _align(folder, "--out", folder / "results", *FAST).exit_code == 0


def test_synchronisation_warnings_are_printed_once(folder, tmp_path, monkeypatch):
    import morphoalign.collection.sync as sync

    monkeypatch.setattr(sync, "MIN_CONNECTIVITY", 2.0)  # above any graph's value: always the tree start
    result = _align(folder, "--out", tmp_path / "out", *FAST, report=True)
    assert result.exit_code == 0, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("warning: synchronisation:")]
    assert len(lines) == 1 and "weakly connected" in lines[0]  # the results are read twice, warned once
    assert "SynchronisationWarning" not in result.output  # no Python warning display


def test_landmark_frame_is_kept_for_later_exports(folder, tmp_path):
    from morphoalign.collection.export import read_tps

    out = tmp_path / "out"
    assert _align(folder, "--out", out, *FAST, "--landmark-frame", "original").exit_code == 0
    original = read_tps(out / "landmarks.tps")[1]
    assert "original coordinates" in (out / "landmarks.tps").read_text()
    result = CliRunner().invoke(cli, ["export", str(out), "--format", "landmarks"])
    assert result.exit_code == 0, result.output
    assert np.array_equal(read_tps(out / "landmarks.tps")[1], original)  # the run's choice
    result = CliRunner().invoke(cli, ["export", str(out), "--format", "landmarks", "--landmark-frame", "common"])
    assert result.exit_code == 0 and "common frame" in (out / "landmarks.tps").read_text()
    assert not np.allclose(read_tps(out / "landmarks.tps")[1], original)
    bad = CliRunner().invoke(cli, ["export", str(out), "--landmark-frame", "mesh"])
    assert bad.exit_code == 2


def test_a_resumed_align_keeps_the_reports_chosen_pair(folder, tmp_path, monkeypatch):
    from morphoalign.report import build as build_module
    from morphoalign.report.backend import RenderBackend

    monkeypatch.setattr(build_module, "probe_offscreen",
                        lambda: RenderBackend(available=False, window="", reason="not needed here"))
    out = tmp_path / "out"
    assert _align(folder, "--out", out, *FAST).exit_code == 0
    chosen = CliRunner().invoke(cli, ["report", str(out), "--pair", "s03", "s00", "--dpi", "40"])
    assert chosen.exit_code == 0, chosen.output
    assert (out / "report" / "pair_s03_s00.png").is_file()
    resumed = _align(folder, "--out", out, *FAST, report=True)
    assert resumed.exit_code == 0, resumed.output
    assert (out / "report" / "pair_s03_s00.png").is_file()  # not replaced by the default pair
    assert "pair_s03_s00.png" in (out / "report" / "index.html").read_text()
    assert list((out / "report").glob("pair_*.png")) == [out / "report" / "pair_s03_s00.png"]


def test_summary_names_what_stopped_each_uncertified_pair_and_how_to_lift_it(folder, tmp_path):
    out = tmp_path / "out"
    run = _align(folder, "--out", out, "--points", "40", "--workers", "1", "--time-limit", "1e-6", report=True)
    assert run.exit_code == 0, run.output
    assert "6 pair(s) not certified to --rtol 0.0001" in run.stdout
    assert "6 stopped by --time-limit: run the same command without it" in run.stdout
    page = (out / "report" / "index.html").read_text(encoding="utf-8")
    # no certified pair: the residual note must not speak of certified pairs
    assert "closest certified pairs" not in page and "none is certified" in page


def test_stop_advice_covers_every_reason_a_collection_can_stop():
    from morphoalign.cli import STOP_ADVICE
    from morphoalign.registration.result import STOP_REASONS

    # every reason but success, the evaluation budget (a collection sets none) and the local method (no search)
    assert set(STOP_ADVICE) == set(STOP_REASONS) - {"certified", "evaluation budget", "local"}
    assert "--time-limit does not" in STOP_ADVICE["box limit"]
