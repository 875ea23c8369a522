"""A study grows and travels: added specimens, removed specimens, tighter requests, a moved results folder."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from collection_fixtures import write_family

from morphoalign.cli import cli
from morphoalign.collection.execution import PairOptions
from morphoalign.collection.export import read_pairs_csv
from morphoalign.collection.pairs import effective_atol, needs_solving, restate
from morphoalign.collection.run import read_results
from morphoalign.collection.store import ResultsStore, StoredPair, store_path
from morphoalign.io.meshes import load_mesh, write_ply
from morphoalign.registration.result import PairAlignment

FAST = ["--points", "30", "--method", "local", "--workers", "1", "--no-report"]
#: Exports that depend on the pairs alone (pairs.csv also holds each run's measured seconds).
SAME = ("distances.csv", "energies.csv", "distances.npy", "specimens.txt", "transforms.json", "landmarks.csv",
        "landmarks.tps")


def _align(*args):
    return CliRunner().invoke(cli, ["align", *map(str, args)])


def _same_outputs(a, b):
    for name in SAME:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    strip = [dataclasses.replace(r, seconds=0.0) for r in read_pairs_csv(a / "pairs.csv")]
    assert strip == [dataclasses.replace(r, seconds=0.0) for r in read_pairs_csv(b / "pairs.csv")]


@pytest.fixture
def study(tmp_path):
    """Five specimens; the first run sees four of them."""
    write_family(tmp_path / "all", 5, seed=7)
    (tmp_path / "in").mkdir()
    for k in range(4):
        shutil.copy(tmp_path / "all" / f"s{k:02d}.ply", tmp_path / "in")
    return tmp_path


def test_an_added_specimen_computes_only_its_pairs(study):
    out = study / "out"
    assert _align(study / "in", "--out", out, *FAST).exit_code == 0
    shutil.copy(study / "all" / "s04.ply", study / "in")
    grown = _align(study / "in", "--out", out, *FAST)
    assert grown.exit_code == 0, grown.output
    assert "aligned 5 specimens, 10 pairs (4 computed, 6 already stored)" in grown.stdout
    assert "added 1 specimen(s): s04" in grown.stdout
    # the grown study is the study run at once on all five
    assert _align(study / "in", "--out", study / "fresh", *FAST).exit_code == 0
    _same_outputs(out, study / "fresh")


def test_a_removed_specimen_drops_its_pairs(study):
    out = study / "out"
    assert _align(study / "in", "--out", out, *FAST).exit_code == 0
    (study / "in" / "s02.ply").unlink()
    shrunk = _align(study / "in", "--out", out, *FAST)
    assert shrunk.exit_code == 0, shrunk.output
    assert "aligned 3 specimens, 3 pairs (0 computed, 3 already stored)" in shrunk.stdout
    assert "removed 1 specimen(s) no longer in" in shrunk.stdout and "and their 3 pair(s): s02" in shrunk.stdout
    assert read_results(out).specimens == ["s00", "s01", "s03"]
    assert not (out / "aligned" / "s02.ply").exists() and not (out / "landmarks" / "s02.mrk.json").exists()
    assert _align(study / "in", "--out", study / "fresh", *FAST).exit_code == 0
    _same_outputs(out, study / "fresh")


def test_a_changed_file_and_another_study_are_still_refused(study):
    out = study / "out"
    assert _align(study / "in", "--out", out, *FAST).exit_code == 0
    mesh = load_mesh(study / "in" / "s01.ply")
    write_ply(study / "in" / "s01.ply", mesh.vertices * (1 + 1e-9), mesh.faces)
    changed = _align(study / "in", "--out", out, *FAST)
    assert changed.exit_code == 1 and "mesh content changed" in changed.output and "s01" in changed.output
    other = study / "other"
    write_family(other, 3, seed=99)
    for path in other.iterdir():
        path.rename(other / f"x{path.name}")
    refused = _align(other, "--out", out, *FAST)
    assert refused.exit_code == 1 and "share no specimen" in refused.output and "--overwrite" in refused.output


def test_a_moved_study_folder_resumes_and_exports(study):
    assert _align(study / "in", "--out", study / "out", *FAST).exit_code == 0
    before = (study / "out" / "aligned" / "s01.ply").read_bytes()
    moved = study.parent / (study.name + "-moved")
    shutil.move(str(study), str(moved))  # DIR and OUT travel together (sent to a collaborator)
    try:
        exported = CliRunner().invoke(cli, ["export", str(moved / "out")])
        assert exported.exit_code == 0, exported.output
        assert (moved / "out" / "aligned" / "s01.ply").read_bytes() == before
        resumed = _align(moved / "in", "--out", moved / "out", *FAST)
        assert resumed.exit_code == 0, resumed.output
        assert "(0 computed, 6 already stored)" in resumed.stdout
        with ResultsStore(store_path(moved / "out"), read_only=True) as store:
            assert {s.relative_path for s in store.specimens()} == {f"s0{k}.ply" for k in range(4)}
            assert all(s.mesh_path.startswith(str(moved)) for s in store.specimens())
    finally:
        shutil.rmtree(moved, ignore_errors=True)


def test_an_out_folder_copied_alone_still_exports(study):
    assert _align(study / "in", "--out", study / "out", *FAST).exit_code == 0
    shutil.copytree(study / "out", study / "elsewhere" / "copy")
    exported = CliRunner().invoke(cli, ["export", str(study / "elsewhere" / "copy"), "--format", "aligned"])
    assert exported.exit_code == 0, exported.output  # the input folder is where the run left it
    assert (study / "elsewhere" / "copy" / "aligned" / "s00.ply").read_bytes() == \
        (study / "out" / "aligned" / "s00.ply").read_bytes()


def test_lifting_the_time_limit_finishes_the_uncertified_pairs(tmp_path):
    write_family(tmp_path / "in", 3, seed=8)
    qbnb = ["--points", "16", "--method", "qbnb", "--workers", "1", "--no-report"]
    first = _align(tmp_path / "in", "--out", tmp_path / "out", *qbnb, "--time-limit", "1e-6")
    assert first.exit_code == 0, first.output
    stopped = read_results(tmp_path / "out").pairs
    assert all(p.stop_reason == "time limit" and not p.certified for p in stopped.values())
    assert "3 pair(s) not certified" in first.stdout
    assert "3 stopped by --time-limit: run the same command without it" in first.stdout
    again = _align(tmp_path / "in", "--out", tmp_path / "out", *qbnb, "--time-limit", "1e-6")
    assert "(0 computed, 3 already stored)" in again.stdout  # the same limit would stop them the same way
    finished = _align(tmp_path / "in", "--out", tmp_path / "out", *qbnb)
    assert finished.exit_code == 0, finished.output
    assert "(3 computed, 0 already stored)" in finished.stdout and "solved 3 stored pair(s) again" in finished.stdout
    assert all(p.certified for p in read_results(tmp_path / "out").pairs.values())


def test_a_tighter_rtol_continues_the_pairs_not_yet_tight_enough(tmp_path):
    write_family(tmp_path / "in", 3, seed=9)
    qbnb = ["--points", "16", "--method", "qbnb", "--workers", "1", "--no-report"]
    assert _align(tmp_path / "in", "--out", tmp_path / "out", *qbnb, "--rtol", "0.5").exit_code == 0
    loose = read_results(tmp_path / "out").pairs
    tight = _align(tmp_path / "in", "--out", tmp_path / "out", *qbnb, "--rtol", "1e-7")
    assert tight.exit_code == 0, tight.output
    result = read_results(tmp_path / "out")
    again = [k for k, p in loose.items() if p.gap > max(effective_atol(None), 1e-7 * p.energy)]
    assert f"({len(again)} computed, {3 - len(again)} already stored)" in tight.stdout
    for key, p in result.pairs.items():
        assert p.certified and p.gap <= max(effective_atol(None), 1e-7 * p.energy), key
        assert p.energy <= loose[key].energy + 1e-12  # never worse than what was stored
    # a looser request afterwards recomputes nothing: the tighter certificates serve it
    looser = _align(tmp_path / "in", "--out", tmp_path / "out", *qbnb, "--rtol", "1e-3")
    assert "(0 computed, 3 already stored)" in looser.stdout


# -- the request rule, on its own -------------------------------------------------------------------------------


def _pair(gap: float, energy: float = 0.1, *, stop: str = "certified", certified: bool = True,
          method: str = "qbnb") -> PairAlignment:
    return PairAlignment(rotation=np.eye(3), translation=np.zeros(3), permutation=np.arange(4), energy=energy,
                         lower_bound=energy - gap, gap=gap, certified=certified, is_reflection=False, evaluations=9,
                         evaluations_per_depth=[9], seconds=0.1, method=method, bound="tight", stop_reason=stop,
                         tolerance=1e-4 * energy)


@pytest.mark.parametrize("stored, asked, expected", [
    # certified at 1e-4, asked 1e-6: solved again unless the gap already meets it
    (StoredPair(_pair(1e-6), 1e-4, None, None), PairOptions(rtol=1e-6), True),
    (StoredPair(_pair(1e-9), 1e-4, None, None), PairOptions(rtol=1e-6), False),
    # asked looser than stored: kept
    (StoredPair(_pair(1e-6), 1e-4, None, None), PairOptions(rtol=1e-3), False),
    # stopped at a time limit: again without a limit or with a longer one, not with the same or a shorter one
    (StoredPair(_pair(0.05, stop="time limit", certified=False), 1e-4, None, 1.0), PairOptions(), True),
    (StoredPair(_pair(0.05, stop="time limit", certified=False), 1e-4, None, 1.0), PairOptions(time_limit=2.0), True),
    (StoredPair(_pair(0.05, stop="time limit", certified=False), 1e-4, None, 1.0), PairOptions(time_limit=1.0), False),
    # stopped by something the request does not change
    (StoredPair(_pair(0.05, stop="box limit", certified=False), 1e-4, None, None), PairOptions(), False),
    (StoredPair(_pair(1e-6, stop="resolution", certified=False), 1e-4, None, None), PairOptions(rtol=1e-6), False),
    # a local method's result depends on no tolerance or limit
    (StoredPair(_pair(0.05, stop="local", certified=False, method="local"), 1e-4, None, 1.0),
     PairOptions(method="local"), False),
    # a tighter atol counts as a tighter request
    (StoredPair(_pair(1e-9), 1e-4, None, None), PairOptions(rtol=0.0, atol=1e-12), True),
])
def test_needs_solving(stored, asked, expected):
    assert needs_solving(stored, asked) is expected


def test_restate_certifies_for_the_study_tolerance():
    p = _pair(1e-5, energy=0.1, stop="time limit", certified=False)
    assert restate(p, 1e-3, None).certified and restate(p, 1e-3, None).stop_reason == "certified"
    assert restate(p, 1e-3, None).tolerance == pytest.approx(1e-4)
    tight = restate(_pair(1e-5), 1e-6, None)
    assert not tight.certified and tight.tolerance == pytest.approx(1e-7)
    assert restate(_pair(1e-9, energy=0.0), 0.0, None).certified  # at the kernel's resolution
