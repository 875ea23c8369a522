"""Mesh ingestion: load specimen surface meshes and refuse bad ones with a reason.

Formats: PLY (ASCII and binary), OFF, OBJ and STL, read with trimesh without
any processing (vertex order and unreferenced vertices are kept, so indices in
the file mean the same thing in memory). A specimen's ID is its file stem.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from morphoalign.errors import MeshError, MorphoalignError

#: File extensions recognised as meshes (lower case, with the dot).
MESH_EXTENSIONS = (".ply", ".off", ".obj", ".stl")


@dataclass
class Specimen:
    """One specimen's surface mesh, as read from disk.

    Attributes
    ----------
    id : str
        The file stem, e.g. ``"001"`` for ``001.off``.
    path : Path
    vertices : ndarray, shape (V, 3), float64
        Vertex coordinates in the file's units.
    faces : ndarray, shape (F, 3), int64
        Triangle vertex indices (may be empty when faces were not required).
    sha256 : str
        Hex digest of the file's bytes, to detect changed inputs.
    """

    id: str
    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    sha256: str

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])


@dataclass
class LoadReport:
    """The outcome of loading a folder: usable specimens and refused files.

    Attributes
    ----------
    specimens : list of Specimen
        Sorted by ID.
    problems : list of MeshError
        One per refused file, each naming the file and the reason.
    """

    specimens: list[Specimen]
    problems: list[MeshError] = field(default_factory=list)

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self.specimens]


def _file_digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read_trimesh(path: Path, data: bytes):
    import trimesh

    file_type = path.suffix.lower().lstrip(".")
    if file_type == "off":
        # The reader accepts a file that ends early (fewer vertices or faces than its header declares).
        _check_off_counts(path, data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            loaded = trimesh.load(
                trimesh.util.wrap_as_stream(data), file_type=file_type, process=False, force="mesh"
            )
        except Exception as exc:  # trimesh raises many types on corrupt input
            raise MeshError(path, f"unreadable or corrupt {file_type.upper()} file ({_plain_reason(exc)})") from None
    return loaded


def _plain_reason(exc: Exception) -> str:
    """The first line of a reader's error, or its type where that line is the array library's own words
    (shapes and dtypes mean nothing to the user)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if not text or any(word in text for word in ("array", "shape", "dtype", "index", "sequence")):
        return "its contents do not follow the format"
    return text


def _check_off_counts(path: Path, data: bytes) -> None:
    """Name what is wrong with an ASCII OFF file that the reader refused: a header without counts, fewer vertex
    or face lines than the header declares (a truncated file), or a line that is not numbers."""
    lines = [line.split("#", 1)[0].strip() for line in data.decode("latin-1").splitlines()]
    lines = [(number, line) for number, line in enumerate(lines, start=1) if line]
    if not lines or not lines[0][1].upper().startswith("OFF") or "BINARY" in lines[0][1].upper():
        return
    head = lines[0][1][3:].split()
    rest = lines[1:]
    if not head:
        if not rest:
            raise MeshError(path, "corrupt OFF file (no vertex and face counts after 'OFF')")
        head, rest = rest[0][1].split(), rest[1:]
    try:
        vertices, faces = int(head[0]), int(head[1])
    except (IndexError, ValueError):
        raise MeshError(path, "corrupt OFF file (the header's vertex and face counts are not whole numbers)") from None
    for number, line in rest[:vertices + faces]:
        try:
            [float(v) for v in line.split()]
        except ValueError:
            raise MeshError(path, f"corrupt OFF file (line {number} is not numbers: {line[:40]!r})") from None
    if len(rest) < vertices:
        raise MeshError(path, f"truncated OFF file (the header declares {vertices} vertices, the file holds "
                              f"{len(rest)} vertex lines)")
    if len(rest) < vertices + faces:
        raise MeshError(path, f"truncated OFF file (the header declares {faces} faces, the file holds "
                              f"{len(rest) - vertices})")
    short = next(((n, line) for n, line in rest[:vertices] if len(line.split()) < 3), None)
    if short is not None:
        raise MeshError(path, f"corrupt OFF file (line {short[0]}: a vertex needs 3 coordinates, not {short[1][:40]!r})")


def _check_binary_stl_length(path: Path, data: bytes) -> None:
    # A binary STL is an 80-byte header, a triangle count and 50 bytes per
    # triangle; a truncated file otherwise reads as an empty mesh.
    if data.lstrip()[:5].lower() == b"solid" and b"facet" in data[:4096]:
        return
    if len(data) < 84:
        raise MeshError(path, f"corrupt binary STL (only {len(data)} bytes, shorter than its 84-byte header)")
    count = int.from_bytes(data[80:84], "little")
    if len(data) < 84 + 50 * count:
        raise MeshError(path, f"corrupt binary STL (truncated: {count} triangles declared, "
                              f"{(len(data) - 84) // 50} present)")


def load_mesh(path, *, require_faces: bool = True, min_vertices: int = 0) -> Specimen:
    """Read one mesh file and check that it can be used.

    Parameters
    ----------
    path : str or Path
        A ``.ply``, ``.off``, ``.obj`` or ``.stl`` file.
    require_faces : bool
        Refuse files without triangles (surface sampling needs faces).
    min_vertices : int
        Refuse meshes with fewer vertices than this (usually the sample size).

    Returns
    -------
    Specimen

    Raises
    ------
    MeshError
        The message names the file and one reason: missing, unsupported format,
        unreadable or corrupt, empty, no faces, non-finite coordinates, zero
        extent, or fewer vertices than requested.
    """
    path = Path(path)
    if not path.exists():
        raise MeshError(path, "no such file")
    if path.is_dir():
        raise MeshError(path, "is a folder, not a mesh file")
    if path.suffix.lower() not in MESH_EXTENSIONS:
        raise MeshError(
            path, f"unsupported format '{path.suffix}' (expected one of {', '.join(MESH_EXTENSIONS)})"
        )
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MeshError(path, f"cannot be read ({exc.strerror or exc})") from None
    if not data.strip():
        raise MeshError(path, "empty file")
    if path.suffix.lower() == ".stl":
        _check_binary_stl_length(path, data)
    mesh = _read_trimesh(path, data)
    vertices = np.asarray(getattr(mesh, "vertices", np.empty((0, 3))), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(mesh, "faces", np.empty((0, 3))), dtype=np.int64).reshape(-1, 3)
    if vertices.shape[0] == 0:
        raise MeshError(path, "empty mesh (no vertices)")
    if require_faces and faces.shape[0] == 0:
        raise MeshError(path, "no faces (a surface mesh with triangles is needed)")
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
        raise MeshError(path, "corrupt: face indices outside the vertex list")
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(vertices), axis=1)))
        raise MeshError(path, f"non-finite coordinates ({bad} vertices are NaN or infinite)")
    if float(np.max(np.ptp(vertices, axis=0))) == 0.0:
        raise MeshError(path, "zero extent (all vertices coincide)")
    if vertices.shape[0] < min_vertices:
        raise MeshError(
            path, f"only {vertices.shape[0]} vertices, fewer than the requested sample size {min_vertices}"
        )
    return Specimen(id=path.stem, path=path, vertices=vertices, faces=faces, sha256=_file_digest(data))


def find_mesh_files(folder, *, recursive: bool = False) -> list[Path]:
    """Mesh files in ``folder`` (sorted; hidden files skipped)."""
    folder = Path(folder)
    pattern = "**/*" if recursive else "*"
    files = [
        p
        for p in folder.glob(pattern)
        if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS and not p.name.startswith(".")
    ]
    return sorted(files)


def load_specimens(
    path,
    *,
    recursive: bool = False,
    strict: bool = False,
    require_faces: bool = True,
    min_vertices: int = 0,
) -> LoadReport:
    """Load a single mesh file or every mesh in a folder.

    A folder run skips bad files (each is returned in ``problems`` and warned
    about) and fails only when fewer than two specimens remain; ``strict``
    makes any bad file fatal. Two files with the same stem are always an error
    naming both.

    Parameters
    ----------
    path : str or Path
        A mesh file or a folder of mesh files.
    recursive : bool
        Also look in sub-folders.
    strict : bool
        Raise on the first bad file instead of skipping it.
    require_faces, min_vertices
        As in :func:`load_mesh`.

    Returns
    -------
    LoadReport

    Raises
    ------
    MorphoalignError
        Missing path, empty folder, duplicate IDs, fewer than two usable
        specimens, or (``strict``) any bad file.
    """
    path = Path(path)
    if not path.exists():
        raise MorphoalignError(f"{path}: no such file or folder")
    if path.is_file():
        return LoadReport([load_mesh(path, require_faces=require_faces, min_vertices=min_vertices)])
    files = find_mesh_files(path, recursive=recursive)
    if not files:
        raise MorphoalignError(
            f"{path}: no mesh files found (looked for {', '.join(MESH_EXTENSIONS)}"
            + ("" if recursive else "; sub-folders are read only when reading recursively")
            + ")"
        )
    by_stem: dict[str, Path] = {}
    for f in files:
        if f.stem in by_stem:
            raise MorphoalignError(
                f"two files give the specimen ID '{f.stem}': {by_stem[f.stem]} and {f}; rename one"
            )
        by_stem[f.stem] = f
    specimens: list[Specimen] = []
    problems: list[MeshError] = []
    for f in files:
        try:
            specimens.append(load_mesh(f, require_faces=require_faces, min_vertices=min_vertices))
        except MeshError as exc:
            if strict:
                raise
            problems.append(exc)
            warnings.warn(f"skipping {exc}", stacklevel=2)
    if len(specimens) < 2:
        found = f"found {len(specimens)} usable specimen" + ("" if len(specimens) == 1 else "s")
        if specimens:
            found += f" ({specimens[0].path.name})"
        why = (f"; skipped {len(problems)}: " + "; ".join(str(p) for p in problems)) if problems else ""
        raise MorphoalignError(f"{path}: {found} of {len(files)} mesh file(s), fewer than two usable specimens{why}")
    specimens.sort(key=lambda s: s.id)
    return LoadReport(specimens, problems)


def write_ply(path, vertices, faces=None) -> None:
    """Write a binary little-endian PLY file atomically.

    Parameters
    ----------
    path : str or Path
    vertices : array_like, shape (V, 3)
    faces : array_like of int, shape (F, 3), optional
    """
    path = Path(path)
    vertices = np.ascontiguousarray(vertices, dtype="<f8").reshape(-1, 3)
    faces = np.empty((0, 3), dtype=np.int64) if faces is None else np.asarray(faces).reshape(-1, 3)
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(vertices)}",
        "property double x",
        "property double y",
        "property double z",
    ]
    if len(faces):
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    body = vertices.tobytes()
    if len(faces):
        face_dtype = np.dtype([("n", "u1"), ("idx", "<i4", (3,))])
        packed = np.empty(len(faces), dtype=face_dtype)
        packed["n"] = 3
        packed["idx"] = faces
        body += packed.tobytes()
    payload = ("\n".join(header) + "\n").encode("ascii") + body
    atomic_write_bytes(path, payload)


def atomic_write_bytes(path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` via a temporary file and ``os.replace``.

    A reader never sees a half-written file, and a run killed mid-write leaves
    the previous version (or nothing) in place.

    Raises
    ------
    MorphoalignError
        The file cannot be written (read-only or missing folder, a file where
        a folder is needed, full disk); the message names ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        # mkdir(exist_ok=True) only fails these ways when a file is in the way.
        raise MorphoalignError(f"{path}: cannot write ({_file_in_the_way(path)} is a file, not a folder)") from None
    except OSError as exc:
        raise MorphoalignError(f"{path}: cannot write ({exc.strerror or exc})") from None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError as exc:
        raise MorphoalignError(f"{path}: cannot write ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
        # mkstemp creates owner-only files; give the result ordinary permissions
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise MorphoalignError(f"{path}: cannot write ({exc.strerror or exc})") from None
        raise


def _file_in_the_way(path: Path) -> Path:
    """The file that blocks creating ``path``'s folder: its nearest existing ancestor, or ``path.parent``."""
    for parent in path.parents:
        if parent.exists():
            return parent if not parent.is_dir() else path.parent
    return path.parent


def atomic_write_text(path, text: str) -> None:
    """Text (UTF-8) version of :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode("utf-8"))


def write_clouds_npz(path, ids, points, centroids, scales, *, metadata: dict | None = None) -> None:
    """Write sampled clouds to one ``.npz`` file.

    Parameters
    ----------
    path : str or Path
    ids : sequence of str, length N
    points : ndarray, shape (N, k, 3)
        Normalised clouds.
    centroids : ndarray, shape (N, 3)
    scales : ndarray, shape (N,)
    metadata : dict, optional
        Stored as a JSON string under ``metadata``.

    The arrays are stored under the keys ``ids``, ``points``, ``centroids``
    and ``scales``; ``raw = points * scales[:, None, None] + centroids[:, None]``.
    """
    import io as _io
    import json

    buffer = _io.BytesIO()
    np.savez(
        buffer,
        ids=np.asarray(list(ids), dtype=str),
        points=np.asarray(points, dtype=np.float64),
        centroids=np.asarray(centroids, dtype=np.float64),
        scales=np.asarray(scales, dtype=np.float64),
        metadata=np.asarray(json.dumps(metadata or {}, sort_keys=True)),
    )
    atomic_write_bytes(path, buffer.getvalue())


def write_clouds_csv(path, ids, points, centroids, scales) -> None:
    """Write sampled clouds as long-form CSV.

    Columns: ``specimen, point, x, y, z, centroid_x, centroid_y, centroid_z,
    scale`` (without ``z`` and ``centroid_z`` for 2D clouds); one row per
    point, coordinates normalised, floats written as Python's shortest
    round-trip repr so that they read back exactly.
    """
    axes = "xyz"[: np.asarray(points[0]).shape[1]] if len(points) else "xyz"
    lines = [",".join(["specimen", "point", *axes, *(f"centroid_{a}" for a in axes), "scale"])]
    for sid, cloud, c, s in zip(ids, points, centroids, scales):
        tail = ",".join([*(repr(float(v)) for v in c), repr(float(s))])
        for i, row in enumerate(np.asarray(cloud, dtype=np.float64)):
            lines.append(f"{_csv_field(sid)},{i},{','.join(repr(float(v)) for v in row)},{tail}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def _csv_field(text: str) -> str:
    text = str(text)
    if any(ch in text for ch in ',"\n'):
        return '"' + text.replace('"', '""') + '"'
    return text
