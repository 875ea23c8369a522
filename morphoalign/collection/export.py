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
A run whose pairs match only some of their points (``overlap < 1``) adds the
synchronised translation ``u`` (``x_common = R (x - centroid) / scale + u``,
``R (x - centroid) + scale u`` at original size), and ``transforms.json``
then gives ``translation`` and the homogeneous ``matrix`` of each specimen.

Point-set studies (TPS, CSV or text point files, 2D or 3D) have no meshes:
their ``aligned`` export is ``aligned.tps``, every specimen's given points in
the same frame, one block per specimen (``LM=`` in 2D, ``LM3=`` in 3D);
landmark files of a 2D study hold ``x y`` (``LM=`` blocks in TPS), and its
transforms carry the homogeneous 3 x 3 ``matrix`` of the whole map too.
Slicer markups are written for 3D studies only.
"""

from __future__ import annotations

import csv
import io as _io
import json
import re
from dataclasses import astuple, dataclass, fields
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from morphoalign.collection.inputs import INPUT_KINDS
from morphoalign.collection.request import LANDMARK_FRAMES, is_partial_study
from morphoalign.collection.result import CollectionResult
from morphoalign.errors import MorphoalignError, ParameterError
from morphoalign.io.meshes import atomic_write_bytes, atomic_write_text, load_mesh, write_ply
from morphoalign.io.pointfiles import points_digest, read_point_file
from morphoalign.io.pointfiles import read_tps as read_tps_specimens
from morphoalign.registration.result import PairAlignment

#: Every file an ``align`` run writes in OUT, by export group (``--format``); a study writes those
#: :func:`study_outputs` keeps.
OUTPUT_FILES = {
    "csv": ("distances.csv", "energies.csv", "distances.npy", "specimens.txt", "pairs.csv"),
    "transforms": ("transforms.json",),
    "aligned": ("aligned.tps",),
    "landmarks": ("landmarks.morphologika.txt", "landmarks.tps", "landmarks.csv", "landmarks_filled.csv"),
}
#: Folders of one file per specimen, by export group: ``(folder, suffix)``.
OUTPUT_FOLDERS = {"aligned": ("aligned", ".ply"), "landmarks": ("landmarks", ".mrk.json")}
#: The export groups, in the order they are written.
FORMATS = tuple(OUTPUT_FILES)
#: Outputs of one kind of study only: the aligned point files of a point-set study (its specimens have no mesh),
#: the aligned meshes of a mesh study, and the Slicer markups, which hold 3D points.
POINT_STUDY_FILES = ("aligned.tps",)
#: Outputs of a study whose pairs matched only some of their points (overlap below 1): which landmarks were filled in.
PARTIAL_STUDY_FILES = ("landmarks_filled.csv",)
MESH_STUDY_FOLDERS = ("aligned",)
SPATIAL_FOLDERS = ("landmarks",)


def is_point_study(result: CollectionResult) -> bool:
    """Whether the study's specimens came from point files (TPS, CSV, text) rather than meshes."""
    return result.parameters.get("inputs") == INPUT_KINDS[1]


def study_outputs(result: CollectionResult) -> tuple[dict[str, tuple[str, ...]], dict[str, tuple[str, str]]]:
    """The entries of :data:`OUTPUT_FILES` and :data:`OUTPUT_FOLDERS` that ``result``'s study writes."""
    points = is_point_study(result)
    partial = is_partial_study(result.parameters)
    files = {group: tuple(n for n in names if (points or n not in POINT_STUDY_FILES)
                          and (partial or n not in PARTIAL_STUDY_FILES))
             for group, names in OUTPUT_FILES.items()}
    folders = {group: entry for group, entry in OUTPUT_FOLDERS.items()
               if not (points and entry[0] in MESH_STUDY_FOLDERS)
               and not (result.dimension != 3 and entry[0] in SPATIAL_FOLDERS)}
    return files, folders


@dataclass(frozen=True)
class PairRecord:
    """One row of ``pairs.csv``: a pair's certificate and work (the columns are the fields, in order).

    ``a < b``; the alignment takes specimen ``a``'s cloud onto ``b``'s.
    ``relative_gap`` is :func:`morphoalign.registration.result.relative_gap`,
    ``tolerance`` the gap the certificate was asked for, ``depths`` the
    rounds of the search, ``seconds`` the solve time stored when the pair
    finished.  ``other_pose_ratio`` and ``other_pose_degrees`` describe the
    best other distinct pose the search met (its energy over this one's, and
    its angle from this one; empty, NA, where none was listed: see
    :attr:`~morphoalign.registration.result.PairAlignment.alternatives`): a
    ratio near 1 says the pair's answer is one of several near-equal poses.
    """

    a: str
    b: str
    energy: float
    distance: float
    lower_bound: float
    gap: float
    relative_gap: float
    tolerance: float
    certified: bool
    stop_reason: str
    reflection: bool
    evaluations: int
    depths: int
    seconds: float
    method: str
    bound: str
    other_pose_ratio: float | None = None
    other_pose_degrees: float | None = None

    @classmethod
    def of(cls, a: str, b: str, p: PairAlignment) -> "PairRecord":
        other = p.alternatives[0] if p.alternatives else None
        ratio = None if other is None or not p.energy > 0 else float(other.energy / p.energy)
        return cls(a=a, b=b, energy=float(p.energy), distance=float(p.distance), lower_bound=float(p.lower_bound),
                   gap=float(p.gap), relative_gap=float(p.relative_gap), tolerance=float(p.tolerance),
                   certified=bool(p.certified), stop_reason=str(p.stop_reason), reflection=bool(p.is_reflection),
                   evaluations=int(p.evaluations), depths=len(p.evaluations_per_depth), seconds=float(p.seconds),
                   method=str(p.method), bound=str(p.bound), other_pose_ratio=ratio,
                   other_pose_degrees=None if other is None else float(other.angle))


@dataclass(frozen=True)
class SpecimenRecord:
    """One row of the specimens table: a specimen's place in the common frame.

    ``residual_degrees`` is its synchronisation residual (see
    :class:`SyncResult`); ``centroid_size`` the scale of its sample in mesh
    units; ``mesh`` the path of its mesh file.
    """

    specimen: str
    reference: bool
    mirrored: bool
    residual_degrees: float
    outlier: bool
    centroid_size: float
    mesh: str


#: Columns of ``pairs.csv`` and of the specimens table.
PAIR_COLUMNS = tuple(f.name for f in fields(PairRecord))
SPECIMEN_COLUMNS = tuple(f.name for f in fields(SpecimenRecord))


def pair_records(result: CollectionResult) -> list[PairRecord]:
    """One :class:`PairRecord` per stored pair, in sorted ``(a, b)`` order."""
    return [PairRecord.of(a, b, p) for (a, b), p in sorted(result.pairs.items())]


def specimen_records(result: CollectionResult) -> list[SpecimenRecord]:
    """One :class:`SpecimenRecord` per specimen, in the result's order."""
    sync = result.sync
    return [
        SpecimenRecord(specimen=s, reference=s == sync.reference, mirrored=bool(sync.mirrored[s]),
                       residual_degrees=float(sync.residuals[s]), outlier=s in sync.outliers,
                       centroid_size=float(result.scales[s]), mesh=str(result.mesh_paths.get(s, "")))
        for s in result.specimens
    ]


MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)

TRANSFORM_CONVENTION = (
    "x_common = R @ (x - centroid) / scale maps original mesh coordinates x of a specimen into the "
    "common frame of the reference specimen at unit centroid size; R is orthogonal (determinant -1 "
    "means mirrored relative to the reference). aligned/*.ply and the landmark files hold "
    "R @ (x - centroid), the common frame at original size. residual_degrees: median angle by which the "
    "specimen's certified pairwise alignments disagree with these transforms; above "
    "outlier_threshold_degrees the specimen is an outlier. other_poses: the pairs whose near-equal other pose "
    "(pose k of the pair's other poses in pairs.csv's order, from 1) the transforms agree with instead of the "
    "pair's best."
)
#: Added to :data:`TRANSFORM_CONVENTION` in a plane study, whose transforms also carry their matrix.
PLANE_TRANSFORM_CONVENTION = (
    " In this 2D study matrix is the same map as one homogeneous 3x3 matrix: [x_common, 1] = matrix @ [x, 1], "
    "matrix = [[R / scale, -R @ centroid / scale], [0, 0, 1]]; x is in the specimen's units: a TPS file's "
    "coordinates multiplied by its SCALE= where it gives one."
)


def homogeneous_matrix(rotation, centroid, scale: float) -> np.ndarray:
    """The ``(d+1) x (d+1)`` matrix of ``x -> R (x - centroid) / scale`` acting on ``[x, 1]``."""
    r = np.asarray(rotation, dtype=float)
    d = len(r)
    matrix = np.eye(d + 1)
    matrix[:d, :d] = r / float(scale)
    matrix[:d, d] = -(r @ np.asarray(centroid, dtype=float)) / float(scale)
    return matrix


TRANSLATION_CONVENTION = (
    " The pairs matched only some of their points (overlap below 1), so each specimen also has a translation u "
    "in the common frame: x_common = R @ (x - centroid) / scale + translation, and matrix is the same map as "
    "one 4x4 homogeneous matrix acting on the mesh's own coordinates: [x_common, 1] = matrix @ [x, 1], "
    "matrix = [[R / scale, translation - R @ centroid / scale], [0, 0, 0, 1]]; scale is 1 (the specimens keep "
    "their size: a damaged specimen's centroid size is not its size); the aligned meshes and landmark files "
    "hold R @ (x - centroid) + scale * translation."
)


def fmt(value: float) -> str:
    """Shortest exact decimal text of a double (``repr``)."""
    return repr(float(value))


def _bool(value: bool) -> str:
    # The spelling R's read.csv and pandas' read_csv both read as logicals.
    return "TRUE" if value else "FALSE"


def _parse_bool(text: str) -> bool:
    return text.strip().lower() == "true"


def _parse_optional_float(text: str) -> float | None:
    return float(text) if text.strip() else None


def _cell(value) -> str:
    if value is None:
        return ""  # read as NA by R's read.csv and as NaN by pandas
    if isinstance(value, bool):
        return _bool(value)
    if isinstance(value, float):
        return fmt(value)
    return str(value)


def _csv_text(rows: Iterable[Sequence[str]]) -> str:
    buffer = _io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerows(rows)
    return buffer.getvalue()


def write_records_csv(path: str | Path, records: Sequence) -> None:
    """A CSV of dataclass records: a header of the field names, one row per record.

    Floats are written exactly (``repr``), booleans as ``TRUE``/``FALSE`` (read as logicals by R's
    ``read.csv`` and by pandas).
    """
    if not records:
        raise ValueError("records: nothing to write")
    header = [f.name for f in fields(records[0])]
    atomic_write_text(path, _csv_text([header] + [[_cell(v) for v in astuple(r)] for r in records]))


def read_records_csv(path: str | Path, kind: type) -> list:
    """Inverse of :func:`write_records_csv` for the dataclass ``kind`` (values typed by its fields)."""
    columns = {f.name: f.type for f in fields(kind)}
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != tuple(columns):
            raise MorphoalignError(f"{path}: unexpected columns {reader.fieldnames}")
        parse = {"bool": _parse_bool, "int": int, "float": float, "float | None": _parse_optional_float, "str": str}
        return [kind(**{k: parse[columns[k]](r[k]) for k in columns}) for r in reader]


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
    """Long form, one row per unordered pair ``a < b`` (columns :data:`PAIR_COLUMNS`)."""
    write_records_csv(path, pair_records(result))


def read_pairs_csv(path: str | Path) -> list[PairRecord]:
    """Rows of ``pairs.csv`` as :class:`PairRecord` objects."""
    return read_records_csv(path, PairRecord)


# -- transforms -----------------------------------------------------------------


def transforms_document(result: CollectionResult, landmark_frame: str = "common") -> dict:
    """The content of ``transforms.json`` (``landmark_frame`` names the frame of the landmark files)."""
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
            "residual_degrees": float(sync.residuals[i]),
            "outlier": i in sync.outliers,
            "mesh": result.mesh_paths[i],
        }
        if sync.translations is not None:
            specimens[i]["translation"] = sync.translation(i).tolist()
            # one convention for every study: matrix acts on the input's own coordinates [x, 1]
            matrix = homogeneous_matrix(r, result.centroids[i], result.scales[i])
            matrix[:-1, -1] += sync.translation(i)
            specimens[i]["matrix"] = matrix.tolist()
        elif result.dimension == 2:
            specimens[i]["matrix"] = homogeneous_matrix(r, result.centroids[i], result.scales[i]).tolist()
    return {
        "convention": TRANSFORM_CONVENTION + (TRANSLATION_CONVENTION if sync.translations is not None else
                                              PLANE_TRANSFORM_CONVENTION if result.dimension == 2 else ""),
        "reference": sync.reference,
        "sync": sync.method,
        "outlier_threshold_degrees": float(sync.threshold),
        "landmark_frame": landmark_frame_description(result, landmark_frame),
        "warnings": list(sync.warnings),
        "other_poses": [{"pair": [a, b], "pose": k} for (a, b), k in sync.other_poses.items()],
        "specimens": specimens,
    }


def write_transforms_json(path: str | Path, result: CollectionResult, landmark_frame: str = "common") -> None:
    atomic_write_text(path, json.dumps(transforms_document(result, landmark_frame), indent=2) + "\n")


def read_transforms_json(path: str | Path) -> dict:
    """``transforms.json`` with ``rotation``, ``centroid`` (and ``translation``, ``matrix`` when present) as
    arrays."""
    with open(path, encoding="utf-8") as fh:
        doc = json.load(fh)
    for entry in doc["specimens"].values():
        d = len(entry["centroid"])
        entry["rotation"] = np.asarray(entry["rotation"], dtype=float).reshape(d, d)
        entry["centroid"] = np.asarray(entry["centroid"], dtype=float).reshape(d)
        if "translation" in entry:
            entry["translation"] = np.asarray(entry["translation"], dtype=float).reshape(d)
        if "matrix" in entry:
            entry["matrix"] = np.asarray(entry["matrix"], dtype=float).reshape(d + 1, d + 1)
    return doc


# -- aligned meshes -------------------------------------------------------------


def write_aligned_meshes(folder: str | Path, result: CollectionResult) -> None:
    """``folder/ID.ply``: each mesh as ``R (x - centroid)`` (``+ scale u`` with translations; common frame,
    original size).

    A mirrored specimen's triangles are wound the other way, so its normals
    point outwards after the reflection.

    Raises
    ------
    MorphoalignError
        When a mesh is gone or its content changed since it was sampled.
    """
    folder = Path(folder)
    hashes = result.parameters.get("sha256", {})
    for i in result.specimens:
        path = Path(result.mesh_paths[i])
        if not path.exists():
            raise MorphoalignError(
                f"{path}: mesh of specimen {i} not found, so {folder}/{i}.ply cannot be written; align the collection "
                "again with the folder that holds its meshes (nothing is recomputed), and the store learns where they are")
        specimen = load_mesh(path)
        if i in hashes and specimen.sha256 != hashes[i]:
            raise MorphoalignError(f"{path}: mesh of specimen {i} changed since alignment; re-run align")
        vertices = result.common_frame(i, specimen.vertices, original_size=True)
        target = folder / f"{i}.ply"
        write_ply(target, vertices, result.common_frame_faces(i, specimen.faces))


def given_points(result: CollectionResult, specimen: str, files: dict | None = None) -> np.ndarray:
    """A point-set specimen's points as its file holds them now, shape (m, d), checked against the store.

    ``files`` caches the specimens of each file read (a TPS file holds many).

    Raises
    ------
    MorphoalignError
        When the point file is gone, or the specimen is no longer in it or its points changed since it was sampled.
    """
    files = {} if files is None else files
    source = Path(result.mesh_paths[specimen])
    if not source.exists():
        raise MorphoalignError(f"{source}: point file of specimen {specimen} not found; align the collection again "
                               "with the folder that holds its files (nothing is recomputed)")
    if source not in files:
        files[source] = {s.id: s for s in read_point_file(source)}
    found = files[source].get(specimen)
    expected = result.parameters.get("sha256", {}).get(specimen)
    if found is None or (expected is not None and points_digest(found.points) != expected):
        raise MorphoalignError(f"{source}: points of specimen {specimen} changed since alignment; re-run align")
    return found.points


def write_aligned_points(path: str | Path, result: CollectionResult, comment: str = "") -> None:
    """``aligned.tps``: every point of each specimen's point file as ``R (x - centroid)``, one block per specimen.

    The point-set counterpart of :func:`write_aligned_meshes`: the given
    points (all of them, not only the sample), in the common frame at the
    specimen's original size, ``ID=`` the specimen.

    Raises
    ------
    MorphoalignError
        When a point file is gone or a specimen's points changed since it was sampled.
    """
    files: dict = {}
    aligned = {i: result.common_frame(i, given_points(result, i, files), original_size=True) for i in result.specimens}
    write_tps(path, list(result.specimens), aligned, comment)


# -- landmarks ------------------------------------------------------------------


def landmark_frame_description(result: CollectionResult, frame: str) -> str:
    """One line saying which frame the landmark files of ``frame`` are in (written into the files that can
    carry it); it avoids the words TPS readers take as fields."""
    if is_point_study(result):
        if frame == "common":
            return (f"pseudo-landmarks in the common frame of reference specimen {result.sync.reference} at each "
                    "specimen's original size (the point files' units, centred), as in aligned.tps")
        return "pseudo-landmarks in the original coordinates of each point file"
    if frame == "common":
        return (f"pseudo-landmarks in the common frame of reference specimen {result.sync.reference} at each "
                "specimen's original size (mesh units, centred); they lie on the aligned meshes")
    return "pseudo-landmarks in the original coordinates of each mesh file (mesh units); they lie on the input mesh"


def landmark_coordinates(result: CollectionResult, frame: str = "common") -> dict[str, np.ndarray]:
    """Pseudo-landmarks of every specimen in one shared order, shape (k, d) each, in mesh units.

    Parameters
    ----------
    result : CollectionResult
    frame : {"common", "original"}
        ``"common"``: ``R (x - centroid)`` (``+ scale u`` with
        translations), the reference's frame at the specimen's original size
        (they lie on ``aligned/ID.ply``);
        ``"original"``: the sampled points ``x`` themselves, in the mesh
        file's coordinates (they lie on the input mesh).
    """
    if frame not in LANDMARK_FRAMES:
        raise ParameterError("landmark_frame", f"must be one of {', '.join(LANDMARK_FRAMES)}, not {frame!r}")
    common = {i: np.asarray(result.landmarks[i]) * result.scales[i] for i in result.specimens}
    if frame == "common":
        return common
    # x = R^T y + centroid for y = R (x - centroid), R orthogonal; in rows: y @ R.
    if result.sync.translations is not None:
        # y = R (x - centroid) + scale u
        common = {i: common[i] - result.scales[i] * result.sync.translation(i) for i in result.specimens}
    return {i: common[i] @ np.asarray(result.sync.transforms[i]) + result.centroids[i] for i in result.specimens}


def write_morphologika(path: str | Path, ids: Sequence[str], landmarks: dict[str, np.ndarray]) -> None:
    """Morphologika text (as auto3dgm writes it): header blocks, then one block per specimen."""
    k, d = np.shape(landmarks[ids[0]])
    lines = ["[individuals]", str(len(ids)), "[landmarks]", str(k), "[dimensions]", str(d), "[names]"]
    lines += list(ids)
    lines += ["", "[rawpoints]"]
    for i in ids:
        lines += ["", f"'{i}", ""]
        lines += [" ".join(fmt(v) for v in row) for row in landmarks[i]]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_morphologika(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(names, landmarks)`` with ``landmarks`` of shape (N, k, d); header keys case-insensitive."""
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


def write_tps(path: str | Path, ids: Sequence[str], landmarks: dict[str, np.ndarray], comment: str = "") -> None:
    """TPS (Rohlf): ``LM3=k``, ``k`` lines ``x y z``, ``ID=name``, ``SCALE=1`` and ``COMMENT=`` per specimen
    (``LM=k`` and lines ``x y`` for 2D points).

    ``SCALE=1``: the coordinates are already in the mesh's units, so readers
    (geomorph's ``readland.tps``) apply no scale factor and do not warn that
    one is missing. The comment line, which such readers skip, says which
    frame the points are in.
    """
    lines: list[str] = []
    for i in ids:
        lines.append(f"{'LM' if np.shape(landmarks[i])[1] == 2 else 'LM3'}={len(landmarks[i])}")
        lines += [" ".join(fmt(v) for v in row) for row in landmarks[i]]
        lines.append(f"ID={i}")
        lines.append("SCALE=1")
        if comment:
            lines.append(f"COMMENT={comment}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_tps(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(ids, landmarks)`` of a TPS file of equal-size blocks, ``landmarks`` shape (N, k, d), each block times its
    ``SCALE=`` (:func:`morphoalign.io.pointfiles.read_tps`)."""
    specimens = read_tps_specimens(path)
    return [s.id for s in specimens], np.array([s.points for s in specimens], dtype=float)


def markups_document(specimen: str, points: np.ndarray, description: str = "") -> dict:
    """A 3D Slicer point-list markups document (``.mrk.json``) for one specimen.

    The coordinate system is declared LPS, Slicer's default for models, so
    the points overlay the mesh they were taken from loaded with default
    settings (``aligned/ID.ply`` for the common frame, the input mesh for the
    original one). ``coordinateUnits`` is ``mm``, Slicer's unit for
    models: coordinates are the mesh file's own numbers. Points are left
    unlocked, so they can be moved or deleted in Slicer; ``description``
    (the frame) is the list's description.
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
            "locked": False,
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
                "name": f"{specimen} pseudo-landmarks",
                "description": description,
                "coordinateSystem": "LPS",
                "coordinateUnits": "mm",
                "locked": False,
                "fixedNumberOfControlPoints": True,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(control_points),
                "controlPoints": control_points,
                "measurements": [],
            }
        ],
    }


def write_markups(folder: str | Path, ids: Sequence[str], landmarks: dict[str, np.ndarray], description: str = "") -> None:
    folder = Path(folder)
    suffix = OUTPUT_FOLDERS["landmarks"][1]
    for i in ids:
        document = markups_document(i, landmarks[i], description)
        atomic_write_text(folder / f"{i}{suffix}", json.dumps(document, indent=2) + "\n")


def read_markups(path: str | Path) -> tuple[str, list[str], np.ndarray]:
    """``(coordinate_system, labels, positions (k, 3))`` of a point-list ``.mrk.json``."""
    with open(path, encoding="utf-8") as fh:
        doc = json.load(fh)
    markup = doc["markups"][0]
    labels = [cp["label"] for cp in markup["controlPoints"]]
    positions = np.array([cp["position"] for cp in markup["controlPoints"]], dtype=float).reshape(-1, 3)
    return markup["coordinateSystem"], labels, positions


def write_landmarks_csv(path: str | Path, ids: Sequence[str], landmarks: dict[str, np.ndarray],
                        missing: dict[str, np.ndarray] | None = None) -> None:
    """Wide CSV: ``id,x1,y1,z1,...,xk,yk,zk``, one row per specimen (``id,x1,y1,...,xk,yk`` in 2D).

    A landmark flagged in ``missing[id]`` is written ``NA`` (all its
    coordinates), as geomorph's ``estimate.missing`` expects.
    """
    k, d = np.shape(landmarks[ids[0]])
    header = ["id"] + [f"{axis}{n}" for n in range(1, k + 1) for axis in "xyz"[:d]]
    rows = [header]
    for i in ids:
        absent = np.repeat(np.asarray(missing[i], dtype=bool), d) if missing and i in missing else np.zeros(k * d, bool)
        rows.append([i] + ["NA" if a else fmt(v) for v, a in zip(np.asarray(landmarks[i]).ravel(), absent)])
    atomic_write_text(path, _csv_text(rows))


def write_filled_csv(path: str | Path, ids: Sequence[str], filled: dict[str, np.ndarray]) -> None:
    """Wide CSV ``id,l1,...,lk`` of ``TRUE``/``FALSE``: which landmarks of each specimen are missing.

    A landmark is missing when a pair on the tree path from the reference
    left it unmatched where the specimen has no surface (overlap below 1,
    :func:`morphoalign.collection.landmarks.tree_correspondences`): it is
    ``NA`` in ``landmarks.csv``, and in the TPS and morphologika files (which
    have no missing value) a nearest-point placeholder to leave out or
    estimate (geomorph's ``estimate.missing``).
    """
    k = len(filled[ids[0]])
    rows = [["id"] + [f"l{n}" for n in range(1, k + 1)]]
    rows += [[i] + [_bool(bool(v)) for v in filled[i]] for i in ids]
    atomic_write_text(path, _csv_text(rows))


def read_landmarks_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(ids, landmarks)``, ``landmarks`` shape (N, k, d), ``d`` from the header (3 when it names ``z1``)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    ids = [r[0] for r in rows[1:]]
    values = np.array([[np.nan if v == "NA" else float(v) for v in r[1:]] for r in rows[1:]], dtype=float)
    return ids, values.reshape(len(ids), -1, 3 if "z1" in rows[0] else 2)


# -- everything -----------------------------------------------------------------


def _remove_partial_files(out: Path) -> None:
    """Delete temporary files left by a run killed while writing an export.

    Atomic writes go through ``.NAME.<random>`` beside ``NAME``; only such
    names of this module's own outputs are removed.
    """
    for names in OUTPUT_FILES.values():
        for name in names:
            for leftover in out.glob(f".{name}.*"):
                leftover.unlink(missing_ok=True)
    for folder, suffix in OUTPUT_FOLDERS.values():
        if (out / folder).is_dir():
            for leftover in (out / folder).glob(f".*{suffix}.*"):
                leftover.unlink(missing_ok=True)


def write_exports(out: str | Path, result: CollectionResult, formats: Iterable[str] = FORMATS, *,
                  landmark_frame: str = "common") -> list[Path]:
    """Write the requested export groups into ``out``; returns the paths written.

    Groups: ``csv`` (distances.csv, energies.csv, distances.npy,
    specimens.txt, pairs.csv), ``transforms`` (transforms.json), ``aligned``
    (aligned/ID.ply; aligned.tps for a study of point files), ``landmarks``
    (landmarks.morphologika.txt, landmarks.tps, landmarks.csv,
    landmarks_filled.csv with overlap below 1, landmarks/ID.mrk.json for 3D studies, in ``landmark_frame``, see
    :func:`landmark_coordinates`); :func:`study_outputs` says which files a
    study writes.
    """
    out = Path(out)
    formats = set(formats)
    unknown = formats - set(FORMATS)
    if unknown:
        raise ParameterError("formats", f"unknown {', '.join(sorted(unknown))} (choose from {', '.join(FORMATS)})")
    ids = list(result.specimens)
    if landmark_frame not in LANDMARK_FRAMES:
        raise ParameterError("landmark_frame", f"must be one of {', '.join(LANDMARK_FRAMES)}, not {landmark_frame!r}")
    _remove_partial_files(out)
    files, folders = study_outputs(result)
    if "csv" in formats:
        distances, energies, matrix, order, pairs = (out / n for n in OUTPUT_FILES["csv"])
        write_matrix_csv(distances, ids, result.distances)
        write_matrix_csv(energies, ids, result.energies)
        write_npy(matrix, result.distances)
        atomic_write_text(order, "".join(f"{i}\n" for i in ids))
        write_pairs_csv(pairs, result)
    if "transforms" in formats:
        (transforms,) = (out / n for n in OUTPUT_FILES["transforms"])
        write_transforms_json(transforms, result, landmark_frame)
    if "landmarks" in formats:
        coords = landmark_coordinates(result, landmark_frame)
        description = landmark_frame_description(result, landmark_frame)
        morphologika, tps, wide, filled = (out / n for n in OUTPUT_FILES["landmarks"])
        write_morphologika(morphologika, ids, coords)
        write_tps(tps, ids, coords, description)
        write_landmarks_csv(wide, ids, coords, result.filled_landmarks)
        if filled.name in files["landmarks"]:
            write_filled_csv(filled, ids, result.filled_landmarks)
        if "landmarks" in folders:
            write_markups(out / folders["landmarks"][0], ids, coords, description)
    if "aligned" in formats:
        if is_point_study(result):
            (aligned,) = (out / n for n in files["aligned"])
            write_aligned_points(aligned, result, landmark_frame_description(result, "common"))
        else:
            write_aligned_meshes(out / folders["aligned"][0], result)
    return output_paths(out, ids, [g for g in FORMATS if g in formats], layout=(files, folders))


def remove_specimen_files(out: str | Path, ids: Iterable[str]) -> None:
    """Delete the per-specimen exports (aligned mesh, markups) of specimens removed from a study."""
    for folder, suffix in OUTPUT_FOLDERS.values():
        for i in ids:
            (Path(out) / folder / f"{i}{suffix}").unlink(missing_ok=True)


def output_paths(out: str | Path, ids: Sequence[str], formats: Iterable[str] = FORMATS, *,
                 layout: tuple[dict, dict] | None = None) -> list[Path]:
    """Every path the export groups ``formats`` write in ``out`` for specimens ``ids``, for the files and folders
    ``layout`` (:func:`study_outputs`; default: those of a mesh study)."""
    out = Path(out)
    files, folders = layout or ({g: tuple(n for n in names if n not in POINT_STUDY_FILES + PARTIAL_STUDY_FILES)
                                 for g, names in OUTPUT_FILES.items()}, OUTPUT_FOLDERS)
    paths: list[Path] = []
    for group in formats:
        paths += [out / name for name in files[group]]
        if group in folders:
            folder, suffix = folders[group]
            paths += [out / folder / f"{i}{suffix}" for i in ids]
    return paths
