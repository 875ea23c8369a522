"""The results store of an ``align`` run: one SQLite database in the output folder.

The store holds everything needed to regenerate every export without
recomputing: the run's parameters, each specimen's sampled cloud (normalised),
centroid, scale, mesh path and content hash, and one row per finished pair.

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

from morphoalign.errors import MorphoalignError, StoredResultsMismatch
from morphoalign.registration.result import PairAlignment

STORE_NAME = "results.sqlite"
#: Version of the tables below; a store of an older version is migrated when
#: opened for writing (``MIGRATIONS[v]`` takes version ``v`` to ``v + 1``).
SCHEMA_VERSION = 1
MIGRATIONS: dict[int, Any] = {}

# Parameters whose change changes the pairwise results; a stored run with
# other values for any of them cannot be resumed.
RESULT_PARAMETERS = (
    "points",
    "method",
    "bound",
    "rtol",
    "atol",
    "reflection",
    "seed",
    "sampling",
    "time_limit",
)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS specimens (
    id        TEXT PRIMARY KEY,
    position  INTEGER NOT NULL UNIQUE,
    mesh_path TEXT NOT NULL,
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
        Absolute path of the mesh the cloud was sampled from.
    sha256 : str
        Content hash of that file when it was sampled.
    cloud : ndarray, shape (k, 3)
        Normalised sample (centred, Frobenius norm 1).
    centroid : ndarray, shape (3,)
    scale : float
        ``raw = cloud * scale + centroid``, in the mesh's units.
    """

    id: str
    mesh_path: str
    sha256: str
    cloud: np.ndarray
    centroid: np.ndarray
    scale: float


def store_path(out: str | Path) -> Path:
    """Path of the results database inside the output folder ``out``."""
    return Path(out) / STORE_NAME


def _to_blob(array: np.ndarray) -> bytes:
    return np.ascontiguousarray(array, dtype="<f8").tobytes()


def _from_blob(blob: bytes, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(blob, dtype="<f8").reshape(shape).astype(np.float64)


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
            raise MorphoalignError(
                f"{self.path.parent}: no results store ({STORE_NAME}); run 'morphoalign align' first"
            )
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
            for position, s in enumerate(sorted(specimens, key=lambda s: s.id)):
                cloud = np.asarray(s.cloud, dtype=np.float64)
                self._db.execute(
                    "INSERT INTO specimens (id, position, mesh_path, sha256, points, cloud, centroid, scale)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        s.id,
                        position,
                        str(s.mesh_path),
                        s.sha256,
                        int(cloud.shape[0]),
                        _to_blob(cloud),
                        _to_blob(np.asarray(s.centroid, dtype=np.float64).reshape(3)),
                        float(s.scale),
                    ),
                )

    def parameters(self) -> dict[str, Any]:
        """The run's parameters as stored by :meth:`initialise`."""
        row = self._db.execute("SELECT value FROM meta WHERE key = 'parameters'").fetchone()
        if row is None:
            raise MorphoalignError(f"{self.path}: the results store is empty; run 'morphoalign align' first")
        return json.loads(row[0])

    def update_parameters(self, changes: dict[str, Any]) -> None:
        """Change parameters that do not affect pairwise results (reference, sync)."""
        bad = sorted(set(changes) & set(RESULT_PARAMETERS))
        if bad:
            raise ValueError(f"parameters {bad} change pairwise results and cannot be updated")
        params = self.parameters()
        params.update(changes)
        with self._transaction():
            self._db.execute(
                "UPDATE meta SET value = ? WHERE key = 'parameters'", (json.dumps(params, sort_keys=True),)
            )

    def specimens(self) -> list[StoredSpecimen]:
        """All specimens, sorted by id."""
        rows = self._db.execute(
            "SELECT id, mesh_path, sha256, points, cloud, centroid, scale FROM specimens ORDER BY id"
        ).fetchall()
        return [
            StoredSpecimen(
                id=r[0],
                mesh_path=r[1],
                sha256=r[2],
                cloud=_from_blob(r[4], (int(r[3]), 3)),
                centroid=_from_blob(r[5], (3,)),
                scale=float(r[6]),
            )
            for r in rows
        ]

    # -- pairs -----------------------------------------------------------
    def add_pair(self, a: str, b: str, alignment: PairAlignment) -> bool:
        """Commit the alignment of ``a`` onto ``b`` (``a < b``).

        Returns False, writing nothing, when the pair is already stored: the
        first stored result of a pair is final.
        """
        if not a < b:
            raise ValueError(f"pair ({a!r}, {b!r}) must be ordered a < b")
        values = (alignment.energy, alignment.lower_bound, alignment.gap, alignment.seconds)
        if not all(np.isfinite(v) for v in values):
            # SQLite stores NaN as NULL, which the schema refuses; say so
            # instead of silently losing the pair.
            raise MorphoalignError(f"pair {a} / {b}: non-finite result (energy, lower bound, gap, seconds = {values})")
        with self._transaction():
            # ON CONFLICT on the key only: any other constraint failure is an
            # error, never a silently dropped row.
            cursor = self._db.execute(
                "INSERT INTO pairs (a, b, energy, lower_bound, gap, certified, reflection,"
                " evaluations, seconds, alignment) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
                " ON CONFLICT (a, b) DO NOTHING",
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
                ),
            )
        return cursor.rowcount == 1

    def finished_pairs(self) -> set[tuple[str, str]]:
        """``(a, b)`` of every stored pair."""
        return {(a, b) for a, b in self._db.execute("SELECT a, b FROM pairs")}

    def pairs(self) -> dict[tuple[str, str], PairAlignment]:
        """All stored pairs, keyed ``(a, b)`` with ``a < b``, in sorted order."""
        rows = self._db.execute("SELECT a, b, alignment FROM pairs ORDER BY a, b").fetchall()
        return {(a, b): PairAlignment.from_json(text) for a, b, text in rows}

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


def check_compatible(
    out: str | Path,
    stored_parameters: dict[str, Any],
    stored_specimens: list[StoredSpecimen],
    parameters: dict[str, Any],
    hashes: dict[str, str],
) -> None:
    """Refuse to resume a store made with different result-changing inputs.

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

    Raises
    ------
    StoredResultsMismatch
        One line naming the first difference found and telling the user to
        pick another output folder or overwrite.
    """
    for key in RESULT_PARAMETERS:
        old, new = stored_parameters.get(key), parameters.get(key)
        if old != new:
            raise StoredResultsMismatch(out, parameter=key, stored=old, requested=new)
    stored = {s.id: s.sha256 for s in stored_specimens}
    added = sorted(set(hashes) - set(stored))
    removed = sorted(set(stored) - set(hashes))
    if added or removed:
        parts = []
        if added:
            parts.append("new: " + ", ".join(added))
        if removed:
            parts.append("missing: " + ", ".join(removed))
        raise StoredResultsMismatch(out, f"existing results cover a different set of specimens ({'; '.join(parts)})")
    changed = sorted(i for i in hashes if hashes[i] != stored[i])
    if changed:
        raise StoredResultsMismatch(out, f"mesh content changed since the results were stored ({', '.join(changed)})")
