"""Files written into the output folder, and readers for each of them.

Every file is written atomically (temporary file + ``os.replace``) and holds
no timestamps, so the same store always gives the same bytes. Floats are
printed with ``repr``: the shortest text that reads back as the same double.

Coordinates
-----------
``transforms.json`` maps a specimen's original mesh coordinates ``x`` into
the common (reference) frame at unit centroid size by
``x_common = R (x - centroid) / scale``. The aligned meshes and all landmark
files use the same frame at the specimen's original size,
``R (x - centroid)``, so that centroid size stays available to
geometric-morphometrics software and the landmarks lie on the aligned meshes.
"""

from __future__ import annotations

import csv
import io as _io
import json
import re
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from morphoalign.collection.result import CollectionResult
from morphoalign.errors import MorphoalignError
from morphoalign.io import atomic_write_bytes, atomic_write_text, load_mesh, write_ply

FORMATS = ("csv", "transforms", "aligned", "landmarks")

PAIR_COLUMNS = (
    "a",
    "b",
    "energy",
    "distance",
    "lower_bound",
    "gap",
    "certified",
    "reflection",
    "evaluations",
    "seconds",
)

MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)

TRANSFORM_CONVENTION = (
    "x_common = R @ (x - centroid) / scale maps original mesh coordinates x of a specimen into the "
    "common frame of the reference specimen at unit centroid size; R is orthogonal (determinant -1 "
    "means mirrored relative to the reference). aligned/*.ply and the landmark files hold "
    "R @ (x - centroid), the common frame at original size."
)


def fmt(value: float) -> str:
    """Shortest exact decimal text of a double (``repr``)."""
    return repr(float(value))


def _bool(value: bool) -> str:
    return "true" if value else "false"


def _csv_text(rows: Iterable[Sequence[str]]) -> str:
    buffer = _io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerows(rows)
    return buffer.getvalue()


# -- matrices -------------------------------------------------------------------


def write_matrix_csv(path: str | Path, ids: Sequence[str], matrix: np.ndarray) -> None:
    """Square CSV: header ``,id1,...,idN``, then ``id_i,m_i1,...,m_iN``.

    Reads with R's ``read.csv(path, row.names = 1, check.names = FALSE)`` and
    pandas' ``read_csv(path, index_col=0)``.
    """
    matrix = np.asarray(matrix, dtype=float)
    rows = [[""] + list(ids)]
    rows += [[i] + [fmt(v) for v in matrix[k]] for k, i in enumerate(ids)]
    atomic_write_text(path, _csv_text(rows))


def read_matrix_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """Inverse of :func:`write_matrix_csv`: ``(ids, matrix)``."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    if header[0] != "":
        raise MorphoalignError(f"{path}: first header cell should be empty")
    ids = header[1:]
    if [r[0] for r in rows[1:]] != ids:
        raise MorphoalignError(f"{path}: row names differ from column names")
    return ids, np.array([[float(v) for v in r[1:]] for r in rows[1:]], dtype=float).reshape(len(ids), len(ids))


def write_npy(path: str | Path, matrix: np.ndarray) -> None:
    buffer = _io.BytesIO()
    np.save(buffer, np.asarray(matrix, dtype=np.float64), allow_pickle=False)
    atomic_write_bytes(path, buffer.getvalue())


def write_pairs_csv(path: str | Path, result: CollectionResult) -> None:
    """Long form, one row per unordered pair ``a < b`` (columns :data:`PAIR_COLUMNS`).

    ``seconds`` is the solve time stored when the pair first finished.
    """
    rows: list[list[str]] = [list(PAIR_COLUMNS)]
    for (a, b), p in sorted(result.pairs.items()):
        rows.append(
            [
                a,
                b,
                fmt(p.energy),
                fmt(p.distance),
                fmt(p.lower_bound),
                fmt(p.gap),
                _bool(p.certified),
                _bool(p.is_reflection),
                str(int(p.evaluations)),
                fmt(p.seconds),
            ]
        )
    atomic_write_text(path, _csv_text(rows))


def read_pairs_csv(path: str | Path) -> list[dict]:
    """Rows of ``pairs.csv`` with typed values."""
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != PAIR_COLUMNS:
            raise MorphoalignError(f"{path}: unexpected columns {reader.fieldnames}")
        rows = []
        for r in reader:
            rows.append(
                {
                    "a": r["a"],
                    "b": r["b"],
                    **{k: float(r[k]) for k in ("energy", "distance", "lower_bound", "gap", "seconds")},
                    "certified": r["certified"] == "true",
                    "reflection": r["reflection"] == "true",
                    "evaluations": int(r["evaluations"]),
                }
            )
    return rows


# -- transforms -----------------------------------------------------------------


def transforms_document(result: CollectionResult) -> dict:
    """The content of ``transforms.json``."""
    sync = result.sync
    specimens = {}
    for i in result.specimens:
        r = np.asarray(sync.transforms[i], dtype=float)
        specimens[i] = {
            "rotation": r.tolist(),
            "determinant": float(np.linalg.det(r)),
            "mirrored": bool(sync.mirrored[i]),
            "centroid": np.asarray(result.centroids[i], dtype=float).tolist(),
            "scale": float(result.scales[i]),
            "residual": float(sync.residuals[i]),
            "outlier": i in sync.outliers,
            "mesh": result.mesh_paths[i],
        }
    return {
        "convention": TRANSFORM_CONVENTION,
        "reference": sync.reference,
        "sync": sync.method,
        "specimens": specimens,
    }


def write_transforms_json(path: str | Path, result: CollectionResult) -> None:
    atomic_write_text(path, json.dumps(transforms_document(result), indent=2) + "\n")


def read_transforms_json(path: str | Path) -> dict:
    """``transforms.json`` with ``rotation`` and ``centroid`` as arrays."""
    with open(path, encoding="utf-8") as fh:
        doc = json.load(fh)
    for entry in doc["specimens"].values():
        entry["rotation"] = np.asarray(entry["rotation"], dtype=float).reshape(3, 3)
        entry["centroid"] = np.asarray(entry["centroid"], dtype=float).reshape(3)
    return doc


def to_common_frame(points: np.ndarray, rotation: np.ndarray, centroid: np.ndarray, scale: float) -> np.ndarray:
    """``R (x - centroid) / scale`` for each row ``x`` of ``points`` (shape (m, 3))."""
    return (np.asarray(points, dtype=float) - centroid) @ np.asarray(rotation).T / scale


# -- aligned meshes -------------------------------------------------------------


def write_aligned_meshes(folder: str | Path, result: CollectionResult) -> list[Path]:
    """``folder/ID.ply``: each mesh as ``R (x - centroid)`` (common frame, original size).

    Raises
    ------
    MorphoalignError
        When a mesh is gone or its content changed since it was sampled.
    """
    folder = Path(folder)
    hashes = result.parameters.get("sha256", {})
    written = []
    for i in result.specimens:
        path = Path(result.mesh_paths[i])
        if not path.exists():
            raise MorphoalignError(f"{path}: mesh of specimen {i} is gone; cannot write {folder}/{i}.ply")
        specimen = load_mesh(path)
        if i in hashes and specimen.sha256 != hashes[i]:
            raise MorphoalignError(f"{path}: mesh of specimen {i} changed since alignment; re-run align")
        vertices = (specimen.vertices - result.centroids[i]) @ np.asarray(result.sync.transforms[i]).T
        target = folder / f"{i}.ply"
        write_ply(target, vertices, specimen.faces)
        written.append(target)
    return written


# -- landmarks ------------------------------------------------------------------


def landmark_coordinates(result: CollectionResult) -> dict[str, np.ndarray]:
    """Pseudo-landmarks in the common frame at original size, shape (k, 3) each."""
    return {i: np.asarray(result.landmarks[i]) * result.scales[i] for i in result.specimens}


def write_morphologika(path: str | Path, ids: Sequence[str], landmarks: dict[str, np.ndarray]) -> None:
    """Morphologika text (as auto3dgm writes it): header blocks, then one block per specimen."""
    k = len(landmarks[ids[0]])
    lines = ["[individuals]", str(len(ids)), "[landmarks]", str(k), "[dimensions]", "3", "[names]"]
    lines += list(ids)
    lines += ["", "[rawpoints]"]
    for i in ids:
        lines += ["", f"'{i}", ""]
        lines += [" ".join(fmt(v) for v in row) for row in landmarks[i]]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_morphologika(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(names, landmarks)`` with ``landmarks`` of shape (N, k, 3); header keys case-insensitive."""
    with open(path, encoding="utf-8") as fh:
        lines = [ln.strip() for ln in fh]
    sections: dict[str, list[str]] = {}
    current = None
    for ln in lines:
        if re.fullmatch(r"\[[^\]]+\]", ln):
            current = ln[1:-1].lower()
            sections[current] = []
        elif ln and current is not None:
            sections[current].append(ln)
    n, k = int(sections["individuals"][0]), int(sections["landmarks"][0])
    names = sections["names"][:n]
    raw = [ln for ln in sections["rawpoints"] if not ln.startswith("'")]
    points = np.array([[float(v) for v in ln.split()] for ln in raw], dtype=float)
    return names, points.reshape(n, k, -1)


def write_tps(path: str | Path, ids: Sequence[str], landmarks: dict[str, np.ndarray]) -> None:
    """TPS (Rohlf): ``LM3=k``, ``k`` lines ``x y z``, ``ID=name`` per specimen."""
    lines: list[str] = []
    for i in ids:
        lines.append(f"LM3={len(landmarks[i])}")
        lines += [" ".join(fmt(v) for v in row) for row in landmarks[i]]
        lines.append(f"ID={i}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_tps(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(ids, landmarks)`` of a 3D TPS file, ``landmarks`` shape (N, k, 3)."""
    with open(path, encoding="utf-8") as fh:
        lines = [ln.strip() for ln in fh if ln.strip()]
    ids, blocks, pos = [], [], 0
    while pos < len(lines):
        head = lines[pos]
        if not head.upper().startswith("LM3="):
            raise MorphoalignError(f"{path}: expected LM3= at line {pos + 1}, found {head!r}")
        k = int(head.split("=", 1)[1])
        blocks.append([[float(v) for v in ln.split()] for ln in lines[pos + 1 : pos + 1 + k]])
        pos += 1 + k
        while pos < len(lines) and not lines[pos].upper().startswith("LM3="):
            key, _, value = lines[pos].partition("=")
            if key.upper() == "ID":
                ids.append(value)
            pos += 1
    return ids, np.array(blocks, dtype=float)


def markups_document(specimen: str, points: np.ndarray) -> dict:
    """A 3D Slicer point-list markups document (``.mrk.json``) for one specimen.

    The coordinate system is declared LPS, Slicer's default for models, so
    the points overlay ``aligned/ID.ply`` loaded with default settings.
    """
    control_points = [
        {
            "id": str(n + 1),
            "label": f"{specimen}-{n + 1}",
            "description": "",
            "associatedNodeID": "",
            "position": [float(v) for v in p],
            "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True,
            "locked": True,
            "visibility": True,
            "positionStatus": "defined",
        }
        for n, p in enumerate(np.asarray(points, dtype=float))
    ]
    return {
        "@schema": MARKUPS_SCHEMA,
        "markups": [
            {
                "type": "Fiducial",
                "coordinateSystem": "LPS",
                "locked": True,
                "fixedNumberOfControlPoints": True,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(control_points),
                "controlPoints": control_points,
                "measurements": [],
            }
        ],
    }


def write_markups(folder: str | Path, ids: Sequence[str], landmarks: dict[str, np.ndarray]) -> None:
    folder = Path(folder)
    for i in ids:
        atomic_write_text(folder / f"{i}.mrk.json", json.dumps(markups_document(i, landmarks[i]), indent=2) + "\n")


def read_markups(path: str | Path) -> tuple[str, list[str], np.ndarray]:
    """``(coordinate_system, labels, positions (k, 3))`` of a point-list ``.mrk.json``."""
    with open(path, encoding="utf-8") as fh:
        doc = json.load(fh)
    markup = doc["markups"][0]
    labels = [cp["label"] for cp in markup["controlPoints"]]
    positions = np.array([cp["position"] for cp in markup["controlPoints"]], dtype=float).reshape(-1, 3)
    return markup["coordinateSystem"], labels, positions


def write_landmarks_csv(path: str | Path, ids: Sequence[str], landmarks: dict[str, np.ndarray]) -> None:
    """Wide CSV: ``id,x1,y1,z1,...,xk,yk,zk``, one row per specimen."""
    k = len(landmarks[ids[0]])
    header = ["id"] + [f"{axis}{n}" for n in range(1, k + 1) for axis in "xyz"]
    rows = [header] + [[i] + [fmt(v) for v in np.asarray(landmarks[i]).ravel()] for i in ids]
    atomic_write_text(path, _csv_text(rows))


def read_landmarks_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(ids, landmarks)``, ``landmarks`` shape (N, k, 3)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    ids = [r[0] for r in rows[1:]]
    values = np.array([[float(v) for v in r[1:]] for r in rows[1:]], dtype=float)
    return ids, values.reshape(len(ids), -1, 3)


# -- everything -----------------------------------------------------------------


def _remove_partial_files(out: Path) -> None:
    """Delete temporary files left by a run killed while writing an export.

    Atomic writes go through ``.NAME.<random>`` beside ``NAME``; only such
    names of this module's own outputs are removed.
    """
    names = ("distances.csv", "energies.csv", "distances.npy", "specimens.txt", "pairs.csv", "transforms.json",
             "landmarks.morphologika.txt", "landmarks.tps", "landmarks.csv")
    for name in names:
        for leftover in out.glob(f".{name}.*"):
            leftover.unlink(missing_ok=True)
    for folder, suffix in (("aligned", ".ply"), ("landmarks", ".mrk.json")):
        if (out / folder).is_dir():
            for leftover in (out / folder).glob(f".*{suffix}.*"):
                leftover.unlink(missing_ok=True)


def write_exports(out: str | Path, result: CollectionResult, formats: Iterable[str] = FORMATS) -> list[Path]:
    """Write the requested export groups into ``out``; returns the paths written.

    Groups: ``csv`` (distances.csv, energies.csv, distances.npy,
    specimens.txt, pairs.csv), ``transforms`` (transforms.json), ``aligned``
    (aligned/ID.ply), ``landmarks`` (landmarks.morphologika.txt,
    landmarks.tps, landmarks.csv, landmarks/ID.mrk.json).
    """
    out = Path(out)
    formats = set(formats)
    unknown = formats - set(FORMATS)
    if unknown:
        raise MorphoalignError(f"--format: unknown {', '.join(sorted(unknown))} (choose from all, {', '.join(FORMATS)})")
    ids = list(result.specimens)
    _remove_partial_files(out)
    written: list[Path] = []
    if "csv" in formats:
        write_matrix_csv(out / "distances.csv", ids, result.distances)
        write_matrix_csv(out / "energies.csv", ids, result.energies)
        write_npy(out / "distances.npy", result.distances)
        atomic_write_text(out / "specimens.txt", "".join(f"{i}\n" for i in ids))
        write_pairs_csv(out / "pairs.csv", result)
        written += [out / n for n in ("distances.csv", "energies.csv", "distances.npy", "specimens.txt", "pairs.csv")]
    if "transforms" in formats:
        write_transforms_json(out / "transforms.json", result)
        written.append(out / "transforms.json")
    if "landmarks" in formats:
        coords = landmark_coordinates(result)
        write_morphologika(out / "landmarks.morphologika.txt", ids, coords)
        write_tps(out / "landmarks.tps", ids, coords)
        write_landmarks_csv(out / "landmarks.csv", ids, coords)
        write_markups(out / "landmarks", ids, coords)
        written += [out / "landmarks.morphologika.txt", out / "landmarks.tps", out / "landmarks.csv"]
        written += [out / "landmarks" / f"{i}.mrk.json" for i in ids]
    if "aligned" in formats:
        written += write_aligned_meshes(out / "aligned", result)
    return written
