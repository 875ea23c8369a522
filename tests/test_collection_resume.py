"""A real `morphoalign align` process killed with SIGKILL part-way, then re-run.

The re-run must give the same outputs as an uninterrupted run: no pair lost
or stored twice, and byte-identical exports (pairs.csv: every column but the
measured solve times, which belong to each run). The killed process runs one
phase (sampling, solving pairs, or writing exports) behind a short sleep per
step, wrapped around the library function inside that process only, so that
it can be killed reliably inside that phase; the sleep changes no result.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest
from click.testing import CliRunner
from collection_fixtures import write_family

from morphoalign.cli import cli
from morphoalign.collection.export import read_pairs_csv
from morphoalign.collection.store import store_path

ARGS = ["--no-report", "--points", "30", "--method", "local", "--workers", "1"]

SLOW_CLI = """
import sys, time
import morphoalign.collection.execution as execution
import morphoalign.collection.export as export
import morphoalign.sampling as sampling

def slowed(function):
    def wrapper(*args, **kwargs):
        time.sleep(0.25)
        return function(*args, **kwargs)
    return wrapper

phase = sys.argv[1]
if phase == "pairs":
    execution.solve_pair = slowed(execution.solve_pair)
elif phase == "sampling":
    sampling.sample_specimen = slowed(sampling.sample_specimen)
elif phase == "exports":
    export.atomic_write_text = slowed(export.atomic_write_text)
    export.atomic_write_bytes = slowed(export.atomic_write_bytes)
    export.write_ply = slowed(export.write_ply)
from morphoalign.cli import cli
cli(sys.argv[2:], prog_name="morphoalign")
"""


def _stored_pairs(out) -> int:
    path = store_path(out)
    if not path.exists():
        return 0
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=1)
        try:
            return int(db.execute("SELECT COUNT(*) FROM pairs").fetchone()[0])
        finally:
            db.close()
    except sqlite3.OperationalError:  # tables not created yet
        return 0


def _kill_when(process, ready, what):
    deadline = time.monotonic() + 120
    while not ready():
        assert process.poll() is None, f"the run ended before {what}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL


@pytest.mark.slow
@pytest.mark.parametrize("phase, kill_after", [("sampling", 0), ("pairs", 1), ("pairs", 9), ("exports", 0)])
def test_sigkill_then_resume_is_byte_identical(tmp_path, phase, kill_after):
    """Killed while sampling, after 1 or 9 of 21 pairs, or while writing the exports."""
    ids = write_family(tmp_path / "in", 7, seed=21)
    total = len(ids) * (len(ids) - 1) // 2
    killed = tmp_path / "killed"
    process = subprocess.Popen(
        [sys.executable, "-c", SLOW_CLI, phase, "align", str(tmp_path / "in"), "--out", str(killed), *ARGS],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    if phase == "sampling":
        _kill_when(process, lambda: store_path(killed).exists(), "the store was opened")
        assert _stored_pairs(killed) == 0
    elif phase == "pairs":
        _kill_when(process, lambda: _stored_pairs(killed) >= kill_after, f"{kill_after} pairs were stored")
        assert kill_after <= _stored_pairs(killed) < total
        assert not (killed / "distances.csv").exists()
    else:
        _kill_when(process, lambda: (killed / "distances.csv").exists(), "the first export was written")
        assert _stored_pairs(killed) == total
        assert not (killed / "landmarks.csv").exists()
        # What a kill inside an atomic write leaves: a temporary beside the target.
        (killed / ".landmarks.csv.k1ll3d").write_text("x1,y1")
        (killed / "aligned").mkdir(exist_ok=True)
        (killed / "aligned" / f".{ids[0]}.ply.k1ll3d").write_bytes(b"ply")
    stored = _stored_pairs(killed)

    resumed = CliRunner().invoke(cli, ["align", str(tmp_path / "in"), "--out", str(killed), *ARGS])
    assert resumed.exit_code == 0, resumed.output
    assert f"({total - stored} computed, {stored} already stored)" in resumed.stdout
    db = sqlite3.connect(store_path(killed))
    assert db.execute("SELECT COUNT(*), COUNT(DISTINCT a || '/' || b) FROM pairs").fetchone() == (total, total)
    db.close()

    assert [p.name for p in killed.rglob(".*")] == []  # no partial files remain

    fresh = tmp_path / "fresh"
    assert CliRunner().invoke(cli, ["align", str(tmp_path / "in"), "--out", str(fresh), *ARGS]).exit_code == 0
    for name in ("distances.csv", "energies.csv", "distances.npy", "transforms.json", "landmarks.csv",
                 "landmarks.tps", "landmarks.morphologika.txt"):
        assert (killed / name).read_bytes() == (fresh / name).read_bytes(), name
    for i in ids:
        assert (killed / "aligned" / f"{i}.ply").read_bytes() == (fresh / "aligned" / f"{i}.ply").read_bytes()
    # pairs.csv: byte-identical except the measured solve times, which are
    # per run; every other column must match exactly.
    killed_rows, fresh_rows = read_pairs_csv(killed / "pairs.csv"), read_pairs_csv(fresh / "pairs.csv")
    assert [(r.a, r.b) for r in killed_rows] == [(r.a, r.b) for r in fresh_rows]
    strip = lambda rows: [dataclasses.replace(r, seconds=0.0) for r in rows]  # noqa: E731
    assert strip(killed_rows) == strip(fresh_rows)
    # The stored times are final: a further run rewrites pairs.csv byte for byte.
    before = (killed / "pairs.csv").read_bytes()
    assert CliRunner().invoke(cli, ["align", str(tmp_path / "in"), "--out", str(killed), *ARGS]).exit_code == 0
    assert (killed / "pairs.csv").read_bytes() == before


@pytest.mark.parametrize("phase", ["pairs"])
def test_ctrl_c_says_what_is_saved_and_exits_130(tmp_path, phase):
    ids = write_family(tmp_path / "in", 5, seed=22)
    total = len(ids) * (len(ids) - 1) // 2
    out = tmp_path / "out"
    process = subprocess.Popen(
        [sys.executable, "-c", SLOW_CLI, phase, "align", str(tmp_path / "in"), "--out", str(out), *ARGS],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.monotonic() + 120
    while _stored_pairs(out) < 2:
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.005)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130
    saved = _stored_pairs(out)
    assert 2 <= saved < total
    assert f"interrupted: {saved} of {total} pairs saved in {out}; run the same command to resume" in stderr
    assert "Traceback" not in stderr
    resumed = CliRunner().invoke(cli, ["align", str(tmp_path / "in"), "--out", str(out), *ARGS])
    assert resumed.exit_code == 0 and f"({total - saved} computed, {saved} already stored)" in resumed.stdout
