"""The SQLite results store: exact round trips, one row per pair, refusal of stale parameters."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from morphoalign.collection.run import read_results, result_parameters
from morphoalign.collection.store import (
    FIXED_PARAMETERS,
    SCHEMA_VERSION,
    ResultsStore,
    StoredSpecimen,
    check_compatible,
    store_path,
)
from morphoalign.errors import MorphoalignError, StoredResultsMismatch
from morphoalign.registration.result import PairAlignment


def _specimens(n: int = 3, k: int = 5) -> list[StoredSpecimen]:
    rng = np.random.default_rng(0)
    out = []
    for t in range(n):
        cloud = rng.normal(size=(k, 3))
        cloud -= cloud.mean(axis=0)
        cloud /= np.linalg.norm(cloud)
        out.append(StoredSpecimen(id=f"sp{t}", mesh_path=f"/data/sp{t}.ply", sha256=f"{t:064x}", cloud=cloud,
                                  centroid=rng.normal(size=3), scale=float(rng.uniform(1, 2))))
    return out


def _alignment(seed: int, k: int = 5) -> PairAlignment:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    e = float(rng.uniform(0, 1))
    return PairAlignment(rotation=q, translation=np.zeros(3), permutation=rng.permutation(k), energy=e,
                         lower_bound=e * 0.9999, gap=e * 1e-4, certified=True, is_reflection=bool(np.linalg.det(q) < 0),
                         evaluations=17, evaluations_per_depth=[8, 9], seconds=0.123456789, method="qbnb",
                         bound="tight", history=[(8, e, 0.0), (17, e, e * 0.9999)])


PARAMS = result_parameters(points=5, method="qbnb", rtol=1e-4, reflection=True, seed=0, sampling="surface",
                           time_limit=None)


def test_round_trip_is_exact_and_wal(tmp_path):
    specimens = _specimens()
    with ResultsStore(tmp_path / "r.sqlite", create=True) as store:
        assert store.journal_mode() == "wal"
        assert not store.is_initialised()
        store.initialise({**PARAMS, "sync": "spectral"}, specimens)
        assert store.add_pair("sp0", "sp1", _alignment(1))
        assert store.add_pair("sp0", "sp2", _alignment(2))
    with ResultsStore(tmp_path / "r.sqlite") as store:
        assert store.parameters() == {**PARAMS, "sync": "spectral"}
        back = store.specimens()
        pairs = store.pairs()
        assert store.finished_pairs() == {("sp0", "sp1"), ("sp0", "sp2")}
    # closed, the store is one file again; a read-only open leaves nothing beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.sqlite"]
    with ResultsStore(tmp_path / "r.sqlite", read_only=True) as store:
        assert store.finished_pairs() == {("sp0", "sp1"), ("sp0", "sp2")}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.sqlite"]
    for a, b in zip(specimens, back):
        assert (a.id, a.mesh_path, a.sha256, a.scale) == (b.id, b.mesh_path, b.sha256, b.scale)
        assert np.array_equal(a.cloud, b.cloud) and np.array_equal(a.centroid, b.centroid)
    for key, seed in ((("sp0", "sp1"), 1), (("sp0", "sp2"), 2)):
        original = _alignment(seed)
        assert pairs[key].to_dict() == original.to_dict()
        assert np.array_equal(pairs[key].rotation, original.rotation)


def test_read_only_store_reads_everything_and_writes_nothing(tmp_path):
    with ResultsStore(tmp_path / "r.sqlite", create=True) as store:
        store.initialise({**PARAMS, "sync": "spectral"}, _specimens())
        store.add_pair("sp0", "sp1", _alignment(1))
    with ResultsStore(tmp_path / "r.sqlite", read_only=True) as store:
        assert store.parameters() == {**PARAMS, "sync": "spectral"}
        assert store.finished_pairs() == {("sp0", "sp1")}
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            store.add_pair("sp0", "sp2", _alignment(2))
    (tmp_path / "bad.sqlite").write_bytes(b"not a database" * 100)
    with pytest.raises(MorphoalignError, match="bad.sqlite: not a usable results store"):
        ResultsStore(tmp_path / "bad.sqlite", read_only=True)


def test_a_non_finite_result_is_refused_not_dropped(tmp_path):
    with ResultsStore(tmp_path / "r.sqlite", create=True) as store:
        store.initialise({**PARAMS, "sync": "spectral"}, _specimens())
        bad = _alignment(1)
        bad.energy = float("nan")
        with pytest.raises(MorphoalignError, match="sp0 / sp1: non-finite result"):
            store.add_pair("sp0", "sp1", bad)
        assert store.finished_pairs() == set()


def test_read_only_store_with_a_pending_log_is_not_opened_as_immutable(tmp_path):
    path = tmp_path / "r.sqlite"
    writer = ResultsStore(path, create=True)
    writer._db.execute("PRAGMA wal_autocheckpoint=0")  # keep committed pages in the log
    writer.initialise({**PARAMS, "sync": "spectral"}, _specimens())
    writer.add_pair("sp0", "sp1", _alignment(1))
    assert (tmp_path / "r.sqlite-wal").stat().st_size > 0
    with ResultsStore(path, read_only=True) as reader:
        assert reader.finished_pairs() == {("sp0", "sp1")}
    writer.close()


def test_a_store_is_initialised_once(tmp_path):
    with ResultsStore(tmp_path / "r.sqlite", create=True) as first, \
            ResultsStore(tmp_path / "r.sqlite", create=True) as second:
        first.initialise({**PARAMS, "sync": "spectral"}, _specimens())
        with pytest.raises(MorphoalignError, match="another run initialised this store"):
            second.initialise({**PARAMS, "sync": "spectral"}, _specimens())
    with ResultsStore(tmp_path / "r.sqlite") as store:
        assert len(store.specimens()) == 3


def test_a_pair_is_stored_once_and_ordered(tmp_path):
    with ResultsStore(tmp_path / "r.sqlite", create=True) as store:
        store.initialise(PARAMS, _specimens())
        assert store.add_pair("sp0", "sp1", _alignment(1))
        assert not store.add_pair("sp0", "sp1", _alignment(5))  # first result is final
        assert store.pairs()[("sp0", "sp1")].energy == _alignment(1).energy
        with pytest.raises(ValueError):
            store.add_pair("sp1", "sp0", _alignment(1))
    db = sqlite3.connect(tmp_path / "r.sqlite")
    with pytest.raises(sqlite3.IntegrityError):
        db.execute("INSERT INTO pairs VALUES ('sp0','sp1',0,0,0,1,0,1,0,'{}',NULL,NULL,NULL)")
    assert db.execute("SELECT COUNT(*) FROM pairs").fetchone()[0] == 1


def test_missing_and_empty_store_are_user_errors(tmp_path):
    with pytest.raises(MorphoalignError, match="no results store"):
        ResultsStore(tmp_path / "nothing.sqlite")
    with ResultsStore(tmp_path / "r.sqlite", create=True) as store:
        with pytest.raises(MorphoalignError, match="empty"):
            store.parameters()
    (tmp_path / "junk.sqlite").write_bytes(b"this is not a database" * 100)
    with pytest.raises(MorphoalignError, match="not a usable results store"):
        ResultsStore(tmp_path / "junk.sqlite")


def test_unfinished_run_cannot_be_read(tmp_path):
    with ResultsStore(store_path(tmp_path), create=True) as store:
        store.initialise(PARAMS, _specimens())
        store.add_pair("sp0", "sp1", _alignment(1))
    with pytest.raises(MorphoalignError, match="2 of 3 pairs are not aligned yet"):
        read_results(tmp_path)


@pytest.mark.parametrize("key", FIXED_PARAMETERS)
def test_each_fixed_parameter_change_is_refused(key):
    specimens = _specimens()
    hashes = {s.id: s.sha256 for s in specimens}
    changed = dict(PARAMS)
    changed[key] = {"points": 6, "method": "local", "bound": "paper", "reflection": False, "seed": 1,
                    "sampling": "vertices", "overlap": 0.5, "correspondence": "given"}[key]
    check_compatible("OUT", PARAMS, specimens, dict(PARAMS), hashes)  # identical: accepted
    with pytest.raises(StoredResultsMismatch) as info:
        check_compatible("OUT", PARAMS, specimens, changed, hashes)
    message = str(info.value)
    assert "\n" not in message and message.startswith("OUT:")
    assert key in message and "overwrite" in message and "--" not in message  # parameters, not flags
    assert (info.value.parameter, info.value.requested) == (key, changed[key])


@pytest.mark.parametrize("key, value", [("rtol", 1e-6), ("atol", 1e-12), ("time_limit", 5.0)])
def test_a_request_change_is_accepted(key, value):
    specimens = _specimens()
    changes = check_compatible("OUT", PARAMS, specimens, {**PARAMS, key: value}, {s.id: s.sha256 for s in specimens})
    assert changes.added == changes.removed == [] and changes.kept == ["sp0", "sp1", "sp2"]


def test_specimen_set_changes_are_reported_content_changes_refused():
    specimens = _specimens()
    hashes = {s.id: s.sha256 for s in specimens}
    changes = check_compatible("OUT", PARAMS, specimens, PARAMS, {"sp0": hashes["sp0"], "sp1": hashes["sp1"], "sp9": "x"})
    assert (changes.added, changes.removed, changes.kept) == (["sp9"], ["sp2"], ["sp0", "sp1"])
    with pytest.raises(StoredResultsMismatch, match=r"mesh content changed .*\(sp1\)"):
        check_compatible("OUT", PARAMS, specimens, PARAMS, {**hashes, "sp1": "f" * 64})
    with pytest.raises(StoredResultsMismatch, match="share no specimen"):
        check_compatible("OUT", PARAMS, specimens, PARAMS, {"other": "0" * 64, "more": "1" * 64})


def test_specimens_are_added_and_removed_with_their_pairs(tmp_path):
    with ResultsStore(tmp_path / "r.sqlite", create=True) as store:
        store.initialise(PARAMS, _specimens(3))
        store.add_pair("sp0", "sp1", _alignment(1), rtol=1e-4)
        store.add_pair("sp0", "sp2", _alignment(2), rtol=1e-4)
        store.add_pair("sp1", "sp2", _alignment(3), rtol=1e-4)
        extra = _specimens(5)[3:]
        store.add_specimens(extra)
        assert [s.id for s in store.specimens()] == ["sp0", "sp1", "sp2", "sp3", "sp4"]
        assert store.remove_specimens(["sp1"]) == 2
        assert [s.id for s in store.specimens()] == ["sp0", "sp2", "sp3", "sp4"]
        assert store.finished_pairs() == {("sp0", "sp2")}
        assert store.stored_pairs()[("sp0", "sp2")].rtol == 1e-4
        # a stored pair is replaced by a new solve and its request
        store.replace_pair("sp0", "sp2", _alignment(7), rtol=1e-6, time_limit=None)
        replaced = store.stored_pairs()[("sp0", "sp2")]
        assert replaced.alignment == _alignment(7) and replaced.rtol == 1e-6


def test_a_version_1_store_is_migrated_when_written_and_read_as_it_is(tmp_path):
    path = tmp_path / "r.sqlite"
    db = sqlite3.connect(path)
    db.executescript(_VERSION_1_SCHEMA)
    params = {**PARAMS, "input": "/data"}
    db.execute("INSERT INTO meta VALUES ('schema_version', '1'), ('parameters', ?)", (json.dumps(params),))
    for position, s in enumerate(_specimens(2)):
        db.execute("INSERT INTO specimens VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                   (s.id, position, f"/data/sub/{s.id}.ply", s.sha256, 5, s.cloud.astype("<f8").tobytes(),
                    s.centroid.astype("<f8").tobytes(), s.scale))
    alignment = _alignment(1)
    db.execute("INSERT INTO pairs VALUES ('sp0', 'sp1', ?, ?, ?, 1, 0, 17, 0.1, ?)",
               (alignment.energy, alignment.lower_bound, alignment.gap, alignment.to_json()))
    db.commit()
    db.close()
    with ResultsStore(path, read_only=True) as store:  # read as it is: nothing written
        assert store.schema_version == 1
        assert [s.relative_path for s in store.specimens()] == ["sp0.ply", "sp1.ply"]
        assert store.stored_pairs()[("sp0", "sp1")].rtol == PARAMS["rtol"]
    with ResultsStore(path) as store:
        assert store.schema_version == SCHEMA_VERSION
        assert [s.relative_path for s in store.specimens()] == ["sub/sp0.ply", "sub/sp1.ply"]
        pair = store.stored_pairs()[("sp0", "sp1")]
        assert pair.alignment == alignment and (pair.rtol, pair.atol, pair.time_limit) == (1e-4, None, None)
    db = sqlite3.connect(path)
    assert db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == (str(SCHEMA_VERSION),)


_VERSION_1_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE specimens (id TEXT PRIMARY KEY, position INTEGER NOT NULL UNIQUE, mesh_path TEXT NOT NULL,
    sha256 TEXT NOT NULL, points INTEGER NOT NULL, cloud BLOB NOT NULL, centroid BLOB NOT NULL, scale REAL NOT NULL);
CREATE TABLE pairs (a TEXT NOT NULL REFERENCES specimens(id), b TEXT NOT NULL REFERENCES specimens(id),
    energy REAL NOT NULL, lower_bound REAL NOT NULL, gap REAL NOT NULL, certified INTEGER NOT NULL,
    reflection INTEGER NOT NULL, evaluations INTEGER NOT NULL, seconds REAL NOT NULL, alignment TEXT NOT NULL,
    PRIMARY KEY (a, b), CHECK (a < b));
"""


def test_update_parameters_rejects_result_parameters(tmp_path):
    with ResultsStore(tmp_path / "r.sqlite", create=True) as store:
        store.initialise(PARAMS, _specimens())
        store.update_parameters({"reference": "sp1", "sync": "mst"})
        assert store.parameters()["reference"] == "sp1"
        with pytest.raises(ValueError):
            store.update_parameters({"points": 9})
        store.update_parameters({"rtol": 1e-6})  # the request may change
        assert store.parameters()["rtol"] == 1e-6


@pytest.mark.parametrize("read_only", [False, True])
def test_a_store_from_a_newer_version_is_refused(tmp_path, read_only):
    with ResultsStore(tmp_path / "r.sqlite", create=True) as store:
        store.initialise(PARAMS, _specimens())
    db = sqlite3.connect(tmp_path / "r.sqlite")
    db.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    db.commit()
    db.close()
    with pytest.raises(MorphoalignError, match=r"r.sqlite: written by a newer morphoalign \(results store schema 99"):
        ResultsStore(tmp_path / "r.sqlite", read_only=read_only)
