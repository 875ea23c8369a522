"""Building the whole report of a finished run: figures, tables, index.html."""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import re
import shutil
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from morphoalign.collection.result import CollectionResult
from morphoalign.errors import MorphoalignError
from morphoalign.registration.result import PairAlignment
from morphoalign.report import figures as fig
from morphoalign.report.backend import RenderBackend, probe_offscreen
from morphoalign.report.geometry import (
    View,
    classical_mds,
    cluster_order,
    open_side,
    principal_frame,
    spanning_tree_edges,
    standard_views,
    to_common_frame,
)
from morphoalign.report.html import MAX_PAIR_ROWS, Table, write_index
from morphoalign.report.style import FigureStyle

#: Folder of the report inside a run's output folder.
REPORT_FOLDER = "report"
#: Files of earlier reports removed before writing a new one, so the page
#: never shows a stale figure.
_STAGING_FOLDER = ".report-staging"
_OWN_PATTERNS = ("gallery.png", "overlay.png", "distances.png", "mds.png", "convergence_summary.png",
                 "pair_*.png", "convergence_*.png", "pairs.csv", "specimens.csv", "index.html")
#: Order of the figures in the page.
_PAGE_ORDER = ("gallery", "overlay", "pair", "distances", "mds", "convergence_pair", "convergence_summary")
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


def parse_size(text: str) -> tuple[float, float]:
    """``"WxH"`` (inches, e.g. ``"8x6"`` or ``"7.5x5"``) -> ``(W, H)``.

    Raises
    ------
    MorphoalignError
        Naming ``--size`` when the text is not two positive numbers joined by ``x``.
    """
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*[xX\u00d7]\s*(\d+(?:\.\d*)?)\s*", str(text))
    if not match:
        raise MorphoalignError(f"--size: expected WIDTHxHEIGHT in inches such as 8x6, got {text!r}")
    return float(match.group(1)), float(match.group(2))


def _check_options(result: CollectionResult, dpi, size, pair) -> tuple[FigureStyle, tuple[str, str] | None]:
    if not isinstance(dpi, (int, np.integer)) or not 20 <= int(dpi) <= 1200:
        raise MorphoalignError(f"--dpi: expected a whole number from 20 to 1200, got {dpi!r}")
    try:
        width, height = (float(v) for v in size)
    except (TypeError, ValueError):
        raise MorphoalignError(f"--size: expected WIDTHxHEIGHT in inches, got {size!r}") from None
    if not (1.0 <= width <= 60.0 and 1.0 <= height <= 60.0):
        raise MorphoalignError(f"--size: width and height must be between 1 and 60 inches, got {width:g}x{height:g}")
    if len(result.specimens) < 2:
        raise MorphoalignError("report: the results hold fewer than two specimens")
    chosen = None
    if pair is not None:
        a, b = (str(s) for s in pair)
        for s in (a, b):
            if s not in result.specimens:
                raise MorphoalignError(f"--pair: no specimen {s!r} in the results (have: {', '.join(result.specimens)})")
        if a == b:
            raise MorphoalignError(f"--pair: needs two different specimens, got {a!r} twice")
        chosen = (a, b)
    return FigureStyle(dpi=int(dpi), size=(width, height)), chosen


def pair_alignment(result: CollectionResult, a: str, b: str) -> PairAlignment:
    """The stored alignment taking ``clouds[a]`` onto ``clouds[b]``, whichever
    order the pair is stored in."""
    if (a, b) in result.pairs:
        return result.pairs[(a, b)]
    if (b, a) in result.pairs:
        return result.pairs[(b, a)].reversed()
    raise MorphoalignError(f"--pair: the results hold no alignment of {a} and {b}")


def default_pair(result: CollectionResult) -> tuple[str, str]:
    """The pair with the weakest certificate: largest gap, then most evaluations,
    then first in specimen order (deterministic)."""
    keys = sorted(result.pairs, key=lambda k: (-result.pairs[k].gap, -result.pairs[k].evaluations,
                                                 result.specimens.index(k[0]), result.specimens.index(k[1])))
    if not keys:
        raise MorphoalignError("report: the results hold no pairwise alignments")
    return keys[0]


def _load_surface(result: CollectionResult, out_dir: Path, sid: str) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Common-frame vertices (normalised units), faces (or None) and a note.

    Reads the specimen's mesh file; when it is gone or changed, the run's
    ``aligned/ID.ply`` (common frame, original size); failing both, the
    sampled cloud is drawn as points.
    """
    from morphoalign.io import load_mesh

    transform = np.asarray(result.sync.transforms[sid], dtype=float)
    centroid = np.asarray(result.centroids[sid], dtype=float)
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
                return to_common_frame(mesh.vertices, centroid, scale, transform), mesh.faces, ""
        except MorphoalignError as exc:
            problem = f"mesh unreadable ({getattr(exc, 'reason', exc)})"
    else:
        problem = "no mesh path stored"
    aligned = out_dir / "aligned" / f"{sid}.ply"
    if aligned.exists():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                mesh = load_mesh(aligned)
            return mesh.vertices / scale, mesh.faces, f"{problem}; drawn from aligned/{sid}.ply"
        except MorphoalignError:
            pass
    cloud = np.asarray(result.clouds[sid], dtype=float) @ transform.T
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
    common = {s: np.asarray(result.clouds[s], dtype=float) @ np.asarray(result.sync.transforms[s], dtype=float).T
              for s in result.specimens}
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


def _publish(staging: Path, report_dir: Path) -> None:
    """Move a finished report from ``staging`` into ``report_dir``.

    Each file is moved with ``os.replace`` (atomic), ``index.html`` last, and
    only then are the previous report's figures that the new one does not
    have removed; files of the user's own in ``report_dir`` are left alone.
    """
    new_files = sorted(p.name for p in staging.iterdir() if p.is_file())
    for name in sorted(new_files, key=lambda n: n == "index.html"):
        os.replace(staging / name, report_dir / name)
    for pattern in _OWN_PATTERNS:
        for old in report_dir.glob(pattern):
            if old.is_file() and old.name not in new_files:
                old.unlink()
    shutil.rmtree(staging, ignore_errors=True)


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(header)
        for row in rows:
            writer.writerow([repr(float(v)) if isinstance(v, float) else v for v in row])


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

    Figures (PNG): the alignment gallery (meshes rendered off-screen, needs
    OpenGL), the overlay of all sampled clouds, one pair with correspondence
    lines, the clustered distance heatmap with its dendrogram, the classical
    MDS with the minimum spanning tree, the convergence of one pair and over
    all pairs. Tables (CSV and in the page): every pair's bounds and gap,
    every specimen's mirroring and synchronisation residual. ``index.html``
    shows all of it and names each figure that could not be made, and why.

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
    MorphoalignError
        Bad ``dpi``, ``size`` or ``pair``. A figure that fails to draw is
        reported in the summary and the page, never raised.

    Notes
    -----
    Cost: ``O(N^2)`` table rows plus one render per specimen and view;
    a few seconds for ten specimens.
    """
    started = time.perf_counter()
    style, chosen = _check_options(result, dpi, size, pair)
    out_dir = Path(out_dir)
    final_dir = out_dir / REPORT_FOLDER
    # Everything is drawn in a staging folder and moved into place at the end,
    # so an interrupted run leaves the previous report whole.
    report_dir = out_dir / _STAGING_FOLDER
    try:
        shutil.rmtree(report_dir, ignore_errors=True)
        report_dir.mkdir(parents=True)
        final_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MorphoalignError(f"{final_dir}: cannot create the report folder ({exc.strerror or exc})") from None
    a, b = chosen or default_pair(result)
    alignment = pair_alignment(result, a, b)
    ids = list(result.specimens)
    reference = result.sync.reference
    mirrored = [bool(result.sync.mirrored.get(s, False)) for s in ids]
    rtol = result.parameters.get("rtol")
    rtol = float(rtol) if isinstance(rtol, (int, float)) and rtol > 0 else None
    frame = _frame(result, out_dir)
    probe_pool = ThreadPoolExecutor(max_workers=1)
    pending_probe = probe_pool.submit(probe or probe_offscreen)
    written: list[Figure] = []
    problems: list[FigureProblem] = []
    notes: list[str] = []

    def attempt(name: str, filename: str, title: str, caption: str, draw: Callable[[Path], None]) -> None:
        path = report_dir / filename
        try:
            draw(path)
        except Exception as exc:  # one broken figure must not cost the others
            if path.exists():
                path.unlink()
            problems.append(FigureProblem(name, title, f"{type(exc).__name__}: {exc}".splitlines()[0][:300]))
            return
        written.append(Figure(name, path, title, caption))

    # overlay of all clouds, and one pair
    attempt("overlay", "overlay.png", "Sampled clouds in the common frame",
            "All sampled point clouds after synchronisation, superimposed and coloured by specimen "
            "(reference in black), projected along the reference's principal axes.",
            lambda path: fig.overlay_figure([frame.common_clouds[s] for s in ids], ids, reference,
                                            frame.views, frame.half_extent, style, path))
    pair_file = f"pair_{safe_name(a)}_{safe_name(b)}.png"

    def draw_pair(path: Path) -> None:
        tb = np.asarray(result.sync.transforms[b], dtype=float)
        p = np.asarray(result.clouds[a], dtype=float)
        q = np.asarray(result.clouds[b], dtype=float)
        moved = (p @ np.asarray(alignment.rotation).T + np.asarray(alignment.translation)) @ tb.T
        matched = q[np.asarray(alignment.permutation)] @ tb.T
        fig.pair_figure(moved, matched, (a, b), alignment, frame.views[:2], style, path)

    attempt("pair", pair_file, f"Correspondences of {a} and {b}",
            f"{a} aligned onto {b} by the pairwise optimum (left) beside {b} (right); each line joins a point "
            "to its match and is coloured by the residual distance (viridis: dark = small).", draw_pair)

    # distances
    distances = np.asarray(result.distances, dtype=float)
    clustering = cluster_order(distances)
    attempt("distances", "distances.png", "Distance matrix",
            "Procrustes distances sqrt(E) between all specimens, rows and columns ordered by average-linkage "
            "hierarchical clustering (dendrogram on the left).",
            lambda path: fig.distance_figure(distances, ids, clustering, style, path))
    index_of = {s: k for k, s in enumerate(ids)}
    tree = sorted((min(index_of[u], index_of[v]), max(index_of[u], index_of[v]))
                  for u, v in result.mst_edges if u in index_of and v in index_of)
    if len(tree) != len(ids) - 1:
        tree = spanning_tree_edges(distances)
    attempt("mds", "mds.png", "Classical MDS",
            "Classical multidimensional scaling of the distance matrix with the minimum spanning tree "
            "(grey) used for the landmark correspondences.",
            lambda path: fig.mds_figure(classical_mds(distances, 2), ids, tree, reference, mirrored, style, path))

    # certificates
    attempt("convergence_pair", f"convergence_{safe_name(a)}_{safe_name(b)}.png", f"Convergence of {a} and {b}",
            "Upper bound (best energy found) and certified lower bound against the cumulative number of "
            "evaluations of F(R) = min over permutations of E(R, pi); the relative gap; and evaluations per "
            "breadth-first depth (as in Figure 1 of Dym and Kovalsky, 2019).",
            lambda path: fig.convergence_pair_figure(alignment, (a, b), rtol, style, path))
    keys = sorted(result.pairs, key=lambda k: (index_of.get(k[0], 0), index_of.get(k[1], 0)))
    attempt("convergence_summary", "convergence_summary.png", "Certificates over all pairs",
            "Relative gap against evaluations for every pair (uncertified in vermillion), evaluations per "
            "depth (median in blue) and each pair's final gap against its total work.",
            lambda path: fig.convergence_summary_figure([result.pairs[k] for k in keys], rtol, style, path))

    # gallery, the only figure that needs OpenGL: drawn last, so that the
    # probe (a child process) runs while the other figures are drawn
    gallery_title = "Alignment gallery"
    try:
        backend = pending_probe.result()
    except Exception as exc:  # a custom probe that fails means: no rendering
        backend = RenderBackend(available=False, window="", reason=f"rendering probe failed ({type(exc).__name__}: {exc})")
    probe_pool.shutdown()
    if backend.available:
        def draw_gallery(path: Path) -> None:
            from morphoalign.report.render import TileMesh, render_tiles

            layout = fig.gallery_layout(len(ids), frame.half_widths, frame.half_height, style)
            tile_notes = []

            def tiles():
                for s, m in zip(ids, mirrored):
                    vertices, faces, note = _load_surface(result, out_dir, s)
                    tile_notes.append("points only" if faces is None else "")
                    if note:
                        notes.append(f"{s}: {note.lstrip('; ')}")
                    yield TileMesh(vertices=vertices, faces=faces, mirrored=m)

            rows = render_tiles(tiles(), frame.views, parallel_scale=frame.half_height, sizes=layout.sizes)
            fig.gallery_figure(rows, ids, mirrored, tile_notes, [v.name for v in frame.views], reference,
                               layout, style, path)

        attempt("gallery", "gallery.png", gallery_title,
                "Every specimen's mesh in the common frame (unit centroid size), seen along the reference's "
                "three principal axes with the same scale and lighting. Mirrored specimens (reflected relative "
                "to the reference) are labelled in vermillion with a dashed frame; the reference is in bold.",
                draw_gallery)
    else:
        problems.append(FigureProblem("gallery", gallery_title, backend.reason))

    # tables
    pair_rows = []
    for k in keys:
        al = result.pairs[k]
        rel = al.gap / al.energy if al.energy > 0 else (0.0 if al.gap <= 0 else math.inf)
        pair_rows.append([k[0], k[1], float(al.energy), float(al.distance), float(al.lower_bound), float(al.gap),
                          float(rel), bool(al.certified), bool(al.is_reflection), int(al.evaluations),
                          len(al.evaluations_per_depth), float(al.seconds), al.method, al.bound])
    pair_header = ["a", "b", "energy", "distance", "lower_bound", "gap", "relative_gap", "certified", "reflection",
                   "evaluations", "depths", "seconds", "method", "bound"]
    residuals = result.sync.residuals
    specimen_rows = [[s, s == reference, mirrored[k], float(residuals.get(s, float("nan"))),
                      s in result.sync.outliers, float(result.scales[s]), str(result.mesh_paths.get(s, ""))]
                     for k, s in enumerate(ids)]
    specimen_header = ["specimen", "reference", "mirrored", "sync_residual", "outlier", "centroid_size", "mesh"]
    tables = [report_dir / "pairs.csv", report_dir / "specimens.csv"]
    _write_csv(tables[0], pair_header, pair_rows)
    _write_csv(tables[1], specimen_header, specimen_rows)

    by_gap = sorted(range(len(pair_rows)), key=lambda r: (-pair_rows[r][5], r))
    shown = by_gap[:MAX_PAIR_ROWS]
    uncertified = [r for r in by_gap if not pair_rows[r][7]]
    gap_columns = ["a", "b", "energy E", "distance", "lower bound", "gap", "relative gap", "certified",
                   "reflection", "evaluations", "depths", "seconds"]
    page_tables = [
        Table("Uncertified pairs", gap_columns, [pair_rows[r][:12] for r in uncertified], [True] * len(uncertified),
              "Pairs whose optimality gap did not reach the tolerance: their energy is an upper bound only."),
        Table("Pairs by gap", gap_columns, [pair_rows[r][:12] for r in shown],
              [not pair_rows[r][7] for r in shown],
              f"Largest gaps first ({len(shown)} of {len(pair_rows)} pairs; all in pairs.csv)."),
        Table("Specimens", ["specimen", "reference", "mirrored", "sync residual", "outlier", "centroid size"],
              [row[:6] for row in specimen_rows], [row[2] or row[4] for row in specimen_rows],
              "Synchronisation residual: mean over a specimen's edges of ||R_i - R_j R_ij||_F. Mirrored: "
              "the specimen's transform to the common frame is a reflection."),
    ]
    seconds = [result.pairs[k].seconds for k in keys]
    evaluations = [result.pairs[k].evaluations for k in keys]
    n_unc = len(uncertified)
    worst = pair_rows[by_gap[0]] if by_gap else None
    summary = [
        ("specimens", len(ids)),
        ("pairs", len(keys)),
        ("certified pairs", f"{len(keys) - n_unc} of {len(keys)}" + (f" ({n_unc} NOT certified)" if n_unc else "")),
        ("largest gap", f"{worst[5]:.3g} ({worst[0]}, {worst[1]})" if worst else "-"),
        ("reference", reference),
        ("synchronisation", result.sync.method),
        ("mirrored specimens", ", ".join(s for s, m in zip(ids, mirrored) if m) or "none"),
        ("synchronisation outliers", ", ".join(result.sync.outliers) or "none"),
        ("largest synchronisation residual",
         f"{max(residuals.values()):.3g}" if residuals else "-"),
        ("pair solving time (sum over pairs)", f"{sum(seconds):.2f} s"),
        ("pair solving time (mean / max per pair)",
         f"{np.mean(seconds):.3f} s / {max(seconds):.3f} s" if seconds else "-"),
        ("evaluations of F (total)", int(sum(evaluations))),
    ]
    parameters = {k: v for k, v in result.parameters.items() if k != "sha256"}
    if isinstance(result.parameters.get("sha256"), dict):
        parameters["sha256"] = f"{len(result.parameters['sha256'])} mesh file digests (checked when re-rendering)"
    written.sort(key=lambda f: _PAGE_ORDER.index(f.name))
    problems.sort(key=lambda p: _PAGE_ORDER.index(p.name))
    not_rendered = [(p.title, p.reason) for p in problems]
    figure_entries = [(f.path.name, f.title, f.caption) for f in written if f.path.exists()]
    if notes:
        figure_entries = [(n, t, c + " Notes: " + "; ".join(notes) + ".") if n == "gallery.png" else (n, t, c)
                          for n, t, c in figure_entries]
    index = report_dir / "index.html"
    write_index(
        index,
        title="morphoalign report",
        lead=f"{len(ids)} specimens, {len(keys)} pairs, common frame of {reference}. "
             "Energies are on normalised clouds (unit centroid size), so E lies in [0, 4] and distance = sqrt(E).",
        summary=summary,
        figures=figure_entries,
        not_rendered=not_rendered,
        tables=page_tables,
        parameters=parameters,
        downloads=[("pairs.csv", "every pair's energy, bounds, gap and work"),
                   ("specimens.csv", "mirroring, synchronisation residual and centroid size of each specimen")],
    )
    _publish(report_dir, final_dir)
    written = [dataclasses.replace(f, path=final_dir / f.path.name) for f in written]
    return ReportSummary(
        report_dir=final_dir,
        index=final_dir / index.name,
        figures=written,
        not_rendered=problems,
        tables=[final_dir / t.name for t in tables],
        backend=backend,
        notes=notes,
        seconds=time.perf_counter() - started,
    )
