"""Building the whole report of a finished run: figures, tables, index.html."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import re
import shutil
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Union

import numpy as np

from morphoalign.collection.export import (
    OUTPUT_FOLDERS,
    PairRecord,
    SpecimenRecord,
    given_points,
    is_point_study,
    pair_records,
    specimen_records,
    write_records_csv,
)
from morphoalign.collection.pairs import effective_atol
from morphoalign.collection.request import is_partial_study
from morphoalign.collection.result import CollectionResult
from morphoalign.collection.sync import residual_neighbours
from morphoalign.errors import MorphoalignError, ParameterError
from morphoalign.registration.result import PairAlignment
from morphoalign.report import figures as fig
from morphoalign.report.backend import RenderBackend, probe_offscreen
from morphoalign.report.geometry import (
    Clustering,
    MDSResult,
    View,
    classical_mds,
    cluster_order,
    is_outline,
    open_side,
    plane_view,
    principal_frame,
    spread_choice,
    standard_views,
)
from morphoalign.report.html import MAX_PAIR_ROWS, Table, write_index
from morphoalign.report.style import FigureStyle

#: Folder of the report inside a run's output folder.
REPORT_FOLDER = "report"
#: Staging folder of a report being drawn (moved into place when complete).
_STAGING_FOLDER = ".report-staging"
#: The options a report was drawn with, beside it, so that a later rebuild
#: (after ``align`` resumes) draws the same pair at the same size.
SETTINGS_FILE = "settings.json"
#: Specimens chosen to spread over a collection (the overlay draws them one by one when it cannot draw all).
SHOWN_SPECIMENS = 7
#: Specimens of the landmarks figure.
LANDMARK_SPECIMENS = 4
#: Margin around the largest sampled extent when framing the gallery tiles:
#: farthest-point samples contain the mesh's extreme points up to a small
#: fraction of its size.
_FRAME_MARGIN = 1.12


@dataclass
class Figure:
    """A figure written to the report folder.

    Attributes
    ----------
    name : str
        Key, e.g. ``"gallery"``.
    path : Path
    title, caption : str
    """

    name: str
    path: Path
    title: str
    caption: str


@dataclass
class FigureProblem:
    """A figure that could not be made, and why (one line)."""

    name: str
    title: str
    reason: str


@dataclass
class ReportSummary:
    """What :func:`build_report` wrote.

    Attributes
    ----------
    report_dir : Path
        ``OUT/report``.
    index : Path
        ``OUT/report/index.html``.
    figures : list of Figure
        PNG files written, in page order.
    not_rendered : list of FigureProblem
        Figures that could not be made, with the reason.
    tables : list of Path
        CSV tables written beside the page.
    backend : RenderBackend
        Result of the off-screen rendering probe.
    notes : list of str
        Specimen-level remarks (e.g. a mesh file gone, drawn as points).
    seconds : float
        Wall-clock time of the build.
    """

    report_dir: Path
    index: Path
    figures: list[Figure]
    not_rendered: list[FigureProblem]
    tables: list[Path]
    backend: RenderBackend
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0


def safe_name(text: str) -> str:
    """``text`` with anything but letters, digits, ``.``, ``_`` and ``-`` replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text)


def _check_options(result: CollectionResult, dpi, size, pair) -> tuple[FigureStyle, tuple[str, str] | None]:
    if not isinstance(dpi, (int, np.integer)) or not 20 <= int(dpi) <= 1200:
        raise ParameterError("dpi", f"expected a whole number from 20 to 1200, got {dpi!r}")
    try:
        width, height = (float(v) for v in size)
    except (TypeError, ValueError):
        raise ParameterError("size", f"expected (width, height) in inches, got {size!r}") from None
    if not (1.0 <= width <= 60.0 and 1.0 <= height <= 60.0):
        raise ParameterError("size", f"width and height must be between 1 and 60 inches, got {width:g}x{height:g}")
    if len(result.specimens) < 2:
        raise MorphoalignError("report: the results hold fewer than two specimens")
    chosen = None
    if pair is not None:
        a, b = (str(s) for s in pair)
        for s in (a, b):
            if s not in result.specimens:
                raise ParameterError("pair", f"no specimen {s!r} in the results (have: {', '.join(result.specimens)})")
        if a == b:
            raise ParameterError("pair", f"needs two different specimens, got {a!r} twice")
        chosen = (a, b)
    return FigureStyle(dpi=int(dpi), size=(width, height)), chosen


def pair_alignment(result: CollectionResult, a: str, b: str) -> PairAlignment:
    """The stored alignment taking ``clouds[a]`` onto ``clouds[b]``, whichever
    order the pair is stored in."""
    if (a, b) in result.pairs:
        return result.pairs[(a, b)]
    if (b, a) in result.pairs:
        return result.pairs[(b, a)].reversed()
    raise ParameterError("pair", f"the results hold no alignment of {a} and {b}")


def median_pair(result: CollectionResult) -> tuple[str, str]:
    """A typical pair: the one of median Procrustes distance (the lower median; first in specimen order on
    ties)."""
    keys = sorted(result.pairs, key=lambda k: (result.pairs[k].energy, result.specimens.index(k[0]),
                                                 result.specimens.index(k[1])))
    if not keys:
        raise MorphoalignError("report: the results hold no pairwise alignments")
    return keys[(len(keys) - 1) // 2]


def default_pair(result: CollectionResult) -> tuple[str, str]:
    """The pair with the weakest certificate: largest gap, then most evaluations,
    then first in specimen order (deterministic)."""
    keys = sorted(result.pairs, key=lambda k: (-result.pairs[k].gap, -result.pairs[k].evaluations,
                                                 result.specimens.index(k[0]), result.specimens.index(k[1])))
    if not keys:
        raise MorphoalignError("report: the results hold no pairwise alignments")
    return keys[0]


def _load_surface(result: CollectionResult, out_dir: Path, sid: str) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Common-frame vertices (normalised units), faces wound for the common frame (or None) and a note.

    Reads the specimen's mesh file; when it is gone or changed, the run's
    ``aligned/ID.ply`` (common frame, original size, already wound); failing
    both, the sampled cloud is drawn as points.
    """
    from morphoalign.io.meshes import load_mesh

    scale = float(result.scales[sid])
    expected = result.parameters.get("sha256", {}) if isinstance(result.parameters.get("sha256"), dict) else {}
    problem = ""
    path = result.mesh_paths.get(sid)
    if path:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                mesh = load_mesh(path)
            if sid in expected and mesh.sha256 != expected[sid]:
                problem = "mesh file changed since alignment"
            else:
                return result.common_frame(sid, mesh.vertices), result.common_frame_faces(sid, mesh.faces), ""
        except MorphoalignError as exc:
            problem = f"mesh unreadable ({getattr(exc, 'reason', exc)})"
    else:
        problem = "no mesh path stored"
    folder, suffix = OUTPUT_FOLDERS["aligned"]
    aligned = out_dir / folder / f"{sid}{suffix}"
    if aligned.exists():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                mesh = load_mesh(aligned)
            return mesh.vertices / scale, mesh.faces, f"{problem}; drawn from {folder}/{sid}{suffix}"
        except MorphoalignError:
            pass
    cloud = result.sync.place(sid, result.clouds[sid])
    return cloud, None, f"{problem}; sampled points drawn"


@dataclass
class _Frame:
    """Views and framing shared by the gallery and the cloud figures.

    ``half_widths[k]`` / ``half_height``: half the visible width of view
    ``k`` / half the visible height of every view (normalised units), the
    largest extent over all specimens plus a margin; ``half_extent`` is the
    largest of them.
    """

    views: list[View]
    half_widths: list[float]
    half_height: float
    common_clouds: dict[str, np.ndarray]

    @property
    def half_extent(self) -> float:
        return max(max(self.half_widths), self.half_height)


def _frame(result: CollectionResult, out_dir: Path) -> _Frame:
    common = {s: result.sync.place(s, result.clouds[s]) for s in result.specimens}
    if result.dimension == 2:
        # A plane study is seen as it lies: no principal axes, no surface to read.
        views = [plane_view()]
        half = _FRAME_MARGIN * float(np.abs(np.concatenate(list(common.values()))).max())
        return _Frame(views=views, half_widths=[half], half_height=half, common_clouds=common)
    reference = result.sync.reference if result.sync.reference in common else result.specimens[0]
    # An open reference surface (a crown scanned without its base) is seen
    # from outside in the first view, with its outer side up in the others.
    vertices, faces, _ = _load_surface(result, out_dir, reference)
    toward = open_side(vertices, faces) if faces is not None else None
    views = standard_views(principal_frame(common[reference], toward=toward))
    stacked = np.concatenate(list(common.values()))
    widths = [_FRAME_MARGIN * float(np.abs(stacked @ v.right).max()) for v in views]
    height = _FRAME_MARGIN * max(float(np.abs(stacked @ v.up).max()) for v in views)
    return _Frame(views=views, half_widths=widths, half_height=height, common_clouds=common)


def _load_shape(result: CollectionResult, sid: str) -> tuple[np.ndarray, str]:
    """A point-set specimen's given points in the common frame (normalised units) and a note.

    Reads the specimen's point file; when it is gone or its points changed,
    the sampled cloud is drawn instead.
    """
    try:
        return result.common_frame(sid, given_points(result, sid)), ""
    except MorphoalignError as exc:
        problem = str(exc)
    return result.sync.place(sid, result.clouds[sid]), f"{problem}; sampled points drawn"


def _publish(staging: Path, report_dir: Path) -> None:
    """Move a finished report from ``staging`` into ``report_dir``.

    Each file is moved with ``os.replace`` (atomic), ``index.html`` last, and
    only then are the previous report's figures that the new one does not
    have removed; files of the user's own in ``report_dir`` are left alone.
    """
    new_files = sorted(p.name for p in staging.iterdir() if p.is_file())
    for name in sorted(new_files, key=lambda n: n == "index.html"):
        os.replace(staging / name, report_dir / name)
    patterns = ([spec.pattern or spec.filename for spec in FIGURES + PLANE_FIGURES] + [name for name, _ in _TABLE_FILES]
                + ["index.html", SETTINGS_FILE])
    for pattern in patterns:
        for old in report_dir.glob(pattern):
            if old.is_file() and old.name not in new_files:
                old.unlink()
    shutil.rmtree(staging, ignore_errors=True)


# ---------------------------------------------------------------- the report's data, computed once


@dataclass
class ChosenPair:
    """The pair shown in the correspondence and convergence figures, and why.

    Attributes
    ----------
    a, b : str
        The alignment takes ``a``'s cloud onto ``b``'s.
    alignment : PairAlignment
    reason : str
        Why this pair (shown in the captions).
    """

    a: str
    b: str
    alignment: PairAlignment
    reason: str


@dataclass
class ReportData:
    """Everything the report shows, computed once from a :class:`CollectionResult`.

    Attributes
    ----------
    result : CollectionResult
    out_dir : Path
        The run's output folder.
    ids : list of str
    reference : str
    mirrored : list of bool
        Per specimen, in ``ids`` order.
    rtol : float or None
        The run's relative tolerance (None when zero or unknown).
    pair : ChosenPair
        The pair of the correspondence figure (default: a typical one).
    certificate_pair : ChosenPair
        The pair of the single-pair convergence figure (default: the weakest
        certificate).
    shown : list of str
        A few specimens spread over the collection (the reference first),
        drawn one by one where all cannot be.
    pairs : list of PairRecord
        Every pair, in specimen order (the pairs table).
    specimens : list of SpecimenRecord
        Every specimen (the specimens table).
    frame : _Frame
        Views and framing of the cloud figures and the gallery.
    clustering : Clustering
    mds : MDSResult
    tree : list of (int, int)
        Minimum spanning tree edges as positions in ``ids``.
    notes : list of str
        Specimen-level remarks gathered while drawing (a mesh gone, ...).
    """

    result: CollectionResult
    out_dir: Path
    ids: list[str]
    reference: str
    mirrored: list[bool]
    rtol: float | None
    pair: ChosenPair
    certificate_pair: ChosenPair
    shown: list[str]
    pairs: list[PairRecord]
    specimens: list[SpecimenRecord]
    frame: _Frame
    clustering: Clustering
    mds: MDSResult
    tree: list[tuple[int, int]]
    notes: list[str] = field(default_factory=list)


def report_data(result: CollectionResult, out_dir: Path, pair: tuple[str, str] | None = None) -> ReportData:
    """Compute the report's data; ``pair`` as checked by :func:`_check_options` (None: the default pair)."""
    ids = list(result.specimens)
    if pair is None:
        typical = ChosenPair(*median_pair(result), None, "a typical pair: the one of median Procrustes distance")
        weakest = ChosenPair(*default_pair(result), None, "the pair with the largest optimality gap")
    else:
        typical = weakest = ChosenPair(*pair, None, "the pair asked for")
    typical.alignment = pair_alignment(result, typical.a, typical.b)
    weakest.alignment = pair_alignment(result, weakest.a, weakest.b)
    rtol = result.parameters.get("rtol")
    position = {s: k for k, s in enumerate(ids)}
    distances = np.asarray(result.distances, dtype=float)
    reference = result.sync.reference if result.sync.reference in position else ids[0]
    return ReportData(
        result=result,
        out_dir=Path(out_dir),
        ids=ids,
        reference=result.sync.reference,
        mirrored=[bool(result.sync.mirrored.get(s, False)) for s in ids],
        rtol=float(rtol) if isinstance(rtol, (int, float)) and rtol > 0 else None,
        pair=typical,
        certificate_pair=weakest,
        shown=[ids[k] for k in spread_choice(distances, position[reference], SHOWN_SPECIMENS)],
        pairs=sorted(pair_records(result), key=lambda r: (position[r.a], position[r.b])),
        specimens=specimen_records(result),
        frame=_frame(result, Path(out_dir)),
        clustering=cluster_order(distances),
        mds=classical_mds(distances, 2),
        tree=sorted((min(position[u], position[v]), max(position[u], position[v])) for u, v in result.mst_edges),
    )


# ---------------------------------------------------------------- figures as data


Text = Union[str, Callable[[ReportData], str]]


@dataclass(frozen=True)
class FigureSpec:
    """One figure of the report.

    Attributes
    ----------
    name : str
        Key, e.g. ``"gallery"``; the list :data:`FIGURES` gives the page order.
    filename, title, caption : str or callable
        Text, or a function of the :class:`ReportData` giving it.
    draw : callable
        ``draw(data, style, path)`` writes the PNG.
    needs_rendering : bool
        Needs the off-screen OpenGL backend (drawn last, after the probe).
    pattern : str
        Glob of this figure's files whatever the data (when ``filename`` is
        a function), so that a new report replaces an old one's.
    applies : callable, optional
        ``applies(data)``: whether the report has this figure (default: always).
    """

    name: str
    filename: Text
    title: Text
    caption: Text
    draw: Callable[[ReportData, FigureStyle, Path], None]
    needs_rendering: bool = False
    pattern: str = ""
    applies: Callable[[ReportData], bool] | None = None

    def text(self, attribute: str, data: ReportData) -> str:
        value = getattr(self, attribute)
        return value(data) if callable(value) else value


def _draw_gallery(data: ReportData, style: FigureStyle, path: Path) -> None:
    from morphoalign.report.render import TileMesh, render_tiles

    frame = data.frame
    pages = fig.gallery_pages(len(data.ids))
    # One layout for every page (the tiles of one render stream share their sizes); the last page only has
    # fewer rows.
    layout = fig.gallery_layout(len(pages[0]), frame.half_widths, frame.half_height, style)
    tile_notes: list[str] = []

    def tiles():
        for s in data.ids:
            vertices, faces, note = _load_surface(data.result, data.out_dir, s)
            tile_notes.append("points only" if faces is None else "")
            if note:
                data.notes.append(f"{s}: {note.lstrip('; ')}")
            yield TileMesh(vertices=vertices, faces=faces)

    rows = render_tiles(tiles(), frame.views, parallel_scale=frame.half_height, sizes=layout.sizes)
    for number, page in enumerate(pages, start=1):
        page_layout = dataclasses.replace(layout, rows=math.ceil(len(page) / layout.columns))
        page_rows = list(itertools.islice(rows, len(page)))
        fig.gallery_figure(page_rows, data.ids[page.start:page.stop], data.mirrored[page.start:page.stop],
                           tile_notes[page.start:page.stop], [v.name for v in frame.views], data.reference,
                           page_layout, style, path.with_name(fig.gallery_page_file(path.name, number)))


def residual_pairs(data: ReportData) -> str:
    """Which pairs a specimen's synchronisation residual is the median over, in words (the certified ones when
    any is, as :func:`morphoalign.collection.sync.synchronise` chooses them)."""
    if any(r.certified for r in data.pairs):
        return "closest certified pairs"
    return "closest pairs (none is certified, so the residuals rest on unproven alignments)"


def _gallery_entries(entries: list[tuple[str, str, str]], folder: Path) -> list[tuple[str, str, str]]:
    """The page's gallery entry, and one per further page of the gallery found in ``folder``."""
    expanded = []
    for name, title, caption in entries:
        expanded.append((name, title, caption))
        if name != GALLERY_FILE:
            continue
        more = []
        while (folder / fig.gallery_page_file(name, len(more) + 2)).exists():
            more.append(fig.gallery_page_file(name, len(more) + 2))
        if more:
            pages = len(more) + 1
            expanded[-1] = (name, f"{title} (page 1 of {pages}, {fig.GALLERY_PAGE} specimens a page)", caption)
            expanded += [(page, f"{title} (page {k} of {pages})", "") for k, page in enumerate(more, start=2)]
    return expanded


def _draw_overlay(data: ReportData, style: FigureStyle, path: Path) -> None:
    fig.overlay_figure([data.frame.common_clouds[s] for s in data.ids], data.ids, data.reference, data.frame.views,
                       data.frame.half_extent, style, path, shown=[data.ids.index(s) for s in data.shown])


def _draw_outlines(data: ReportData, style: FigureStyle, path: Path) -> None:
    shapes = []
    for s in data.ids:
        shape, note = _load_shape(data.result, s) if is_point_study(data.result) else (data.frame.common_clouds[s], "")
        if note:
            data.notes.append(f"{s}: {note}")
        shapes.append(shape)
    half = _FRAME_MARGIN * max(float(np.abs(x).max()) for x in shapes)
    fig.outlines_figure(shapes, [is_outline(x) for x in shapes], data.ids, data.reference, half, style, path,
                        shown=[data.ids.index(s) for s in data.shown])


def _pair_in_common_frame(data: ReportData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The chosen pair in the common frame: ``a``'s cloud moved onto ``b`` by the pair's motion, then both by
    ``b``'s frame, ``b``'s cloud, and the pair's matching (``-1``: unmatched)."""
    result, chosen = data.result, data.pair
    p = np.asarray(result.clouds[chosen.a], dtype=float)
    q = np.asarray(result.clouds[chosen.b], dtype=float)
    moved = result.sync.place(chosen.b, chosen.alignment.apply(p))
    return moved, result.sync.place(chosen.b, q), np.asarray(chosen.alignment.permutation)


def _draw_pair(data: ReportData, style: FigureStyle, path: Path) -> None:
    chosen = data.pair
    moved, target, permutation = _pair_in_common_frame(data)
    rows = np.flatnonzero(permutation >= 0)
    fig.pair_figure(moved[rows], target[permutation[rows]], (chosen.a, chosen.b), chosen.alignment,
                    data.frame.views[:2], data.frame.half_extent, style, path)


def _draw_unmatched(data: ReportData, style: FigureStyle, path: Path) -> None:
    moved, target, permutation = _pair_in_common_frame(data)
    fig.unmatched_figure(moved, target, permutation, (data.pair.a, data.pair.b), data.pair.alignment,
                         data.frame.views[:2], data.frame.half_extent, style, path)


def _has_unmatched(data: ReportData) -> bool:
    return data.pair.alignment.matches < len(data.pair.alignment.permutation)


def _draw_distances(data: ReportData, style: FigureStyle, path: Path) -> None:
    fig.distance_figure(np.asarray(data.result.distances, dtype=float), data.ids, data.clustering, style, path)


def _draw_mds(data: ReportData, style: FigureStyle, path: Path) -> None:
    fig.mds_figure(data.mds, data.ids, data.tree, data.reference, data.mirrored, style, path,
                   outliers=list(data.result.sync.outliers))


def _draw_landmarks(data: ReportData, style: FigureStyle, path: Path) -> None:
    fig.landmarks_figure(data.result.landmarks, data.shown[:LANDMARK_SPECIMENS], data.reference, data.frame.views[0],
                         data.frame.half_extent, style, path)


def _draw_residuals(data: ReportData, style: FigureStyle, path: Path) -> None:
    sync = data.result.sync
    fig.residuals_figure(sync.residuals, sync.edge_residuals, sync.threshold, list(sync.outliers), style, path)


def _draw_convergence_pair(data: ReportData, style: FigureStyle, path: Path) -> None:
    chosen = data.certificate_pair
    fig.convergence_pair_figure(chosen.alignment, (chosen.a, chosen.b), data.rtol, style, path)


def _draw_convergence_summary(data: ReportData, style: FigureStyle, path: Path) -> None:
    keys = [(r.a, r.b) for r in data.pairs]
    fig.convergence_summary_figure([data.result.pairs[k] for k in keys], data.rtol, style, path)


def _pair_file(prefix: str, which: str = "pair") -> Callable[[ReportData], str]:
    def name(data: ReportData) -> str:
        chosen = getattr(data, which)
        return f"{prefix}_{safe_name(chosen.a)}_{safe_name(chosen.b)}.png"
    return name


def _overlay_caption(data: ReportData) -> str:
    if len(data.ids) <= fig.OVERLAY_SPECIMENS:
        return ("All sampled point clouds after synchronisation, superimposed and coloured by specimen (reference in "
                "black), seen along the reference's principal axes.")
    return (f"The density of all {len(data.ids)} sampled clouds after synchronisation (grey), with the reference "
            f"(black) and {len(data.shown) - 1} specimens chosen to spread over the collection (farthest from each "
            "other in Procrustes distance) drawn in colour, seen along the reference's principal axes.")


#: The gallery's (first page's) file; further pages are :func:`~morphoalign.report.figures.gallery_page_file`.
GALLERY_FILE = "gallery.png"

#: The report's figures, in page order.
FIGURES = (
    FigureSpec(
        "gallery", GALLERY_FILE, "Alignment gallery",
        "Every specimen's mesh in the common frame (unit centroid size), seen along the reference's three "
        "principal axes with the same scale and lighting. Mirrored specimens (reflected relative to the reference) "
        "are labelled in vermillion with a dashed frame; the reference is in bold.",
        _draw_gallery, needs_rendering=True, pattern="gallery*.png"),
    FigureSpec("overlay", "overlay.png", "Sampled clouds in the common frame", _overlay_caption, _draw_overlay),
    FigureSpec(
        "pair", _pair_file("pair"), lambda d: f"Correspondences of {d.pair.a} and {d.pair.b}",
        lambda d: f"{d.pair.a} aligned onto {d.pair.b} by their pairwise optimum (blue) over {d.pair.b} (orange), "
                  f"{d.pair.reason}; each segment joins a point to its match, coloured by its length (viridis: dark "
                  "= short), seen along the reference's first two principal axes.",
        _draw_pair, pattern="pair_*.png"),
    FigureSpec(
        "unmatched", _pair_file("unmatched"), lambda d: f"Unmatched points of {d.pair.a} and {d.pair.b}",
        lambda d: f"The same pair with the points its partial matching leaves out ({d.pair.alignment.matches} of "
                  f"{len(d.pair.alignment.permutation)} points matched, overlap "
                  f"{float(d.result.parameters.get('overlap', 1.0)):g}): {d.pair.a} aligned (blue) and {d.pair.b} "
                  "(orange), matched points small and pale, unmatched ones large with a dark edge (vermillion for "
                  f"{d.pair.b}). Damage, missing parts and debris should show up here, not in the matches.",
        _draw_unmatched, pattern="unmatched_*.png", applies=_has_unmatched),
    FigureSpec(
        "distances", "distances.png", "Distance matrix",
        lambda d: ("Procrustes distances sqrt(E)" if not is_partial_study(d.result.parameters) else
                   "Distances sqrt(E n / n_p) of the partial matchings (no metric)")
        + " between all specimens, rows and columns ordered by average-linkage hierarchical clustering "
          "(dendrogram on the left).",
        _draw_distances),
    FigureSpec(
        "mds", "mds.png", "Classical MDS",
        lambda d: "Classical multidimensional scaling of the distance matrix with the minimum spanning tree (grey) "
                  "used for the landmark correspondences."
                  + ("" if len(d.ids) <= fig.MDS_ALL_LABELS else
                     " Named: the reference, the outliers and the specimens at the edge of the plot; every "
                     "specimen's coordinates are in mds.csv."),
        _draw_mds),
    FigureSpec(
        "landmarks", "landmarks.png", "Pseudo-landmarks by index",
        lambda d: f"The exported pseudo-landmarks of {min(len(d.shown), LANDMARK_SPECIMENS)} specimens spread over the "
                  "collection (the reference first), in the common frame: each landmark is coloured by where it lies "
                  f"on the reference and landmarks 1 to {fig.NAMED_LANDMARKS} are numbered, so the same number and "
                  "colour should sit on the same part of every specimen. Check this before gpagen.",
        _draw_landmarks),
    FigureSpec(
        "residuals", "residuals.png", "Synchronisation residuals",
        lambda d: "Left: each specimen's synchronisation residual, the (lower) median angle by which its "
                  f"{residual_pairs(d)} ({residual_neighbours(len(d.ids))} of them) disagree with the synchronised "
                  "frames, "
                  f"sorted, against the outlier threshold of {d.result.sync.threshold:.3g} degrees. Right: the "
                  "disagreement of every pair (between very different shapes, optimal alignments need not agree).",
        _draw_residuals),
    FigureSpec(
        "convergence_pair", _pair_file("convergence", "certificate_pair"),
        lambda d: f"Convergence of {d.certificate_pair.a} and {d.certificate_pair.b}",
        lambda d: "Upper bound (best energy found) and certified lower bound against the cumulative number of "
                  "evaluations of F(R) = min over permutations of E(R, pi); the relative gap; and evaluations per "
                  "round of the search (as in Figure 1 of Dym and Kovalsky, 2019; the seed's evaluations in their "
                  f"own bar before round 0), for {d.certificate_pair.reason}.",
        _draw_convergence_pair, pattern="convergence_*_*.png"),
    FigureSpec(
        "convergence_summary", "convergence_summary.png", "Certificates over all pairs",
        "Relative gap against evaluations for every pair (uncertified in vermillion), evaluations per round "
        "(median in blue) and each pair's final gap against its total work.",
        _draw_convergence_summary),
)


def _plane_spec(name: str, **changes) -> FigureSpec:
    """The 3D figure ``name`` as a plane study draws it (a caption without principal axes, say)."""
    return dataclasses.replace(next(spec for spec in FIGURES if spec.name == name), **changes)


#: The figures of a plane (2D) study, in page order: its specimens drawn as they lie instead of rendered meshes
#: and clouds seen along principal axes; nothing needs OpenGL.
PLANE_FIGURES = (
    FigureSpec(
        "outlines", "outlines.png", "Specimens in the common frame",
        lambda d: "Every specimen's given points after synchronisation (unit centroid size), superimposed: a closed "
                  "line where the points trace an outline, dots for landmark sets; the reference in black"
                  + ("." if len(d.ids) <= fig.OVERLAY_SPECIMENS else
                     f", {len(d.shown) - 1} specimens chosen to spread over the collection in colour, the others grey.")
                  + (" Notes: " + "; ".join(d.notes) + "." if d.notes else ""),
        _draw_outlines),
    _plane_spec(
        "pair",
        caption=lambda d: f"{d.pair.a} aligned onto {d.pair.b} by their pairwise optimum (blue) over {d.pair.b} "
                          f"(orange), {d.pair.reason}; each segment joins a sampled point to its match, coloured by "
                          "its length (viridis: dark = short), in the common frame."),
    *(spec for spec in FIGURES if spec.name in ("distances", "mds")),
    _plane_spec(
        "landmarks",
        caption=lambda d: f"The exported pseudo-landmarks of {min(len(d.shown), LANDMARK_SPECIMENS)} specimens spread "
                          "over the collection (the reference first), in the common frame: each landmark is coloured "
                          f"by where it lies on the reference and landmarks 1 to {fig.NAMED_LANDMARKS} are numbered, "
                          "so the same number and colour should sit on the same part of every specimen."),
    *(spec for spec in FIGURES if spec.name in ("residuals", "convergence_pair", "convergence_summary")),
)


def figure_specs(result: CollectionResult) -> tuple[FigureSpec, ...]:
    """The figures of ``result``'s report: :data:`PLANE_FIGURES` for a 2D study, else :data:`FIGURES`."""
    return PLANE_FIGURES if result.dimension == 2 else FIGURES


def _draw_figures(
    data: ReportData, style: FigureStyle, folder: Path, specs, backend: Callable[[], RenderBackend]
) -> tuple[list[Figure], list[FigureProblem]]:
    """Draw every spec into ``folder``: a figure that fails is reported, never raised.

    Specs that need rendering are drawn last, so that ``backend()`` (which
    waits for the probe) is called as late as possible.
    """
    written: list[Figure] = []
    problems: list[FigureProblem] = []
    order = sorted(specs, key=lambda spec: spec.needs_rendering)
    for spec in order:
        title = spec.text("title", data)
        if spec.needs_rendering:
            found = backend()
            if not found.available:
                problems.append(FigureProblem(spec.name, title, found.reason))
                continue
        path = folder / spec.text("filename", data)
        try:
            spec.draw(data, style, path)
        except Exception as exc:  # one broken figure must not cost the others
            if path.exists():
                path.unlink()
            problems.append(FigureProblem(spec.name, title, f"{type(exc).__name__}: {exc}".splitlines()[0][:300]))
            continue
        written.append(Figure(spec.name, path, title, spec.text("caption", data)))
    page = [spec.name for spec in specs]
    written.sort(key=lambda f: page.index(f.name))
    problems.sort(key=lambda p: page.index(p.name))
    return written, problems


# ---------------------------------------------------------------- the page


#: Columns of the page's pair tables: ``(PairRecord field, heading)``.
_PAIR_TABLE = (("a", "a"), ("b", "b"), ("energy", "energy E"), ("distance", "distance"),
               ("lower_bound", "lower bound"), ("gap", "gap"), ("relative_gap", "relative gap"),
               ("certified", "certified"), ("reflection", "reflection"), ("evaluations", "evaluations"),
               ("depths", "depths"), ("seconds", "seconds"))
_SPECIMEN_TABLE = (("specimen", "specimen"), ("reference", "reference"), ("mirrored", "mirrored"),
                   ("residual_degrees", "sync residual (degrees)"), ("outlier", "outlier"),
                   ("centroid_size", "centroid size"))


def _rows(records, columns) -> list[list]:
    return [[getattr(r, name) for name, _ in columns] for r in records]


def page_tables(data: ReportData) -> list[Table]:
    """The page's tables: uncertified pairs, pairs by gap (at most ``MAX_PAIR_ROWS``), specimens."""
    by_gap = sorted(data.pairs, key=lambda r: -r.gap)
    shown = by_gap[:MAX_PAIR_ROWS]
    all_uncertified = [r for r in by_gap if not r.certified]
    uncertified = all_uncertified[:MAX_PAIR_ROWS]
    headings = [heading for _, heading in _PAIR_TABLE]
    sync = data.result.sync
    return [
        Table("Uncertified pairs", headings, _rows(uncertified, _PAIR_TABLE), [True] * len(uncertified),
              "Pairs whose optimality gap did not reach the tolerance: their energy is an upper bound only"
              + (f" ({len(uncertified)} of {len(all_uncertified)} shown, largest gaps first; all in pairs.csv)."
                 if len(all_uncertified) > len(uncertified) else ".")),
        Table("Pairs by gap", headings, _rows(shown, _PAIR_TABLE), [not r.certified for r in shown],
              f"Largest gaps first ({len(shown)} of {len(data.pairs)} pairs; all in pairs.csv)."),
        Table("Specimens", [heading for _, heading in _SPECIMEN_TABLE], _rows(data.specimens, _SPECIMEN_TABLE),
              [r.mirrored or r.outlier for r in data.specimens],
              "Synchronisation residual (degrees): the (lower) median, over a specimen's "
              + residual_pairs(data) + ", of "
              "the angle by which the pair's alignment disagrees with the synchronised frames (the angle of "
              f"T_i^T T_j R_ij); above {sync.threshold:.3g} degrees the specimen is an outlier. Mirrored: the "
              "specimen's transform to the common frame is a reflection."),
    ]


def page_summary(data: ReportData) -> list[tuple[str, object]]:
    """The key numbers shown first on the page, as ``(label, value)``."""
    records, sync = data.pairs, data.result.sync
    uncertified = sum(not r.certified for r in records)
    worst = max(records, key=lambda r: r.gap, default=None)
    seconds = [r.seconds for r in records]
    residuals = sync.residuals
    return [
        ("specimens", len(data.ids)),
        ("pairs", len(records)),
        ("certified pairs", f"{len(records) - uncertified} of {len(records)}"
         + (f" ({uncertified} NOT certified)" if uncertified else "")),
        ("largest gap", f"{worst.gap:.3g} ({worst.a}, {worst.b})" if worst else "-"),
        ("reference", data.reference),
        ("synchronisation", sync.method),
        ("mirrored specimens", ", ".join(s for s, m in zip(data.ids, data.mirrored) if m) or "none"),
        ("synchronisation outliers", ", ".join(sync.outliers) or "none"),
        ("largest synchronisation residual",
         f"{max(residuals.values()):.3g} degrees (outliers above {sync.threshold:.3g} degrees)" if residuals else "-"),
        ("synchronisation warnings", "; ".join(sync.warnings) or "none"),
        ("pair solving time (sum over pairs)", f"{sum(seconds):.2f} s"),
        ("pair solving time (mean / max per pair)",
         f"{np.mean(seconds):.3f} s / {max(seconds):.3f} s" if seconds else "-"),
        ("evaluations of F (total)", int(sum(r.evaluations for r in records))),
    ]


_METHODS = {"qbnb": "qbnb (certified global optimum)",
            "local": "local (auto3dgm's principal-axis starts; no certificate)",
            "rpm-htb": "rpm-htb (Lian and Zuo's branch and bound, stopped by depth)"}


_CORRESPONDENCES = {
    "given": "given: point i of every specimen is the same landmark, in the file's order (as gpagen); mirror images "
             "found from the determinant. For outlines or semilandmarks, run a new study with --correspondence search",
    "search points": "search: the certified optimum over all correspondences. For homologous landmarks in one order, "
                     "run a new study with --correspondence given",
    "search": "search: the certified optimum over all correspondences of the sampled points",
}


def page_parameters(result: CollectionResult) -> dict[str, str]:
    """The run's parameters as a user would say them (``reference: medoid (alpha_03)``, ``time limit: none``)."""
    p = dict(result.parameters)
    said: dict[str, str] = {}
    overlap = float(p.pop("overlap", 1.0))
    if "points" in p and p.get("inputs") == "points":
        # Point files are sampled from their own points: sampling mode and seed play no part.
        for key in ("sampling", "seed", "inputs"):
            p.pop(key, None)
        said["points per specimen"] = f"{p.pop('points')} (the given points, farthest-point sampled when more)"
    if "points" in p:
        said["points per specimen"] = f"{p.pop('points')} ({p.pop('sampling', 'surface')} sampling, seed {p.pop('seed', 0)})"
    correspondence = p.pop("correspondence", "search")
    said["correspondence"] = _CORRESPONDENCES[correspondence if correspondence == "given" else
                                              "search points" if is_point_study(result) else "search"]
    if correspondence == "given":
        # Closed-form Procrustes: the search options played no part.
        for key in ("method", "bound"):
            p.pop(key, None)
        said["method"] = "Procrustes with the points' own order (closed form, exact); frames by generalised Procrustes"
    if "method" in p:
        said["method"] = _METHODS.get(p["method"], str(p["method"]))
        p.pop("method")
    if "bound" in p:
        said["cube bound"] = str(p.pop("bound"))
    if "rtol" in p:
        said["relative tolerance (rtol)"] = f"{p.pop('rtol'):g}"
    if "atol" in p:
        atol = p.pop("atol")
        said["absolute tolerance (atol)"] = (f"the assignment kernel's resolution ({effective_atol(None):g})"
                                             if atol is None else f"{atol:g}")
    if "reflection" in p:
        said["reflections"] = "allowed (rotations and mirror images)" if p.pop("reflection") else "not allowed"
    if "time_limit" in p:
        limit = p.pop("time_limit")
        said["time limit"] = "none" if limit is None else f"{limit:g} s per pair"
    if is_partial_study(result.parameters):
        from morphoalign.registration.partial.align import matches_for

        points = len(next(iter(result.clouds.values()))) if result.clouds else 0
        said["matched fraction (overlap)"] = (f"{overlap:g}: {matches_for(overlap, points)} of {points} points matched "
                                              "per pair; distances sqrt(E n / n_p), not a metric")
    chosen = p.pop("reference", None)
    medoid = "medoid of the complete specimens" if result.damaged else "medoid"
    said["reference"] = f"{result.sync.reference} (chosen)" if chosen else f"{medoid} ({result.sync.reference})"
    if result.damaged:
        said["damaged"] = ", ".join(result.damaged) + " (less of their partners' surface lands on them: leaves of the "\
            "landmark tree, never the default reference)"
    p.pop("sync", None)
    said["synchronisation"] = result.sync.method
    said["landmark frame"] = str(p.pop("landmark_frame", None) or "common")
    if "input" in p:
        said["input folder"] = str(p.pop("input"))
    p.pop("input_from_out", None)
    hashes = p.pop("sha256", None)
    if isinstance(hashes, dict) and is_point_study(result):
        said["point-set specimens"] = f"{len(hashes)} (their points are checked when the report reads them)"
    elif isinstance(hashes, dict):
        said["mesh files"] = f"{len(hashes)} (their content hashes are checked when the report reads them)"
    said.update({k: str(v) for k, v in sorted(p.items())})
    return said


@dataclass(frozen=True)
class MDSRecord:
    """One row of ``mds.csv``: a specimen's classical MDS coordinates (the MDS figure's points)."""

    specimen: str
    mds_1: float
    mds_2: float


#: CSV tables written beside the page: ``(file, description)``.
_TABLE_FILES = (("pairs.csv", "every pair's energy, bounds, gap and work"),
                ("specimens.csv", "mirroring, synchronisation residual and centroid size of each specimen"),
                ("mds.csv", "every specimen's coordinates in the MDS figure"))


def _write_page(data: ReportData, figures: list[Figure], problems: list[FigureProblem], folder: Path) -> list[Path]:
    """Write the CSV tables and ``index.html`` into ``folder``; returns the tables' paths."""
    tables = [folder / name for name, _ in _TABLE_FILES]
    write_records_csv(tables[0], data.pairs)
    write_records_csv(tables[1], data.specimens)
    write_records_csv(tables[2], [MDSRecord(s, float(x), float(y)) for s, (x, y) in
                                  zip(data.ids, data.mds.coordinates[:, :2])])
    entries = [(f.path.name, f.title, f.caption) for f in figures if f.path.exists()]
    if data.notes:
        entries = [(n, t, c + " Notes: " + "; ".join(data.notes) + ".") if n == GALLERY_FILE else (n, t, c)
                   for n, t, c in entries]
    entries = _gallery_entries(entries, folder)
    write_index(
        folder / "index.html",
        title="morphoalign report",
        lead=f"{len(data.ids)} specimens, {len(data.pairs)} pairs, common frame of {data.reference}. "
             "Energies are on normalised clouds (unit centroid size), so E lies in [0, 4] and distance = sqrt(E)."
             + (f" {sum(data.mirrored)} specimens are mirrored relative to the reference: their best alignment to "
                "it is a reflection. When a whole species comes out mirrored, the mirror images of its shapes fit "
                "the reference's species better than the shapes themselves (as between the synthetic species of "
                "sample_meshes); aligning without reflections searches rotations only." if any(data.mirrored) else ""),
        summary=page_summary(data),
        figures=entries,
        not_rendered=[(p.title, p.reason) for p in problems],
        tables=page_tables(data),
        parameters=page_parameters(data.result),
        downloads=list(_TABLE_FILES),
    )
    return tables


# ---------------------------------------------------------------- the driver


def previous_settings(out_dir, result: CollectionResult | None = None) -> dict:
    """The options (``pair``, ``dpi``, ``size``) the last report in ``out_dir`` was drawn with, as keyword
    arguments of :func:`build_report`; a pair whose specimens ``result`` no longer holds is left out."""
    path = Path(out_dir) / REPORT_FOLDER / SETTINGS_FILE
    try:
        settings = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    chosen = {}
    if isinstance(settings.get("dpi"), int):
        chosen["dpi"] = settings["dpi"]
    if isinstance(settings.get("size"), list) and len(settings["size"]) == 2:
        chosen["size"] = tuple(float(v) for v in settings["size"])
    pair = settings.get("pair")
    if isinstance(pair, list) and len(pair) == 2 and (result is None or set(pair) <= set(result.specimens)):
        chosen["pair"] = tuple(pair)
    return chosen


def build_report(
    result: CollectionResult,
    out_dir,
    *,
    dpi: int = 150,
    size: tuple[float, float] = (8.0, 6.0),
    pair: tuple[str, str] | None = None,
    probe: Callable[[], RenderBackend] | None = None,
) -> ReportSummary:
    """Write the report of a finished run to ``out_dir/report``.

    Figures (PNG, :data:`FIGURES`): the alignment gallery (meshes rendered
    off-screen, needs OpenGL), the overlay of all sampled clouds, one pair
    with correspondence lines, the clustered distance heatmap with its
    dendrogram, the classical MDS with the minimum spanning tree, the
    convergence of one pair and over all pairs. Tables (CSV and in the
    page): every pair's bounds and gap, every specimen's mirroring and
    synchronisation residual. ``index.html`` shows all of it and names each
    figure that could not be made, and why.

    Parameters
    ----------
    result : CollectionResult
    out_dir : path-like
        The run's output folder ``OUT``; the report goes to ``OUT/report``.
    dpi : int
        Pixels per inch of the PNG files.
    size : (float, float)
        Width and height in inches of a single-panel figure (the gallery
        keeps the width and grows in height with the number of specimens).
    pair : (str, str), optional
        Specimens of the pair figure and the single-pair convergence plot;
        default: the pair with the largest gap.
    probe : callable, optional
        Returns the :class:`RenderBackend`; default
        :func:`morphoalign.report.backend.probe_offscreen`.

    Returns
    -------
    ReportSummary

    Raises
    ------
    ParameterError
        Bad ``dpi``, ``size`` or ``pair``. A figure that fails to draw is
        reported in the summary and the page, never raised.

    Notes
    -----
    Everything is drawn in a staging folder and moved into place at the end
    (:func:`_publish`), so an interrupted run leaves the previous report
    whole. Cost: ``O(N^2)`` table rows plus one render per specimen and
    view; a few seconds for ten specimens.
    """
    started = time.perf_counter()
    style, chosen = _check_options(result, dpi, size, pair)
    out_dir = Path(out_dir)
    final_dir = out_dir / REPORT_FOLDER
    staging = out_dir / _STAGING_FOLDER
    try:
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        final_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MorphoalignError(f"{final_dir}: cannot create the report folder ({exc.strerror or exc})") from None
    specs = figure_specs(result)
    if not any(spec.needs_rendering for spec in specs):
        # Nothing to render (a plane study): no OpenGL probe either.
        probe = probe or (lambda: RenderBackend(available=False, window="", reason="no figure needs rendering"))
    # The probe (a child process) runs while the figures that need no OpenGL are drawn.
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(probe or probe_offscreen)

        def backend() -> RenderBackend:
            try:
                return pending.result()
            except Exception as exc:  # a custom probe that fails means: no rendering
                return RenderBackend(available=False, window="",
                                     reason=f"rendering probe failed ({type(exc).__name__}: {exc})")

        data = report_data(result, out_dir, chosen)
        specs = [spec for spec in specs if spec.applies is None or spec.applies(data)]
        figures, problems = _draw_figures(data, style, staging, specs, backend)
        found = backend()
    tables = _write_page(data, figures, problems, staging)
    settings = {"pair": list(chosen) if chosen else None, "dpi": style.dpi, "size": list(style.size)}
    (staging / SETTINGS_FILE).write_text(json.dumps(settings, indent=2) + "\n", encoding="utf-8")
    _publish(staging, final_dir)
    return ReportSummary(
        report_dir=final_dir,
        index=final_dir / "index.html",
        figures=[dataclasses.replace(f, path=final_dir / f.path.name) for f in figures],
        not_rendered=problems,
        tables=[final_dir / t.name for t in tables],
        backend=found,
        notes=data.notes,
        seconds=time.perf_counter() - started,
    )
