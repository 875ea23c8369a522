"""Point-set specimens: landmark and outline files in 2D or 3D, read and refused with a reason.

Formats (by extension, lower case):

``.tps``
    Rohlf's TPS format as geomorph's ``readland.tps`` / ``writeland.tps`` and
    tpsDig use it: each specimen starts with ``LM=n`` (2D) or ``LM3=n`` (3D)
    followed by ``n`` coordinate rows; ``ID=``, ``IMAGE=`` and ``SCALE=``
    lines after the rows describe it; one file may hold many specimens.
    ``CURVES=c`` (or ``OUTLINES=c``) announces ``c`` blocks ``POINTS=m`` of
    ``m`` rows each: ignored by default (as geomorph does), appended after the
    landmarks with ``curves="append"`` (geomorph's ``readcurves=TRUE``).
    ``COMMENT=``, ``VARIABLES=``, ``RADII=`` and other keyword lines are ignored.
    ``SCALE=s`` multiplies the specimen's coordinates by ``s`` (pixels to
    units); the specimen records it and the load report says so.
``.csv``
    One point per row, ``x, y`` or ``x, y, z``, comma (or semicolon)
    separated, an optional header row (any non-numeric first row).
``.txt``
    One point per row, whitespace separated, ``#`` comments; optionally a
    first row holding only the point count, as Go-ICP writes its point lists.

A specimen's ID is, for TPS, its ``ID=`` value, else its ``IMAGE=`` stem,
else the file stem (``stem_k``, counting from 1, when the file holds several
specimens); for CSV and text it is the file stem.  Every refusal is a
:class:`~morphoalign.errors.PointFileError` naming the file (and the line)
and one reason.
"""

from __future__ import annotations

import csv
import hashlib
import warnings
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np

from morphoalign.errors import AdvisedError, MorphoalignError, PointFileError
from morphoalign.io.meshes import atomic_write_text

#: File extensions recognised as point-set specimens (lower case, with the dot).
POINT_EXTENSIONS = (".tps", ".csv", ".txt")
#: What to do with TPS ``CURVES=`` / ``OUTLINES=`` points.
CURVE_MODES = ("ignore", "append")
#: TPS keywords that describe a specimen but carry nothing this package uses.
_TPS_IGNORED_KEYS = ("COMMENT", "VARIABLES", "RADII", "RADIIXY", "CHAIN", "CHAINS")


@dataclass
class PointSpecimen:
    """One specimen's points, as read from a file.

    Attributes
    ----------
    id : str
    path : Path
        The file it came from (several specimens may share one TPS file).
    points : ndarray, shape (n, d), float64
        Coordinates, ``d`` = 2 or 3, already multiplied by ``scale`` when given.
    sha256 : str
        Hex digest of the shape and the little-endian float64 bytes of
        ``points``: it changes when the specimen's coordinates change, not
        when another specimen of the same file does.
    scale : float or None
        The TPS ``SCALE=`` factor applied to the file's coordinates.
    image : str or None
        The TPS ``IMAGE=`` value.
    index : int
        Position of the specimen in its file (0 for single-specimen files).
    """

    id: str
    path: Path
    points: np.ndarray
    sha256: str
    scale: float | None = None
    image: str | None = None
    index: int = 0

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def dimension(self) -> int:
        return int(self.points.shape[1])


@dataclass
class PointLoadReport:
    """The outcome of loading point-set files: usable specimens, refused files and notes.

    Attributes
    ----------
    specimens : list of PointSpecimen
        Sorted by ID.
    problems : list of PointFileError
        One per refused file, each naming the file and the reason.
    notes : list of str
        What was done to the data on the way in (``SCALE=`` applied, curves
        ignored), one line each, naming the file.
    """

    specimens: list[PointSpecimen]
    problems: list[PointFileError] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self.specimens]

    @property
    def dimension(self) -> int | None:
        """2 or 3 (all specimens share it), None when there are none."""
        return self.specimens[0].dimension if self.specimens else None


def points_digest(points: np.ndarray) -> str:
    """SHA-256 of ``points``' shape and little-endian float64 bytes (see :class:`PointSpecimen`)."""
    points = np.ascontiguousarray(points, dtype="<f8")
    return hashlib.sha256(f"{points.shape}".encode("ascii") + points.tobytes()).hexdigest()


def _number(token: str, path: Path, line_no: int) -> float:
    """``float(token)``, or a one-line refusal naming the line (NA, words, NaN, infinity)."""
    if token.upper() == "NA":
        raise PointFileError(path, f"line {line_no}: missing value 'NA' (estimate or remove missing landmarks first)")
    try:
        value = float(token)
    except ValueError:
        raise PointFileError(path, f"line {line_no}: non-numeric value {token!r}") from None
    if not np.isfinite(value):
        raise PointFileError(path, f"line {line_no}: non-finite value {token!r}")
    return value


def _count(value: str, key: str, path: Path, line_no: int) -> int:
    try:
        count = int(value)
    except ValueError:
        raise PointFileError(path, f"line {line_no}: {key}={value!r} is not a whole number") from None
    if count < 0:
        raise PointFileError(path, f"line {line_no}: {key}={count} is negative")
    return count


def _check_points(path: Path, points: np.ndarray, where: str = "") -> None:
    """Refuse an empty set or one whose points all coincide."""
    if len(points) == 0:
        raise PointFileError(path, f"{where}no points")
    if len(points) > 1 and float(np.max(np.ptp(points, axis=0))) == 0.0:
        raise PointFileError(path, f"{where}zero extent (all {len(points)} points coincide)")


def _check_id(path: Path, spec_id: str, line_no: int) -> str:
    if "/" in spec_id or "\\" in spec_id or any(ord(ch) < 32 for ch in spec_id):
        raise PointFileError(path, f"line {line_no}: ID {spec_id!r} contains a path separator or control character")
    return spec_id


def _image_stem(image: str) -> str:
    """``IMAGE=`` value without folders and extension (either kind of separator)."""
    name = PureWindowsPath(image).name if "\\" in image else PurePosixPath(image).name
    return Path(name).stem or name


@dataclass
class _TpsRecord:
    """A TPS specimen being read: its ``LM=`` line, rows, and the keyword values after them."""

    line_no: int
    dimension: int
    landmarks: list[list[float]] = field(default_factory=list)
    curve_points: list[list[float]] = field(default_factory=list)
    curves_declared: int = 0
    curves_line: int = 0
    curves_found: int = 0
    spec_id: str | None = None
    image: str | None = None
    scale: float | None = None


def _tps_records(path: Path, text: str) -> list[_TpsRecord]:
    """Parse TPS text into records; every count and value is checked here."""
    records: list[_TpsRecord] = []
    record: _TpsRecord | None = None
    # The open block of rows: its keyword ("LM", "LM3" or "POINTS"), line, declared and found rows.
    block, block_line, declared, found = "", 0, 0, 0

    def rows_missing(where: str) -> PointFileError:
        return PointFileError(path, f"line {block_line}: {block}={declared} but {found} coordinate rows "
                                    f"before {where}")

    def curves_missing(where: str) -> PointFileError:
        return PointFileError(path, f"line {record.curves_line}: CURVES={record.curves_declared} but "
                                    f"{record.curves_found} POINTS= blocks before {where}")

    for line_no, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        if "=" in line:
            key, _, value = line.partition("=")
            key, value = key.strip().upper(), value.strip()
            if found < declared:
                raise rows_missing(f"{key}= at line {line_no}")
            if key in ("LM", "LM3"):
                if record is not None and record.curves_found < record.curves_declared:
                    raise curves_missing(f"line {line_no}")
                record = _TpsRecord(line_no=line_no, dimension=2 if key == "LM" else 3)
                records.append(record)
                block, block_line, declared, found = key, line_no, _count(value, key, path, line_no), 0
            elif record is None:
                if key not in _TPS_IGNORED_KEYS:
                    raise PointFileError(path, f"line {line_no}: {key}= before the first LM= (or LM3=) line")
            elif key in ("CURVES", "OUTLINES"):
                if record.curves_found < record.curves_declared:
                    raise curves_missing(f"line {line_no}")
                record.curves_declared += _count(value, key, path, line_no)
                record.curves_line = line_no
            elif key == "POINTS":
                if record.curves_found >= record.curves_declared:
                    raise PointFileError(path, f"line {line_no}: POINTS= outside a CURVES= (or OUTLINES=) block")
                record.curves_found += 1
                block, block_line, declared, found = key, line_no, _count(value, key, path, line_no), 0
            elif key == "ID":
                record.spec_id = _check_id(path, value, line_no) if value else None
            elif key == "IMAGE":
                record.image = value or None
            elif key == "SCALE":
                scale = _number(value, path, line_no)
                if not scale > 0:
                    raise PointFileError(path, f"line {line_no}: SCALE={value} must be positive")
                record.scale = scale
            # other keywords (COMMENT=, VARIABLES=, RADII=, ...) carry nothing used here
            continue
        if record is None:
            raise PointFileError(path, f"line {line_no}: coordinates before the first LM= (or LM3=) line")
        if found >= declared:
            raise PointFileError(path, f"line {line_no}: a coordinate row beyond the {declared} declared by "
                                       f"{block}= at line {block_line}")
        tokens = line.split()
        if len(tokens) != record.dimension:
            kind = "LM=, 2D" if record.dimension == 2 else "LM3=, 3D"
            raise PointFileError(path, f"line {line_no}: {len(tokens)} values, expected {record.dimension} "
                                       f"({kind} at line {record.line_no})")
        row = [_number(t, path, line_no) for t in tokens]
        (record.landmarks if block != "POINTS" else record.curve_points).append(row)
        found += 1
    if found < declared:
        raise rows_missing("the end of the file")
    if record is not None and record.curves_found < record.curves_declared:
        raise curves_missing("the end of the file")
    return records


def read_tps(path, *, curves: str = "ignore", notes: list[str] | None = None) -> list[PointSpecimen]:
    """Read every specimen of a TPS file.

    Parameters
    ----------
    path : str or Path
    curves : {"ignore", "append"}
        ``CURVES=`` / ``OUTLINES=`` points: skipped (checked, not kept), or
        appended after each specimen's landmarks.
    notes : list of str, optional
        Receives one line per specimen whose ``SCALE=`` was applied and per
        file whose curve points were ignored.

    Returns
    -------
    list of PointSpecimen
        In file order.

    Raises
    ------
    PointFileError
        No ``LM=`` block, a row count different from the declared one, a row
        with the wrong number of values, a non-numeric, missing (``NA``) or
        non-finite value, ``SCALE=`` on some specimens only or not positive,
        no points left, all points coinciding, or two specimens with one ID.
    """
    if curves not in CURVE_MODES:
        raise ValueError(f"curves must be one of {', '.join(CURVE_MODES)}, got {curves!r}")
    path = Path(path)
    text = _read_text(path)
    records = _tps_records(path, text)
    if not records:
        raise PointFileError(path, "no LM= (or LM3=) block: not a TPS landmark file")
    scaled = [r for r in records if r.scale is not None]
    if scaled and len(scaled) != len(records):
        missing = next(r for r in records if r.scale is None)
        raise PointFileError(path, f"SCALE= given for {len(scaled)} of {len(records)} specimens (none for the one "
                                   f"at line {missing.line_no}): units would be mixed")
    specimens: list[PointSpecimen] = []
    seen: dict[str, int] = {}
    ignored_curve_points = 0
    for k, r in enumerate(records):
        rows = r.landmarks + (r.curve_points if curves == "append" else [])
        if curves == "ignore":
            ignored_curve_points += len(r.curve_points)
        where = f"specimen at line {r.line_no}: "
        if not rows:
            hint = (f"; its {len(r.curve_points)} curve points are ignored (curves='append' reads them)"
                    if r.curve_points else "")
            raise PointFileError(path, f"{where}no landmarks ({'LM' if r.dimension == 2 else 'LM3'}=0){hint}")
        points = np.asarray(rows, dtype=np.float64).reshape(-1, r.dimension)
        if r.scale is not None:
            points = points * r.scale
        _check_points(path, points, where)
        if r.spec_id:
            spec_id = r.spec_id
        elif r.image:
            spec_id = _check_id(path, _image_stem(r.image), r.line_no)
        else:
            spec_id = path.stem if len(records) == 1 else f"{path.stem}_{k + 1}"
        if spec_id in seen:
            raise PointFileError(path, f"two specimens have the ID {spec_id!r} (at lines {seen[spec_id]} and "
                                       f"{r.line_no})")
        seen[spec_id] = r.line_no
        if r.scale is not None and notes is not None:
            notes.append(f"{path}: specimen {spec_id!r}: coordinates multiplied by SCALE={r.scale:g}")
        specimens.append(PointSpecimen(id=spec_id, path=path, points=points, sha256=points_digest(points),
                                       scale=r.scale, image=r.image, index=k))
    if ignored_curve_points and notes is not None:
        notes.append(f"{path}: {ignored_curve_points} curve points ignored (curves='append' reads them)")
    return specimens


def _read_text(path: Path) -> str:
    if not path.exists():
        raise PointFileError(path, "no such file")
    if path.is_dir():
        raise PointFileError(path, "is a folder, not a point file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PointFileError(path, f"cannot be read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        try:
            text = data.decode("latin-1")
        except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes every byte
            raise PointFileError(path, "not a text file") from None
    if "\x00" in text:
        raise PointFileError(path, "not a text file (contains NUL bytes)")
    if not text.strip():
        raise PointFileError(path, "empty file")
    return text


def _rows_to_points(path: Path, rows: list[tuple[int, list[str]]]) -> np.ndarray:
    """Numeric rows of 2 or 3 values, all of one width, as an ``(n, d)`` array."""
    if not rows:
        raise PointFileError(path, "no coordinate rows")
    first_line, first = rows[0]
    width = len(first)
    if width not in (2, 3):
        raise PointFileError(path, f"line {first_line}: {width} values per row; expected 2 (x y) or 3 (x y z)")
    values = []
    for line_no, tokens in rows:
        if len(tokens) != width:
            mixed = " (mixed 2D and 3D rows)" if len(tokens) in (2, 3) else ""
            raise PointFileError(path, f"line {line_no}: {len(tokens)} values, but line {first_line} has "
                                       f"{width}{mixed}")
        values.append([_number(t, path, line_no) for t in tokens])
    return np.asarray(values, dtype=np.float64).reshape(-1, width)


def read_csv_points(path) -> PointSpecimen:
    """Read one specimen from a CSV file: ``x, y`` (or ``x, y, z``) per row, optional header.

    The first non-empty row is a header when any of its fields is not a
    number.  Fields are separated by commas, or by semicolons when the first
    row has no comma.

    Raises
    ------
    PointFileError
        Empty file, no coordinate rows, rows of different widths (mixed 2D and
        3D), a width other than 2 or 3, a non-numeric or non-finite value, all
        points coinciding.
    """
    path = Path(path)
    text = _read_text(path)
    lines = [(k, line) for k, line in enumerate(text.splitlines(), 1) if line.strip()]
    delimiter = ";" if "," not in lines[0][1] and ";" in lines[0][1] else ","
    parsed = []
    for (line_no, _), fields in zip(lines, csv.reader([line for _, line in lines], delimiter=delimiter)):
        parsed.append((line_no, [f.strip() for f in fields]))
    if parsed and not all(_is_number(f) for f in parsed[0][1]):
        parsed = parsed[1:]
    points = _rows_to_points(path, parsed)
    _check_points(path, points)
    return PointSpecimen(id=path.stem, path=path, points=points, sha256=points_digest(points))


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def read_text_points(path) -> PointSpecimen:
    """Read one specimen from whitespace-separated text: one point per row, ``#`` comments.

    A first row holding a single whole number is the point count (Go-ICP's
    point lists): the rows that follow must number exactly that.

    Raises
    ------
    PointFileError
        As :func:`read_csv_points`, and a count row that disagrees with the
        rows present.
    """
    path = Path(path)
    text = _read_text(path)
    rows = []
    for line_no, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            rows.append((line_no, line.replace(",", " ").split()))
    if not rows:
        raise PointFileError(path, "no coordinate rows (only comments)")
    declared = None
    if len(rows[0][1]) == 1 and rows[0][1][0].isdigit():
        (count_line, (token,)), rows = rows[0], rows[1:]
        declared = int(token)
        if declared != len(rows):
            raise PointFileError(path, f"line {count_line}: declares {declared} points, the file has {len(rows)} rows")
    points = _rows_to_points(path, rows)
    _check_points(path, points)
    return PointSpecimen(id=path.stem, path=path, points=points, sha256=points_digest(points))


def read_point_file(path, *, curves: str = "ignore", notes: list[str] | None = None) -> list[PointSpecimen]:
    """Every specimen in one ``.tps``, ``.csv`` or ``.txt`` file (a list, since TPS files may hold many).

    Raises
    ------
    PointFileError
        Unsupported extension, or any refusal of the format's reader.
    """
    if curves not in CURVE_MODES:
        raise ValueError(f"curves must be one of {', '.join(CURVE_MODES)}, got {curves!r}")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".tps":
        return read_tps(path, curves=curves, notes=notes)
    if suffix == ".csv":
        return [read_csv_points(path)]
    if suffix == ".txt":
        return [read_text_points(path)]
    raise PointFileError(path, f"unsupported format '{path.suffix}' (expected one of {', '.join(POINT_EXTENSIONS)})")


def find_point_files(folder, *, recursive: bool = False) -> list[Path]:
    """Point files in ``folder`` (sorted; hidden files skipped)."""
    folder = Path(folder)
    pattern = "**/*" if recursive else "*"
    return sorted(p for p in folder.glob(pattern)
                  if p.is_file() and p.suffix.lower() in POINT_EXTENSIONS and not p.name.startswith("."))


def load_point_specimens(path, *, recursive: bool = False, strict: bool = False, min_points: int = 0,
                         curves: str = "ignore") -> PointLoadReport:
    """Load the specimens of one point file or of every point file in a folder.

    As :func:`morphoalign.io.meshes.load_specimens` does for meshes: a folder run
    skips bad files (each returned in ``problems`` and warned about) and fails
    only when fewer than two specimens remain; ``strict`` makes any bad file
    fatal.  A specimen with fewer than ``min_points`` points refuses its file.

    Parameters
    ----------
    path : str or Path
        A ``.tps``, ``.csv`` or ``.txt`` file, or a folder of them.
    recursive : bool
        Also look in sub-folders.
    strict : bool
        Raise on the first bad file instead of skipping it.
    min_points : int
        Refuse specimens with fewer points (usually the sample size).
    curves : {"ignore", "append"}
        TPS curve points (see :func:`read_tps`).

    Returns
    -------
    PointLoadReport

    Raises
    ------
    MorphoalignError
        Missing path, a folder without point files, two specimens with one ID
        (naming both files), 2D and 3D specimens together, ``SCALE=``-scaled
        and unscaled specimens together, fewer than two usable specimens in a
        folder, or (``strict``, or a single file) any bad file.
    """
    if curves not in CURVE_MODES:
        raise ValueError(f"curves must be one of {', '.join(CURVE_MODES)}, got {curves!r}")
    path = Path(path)
    if not path.exists():
        raise MorphoalignError(f"{path}: no such file or folder")
    notes: list[str] = []

    def read(f: Path) -> list[PointSpecimen]:
        found = read_point_file(f, curves=curves, notes=notes)
        for s in found:
            if s.n_points < min_points:
                raise PointFileError(f, f"specimen {s.id!r} has only {s.n_points} points, fewer than the "
                                        f"requested {min_points}")
        return found

    if path.is_file():
        specimens = read(path)
        _check_collection(specimens)
        return PointLoadReport(sorted(specimens, key=lambda s: s.id), [], notes)
    files = find_point_files(path, recursive=recursive)
    if not files:
        looked = f"{path}: no point files found (looked for {', '.join(POINT_EXTENSIONS)}"
        if recursive:
            raise MorphoalignError(looked + ")")
        raise AdvisedError(looked, "recursive", end=")")
    specimens: list[PointSpecimen] = []
    problems: list[PointFileError] = []
    for f in files:
        try:
            specimens.extend(read(f))
        except PointFileError as exc:
            if strict:
                raise
            problems.append(exc)
            warnings.warn(f"skipping {exc}", stacklevel=2)
    _check_collection(specimens)
    if len(specimens) < 2:
        detail = f" ({len(problems)} refused: " + "; ".join(str(p) for p in problems) + ")" if problems else ""
        raise MorphoalignError(f"{path}: fewer than two usable specimens{detail}")
    specimens.sort(key=lambda s: s.id)
    return PointLoadReport(specimens, problems, notes)


def _check_collection(specimens: list[PointSpecimen]) -> None:
    """One ID per specimen, one dimension and one kind of units for all."""
    by_id: dict[str, PointSpecimen] = {}
    for s in specimens:
        if s.id in by_id:
            raise MorphoalignError(f"two specimens have the ID '{s.id}': in {by_id[s.id].path} and {s.path}; "
                                   "rename one")
        by_id[s.id] = s
    dims = {s.dimension for s in specimens}
    if len(dims) > 1:
        a = next(s for s in specimens if s.dimension == 2)
        b = next(s for s in specimens if s.dimension == 3)
        raise MorphoalignError(f"mixed 2D and 3D specimens: '{a.id}' in {a.path} is 2D, '{b.id}' in {b.path} is 3D")
    scaled = [s for s in specimens if s.scale is not None]
    if scaled and len(scaled) != len(specimens):
        b = next(s for s in specimens if s.scale is None)
        raise MorphoalignError(f"mixed units: '{scaled[0].id}' in {scaled[0].path} was scaled by SCALE=, "
                               f"'{b.id}' in {b.path} has no SCALE= ({len(scaled)} of {len(specimens)} scaled)")


def format_tps(ids, points) -> str:
    """TPS text for specimens: ``LM=n`` (``LM3=n`` in 3D), the rows, then ``ID=``, as geomorph writes.

    Coordinates are written as Python's shortest round-trip repr, so that
    they read back exactly.

    Parameters
    ----------
    ids : sequence of str, length N
    points : sequence of array_like, each shape (n_k, d), d = 2 or 3, one d for all

    Raises
    ------
    ValueError
        Lengths differ, an ID is empty or holds a line break or '=', a point
        array is empty, not 2D/3D, non-finite, or of another dimension than the first.
    """
    ids = [str(i) for i in ids]
    points = [np.asarray(p, dtype=np.float64) for p in points]
    if len(ids) != len(points):
        raise ValueError(f"ids and points must have the same length, got {len(ids)} and {len(points)}")
    lines: list[str] = []
    dimension = None
    for spec_id, X in zip(ids, points):
        if not spec_id or any(ch in spec_id for ch in "\r\n="):
            raise ValueError(f"ids must be non-empty without line breaks or '=', got {spec_id!r}")
        if X.ndim != 2 or X.shape[1] not in (2, 3) or len(X) == 0:
            raise ValueError(f"points of {spec_id!r} must have shape (n, 2) or (n, 3) with n >= 1, got {X.shape}")
        if dimension is None:
            dimension = X.shape[1]
        elif X.shape[1] != dimension:
            raise ValueError(f"points must all be 2D or all 3D; {spec_id!r} has {X.shape[1]} columns, not {dimension}")
        if not np.all(np.isfinite(X)):
            raise ValueError(f"points of {spec_id!r} contain NaN or infinite coordinates")
        lines.append(f"{'LM' if dimension == 2 else 'LM3'}={len(X)}")
        lines.extend(" ".join(repr(float(v)) for v in row) for row in X)
        lines.append(f"ID={spec_id}")
    return "\n".join(lines) + "\n"


def write_tps(path, ids, points) -> None:
    """Write specimens to a TPS file atomically (see :func:`format_tps`); read back by :func:`read_tps`."""
    atomic_write_text(path, format_tps(ids, points))
