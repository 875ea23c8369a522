"""The results store of an ``align`` run: one SQLite database in the output folder.

The store holds everything needed to regenerate every export without
recomputing: the run's parameters, each specimen's sampled cloud (normalised),
centroid, scale, mesh path and content hash, and one row per finished pair
with the tolerances and time limit it was solved under.

A study grows: specimens are added (their pairs computed, the others kept)
and removed (their pairs dropped); pairs solved under a looser request (a
larger tolerance, a time limit) are solved again when a tighter one comes.
Inputs are identified by their path relative to the input folder and their
content hash, so a study folder that is moved or copied still resumes.

Durability model
----------------
The database runs in WAL mode with ``synchronous=FULL``. Parameters and
specimens are written in one transaction when a run starts; each pair is
committed on its own the moment it finishes. A process killed at any moment
(``SIGKILL`` included) therefore leaves either the complete row of a pair or
nothing of it, and ``pairs`` is keyed by ``(a, b)`` so that no pair can be
stored twice.

Arrays are stored as little-endian float64 bytes, so clouds and matrices read
back bit for bit; pair alignments are stored as JSON, whose floats are
written with ``repr`` and so also round-trip exactly.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from morphoalign.errors import AdvisedError, MorphoalignError, StoredResultsMismatch
from morphoalign.registration.result import PairAlignment

STORE_NAME = "results.sqlite"
#: Version of the tables below; a store of an older version is migrated when
#: opened for writing (see ``MIGRATIONS``) and read as it is when opened read-only.
SCHEMA_VERSION = 5

#: Parameters fixed for the life of a study: a change changes every pair, so
#: a store made with other values cannot be continued.
FIXED_PARAMETERS = ("points", "method", "bound", "reflection", "seed", "sampling", "overlap", "correspondence")
#: Values of fixed parameters that stores older than the parameter hold implicitly.
IMPLIED_PARAMETERS = {"overlap": 1.0, "correspondence": "search"}
#: Parameters of the request each pair is solved under; a run may change
#: them (a tighter tolerance, no time limit) and the pairs follow.
REQUEST_PARAMETERS = ("rtol", "atol", "time_limit")
#: Everything that decides the pairwise results.
RESULT_PARAMETERS = FIXED_PARAMETERS + REQUEST_PARAMETERS

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS specimens (
    id        TEXT PRIMARY KEY,
    position  INTEGER NOT NULL UNIQUE,
    mesh_path TEXT NOT NULL,
    relative_path TEXT NOT NULL DEFAULT '',
    sha256    TEXT NOT NULL,
    points    INTEGER NOT NULL,
    cloud     BLOB NOT NULL,
    centroid  BLOB NOT NULL,
    scale     REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS pairs (
    a           TEXT NOT NULL REFERENCES specimens(id),
    b           TEXT NOT NULL REFERENCES specimens(id),
    energy      REAL NOT NULL,
    lower_bound REAL NOT NULL,
    gap         REAL NOT NULL,
    certified   INTEGER NOT NULL,
    reflection  INTEGER NOT NULL,
    evaluations INTEGER NOT NULL,
    seconds     REAL NOT NULL,
    alignment   TEXT NOT NULL,
    rtol        REAL,
    atol        REAL,
    time_limit  REAL,
    PRIMARY KEY (a, b),
    CHECK (a < b)
);
CREATE TABLE IF NOT EXISTS landmark_clouds (
    id     TEXT PRIMARY KEY REFERENCES specimens(id),
    points INTEGER NOT NULL,
    cloud  BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS landmark_pairs (
    a         TEXT NOT NULL REFERENCES specimens(id),
    b         TEXT NOT NULL REFERENCES specimens(id),
    points    INTEGER NOT NULL,
    alignment TEXT NOT NULL,
    PRIMARY KEY (a, b),
    CHECK (a < b)
);
"""


@dataclass
class StoredSpecimen:
    """One specimen as kept in the store.

    Attributes
    ----------
    id : str
    mesh_path : str
        Absolute path of the mesh when it was last seen.
    sha256 : str
        Content hash of that file when it was sampled.
    cloud : ndarray, shape (k, d)
        Normalised sample (centred, Frobenius norm 1); ``d`` = 3, or 2 for a
        plane study (the dimension is the blob's length over ``8 k``).
    centroid : ndarray, shape (d,)
    scale : float
        ``raw = cloud * scale + centroid``, in the mesh's units.
    relative_path : str
        Path of the mesh relative to the input folder (POSIX separators),
        which stays valid when the study folder moves.
    """

    id: str
    mesh_path: str
    sha256: str
    cloud: np.ndarray
    centroid: np.ndarray
    scale: float
    relative_path: str = ""


@dataclass
class StoredPair:
    """A stored pair and the request it was solved under.

    Attributes
    ----------
    alignment : PairAlignment
        As the solver returned it.
    rtol, atol, time_limit : float or None
        The tolerances and time limit of that solve (``atol`` None: the
        kernel's resolution; ``time_limit`` None: none).
    """

    alignment: PairAlignment
    rtol: float | None
    atol: float | None
    time_limit: float | None


def store_path(out: str | Path) -> Path:
    """Path of the results database inside the output folder ``out``."""
    return Path(out) / STORE_NAME


def _to_blob(array: np.ndarray) -> bytes:
    return np.ascontiguousarray(array, dtype="<f8").tobytes()


def _from_blob(blob: bytes, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(blob, dtype="<f8").reshape(shape).astype(np.float64)


def relative_mesh_path(mesh: str | Path, folder: str | Path | None) -> str:
    """``mesh`` relative to ``folder`` with POSIX separators (its file name when it is not inside)."""
    mesh = Path(mesh)
    if folder is not None:
        try:
            return mesh.resolve().relative_to(Path(folder).resolve()).as_posix()
        except ValueError:
            pass
    return mesh.name


def _columns(db: sqlite3.Connection, table: str) -> set[str]:
    return {row[1] for row in db.execute(f"PRAGMA table_info({table})")}


def _migrate_1_to_2(db: sqlite3.Connection) -> None:
    """Version 1 -> 2: specimens learn their path relative to the input folder, pairs their request."""
    row = db.execute("SELECT value FROM meta WHERE key = 'parameters'").fetchone()
    parameters = json.loads(row[0]) if row else {}
    if "relative_path" not in _columns(db, "specimens"):
        db.execute("ALTER TABLE specimens ADD COLUMN relative_path TEXT NOT NULL DEFAULT ''")
    for column in ("rtol", "atol", "time_limit"):
        if column not in _columns(db, "pairs"):
            db.execute(f"ALTER TABLE pairs ADD COLUMN {column} REAL")
    for sid, mesh_path in db.execute("SELECT id, mesh_path FROM specimens").fetchall():
        db.execute("UPDATE specimens SET relative_path = ? WHERE id = ?",
                   (relative_mesh_path(mesh_path, parameters.get("input")), sid))
    db.execute("UPDATE pairs SET rtol = ?, atol = ?, time_limit = ?",
               tuple(parameters.get(k) for k in REQUEST_PARAMETERS))


def _migrate_2_to_3(db: sqlite3.Connection) -> None:
    """Version 2 -> 3: dense pseudo-landmarks (their tables are created with the schema; nothing to move)."""


def _migrate_3_to_4(db: sqlite3.Connection) -> None:
    """Version 3 -> 4: the matched fraction ``overlap`` joins the fixed parameters; older runs matched every
    point (``overlap = 1``).  A version-3 reader would continue a partial study as a bijective one, hence the
    new version."""
    _imply_parameters(db, ("overlap",))


def _migrate_4_to_5(db: sqlite3.Connection) -> None:
    """Version 4 -> 5: how the correspondence is found, ``correspondence``, joins the fixed parameters; older
    runs searched it (``"search"``).  A version-4 reader would continue a study of given landmarks by searching
    permutations, hence the new version."""
    _imply_parameters(db, ("correspondence",))


def _imply_parameters(db: sqlite3.Connection, keys: Iterable[str]) -> None:
    """Write the :data:`IMPLIED_PARAMETERS` of ``keys`` into an older store's parameters."""
    row = db.execute("SELECT value FROM meta WHERE key = 'parameters'").fetchone()
    if row is not None:
        parameters = json.loads(row[0])
        for key in keys:
            parameters.setdefault(key, IMPLIED_PARAMETERS[key])
        db.execute("UPDATE meta SET value = ? WHERE key = 'parameters'", (json.dumps(parameters, sort_keys=True),))


#: ``MIGRATIONS[v]`` takes a store of schema version ``v`` to ``v + 1``.
MIGRATIONS = {1: _migrate_1_to_2, 2: _migrate_2_to_3, 3: _migrate_3_to_4, 4: _migrate_4_to_5}


class ResultsStore:
    """Read and write access to ``OUT/results.sqlite``.

    Parameters
    ----------
    path : path-like
        The database file.
    create : bool
        Create the file (and its schema) when absent; otherwise a missing
        file is a :class:`MorphoalignError`.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, path: str | Path, *, create: bool = False, read_only: bool = False):
        self.path = Path(path)
        if not self.path.exists() and not create:
            raise AdvisedError(f"{self.path.parent}: no results store ({STORE_NAME})", "align first")
        self.read_only = read_only
        if read_only:
            self._db = self._connect_read_only()
            self.schema_version = self._check_version(migrate=False)
            return
        try:
            self._db = sqlite3.connect(str(self.path), isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.execute("PRAGMA busy_timeout=30000")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise MorphoalignError(f"{self.path}: not a usable results store ({exc})") from None
        self.schema_version = self._check_version(migrate=True)

    def _check_version(self, *, migrate: bool) -> int:
        """The store's schema version, after migrating an older one (when writable).

        A store written by a newer version of morphoalign is refused: its
        tables may hold what this version would misread or drop.
        """
        try:
            row = self._db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise MorphoalignError(f"{self.path}: not a usable results store ({exc})") from None
        if row is None:  # empty: initialise() writes the current version
            return SCHEMA_VERSION
        try:
            version = int(row[0])
        except ValueError:
            raise MorphoalignError(f"{self.path}: not a usable results store (schema version {row[0]!r})") from None
        if version > SCHEMA_VERSION:
            raise MorphoalignError(
                f"{self.path}: written by a newer morphoalign (results store schema {version}; this version reads "
                f"schemas up to {SCHEMA_VERSION}); upgrade morphoalign to read or continue it"
            )
        if version < SCHEMA_VERSION and migrate:
            with self._transaction():
                for step in range(version, SCHEMA_VERSION):
                    MIGRATIONS[step](self._db)
                self._db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))
            version = SCHEMA_VERSION
        return version

    def _connect_read_only(self) -> sqlite3.Connection:
        # A WAL database needs its -shm file even to read; on read-only media
        # (a finished run on a CD or a read-only share) fall back to opening
        # it as immutable, which is safe because nothing writes to it there.
        uri = self.path.resolve().as_uri()
        wal = self.path.with_name(self.path.name + "-wal")
        # immutable=1 ignores the write-ahead log, so it is only safe when no
        # committed pages are waiting there (a run killed before a checkpoint).
        queries = ("mode=ro",) if wal.exists() and wal.stat().st_size > 0 else ("mode=ro", "immutable=1")
        last = None
        for query in queries:
            try:
                db = sqlite3.connect(f"{uri}?{query}", uri=True, isolation_level=None)
                db.execute("SELECT count(*) FROM meta").fetchone()
                return db
            except sqlite3.DatabaseError as exc:
                last = exc
        raise MorphoalignError(f"{self.path}: not a usable results store ({last})")

    # -- context manager -------------------------------------------------
    def __enter__(self) -> "ResultsStore":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    def close(self) -> None:
        if not self.read_only:
            # Back to a rollback journal: the finished store is one file, and a
            # later read-only open needs no -wal and -shm files beside it.  A
            # store another process still has open stays in WAL mode.
            try:
                self._db.execute("PRAGMA busy_timeout=0")
                self._db.execute("PRAGMA journal_mode=DELETE")
            except sqlite3.DatabaseError:
                pass
        self._db.close()

    # -- state -----------------------------------------------------------
    def is_initialised(self) -> bool:
        """True once :meth:`initialise` has committed parameters and specimens."""
        row = self._db.execute("SELECT value FROM meta WHERE key = 'parameters'").fetchone()
        return row is not None

    def journal_mode(self) -> str:
        """SQLite's journal mode of this connection (``"wal"``)."""
        return str(self._db.execute("PRAGMA journal_mode").fetchone()[0])

    def initialise(self, parameters: dict[str, Any], specimens: Iterable[StoredSpecimen]) -> None:
        """Write the parameters and all specimens in one transaction.

        Either everything is committed or nothing is, so a run killed while
        starting leaves an empty store that a re-run initialises afresh.
        """
        specimens = list(specimens)
        with self._transaction():
            # Checked again inside the write lock: two runs started at once on
            # the same empty OUT must not both initialise it.
            if self.is_initialised():
                raise MorphoalignError(
                    f"{self.path}: another run initialised this store at the same time; "
                    "run one command per output folder"
                )
            self._db.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('schema_version', ?)",
                (str(SCHEMA_VERSION),),
            )
            self._db.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('parameters', ?)",
                (json.dumps(parameters, sort_keys=True),),
            )
            self._insert_specimens(specimens)

    def _insert_specimens(self, specimens: Iterable[StoredSpecimen]) -> None:
        (start,) = self._db.execute("SELECT COALESCE(MAX(position) + 1, 0) FROM specimens").fetchone()
        for position, s in enumerate(sorted(specimens, key=lambda s: s.id), start=int(start)):
            cloud = np.asarray(s.cloud, dtype=np.float64)
            self._db.execute(
                "INSERT INTO specimens (id, position, mesh_path, relative_path, sha256, points, cloud, centroid, scale)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (s.id, position, str(s.mesh_path), s.relative_path, s.sha256, int(cloud.shape[0]), _to_blob(cloud),
                 _to_blob(np.asarray(s.centroid, dtype=np.float64).reshape(-1)), float(s.scale)),
            )

    def add_specimens(self, specimens: Iterable[StoredSpecimen]) -> None:
        """Add specimens to an initialised store, in one transaction (a study grows)."""
        specimens = list(specimens)
        if specimens:
            with self._transaction():
                self._insert_specimens(specimens)

    def remove_specimens(self, ids: Iterable[str]) -> int:
        """Drop specimens and every pair that involves them, in one transaction; returns the pairs dropped."""
        ids = sorted(set(ids))
        if not ids:
            return 0
        marks = ", ".join("?" * len(ids))
        with self._transaction():
            dropped = self._db.execute(f"DELETE FROM pairs WHERE a IN ({marks}) OR b IN ({marks})", ids + ids).rowcount
            self._db.execute(f"DELETE FROM landmark_pairs WHERE a IN ({marks}) OR b IN ({marks})", ids + ids)
            self._db.execute(f"DELETE FROM landmark_clouds WHERE id IN ({marks})", ids)
            self._db.execute(f"DELETE FROM specimens WHERE id IN ({marks})", ids)
        return int(dropped)

    def update_locations(self, locations: dict[str, tuple[str, str]]) -> None:
        """Record where each specimen's mesh is now: ``{id: (absolute path, path relative to the input folder)}``."""
        with self._transaction():
            for sid, (mesh_path, relative_path) in sorted(locations.items()):
                self._db.execute("UPDATE specimens SET mesh_path = ?, relative_path = ? WHERE id = ?",
                                 (str(mesh_path), relative_path, sid))

    def parameters(self) -> dict[str, Any]:
        """The run's parameters as stored by :meth:`initialise`."""
        row = self._db.execute("SELECT value FROM meta WHERE key = 'parameters'").fetchone()
        if row is None:
            raise AdvisedError(f"{self.path}: the results store is empty", "align first")
        # an older store opened read-only holds the implied values only implicitly
        return {**IMPLIED_PARAMETERS, **json.loads(row[0])}

    def update_parameters(self, changes: dict[str, Any]) -> None:
        """Change parameters that the stored pairs survive (reference, sync, the request, the input folder).

        The :data:`FIXED_PARAMETERS` of a study cannot change.
        """
        bad = sorted(set(changes) & set(FIXED_PARAMETERS))
        if bad:
            raise ValueError(f"parameters {bad} change every pair and cannot be updated")
        params = self.parameters()
        params.update(changes)
        with self._transaction():
            self._db.execute(
                "UPDATE meta SET value = ? WHERE key = 'parameters'", (json.dumps(params, sort_keys=True),)
            )

    def specimens(self) -> list[StoredSpecimen]:
        """All specimens, sorted by id."""
        # A version-1 store opened read-only has no relative paths: the file name stands in.
        relative = "relative_path" if "relative_path" in _columns(self._db, "specimens") else "''"
        rows = self._db.execute(
            f"SELECT id, mesh_path, sha256, points, cloud, centroid, scale, {relative} FROM specimens ORDER BY id"
        ).fetchall()
        return [
            StoredSpecimen(
                id=r[0],
                mesh_path=r[1],
                sha256=r[2],
                cloud=_from_blob(r[4], (int(r[3]), -1)),
                centroid=_from_blob(r[5], (-1,)),
                scale=float(r[6]),
                relative_path=r[7] or Path(r[1]).name,
            )
            for r in rows
        ]

    # -- pairs -----------------------------------------------------------
    def add_pair(self, a: str, b: str, alignment: PairAlignment, *, rtol: float | None = None,
                 atol: float | None = None, time_limit: float | None = None) -> bool:
        """Commit the alignment of ``a`` onto ``b`` (``a < b``) and the request it was solved under.

        Returns False, writing nothing, when the pair is already stored: the
        first stored result of a pair is final unless :meth:`replace_pair`
        replaces it.
        """
        return self._write_pair(a, b, alignment, (rtol, atol, time_limit), replace=False)

    def replace_pair(self, a: str, b: str, alignment: PairAlignment, *, rtol: float | None = None,
                     atol: float | None = None, time_limit: float | None = None) -> bool:
        """Replace a stored pair by a new solve under a tighter request (or add it); returns True."""
        return self._write_pair(a, b, alignment, (rtol, atol, time_limit), replace=True)

    def _write_pair(self, a: str, b: str, alignment: PairAlignment, request: tuple, *, replace: bool) -> bool:
        if not a < b:
            raise ValueError(f"pair ({a!r}, {b!r}) must be ordered a < b")
        values = (alignment.energy, alignment.lower_bound, alignment.gap, alignment.seconds)
        if not all(np.isfinite(v) for v in values):
            # SQLite stores NaN as NULL, which the schema refuses; say so
            # instead of silently losing the pair.
            raise MorphoalignError(f"pair {a} / {b}: non-finite result (energy, lower bound, gap, seconds = {values})")
        # ON CONFLICT on the key only: any other constraint failure is an
        # error, never a silently dropped row.
        conflict = ("DO UPDATE SET energy = excluded.energy, lower_bound = excluded.lower_bound, gap = excluded.gap,"
                    " certified = excluded.certified, reflection = excluded.reflection,"
                    " evaluations = excluded.evaluations, seconds = excluded.seconds, alignment = excluded.alignment,"
                    " rtol = excluded.rtol, atol = excluded.atol, time_limit = excluded.time_limit"
                    if replace else "DO NOTHING")
        with self._transaction():
            cursor = self._db.execute(
                "INSERT INTO pairs (a, b, energy, lower_bound, gap, certified, reflection, evaluations, seconds,"
                " alignment, rtol, atol, time_limit) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
                f" ON CONFLICT (a, b) {conflict}",
                (
                    a,
                    b,
                    float(alignment.energy),
                    float(alignment.lower_bound),
                    float(alignment.gap),
                    int(bool(alignment.certified)),
                    int(bool(alignment.is_reflection)),
                    int(alignment.evaluations),
                    float(alignment.seconds),
                    alignment.to_json(),
                    *(None if v is None else float(v) for v in request),
                ),
            )
        return cursor.rowcount == 1

    def stored_pairs(self) -> dict[tuple[str, str], StoredPair]:
        """All stored pairs with the request each was solved under, keyed ``(a, b)``, sorted."""
        if "rtol" in _columns(self._db, "pairs"):
            rows = self._db.execute("SELECT a, b, alignment, rtol, atol, time_limit FROM pairs ORDER BY a, b").fetchall()
        else:  # a version-1 store opened read-only: every pair was solved under the run's request
            request = tuple(self.parameters().get(k) for k in REQUEST_PARAMETERS)
            rows = [(a, b, text, *request) for a, b, text in
                    self._db.execute("SELECT a, b, alignment FROM pairs ORDER BY a, b").fetchall()]
        return {(a, b): StoredPair(PairAlignment.from_json(text), rtol, atol, limit)
                for a, b, text, rtol, atol, limit in rows}

    def finished_pairs(self) -> set[tuple[str, str]]:
        """``(a, b)`` of every stored pair."""
        return {(a, b) for a, b in self._db.execute("SELECT a, b FROM pairs")}

    def pairs(self) -> dict[tuple[str, str], PairAlignment]:
        """All stored pairs, keyed ``(a, b)`` with ``a < b``, in sorted order."""
        rows = self._db.execute("SELECT a, b, alignment FROM pairs ORDER BY a, b").fetchall()
        return {(a, b): PairAlignment.from_json(text) for a, b, text in rows}

    # -- dense pseudo-landmarks ------------------------------------------
    def _has_landmark_tables(self) -> bool:
        # A version-2 store opened read-only has none.
        return bool(self._db.execute(
            "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = 'landmark_clouds'").fetchone()[0])

    def landmark_clouds(self, points: int) -> dict[str, np.ndarray]:
        """Each specimen's ``points``-point landmark cloud (in the frame of its search cloud), by id."""
        if not self._has_landmark_tables():
            return {}
        rows = self._db.execute("SELECT id, cloud FROM landmark_clouds WHERE points = ? ORDER BY id",
                                (int(points),)).fetchall()
        return {sid: _from_blob(blob, (int(points), -1)) for sid, blob in rows}

    def add_landmark_clouds(self, clouds: dict[str, np.ndarray]) -> None:
        """Store landmark clouds (replacing a specimen's cloud of another size), in one transaction."""
        with self._transaction():
            for sid, cloud in sorted(clouds.items()):
                cloud = np.asarray(cloud, dtype=np.float64)
                self._db.execute("INSERT OR REPLACE INTO landmark_clouds (id, points, cloud) VALUES (?, ?, ?)",
                                 (sid, int(cloud.shape[0]), _to_blob(cloud)))

    def landmark_pairs(self, points: int) -> dict[tuple[str, str], PairAlignment]:
        """The stored dense correspondences at ``points`` points, keyed ``(a, b)``, sorted."""
        if not self._has_landmark_tables():
            return {}
        rows = self._db.execute("SELECT a, b, alignment FROM landmark_pairs WHERE points = ? ORDER BY a, b",
                                (int(points),)).fetchall()
        return {(a, b): PairAlignment.from_json(text) for a, b, text in rows}

    def add_landmark_pair(self, a: str, b: str, alignment: PairAlignment) -> None:
        """Commit the dense correspondence of ``a`` onto ``b`` (``a < b``), replacing one of another size."""
        if not a < b:
            raise ValueError(f"pair ({a!r}, {b!r}) must be ordered a < b")
        with self._transaction():
            self._db.execute("INSERT OR REPLACE INTO landmark_pairs (a, b, points, alignment) VALUES (?, ?, ?, ?)",
                             (a, b, len(alignment.permutation), alignment.to_json()))

    def clear_landmark_pairs(self) -> None:
        """Forget every dense correspondence (their method changed)."""
        with self._transaction():
            self._db.execute("DELETE FROM landmark_pairs")

    # -- helpers ---------------------------------------------------------
    def _transaction(self):
        return _Transaction(self._db)


class _Transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on error)."""

    def __init__(self, db: sqlite3.Connection):
        self._db = db

    def __enter__(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self._db.execute("COMMIT")
        else:
            self._db.execute("ROLLBACK")


@dataclass
class StudyChanges:
    """How the specimens of a requested run differ from a store's.

    Attributes
    ----------
    added : list of str
        In the run, not in the store: sampled and aligned against all others.
    removed : list of str
        In the store, not in the run: dropped with their pairs.
    kept : list of str
        In both, with the same file content.
    """

    added: list[str]
    removed: list[str]
    kept: list[str]


def check_compatible(
    out: str | Path,
    stored_parameters: dict[str, Any],
    stored_specimens: list[StoredSpecimen],
    parameters: dict[str, Any],
    hashes: dict[str, str],
) -> StudyChanges:
    """Check that a requested run can continue a store, and say how its specimens differ.

    Parameters
    ----------
    out : path-like
        The output folder, named in the message.
    stored_parameters, stored_specimens
        What the store holds.
    parameters : dict
        The requested run's parameters.
    hashes : dict of str -> str
        Content hash of each specimen the requested run would use.

    Returns
    -------
    StudyChanges

    Raises
    ------
    StoredResultsMismatch
        One line naming the first problem and telling the user to pick another
        output folder or overwrite: a :data:`FIXED_PARAMETERS` value differs,
        a kept specimen's file content changed, or the run shares no
        specimen with the store (another study, not a grown one).
    """
    for key in FIXED_PARAMETERS:
        old, new = stored_parameters.get(key, IMPLIED_PARAMETERS.get(key)), parameters.get(key)
        if old != new:
            raise StoredResultsMismatch(out, parameter=key, stored=old, requested=new)
    stored = {s.id: s.sha256 for s in stored_specimens}
    kept = sorted(set(hashes) & set(stored))
    if stored and not kept:
        raise StoredResultsMismatch(
            out, f"the existing results share no specimen with this folder (stored: {', '.join(sorted(stored)[:5])}"
                 + (", ..." if len(stored) > 5 else "") + ")")
    changed = [i for i in kept if hashes[i] != stored[i]]
    if changed:
        raise StoredResultsMismatch(out, f"mesh content changed since the results were stored ({', '.join(changed)})")
    return StudyChanges(added=sorted(set(hashes) - set(stored)), removed=sorted(set(stored) - set(hashes)), kept=kept)
