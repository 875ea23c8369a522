"""Fragments and partial scans fitted to one complete model: reading, fitting, the output files.

A fragment (a broken tooth, one side of a bone, a single-view scan) is
placed in the frame of a complete model by :func:`morphoalign.fit_fragment`
(certified rigid closest-point fit).  This module turns files into the clouds
that function takes and its result into files:

* the **fragment** is farthest-point sampled to ``points`` points: evenly over
  its surface when it is a mesh with triangles, over its points otherwise;
* the **model** is used whole: all its vertices or points and, for a mesh with
  fewer than :data:`~morphoalign.sampling.DENSE_SURFACE_POINTS` vertices, also
  a dense area-weighted surface sample, so that large triangles do not leave
  holes in the surface the fragment is fitted to;
* per fragment ``ID`` (the file stem) the output folder receives the files of
  :data:`FRAGMENT_FILES`; a folder of fragments also gets the table
  :data:`FIT_TABLE`, one :class:`FitRecord` per fragment.

The transform files.  With ``A`` the homogeneous 4 x 4 matrix of the fit
(``[y; 1] = A [p; 1]``, fragment file coordinates to model file coordinates),
``ID.matrix.txt`` holds ``A`` itself and ``ID.tfm`` the same motion for 3D
Slicer (:func:`slicer_transform`): Slicer's world frame is RAS and the file
coordinates are taken as RAS, while an ITK transform file holds the transform
in LPS and in the resampling direction (from the parent, here the model,
to the child, the fragment).  So the file holds ``C A^{-1} C`` with
``C = diag(-1, -1, 1, 1)`` (RAS <-> LPS, its own inverse); applied to the
fragment in Slicer as a transform node, it moves the fragment onto the model.

Fitting a folder resumes: a fragment whose document in the output folder was
made from the same files with the same options is read back, not fitted again.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from morphoalign.collection.export import write_records_csv
from morphoalign.errors import MeshError, MorphoalignError, ParameterError, PointFileError
from morphoalign.io.meshes import MESH_EXTENSIONS, atomic_write_text, load_mesh, write_ply
from morphoalign.io.pointfiles import POINT_EXTENSIONS, read_point_file
from morphoalign.registration.fragment.fit import (
    MAX_LOOKUPS,
    FragmentFit,
    check_clouds,
    fit_fragment,
    inlier_count,
)
from morphoalign.registration.fragment.quality import foreign_warning
from morphoalign.registration.geometry import ALTERNATIVES
from morphoalign.registration.search import check_search_options
from morphoalign.sampling import DENSE_SURFACE_POINTS, check_sample_size, dense_surface_sample, sample_surface

#: Files written for each fragment ``ID`` in the output folder: the fragment's
#: sample in the model's frame, the fragment's own mesh in the model's frame
#: (mesh input only), the transform as a 4 x 4 matrix and as a 3D Slicer (ITK)
#: transform file, the fit document and the figure.
FRAGMENT_FILES = {"points": "{id}.ply", "mesh": "{id}.aligned.ply", "matrix": "{id}.matrix.txt",
                  "transform": "{id}.tfm", "document": "{id}.json", "figure": "{id}.png"}
#: The table of a folder of fragments, in the output folder.
FIT_TABLE = "fits.csv"
#: Version of the fit document's layout.
DOCUMENT_SCHEMA = 2
#: Options that change a fit: a stored document is reused only when all of them agree.
FIT_OPTIONS = ("points", "trim", "rtol", "mse_atol", "reflection", "time_limit", "max_lookups", "seed")
#: Default fragment sample size of :func:`fit_fragments` (and of ``morphoalign fit``).
FIT_POINTS = 100
#: RAS <-> LPS (3D Slicer's world frame <-> ITK's), its own inverse.
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
#: What a fragment or model file may be.
SHAPE_EXTENSIONS = MESH_EXTENSIONS + POINT_EXTENSIONS


@dataclass
class Shape:
    """A fragment or model as read from one file.

    Attributes
    ----------
    id : str
        The file stem.
    path : Path
    points : ndarray, shape (V, 3)
        All vertices (mesh) or points (point file), in the file's units.
    faces : ndarray of int64, shape (F, 3), or None
        Triangles of a mesh; None for a point file or a mesh without faces.
    sha256 : str
        Digest of the file (mesh) or of its points (point file).
    """

    id: str
    path: Path
    points: np.ndarray
    faces: np.ndarray | None
    sha256: str


def read_shape(path) -> Shape:
    """Read a mesh (PLY, OFF, OBJ, STL) or a 3-D point file (TPS, CSV, text with an optional count row).

    Raises
    ------
    MeshError, PointFileError
        One line naming the file and the reason (missing, empty, corrupt,
        non-finite coordinates, not 3-D, several specimens in one file...).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in POINT_EXTENSIONS:
        if not path.is_file():
            raise PointFileError(path, "no such file" if not path.exists() else "is a folder, not a point file")
        specimens = read_point_file(path)
        if len(specimens) != 1:
            raise PointFileError(path, f"holds {len(specimens)} specimens; a fragment or model is one")
        points = np.ascontiguousarray(specimens[0].points, dtype=np.float64)
        if points.shape[1] != 3:
            raise PointFileError(path, f"{points.shape[1]}-D points; fitting needs 3-D coordinates")
        return Shape(id=path.stem, path=path, points=points, faces=None, sha256=specimens[0].sha256)
    if suffix not in MESH_EXTENSIONS and path.exists() and not path.is_dir():
        raise MeshError(path, f"unsupported format '{path.suffix}' (expected one of {', '.join(SHAPE_EXTENSIONS)})")
    mesh = load_mesh(path, require_faces=False)
    faces = mesh.faces if mesh.n_faces else None
    return Shape(id=mesh.id, path=path, points=mesh.vertices, faces=faces, sha256=mesh.sha256)


def fragment_sample(shape: Shape, points: int, *, seed: int = 0) -> np.ndarray:
    """The fragment's ``points``-point farthest-point sample, shape (points, 3), in the file's units.

    Over an area-weighted surface sample for a mesh with triangles (any vertex
    count, at most :data:`DENSE_SURFACE_POINTS` points), over the points
    otherwise.

    Raises
    ------
    ParameterError
        ``points`` above what surface sampling takes.
    MorphoalignError
        Fewer points in the file than requested (naming the file).
    """
    from morphoalign.sampling import farthest_point_sampling

    if shape.faces is not None:
        check_sample_size(points, "surface")
        try:
            return sample_surface(shape.points, shape.faces, points, seed=seed)
        except ValueError as exc:
            raise MorphoalignError(f"{shape.path}: cannot sample {points} points ({exc})") from None
    if len(shape.points) < points:
        raise MorphoalignError(f"{shape.path}: only {len(shape.points)} points, fewer than the requested "
                               f"sample size {points}")
    return shape.points[farthest_point_sampling(shape.points, points)]


def model_cloud(shape: Shape, *, seed: int = 0) -> np.ndarray:
    """The model's points, shape (m, 3): all its vertices, plus a dense surface sample for a coarse mesh."""
    if shape.faces is None or len(shape.points) >= DENSE_SURFACE_POINTS:
        return shape.points
    try:
        surface = dense_surface_sample(shape.points, shape.faces, DENSE_SURFACE_POINTS, seed=seed)
    except ValueError as exc:
        raise MorphoalignError(f"{shape.path}: {exc}") from None
    return np.vstack([shape.points, surface])


@dataclass
class FitRecord:
    """One row of :data:`FIT_TABLE` (the columns are the fields, in order).

    ``verdict`` is :attr:`FragmentFit.verdict`; ``altJ_energy``, ``altJ_rmse``
    and ``altJ_angle`` (degrees to the returned rotation) describe the ``J``-th
    of :attr:`FragmentFit.alternatives`, empty where there are fewer;
    ``warning`` is :attr:`FragmentFit.warning` (empty unless the fragment may
    not be part of the model).
    """

    fragment: str
    energy: float
    rmse: float
    lower_bound: float
    gap: float
    certified: bool
    reflection: bool
    inliers: int
    outer_evaluations: int
    evaluations: int
    seconds: float
    stop_reason: str
    verdict: str
    alternatives: int
    alt1_energy: float | None = None
    alt1_rmse: float | None = None
    alt1_angle: float | None = None
    alt2_energy: float | None = None
    alt2_rmse: float | None = None
    alt2_angle: float | None = None
    alt3_energy: float | None = None
    alt3_rmse: float | None = None
    alt3_angle: float | None = None
    warning: str = ""


assert ALTERNATIVES == 3, "FitRecord has columns for three alternatives"


@dataclass
class FragmentResult:
    """A fragment's fit with what its files need.

    Attributes
    ----------
    id : str
    fit : FragmentFit
    sample : ndarray, shape (points, 3)
        The fragment's sample in its file's units (``fit.apply(sample)`` is in the model's frame).
    document : dict
        The JSON document: inputs and their digests, options, the summary keys and the full fit.
    resumed : bool
        Read back from an earlier document instead of fitted.
    """

    id: str
    fit: FragmentFit
    sample: np.ndarray
    document: dict
    resumed: bool = False
    shape: Shape | None = None

    @property
    def record(self) -> FitRecord:
        f = self.fit
        others = {}
        for j, pose in enumerate(f.alternatives, start=1):
            others.update({f"alt{j}_energy": pose.energy, f"alt{j}_rmse": pose.rmse, f"alt{j}_angle": pose.angle})
        return FitRecord(fragment=self.id, energy=f.energy, rmse=f.rmse, lower_bound=f.lower_bound, gap=f.gap,
                         certified=f.certified, reflection=f.is_reflection, inliers=len(f.inliers),
                         outer_evaluations=f.outer_evaluations, evaluations=f.evaluations, seconds=f.seconds,
                         stop_reason=f.stop_reason, verdict=f.verdict, alternatives=len(f.alternatives), **others,
                         warning=f.warning)


def fit_document(fragment: Shape, model: Shape, model_points: int, fit: FragmentFit, options: dict) -> dict:
    """The JSON document of one fit: inputs, options, the summary keys, then ``fit`` (:meth:`FragmentFit.to_dict`)."""
    return {
        "schema": DOCUMENT_SCHEMA,
        "fragment": str(fragment.path),
        "model": str(model.path),
        "fragment_sha256": fragment.sha256,
        "model_sha256": model.sha256,
        "model_points": int(model_points),
        "options": {key: options[key] for key in FIT_OPTIONS},
        "energy": fit.energy,
        "rmse": fit.rmse,
        "gap": fit.gap,
        "certified": fit.certified,
        "verdict": fit.verdict,
        "warning": fit.warning,
        "reflection": fit.is_reflection,
        "alternatives": [{"energy": a.energy, "rmse": a.rmse, "angle": a.angle, "reflection": a.is_reflection}
                         for a in fit.alternatives],
        "matrix": fit.matrix.tolist(),
        "evaluations": fit.evaluations,
        "seconds": fit.seconds,
        "fit": fit.to_dict(),
    }


def _check_options(points: int, trim: float, rtol: float, mse_atol: float, time_limit: float | None,
                   max_lookups: int | None, workers: int) -> None:

    if points < 4:
        raise ParameterError("points", f"must be at least 4, not {points}")
    if not 0 <= trim < 1:
        raise ParameterError("trim", f"must be in [0, 1), not {trim}")
    check_search_options(rtol=rtol, max_lookups=max_lookups, time_limit=time_limit, workers=workers)
    if not mse_atol >= 0:
        raise ParameterError("mse_atol", f"must be non-negative, not {mse_atol}")


def _stored(path: Path, fragment: Shape, model: Shape, options: dict) -> FragmentFit | None:
    """The fit stored at ``path`` when it was made from these files with these options, else None."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
        same = (document.get("schema") == DOCUMENT_SCHEMA and document.get("fragment_sha256") == fragment.sha256
                and document.get("model_sha256") == model.sha256
                and document.get("options") == {key: options[key] for key in FIT_OPTIONS})
        return FragmentFit.from_dict(document["fit"]) if same else None
    except (OSError, ValueError, KeyError, TypeError):
        return None  # absent, unreadable or from another layout: fit again


def find_fragments(folder, *, exclude=()) -> list[Path]:
    """Mesh and point files in ``folder`` (sorted, hidden files skipped), less ``exclude``."""
    folder = Path(folder)
    skip = {Path(p).resolve() for p in exclude}
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and p.suffix.lower() in SHAPE_EXTENSIONS and not p.name.startswith(".")
                  and p.resolve() not in skip)


@dataclass
class FitSummary:
    """What :func:`fit_fragments` did.

    Attributes
    ----------
    results : list of FragmentResult
        One per fragment, in file order.
    model : Shape
    model_points : int
        Points of the model cloud the fragments were fitted to.
    index_seconds : float
        Time to build the model's closest-point structures (0 when every fit was resumed).
    table : Path or None
        :data:`FIT_TABLE` in the output folder (folder input only).
    """

    results: list[FragmentResult]
    model: Shape
    model_points: int
    index_seconds: float
    table: Path | None


def fit_fragments(source, model, *, out=None, points: int = FIT_POINTS, trim: float = 0.0, rtol: float = 1e-4,
                  mse_atol: float = 0.0, reflection: bool = True, time_limit: float | None = None,
                  max_lookups: int | None = MAX_LOOKUPS, seed: int = 0, workers: int = 1,
                  figure: Callable[[Shape, np.ndarray, np.ndarray, FragmentFit, Path], None] | None = None,
                  progress: Callable[[FragmentResult], None] | None = None) -> FitSummary:
    """Fit one fragment file, or every fragment file of a folder, to one model file.

    Parameters
    ----------
    source : path-like
        A mesh or point file, or a folder of them (the model file itself is skipped when it lies there).
    model : path-like
        A mesh or point file.
    out : path-like, optional
        Output folder: per fragment the files of :data:`FRAGMENT_FILES`, and
        :data:`FIT_TABLE` for a folder.  Needed for a folder.
    points : int
        Fragment sample size.
    trim, rtol, reflection, time_limit, max_lookups
        As :func:`morphoalign.fit_fragment` (the budgets per fragment).
    mse_atol : float
        Absolute tolerance *per inlier point* (squared model units; Go-ICP's
        MSE threshold): :func:`morphoalign.fit_fragment` gets the total
        ``atol = mse_atol * k``, ``k = points - floor(trim points)``.
    seed : int
        Seed of the dense surface samples.
    workers : int
        Threads of each fit (the results do not depend on it).
    figure : callable, optional
        ``figure(model, model_cloud, placed_sample, fit, path)`` draws one
        fragment's figure (for example
        :func:`morphoalign.report.fragment.fragment_figure`); no figure when None.
    progress : callable, optional
        Called with each :class:`FragmentResult` as it is done.

    Returns
    -------
    FitSummary

    Raises
    ------
    ParameterError
        Bad ``points``, ``trim``, ``rtol``, ``mse_atol``, ``time_limit`` or
        ``max_lookups``; a folder without ``out``.
    MorphoalignError
        A bad file (naming it): every input is read, sampled and checked
        (:func:`morphoalign.registration.fragment.fit.check_clouds`: a model whose
        points coincide, a fragment on one line) before the first fit, so a
        bad one stops the run before anything is written.
    """
    from morphoalign.registration.fragment.closest import build_model_index

    _check_options(points, trim, rtol, mse_atol, time_limit, max_lookups, workers)
    source, out = Path(source), None if out is None else Path(out)
    options = {"points": int(points), "trim": float(trim), "rtol": float(rtol), "mse_atol": float(mse_atol),
               "reflection": bool(reflection), "time_limit": None if time_limit is None else float(time_limit),
               "max_lookups": None if max_lookups is None else int(max_lookups), "seed": int(seed)}
    folder = source.is_dir()
    if folder and out is None:
        raise ParameterError("out", f"{source} is a folder: an output folder is needed for its table", usage=True)
    model_shape = read_shape(model)
    paths = find_fragments(source, exclude=[model]) if folder else [source]
    if folder and not paths:
        raise MorphoalignError(f"{source}: no mesh or point files ({', '.join(SHAPE_EXTENSIONS)})")
    fragments = [read_shape(p) for p in paths]
    ids = [f.id for f in fragments]
    for i, sid in enumerate(ids):
        if sid in ids[:i]:
            raise MorphoalignError(f"{fragments[i].path} and {fragments[ids.index(sid)].path} share the ID {sid!r}; "
                                   f"rename one")
    samples = [fragment_sample(f, points, seed=seed) for f in fragments]
    Q = model_cloud(model_shape, seed=seed)
    for shape, sample in [(model_shape, None)] + list(zip(fragments, samples)):
        try:
            check_clouds(samples[0] if sample is None else sample, Q)
        except ParameterError as exc:
            if (exc.parameter == "model") == (sample is None):
                raise MorphoalignError(f"{shape.path}: {exc.problem}") from None
    atol = float(mse_atol) * inlier_count(int(points), float(trim))

    index, index_seconds, results = None, 0.0, []
    for shape, sample in zip(fragments, samples):
        stored = None if out is None else _stored(out / FRAGMENT_FILES["document"].format(id=shape.id), shape,
                                                  model_shape, options)
        if stored is not None:
            # a document without the words (an earlier version's, or a fit that needed none) gets them from the
            # residual: one look at the model, no fit
            proven = float(np.sqrt(max(stored.lower_bound, 0.0) / max(len(stored.inliers), 1)))
            fit = stored if stored.warning else replace(stored, warning=foreign_warning(stored.rmse, Q, proven=proven))
        else:
            if index is None:
                started = time.perf_counter()
                index = build_model_index(Q)  # once per model, shared by its fragments
                index_seconds = time.perf_counter() - started
            fit = fit_fragment(sample, Q, rtol=rtol, atol=atol, trim=trim, reflection=reflection,
                               time_limit=time_limit, max_lookups=max_lookups, index=index, workers=workers)
        result = FragmentResult(id=shape.id, fit=fit, sample=sample, resumed=stored is not None, shape=shape,
                                document=fit_document(shape, model_shape, len(Q), fit, options))
        if out is not None:
            write_fragment_files(out, result, model_shape, Q, figure=figure)
        results.append(result)
        if progress is not None:
            progress(result)
    table = None
    if folder:
        table = out / FIT_TABLE
        write_records_csv(table, [r.record for r in results])
    return FitSummary(results=results, model=model_shape, model_points=len(Q), index_seconds=index_seconds,
                      table=table)


def write_fragment_files(out, result: FragmentResult, model: Shape, model_points: np.ndarray, *,
                         figure=None) -> list[Path]:
    """Write one fragment's files (:data:`FRAGMENT_FILES`) into ``out``; each is written whole or not at all.

    ``ID.aligned.ply`` (every vertex of the fragment's file moved by the fit,
    its triangles kept) only when the fragment was read from a mesh file.
    The document is written last: it marks the fragment as done for a resumed run.
    """
    out = Path(out)
    names = {kind: out / pattern.format(id=result.id) for kind, pattern in FRAGMENT_FILES.items()}
    placed = result.fit.apply(result.sample)
    write_ply(names["points"], placed)
    written = [names["points"]]
    shape = result.shape
    if shape is not None and shape.path.suffix.lower() in MESH_EXTENSIONS:
        write_ply(names["mesh"], result.fit.apply(shape.points), shape.faces)
        written.append(names["mesh"])
    write_matrix_text(names["matrix"], result.fit.matrix)
    write_slicer_transform(names["transform"], result.fit.matrix)
    written += [names["matrix"], names["transform"]]
    if figure is not None:
        figure(model, model_points, placed, result.fit, names["figure"])
        written.append(names["figure"])
    write_document(names["document"], result.document)
    written.append(names["document"])
    return written


def write_matrix_text(path, matrix: np.ndarray) -> None:
    """Write the fit's homogeneous 4 x 4 matrix ``A`` (``[y; 1] = A [p; 1]``, fragment -> model) as text.

    Four rows of four numbers (exact decimals, ``repr``) after ``#`` comment
    lines; ``numpy.loadtxt`` and R's ``read.table`` read it.
    """
    rows = [" ".join(repr(float(v)) for v in row) for row in np.asarray(matrix, dtype=np.float64)]
    atomic_write_text(path, "# fragment -> model: [y; 1] = A [p; 1], in the files' coordinates\n"
                            "# rows of A (rotation in the first three columns, translation in the last)\n"
                            + "\n".join(rows) + "\n")


def slicer_transform(matrix: np.ndarray) -> np.ndarray:
    """The 4 x 4 matrix an ITK transform file must hold for 3D Slicer to apply ``matrix`` (RAS, child -> parent).

    ``C A^{-1} C`` with ``C`` = :data:`RAS_TO_LPS`: ITK files are in LPS and in
    the resampling direction (parent -> child), see the module docstring.
    """
    return RAS_TO_LPS @ np.linalg.inv(np.asarray(matrix, dtype=np.float64)) @ RAS_TO_LPS


def write_slicer_transform(path, matrix: np.ndarray) -> None:
    """Write ``matrix`` (fragment -> model, RAS) as an ITK text transform file (``.tfm``) that 3D Slicer reads.

    ``AffineTransform_double_3_3`` whose ``Parameters`` are the 9 entries of
    the linear part of :func:`slicer_transform` (row by row) and its
    translation, ``FixedParameters`` the centre ``0 0 0``: ITK maps ``x`` to
    ``M x + t``.  Loaded into Slicer and set as the fragment's parent
    transform, it moves the fragment onto the model.
    """
    M = slicer_transform(matrix)
    numbers = [repr(float(v)) for v in M[:3, :3].reshape(-1)] + [repr(float(v)) for v in M[:3, 3]]
    atomic_write_text(path, "#Insight Transform File V1.0\n"
                            "# morphoalign fit: fragment -> model in RAS is A (ID.matrix.txt); ITK stores\n"
                            "# diag(-1,-1,1) applied on both sides of inv(A): LPS, model (fixed) -> fragment (moving)\n"
                            "#Transform 0\n"
                            "Transform: AffineTransform_double_3_3\n"
                            f"Parameters: {' '.join(numbers)}\n"
                            "FixedParameters: 0 0 0\n")


def write_document(path, document: dict) -> None:
    """Write a fit document as indented JSON, atomically."""
    atomic_write_text(path, json.dumps(document, indent=2) + "\n")


__all__ = ["FIT_POINTS", "FIT_TABLE", "FRAGMENT_FILES", "RAS_TO_LPS", "FitRecord", "FitSummary", "FragmentResult",
           "Shape", "fit_fragments", "fragment_sample", "model_cloud", "read_shape", "slicer_transform",
           "write_fragment_files", "write_matrix_text", "write_slicer_transform"]

