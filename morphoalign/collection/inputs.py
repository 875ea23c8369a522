"""The specimens of a study: surface meshes, or point files (2D or 3D landmark and outline sets).

A folder holding mesh files is a mesh study, as it always was (CSV and text
files beside the meshes are metadata, not specimens); a folder without
meshes is a point-set study of its ``.tps``, ``.csv`` and ``.txt`` files
(:mod:`morphoalign.io.pointfiles`), every specimen of a TPS file counting as
one specimen of the study.  TPS files beside meshes, and 2D specimens beside
3D ones, are refused with one line naming a file of each kind.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

from morphoalign.errors import MorphoalignError, ParameterError
from morphoalign.io.meshes import Specimen, find_mesh_files, load_mesh, load_specimens
from morphoalign.io.pointfiles import POINT_EXTENSIONS, PointSpecimen, find_point_files, load_point_specimens
from morphoalign.registration.pair import CORRESPONDENCES
from morphoalign.sampling import DEFAULT_POINTS, SampledCloud, required_vertices, sample_specimens

#: What a study is made of (the ``inputs`` parameter of a point-set study's store; mesh studies store none).
INPUT_KINDS = ("meshes", "points")

StudySpecimen = Union[Specimen, PointSpecimen]


@dataclass
class StudyInput:
    """The usable specimens of a study and the files refused.

    Attributes
    ----------
    specimens : list of Specimen or PointSpecimen
        Sorted by ID.
    problems : list of MorphoalignError
        One per refused file (:class:`~morphoalign.errors.MeshError` or
        :class:`~morphoalign.errors.PointFileError`), naming it and the reason.
    kind : {"meshes", "points"}
    dimension : int
        3 for meshes; 2 or 3 for point files.
    notes : list of str
        What was done to point data on the way in (``SCALE=`` applied, ...).
    points : int
        The sample size the study was loaded for: the one asked for, else
        :data:`~morphoalign.sampling.DEFAULT_POINTS` for meshes and the
        fewest points of a specimen for point files.
    """

    specimens: list[StudySpecimen]
    problems: list[MorphoalignError] = field(default_factory=list)
    kind: str = INPUT_KINDS[0]
    dimension: int = 3
    notes: list[str] = field(default_factory=list)
    points: int = DEFAULT_POINTS

    @property
    def point_counts(self) -> dict[str, int]:
        """Each point specimen's own number of points (empty for meshes)."""
        return {s.id: len(s.points) for s in self.specimens if isinstance(s, PointSpecimen)}

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self.specimens]


def is_point_file(path: str | Path) -> bool:
    """Whether ``path`` names a point file by its extension."""
    return Path(path).suffix.lower() in POINT_EXTENSIONS


def study_kind(path: str | Path, *, recursive: bool = False) -> str:
    """``"meshes"`` or ``"points"``: what the file or folder ``path`` holds (see the module notes).

    Raises
    ------
    MorphoalignError
        A folder with both meshes and TPS files.
    """
    path = Path(path)
    if path.is_file() or not path.exists():
        return "points" if is_point_file(path) else "meshes"
    meshes = find_mesh_files(path, recursive=recursive)
    if not meshes:
        return "points" if find_point_files(path, recursive=recursive) else "meshes"
    tps = [p for p in find_point_files(path, recursive=recursive) if p.suffix.lower() == ".tps"]
    if tps:
        raise MorphoalignError(f"{path}: mixed meshes and point files: {meshes[0].name} is a mesh (3D), {tps[0].name} "
                               "a TPS landmark file; put each study in its own folder")
    return "meshes"


def load_study(path: str | Path, *, points: int | None, sampling: str, recursive: bool = False,
               strict: bool = False, minimum: int = 2) -> StudyInput:
    """Load the specimens of a folder (or a file) of meshes or point files for a ``points``-point study.

    ``minimum`` is the fewest specimens a point file or folder must give (2
    for a study; 1 to sample a single specimen).  ``points=None`` is
    :data:`~morphoalign.sampling.DEFAULT_POINTS` for meshes and, for point
    files, the specimens' own count (the fewest among them): a landmark file
    is used as it is unless a smaller sample is asked for.

    Meshes must allow the sample (:func:`morphoalign.sampling.required_vertices`);
    a point specimen with fewer than ``points`` points refuses its file (in a
    folder run it is skipped, as a mesh with too few vertices is).

    Raises
    ------
    MorphoalignError
        As :func:`morphoalign.io.meshes.load_specimens` and
        :func:`morphoalign.io.pointfiles.load_point_specimens` (mixed 2D and 3D
        specimens among them), :func:`study_kind`, and a point file of one
        specimen.
    """
    kind = study_kind(path, recursive=recursive)
    with warnings.catch_warnings():
        # Refused files are returned in ``problems``, for the caller to report.
        warnings.simplefilter("ignore")
        if kind == "meshes":
            points = DEFAULT_POINTS if points is None else points
            report = load_specimens(path, recursive=recursive, strict=strict,
                                    min_vertices=required_vertices(points, sampling))
            return StudyInput(list(report.specimens), list(report.problems), points=points)
        report = load_point_specimens(path, recursive=recursive, strict=strict,
                                      min_points=MIN_POINTS if points is None else points)
    if len(report.specimens) < minimum:
        # A folder of fewer is refused by the loader; a single file is checked here.
        raise MorphoalignError(f"{path}: holds {len(report.specimens)} specimen; a study needs at least two")
    if points is None:
        points = min(len(s.points) for s in report.specimens)
    return StudyInput(list(report.specimens), list(report.problems), kind="points", dimension=report.dimension or 2,
                      notes=list(report.notes), points=points)


#: Fewest points of a usable specimen (three points span a plane only).
MIN_POINTS = 4


def choose_correspondence(study: StudyInput, correspondence: str | None, *, partial: bool = False) -> str:
    """How the pairs of ``study`` are corresponded: ``correspondence``, or by default ``"given"`` for point files
    whose specimens all have ``study.points`` points (homologous landmarks: point ``i`` of every specimen is the
    same landmark, as tpsDig and geomorph keep them) and ``"search"`` otherwise (meshes, outlines or
    semilandmarks of different counts, subsampled landmark sets, and every ``partial`` request: a partial
    matching, RPM-HTB or a non-rigid transform, which search the correspondence by definition).

    Raises
    ------
    ParameterError
        ``correspondence`` not one of :data:`~morphoalign.registration.pair.CORRESPONDENCES`; ``"given"`` for
        meshes, or for point specimens that do not all have ``study.points`` points (naming those off the count
        most of them share).
    """
    if correspondence is not None and correspondence not in CORRESPONDENCES:
        raise ParameterError("correspondence", f"must be one of {', '.join(CORRESPONDENCES)}, not {correspondence!r}")
    counts = study.point_counts
    odd = {sid: count for sid, count in counts.items() if count != study.points}
    if correspondence is None:
        return "given" if study.kind == INPUT_KINDS[1] and counts and not odd and not partial else "search"
    if correspondence == "given":
        if study.kind == INPUT_KINDS[0]:
            raise ParameterError("correspondence", "'given' needs point files of landmarks in one order; the points "
                                                   "sampled from meshes have no given order (use 'search')")
        if odd and len(set(counts.values())) == 1:
            raise ParameterError("points", f"correspondence 'given' uses all {next(iter(counts.values()))} points of "
                                           f"every specimen in the file's order, not a sample of {study.points}; "
                                           "leave it unset")
        if odd:
            # Name the specimens off the count most of them share (the larger on a tie).
            usual = max(set(counts.values()), key=lambda c: (list(counts.values()).count(c), c))
            off = sorted(sid for sid, count in counts.items() if count != usual)
            shown = ", ".join(f"{sid} has {counts[sid]}" for sid in off[:5]) + (", ..." if len(off) > 5 else "")
            raise ParameterError("correspondence", f"'given' uses every point in the file's order, so every specimen "
                                                   f"needs the same number of points: {shown}, the other "
                                                   f"{len(counts) - len(off)} have {usual} (or use 'search')")
    return correspondence


def sample_clouds(specimens: list[StudySpecimen], points: int, *, sampling: str, seed: int,
                  partial: bool = False) -> list[SampledCloud]:
    """Every specimen's farthest-point sample of ``points`` points, centred and at unit centroid size; for a
    ``partial`` matching centred in the specimen's own units instead.

    A partial matching keeps each specimen's size: a damaged specimen's centroid size is not its size
    (:func:`~morphoalign.sampling.in_own_units`).
    """
    return sample_specimens(specimens, points, mode=sampling, seed=seed, keep_size=partial)


def load_one(path: str | Path, *, points: int | None, sampling: str) -> StudySpecimen:
    """The one specimen of a mesh or point file (``pair``'s A and B); ``points=None`` as in :func:`load_study`.

    Raises
    ------
    MorphoalignError
        As :func:`morphoalign.io.meshes.load_mesh` or
        :func:`morphoalign.io.pointfiles.load_point_specimens`, and a point file
        holding several specimens (naming how many).
    """
    if not is_point_file(path):
        return load_mesh(path, min_vertices=required_vertices(DEFAULT_POINTS if points is None else points, sampling))
    specimens = load_point_specimens(path, min_points=MIN_POINTS if points is None else points).specimens
    if len(specimens) != 1:
        raise MorphoalignError(f"{path}: holds {len(specimens)} specimens ({', '.join(s.id for s in specimens[:5])}"
                               f"{', ...' if len(specimens) > 5 else ''}); give a file of one specimen")
    return specimens[0]


def pair_study(specimens: list[StudySpecimen], points: int | None) -> StudyInput:
    """Two specimens loaded by :func:`load_one` as a study of their own: point files if both are, and
    ``points`` defaulted as :func:`load_study` does."""
    kind = INPUT_KINDS[1] if all(isinstance(s, PointSpecimen) for s in specimens) else INPUT_KINDS[0]
    if points is None:
        points = min(len(s.points) for s in specimens) if kind == INPUT_KINDS[1] else DEFAULT_POINTS
    return StudyInput(list(specimens), kind=kind, dimension=check_same_dimension(specimens), points=points)


def check_same_dimension(specimens: list[StudySpecimen]) -> int:
    """The dimension shared by ``specimens`` (3 for meshes).

    Raises
    ------
    MorphoalignError
        2D and 3D specimens together, naming one of each.
    """
    dims = [_dimension(s) for s in specimens]
    if len(set(dims)) > 1:
        a, b = (specimens[dims.index(d)] for d in (2, 3))
        raise MorphoalignError(f"mixed 2D and 3D specimens: {a.path} is 2D, {b.path} is 3D")
    return dims[0]


def _dimension(specimen: StudySpecimen) -> int:
    return specimen.dimension if isinstance(specimen, PointSpecimen) else 3


