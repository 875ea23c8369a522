"""Report figures drawn with matplotlib (Agg, no pyplot state).

Each function draws one PNG from arrays and returns nothing; the caller
chooses the path. Sizes are in inches at ``style.dpi``; coordinates are in
the collection's normalised units (unit centroid size). Colours: viridis for
sequential values, Okabe-Ito for categories, vermillion for flags.

Cost: drawing is linear in what is drawn: ``O(N k)`` points for the
overlay, ``O(k)`` lines for a pair, ``O(N^2)`` cells for the heatmap,
``O(P D)`` segments for ``P`` pairs of ``D`` depths; the gallery mosaic is
``O(width x height)`` pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize, hsv_to_rgb
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator, NullFormatter
from scipy.cluster import hierarchy

from morphoalign.registration.result import PairAlignment, relative_gap
from morphoalign.report.geometry import Clustering, MDSResult, View, hull_points
from morphoalign.report.style import (
    FLAG_COLOUR,
    OKABE_ITO,
    REFERENCE_COLOUR,
    SEQUENTIAL,
    FigureStyle,
    new_figure,
    report_rc,
    save_figure,
    specimen_colours,
)

#: Floor for gaps on logarithmic axes (a zero gap is drawn here).
GAP_FLOOR = 1e-12


def label_fontsize(n: int, largest: float = 9.0, smallest: float = 5.5) -> float:
    """Tick-label size in points for ``n`` labels sharing one axis: full size
    up to 20 labels, then shrinking so that they do not overlap."""
    if n <= 20:
        return largest
    return max(smallest, largest * 20.0 / n)


# ---------------------------------------------------------------- gallery


@dataclass(frozen=True)
class GalleryLayout:
    """Pixel layout of the gallery mosaic.

    Specimens are laid out in ``columns`` x ``rows`` cells; each cell holds
    one tile per view side by side under a label band. All tiles have one
    height and each view's tile is as wide as that view's extent needs, at
    one scale (pixels per normalised unit) throughout. The number of columns
    makes the mosaic about 4:3 landscape: with cells ``a`` tile-heights wide,
    ``columns = round(sqrt(4 N / (3 a)) + 1/4)``.

    Attributes
    ----------
    columns, rows : int
        Grid of specimen cells.
    tile_widths : tuple of int
        Width in pixels of each view's tile.
    tile_height, label_px, header_px, gap_px : int
        Tile height, label band height, header height and gap between cells.
    """

    columns: int
    rows: int
    tile_widths: tuple[int, ...]
    tile_height: int
    label_px: int
    header_px: int
    gap_px: int

    @property
    def sizes(self) -> list[tuple[int, int]]:
        """``(width, height)`` of each view's tile."""
        return [(w, self.tile_height) for w in self.tile_widths]

    @property
    def cell_width(self) -> int:
        return sum(self.tile_widths)

    @property
    def cell_height(self) -> int:
        return self.label_px + self.tile_height

    @property
    def width_px(self) -> int:
        return self.columns * self.cell_width + (self.columns + 1) * self.gap_px

    @property
    def height_px(self) -> int:
        return self.header_px + self.rows * self.cell_height + (self.rows + 1) * self.gap_px

    def cell_origin(self, index: int) -> tuple[int, int]:
        """``(x, y)`` pixel of the top-left corner of cell ``index`` (row-major)."""
        r, c = divmod(index, self.columns)
        x = self.gap_px + c * (self.cell_width + self.gap_px)
        y = self.header_px + self.gap_px + r * (self.cell_height + self.gap_px)
        return x, y

    def tile_box(self, index: int, view: int) -> tuple[int, int, int, int]:
        """``(x, y, width, height)`` in pixels of tile ``view`` of cell ``index``."""
        x, y = self.cell_origin(index)
        return x + sum(self.tile_widths[:view]), y + self.label_px, self.tile_widths[view], self.tile_height


#: Specimens on one page of the gallery: beyond it the gallery is split into pages of this many, each
#: drawn at the size of a one-page gallery of this many, so that tiles and labels stay legible however large
#: the study (a single mosaic of 116 specimens was 3,810 x 3,828 pixels with thumbnails under an inch).
GALLERY_PAGE = 24


def gallery_pages(n: int, page: int | None = None) -> list[range]:
    """The specimens (as index ranges, in order) of each page of an ``n``-specimen gallery, ``page``
    (default :data:`GALLERY_PAGE`) a page."""
    page = GALLERY_PAGE if page is None else page
    return [range(start, min(start + page, n)) for start in range(0, n, page)] or [range(0)]


def gallery_page_file(filename: str, page: int) -> str:
    """``gallery.png`` for the first page, ``gallery_2.png``, ``gallery_3.png`` ... for the next ones."""
    if page == 1:
        return filename
    stem, dot, suffix = filename.rpartition(".")
    return f"{stem}_{page}{dot}{suffix}"


def gallery_layout(
    n: int, half_widths: list[float], half_height: float, style: FigureStyle, min_tile_in: float = 1.0
) -> GalleryLayout:
    """Layout for ``n`` specimens, one tile per view (of one page: ``n`` up to :data:`GALLERY_PAGE`).

    Parameters
    ----------
    n : int
        Number of specimens.
    half_widths : list of float
        Half the visible width of each view (normalised units).
    half_height : float
        Half the visible height, common to all views (normalised units).
    style : FigureStyle
        The mosaic is ``style.size[0]`` inches wide unless tiles would be
        less than ``min_tile_in`` inches high, in which case it grows.
    """
    ratios = [max(w, 1e-12) / max(half_height, 1e-12) for w in half_widths]
    across = sum(ratios)
    columns = max(1, min(n, round(math.sqrt(4.0 * n / (3.0 * across)) + 0.25)))
    rows = math.ceil(n / columns)
    dpi = style.dpi
    gap_in = 0.2
    tile_in = max(min_tile_in, (style.size[0] - (columns + 1) * gap_in) / (columns * across))
    height = max(24, round(tile_in * dpi))
    return GalleryLayout(
        columns=columns,
        rows=rows,
        tile_widths=tuple(max(8, round(r * height)) for r in ratios),
        tile_height=height,
        label_px=round(0.26 * dpi),
        header_px=round(0.5 * dpi),
        gap_px=max(2, round(gap_in * dpi)),
    )


def _fit_label(text: str, width_px: float, dpi: int, size: float = 9.5, minimum: float = 6.5) -> tuple[str, float]:
    # Average glyph width of the default sans font is about 0.6 em.
    def width(s, pt):
        return len(s) * 0.6 * pt / 72.0 * dpi

    while size > minimum and width(text, size) > width_px:
        size -= 0.5
    if width(text, size) > width_px:
        keep = max(1, int(width_px / (0.6 * size / 72.0 * dpi)) - 1)
        text = text[:keep] + "\u2026"
    return text, size


def gallery_figure(
    rows: Iterable[list[np.ndarray]],
    labels: list[str],
    mirrored: list[bool],
    notes: list[str],
    view_names: list[str],
    reference: str,
    layout: GalleryLayout,
    style: FigureStyle,
    path: Path,
) -> None:
    """Compose rendered tiles into the alignment gallery.

    The tiles are pasted pixel for pixel into one mosaic (no resampling) as
    they arrive, so only one specimen's tiles are held at a time; the mosaic
    is drawn on a figure of exactly ``width_px x height_px`` pixels, and the
    labels are matplotlib text so they match the other figures' fonts.

    Parameters
    ----------
    rows : iterable of list of ndarray, shape (tile_height, tile_widths[k], 3), uint8
        One list of tiles per specimen, e.g. the generator of
        :func:`morphoalign.report.render.render_tiles`. It is consumed before
        any label is drawn, so ``notes`` may be filled while it runs.
    labels : list of str
        Specimen IDs, same order.
    mirrored : list of bool
        Marks (vermillion label and frame) for reflected specimens.
    notes : list of str
        Short per-specimen note shown after the label (e.g. points only).
    """
    canvas = np.full((layout.height_px, layout.width_px, 3), 255, dtype=np.uint8)
    for i, row in enumerate(rows):
        for k, tile in enumerate(row):
            x, y, tw, th = layout.tile_box(i, k)
            canvas[y : y + th, x : x + tw] = tile[:th, :tw]
    w, h = layout.width_px, layout.height_px
    with report_rc():
        fig = new_figure(style, size=(w / style.dpi, h / style.dpi), layout=None)
        # figimage places the mosaic pixel for pixel (no resampling, and much
        # cheaper than an axes image); a transparent axes in pixel units
        # above it carries the labels and frames.
        fig.figimage(canvas, 0, 0, origin="upper", zorder=0)
        ax = fig.add_axes((0.0, 0.0, 1.0, 1.0), zorder=1)
        ax.patch.set_visible(False)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.axis("off")
        header = (
            f"Frame of {reference}: views along its principal axes "
            f"({', '.join(view_names)}); same scale and lighting"
        )
        header, hsize = _fit_label(header, w - 2 * layout.gap_px, style.dpi, size=10.0, minimum=6.5)
        ax.text(layout.gap_px, layout.header_px * 0.5, header, fontsize=hsize, va="center", ha="left")
        for i, label in enumerate(labels):
            x, y = layout.cell_origin(i)
            text = label + (" (mirrored)" if mirrored[i] else "") + (f" [{notes[i]}]" if notes[i] else "")
            text, size = _fit_label(text, layout.cell_width - 4, style.dpi)
            colour = FLAG_COLOUR if mirrored[i] else "black"
            weight = "bold" if label == reference else "normal"
            ax.text(x + layout.cell_width / 2, y + layout.label_px * 0.55, text, fontsize=size,
                    color=colour, ha="center", va="center", fontweight=weight)
            if mirrored[i]:
                # drawn in the gap around the cell, so it never covers a tile,
                # and inset from the middle of the gap, so neighbours' frames stay apart
                half_gap = 0.3 * layout.gap_px
                ax.add_patch(Rectangle((x - half_gap, y - half_gap), layout.cell_width + 2 * half_gap,
                                       layout.cell_height + 2 * half_gap, fill=False,
                                       edgecolor=FLAG_COLOUR, linewidth=1.5, linestyle="--"))
        save_figure(fig, path)


# ---------------------------------------------------------------- labels that avoid each other


def place_labels(ax, xy: np.ndarray, labels: list[str], order: list[int], *, fontsize: float,
                 point_size: float, leader_beyond: float = 14.0) -> list[int]:
    """Label points of ``ax`` so that no label covers another label or a point; returns the indices labelled.

    Labels are placed in ``order`` (most important first). Each tries
    offsets at growing distance in eight directions, in screen pixels of the
    finished layout, and takes the first whose box stays inside the axes and
    clear of every placed label and every point (``point_size`` is the
    markers' size in points^2); far offsets get a thin leader line. A label
    with no free place is left out. Deterministic. Cost ``O(L^2 + L N)`` box
    tests for ``L`` labels and ``N`` points.
    """
    fig = ax.figure
    fig.canvas.draw()  # the layout, hence the data-to-pixel transform, is final from here on
    renderer = fig.canvas.get_renderer()
    to_pixels = ax.transData.transform
    points = to_pixels(np.asarray(xy, dtype=float)) if len(xy) else np.zeros((0, 2))
    radius = 0.5 * math.sqrt(point_size) * fig.dpi / 72.0 + 1.5
    frame = ax.get_window_extent(renderer)
    placed: list[tuple[float, float, float, float]] = []
    done = []
    directions = [(1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1)]
    for i in order:
        text = ax.annotate(labels[i], xy[i], xytext=(0, 0), textcoords="offset pixels", fontsize=fontsize,
                           ha="left", va="bottom", zorder=5, annotation_clip=False)
        text.set_in_layout(False)
        box = text.get_window_extent(renderer)
        w, h = box.width, box.height
        found = None
        for distance in (radius, radius + 6, radius + 14, radius + 26, radius + 42):
            for dx, dy in directions:
                ox = dx * distance - (w if dx < 0 else (w / 2 if dx == 0 else 0))
                oy = dy * distance - (h if dy < 0 else (h / 2 if dy == 0 else 0))
                x0, y0 = points[i, 0] + ox, points[i, 1] + oy
                candidate = (x0, y0, x0 + w, y0 + h)
                if not (frame.x0 <= x0 and x0 + w <= frame.x1 and frame.y0 <= y0 and y0 + h <= frame.y1):
                    continue
                if any(x0 < b[2] and b[0] < x0 + w and y0 < b[3] and b[1] < y0 + h for b in placed):
                    continue
                nearest_x = np.clip(points[:, 0], x0, x0 + w)
                nearest_y = np.clip(points[:, 1], y0, y0 + h)
                if np.any(np.hypot(points[:, 0] - nearest_x, points[:, 1] - nearest_y) < radius):
                    continue
                found = (ox, oy, distance, candidate)
                break
            if found:
                break
        if found is None:
            text.remove()
            continue
        ox, oy, distance, candidate = found
        text.xyann = (ox, oy)
        if distance > leader_beyond:
            # a thin line from the point to the label's nearest corner
            x0, y0, x1, y1 = candidate
            corner = (np.clip(points[i, 0], x0, x1), np.clip(points[i, 1], y0, y1))
            end = ax.transData.inverted().transform(corner)
            ax.plot([xy[i][0], end[0]], [xy[i][1], end[1]], color="#aaaaaa", linewidth=0.5, zorder=4)
        placed.append(candidate)
        done.append(i)
    return done


# ---------------------------------------------------------------- clouds


def _square_limits(ax, half: float) -> None:
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")


def _view_axes(ax, view: View, half: float) -> None:
    """Equal square limits, the screen axes named after the reference's principal axes, few ticks."""
    _square_limits(ax, half)
    if view.name:  # a plane study's one view has none
        ax.set_title(f"view along {view.name}")
    ax.set_xlabel(f"{view.axis_labels[0]} (unit centroid size)" if view.axis_labels[0] else "")
    ax.set_ylabel(view.axis_labels[1])
    ax.xaxis.set_major_locator(MaxNLocator(3, symmetric=True))
    ax.yaxis.set_major_locator(MaxNLocator(3, symmetric=True))
    ax.tick_params(labelsize=8)


#: Specimens drawn one by one in the overlay; a larger collection is drawn
#: as a density with a few chosen specimens on top.
OVERLAY_SPECIMENS = 8


def draw_overlay(
    clouds: list[np.ndarray],
    labels: list[str],
    reference: str,
    views: list[View],
    half_extent: float,
    style: FigureStyle,
    shown: list[int] | None = None,
):
    """All sampled clouds superimposed in the common frame; returns the Figure.

    One orthographic panel per standard view (same limits in all, axes
    named after the reference's principal axes). Up to
    :data:`OVERLAY_SPECIMENS` specimens each get their own colour (the
    reference black, the others Okabe-Ito, all distinct); a larger
    collection is drawn as the density of all its points (grey) with the
    specimens ``shown`` (default: the first few) coloured on top.

    Parameters
    ----------
    clouds : list of ndarray, shape (k, 3)
        ``T_i x`` for each specimen's normalised cloud.
    half_extent : float
        Axis limits are ``[-half_extent, half_extent]`` (normalised units).
    shown : list of int, optional
        Specimens to colour when the collection is larger than
        :data:`OVERLAY_SPECIMENS`, reference first.
    """
    n = len(labels)
    ref = labels.index(reference) if reference in labels else 0
    if n <= OVERLAY_SPECIMENS:
        shown = [i for i in range(n) if i != ref] + [ref]
        density = False
    else:
        shown = [i for i in (shown or list(range(OVERLAY_SPECIMENS - 1))) if i != ref][: OVERLAY_SPECIMENS - 2] + [ref]
        density = True
    palette = specimen_colours(len(shown) - 1)
    with report_rc():
        fig = new_figure(style)
        grid = fig.subplots(2, 2).ravel()
        axes, legend_ax = grid[: len(views)], grid[3]
        handles, names = [], []
        everything = np.concatenate([np.asarray(c, dtype=float) for c in clouds])
        for panel, (ax, view) in enumerate(zip(axes, views)):
            if density:
                xy = view.project(everything)
                ax.hexbin(xy[:, 0], xy[:, 1], gridsize=45, extent=(-half_extent, half_extent, -half_extent, half_extent),
                          cmap="Greys", bins="log", mincnt=1, linewidths=0, zorder=1)
            for slot, i in enumerate(shown):
                xy = view.project(clouds[i])
                colour = REFERENCE_COLOUR if i == ref else palette[slot]
                h = ax.scatter(xy[:, 0], xy[:, 1], s=6 if density else 9, color=colour, linewidths=0,
                               alpha=0.9, zorder=3 if i == ref else 2)
                if panel == 0:
                    handles.append(h)
                    names.append(labels[i] + (" (reference)" if i == ref else ""))
            _view_axes(ax, view, half_extent)
        if density:
            handles.append(Rectangle((0, 0), 1, 1, color="#888888"))
            names.append(f"all {n} specimens (density)")
        legend_ax.axis("off")
        legend_ax.legend(handles, names, loc="center", fontsize=8.5, markerscale=2.5, frameon=False,
                         title="specimens drawn one by one" if density else "specimen")
        fig.suptitle("Sampled clouds in the common frame")
        return fig


def draw_outlines(
    shapes: list[np.ndarray],
    outlines: list[bool],
    labels: list[str],
    reference: str,
    half_extent: float,
    style: FigureStyle,
    shown: list[int] | None = None,
):
    """A plane study's specimens superimposed in the common frame; returns the Figure.

    Each specimen's given points (all of them, unit centroid size) are drawn
    as a closed line where they trace an outline (``outlines[i]``) and as dots
    otherwise (landmark sets). Up to :data:`OVERLAY_SPECIMENS` specimens each
    get their own colour (the reference black); a larger collection is drawn
    in light grey with the specimens ``shown`` (reference first) coloured on
    top.

    Parameters
    ----------
    shapes : list of ndarray, shape (m_i, 2)
        ``T_i (x - centroid_i) / scale_i`` for each specimen's points.
    """
    n = len(labels)
    ref = labels.index(reference) if reference in labels else 0
    crowd = n > OVERLAY_SPECIMENS
    if crowd:
        chosen = [i for i in (shown or list(range(OVERLAY_SPECIMENS - 1))) if i != ref][: OVERLAY_SPECIMENS - 2]
    else:
        chosen = [i for i in range(n) if i != ref]
    chosen.append(ref)
    palette = specimen_colours(len(chosen) - 1)

    def draw(ax, i, colour, width, size, zorder, label=None):
        xy = np.asarray(shapes[i], dtype=float)
        if outlines[i]:
            closed = np.vstack([xy, xy[:1]])
            return ax.plot(closed[:, 0], closed[:, 1], color=colour, linewidth=width, zorder=zorder, label=label)[0]
        return ax.scatter(xy[:, 0], xy[:, 1], s=size, color=colour, linewidths=0, zorder=zorder, label=label)

    with report_rc():
        fig = new_figure(style)
        ax = fig.subplots()
        if crowd:
            for i in range(n):
                if i not in chosen:
                    draw(ax, i, "#bbbbbb", 0.6, 4, 1)
        handles, names = [], []
        for slot, i in enumerate(chosen):
            colour = REFERENCE_COLOUR if i == ref else palette[slot]
            handles.append(draw(ax, i, colour, 1.8 if i == ref else 1.2, 12, 3 if i == ref else 2))
            names.append(labels[i] + (" (reference)" if i == ref else ""))
        if crowd:
            handles.append(Rectangle((0, 0), 1, 1, color="#bbbbbb"))
            names.append(f"the other {n - len(chosen)} specimens")
        _square_limits(ax, half_extent)
        ax.set_xlabel("x (unit centroid size)")
        ax.set_ylabel("y")
        ax.tick_params(labelsize=8)
        fig.legend(handles, names, loc="outside right center", fontsize=8.5, markerscale=1.5, frameon=False)
        fig.suptitle("Specimens in the common frame")
        return fig


def outlines_figure(shapes, outlines, labels, reference, half_extent, style, path, shown=None) -> None:
    """:func:`draw_outlines` written to ``path``."""
    save_figure(draw_outlines(shapes, outlines, labels, reference, half_extent, style, shown), path)


def overlay_figure(clouds, labels, reference, views, half_extent, style, path, shown=None) -> None:
    """:func:`draw_overlay` written to ``path``."""
    save_figure(draw_overlay(clouds, labels, reference, views, half_extent, style, shown), path)


def draw_pair(
    moved: np.ndarray,
    matched: np.ndarray,
    names: tuple[str, str],
    alignment: PairAlignment,
    views: list[View],
    half_extent: float,
    style: FigureStyle,
):
    """One pair's correspondences: the two aligned clouds overlaid, each match a short segment; returns the Figure.

    Blue: ``R p_i`` (the first specimen aligned onto the second); orange:
    ``q_pi(i)``; each segment joins a point to its match and is coloured by
    its length, the residual ``||R p_i - q_pi(i)||`` (viridis), the longest
    drawn on top. Both clouds are shown in the common frame (the second
    specimen's synchronised transform applied to both), so the panels line
    up with the gallery.

    Parameters
    ----------
    moved : ndarray, shape (n, 3)
        ``T_b R p_i``.
    matched : ndarray, shape (n, 3)
        ``T_b q_pi(i)``, in the same order as ``moved``.
    """
    residual = np.linalg.norm(moved - matched, axis=1)
    norm = Normalize(vmin=0.0, vmax=max(float(residual.max()), 1e-12))
    order = np.argsort(residual, kind="stable")
    a, b = names
    with report_rc():
        fig = new_figure(style)
        axes = fig.subplots(1, len(views), squeeze=False)[0]
        for ax, view in zip(axes, views):
            p, q = view.project(moved), view.project(matched)
            lines = LineCollection(np.stack([p[order], q[order]], axis=1), cmap=SEQUENTIAL, norm=norm, linewidths=1.0,
                                   zorder=2)
            lines.set_array(residual[order])
            ax.add_collection(lines)
            ax.scatter(p[:, 0], p[:, 1], s=7, color=OKABE_ITO["blue"], linewidths=0, zorder=3, label=f"{a} aligned")
            ax.scatter(q[:, 0], q[:, 1], s=7, color=OKABE_ITO["orange"], linewidths=0, zorder=3, label=b)
            _view_axes(ax, view, half_extent)
        bar = fig.colorbar(lines, ax=list(axes), shrink=0.8, location="right")
        bar.set_label("residual $\\|R p_i - q_{\\pi(i)}\\|$ (unit centroid size)")
        status = "certified" if alignment.certified else "NOT certified"
        mirror = ", reflection" if alignment.is_reflection else ""
        fig.suptitle(_pair_title(a, b, f"E = {alignment.energy:.4g}, distance = {alignment.distance:.4g}, "
                                       f"gap = {alignment.gap:.2g} ({status}{mirror})"))
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=2, fontsize=9,
                   markerscale=2.5, frameon=False)
        return fig


def _pair_title(a: str, b: str, details: str) -> str:
    """A pair figure's title: the pair on one line, its numbers on the next (long specimen names do not
    push the verdict out of the figure)."""
    return f"{a} \u2192 {b}\n{details}"


def pair_figure(moved, matched, names, alignment, views, half_extent, style, path) -> None:
    """:func:`draw_pair` written to ``path``."""
    save_figure(draw_pair(moved, matched, names, alignment, views, half_extent, style), path)


def draw_unmatched(
    moved: np.ndarray,
    target: np.ndarray,
    permutation: np.ndarray,
    names: tuple[str, str],
    alignment: PairAlignment,
    views: list[View],
    half_extent: float,
    style: FigureStyle,
):
    """One pair's partial matching: which points of both specimens are left unmatched; returns the Figure.

    Parameters
    ----------
    moved : ndarray, shape (n, 3)
        The first specimen's cloud aligned onto the second, in the common frame.
    target : ndarray, shape (m, 3)
        The second specimen's cloud in the common frame.
    permutation : ndarray of int, shape (n,)
        ``permutation[i]``: the point of ``target`` matched to ``moved[i]``, ``-1`` if none.
    """
    permutation = np.asarray(permutation, dtype=np.int64)
    free_a = permutation < 0
    free_b = np.ones(len(target), dtype=bool)
    free_b[permutation[~free_a]] = False
    a, b = names
    with report_rc():
        fig = new_figure(style)
        axes = fig.subplots(1, len(views), squeeze=False)[0]
        for ax, view in zip(axes, views):
            p, q = view.project(moved), view.project(target)
            ax.scatter(p[~free_a, 0], p[~free_a, 1], s=6, color=OKABE_ITO["sky blue"], alpha=0.5, linewidths=0,
                       zorder=2, label=f"{a} matched")
            ax.scatter(q[~free_b, 0], q[~free_b, 1], s=6, color=OKABE_ITO["orange"], alpha=0.5, linewidths=0,
                       zorder=2, label=f"{b} matched")
            ax.scatter(p[free_a, 0], p[free_a, 1], s=30, color=OKABE_ITO["blue"], edgecolors="black",
                       linewidths=0.6, zorder=4, label=f"{a} unmatched ({int(free_a.sum())})")
            ax.scatter(q[free_b, 0], q[free_b, 1], s=30, marker="D", color=OKABE_ITO["vermillion"],
                       edgecolors="black", linewidths=0.6, zorder=4, label=f"{b} unmatched ({int(free_b.sum())})")
            _view_axes(ax, view, half_extent)
        fig.suptitle(_pair_title(a, b, f"{alignment.matches} of {len(permutation)} points matched, "
                                       f"distance = {alignment.distance:.4g}"))
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=2, fontsize=9,
                   markerscale=1.5, frameon=False)
        return fig


def unmatched_figure(moved, target, permutation, names, alignment, views, half_extent, style, path) -> None:
    """:func:`draw_unmatched` written to ``path``."""
    save_figure(draw_unmatched(moved, target, permutation, names, alignment, views, half_extent, style), path)


# ---------------------------------------------------------------- distances

#: Most specimen names written along one axis of the heatmap; beyond, every
#: ``ceil(N / MAX_TICK_LABELS)``-th.
MAX_TICK_LABELS = 40


def label_stride(n: int, most: int = MAX_TICK_LABELS) -> int:
    """Every how many rows a name is written so that at most ``most`` names share an axis."""
    return max(1, math.ceil(n / most))


def draw_distances(distances: np.ndarray, labels: list[str], clustering: Clustering, style: FigureStyle):
    """Heatmap of the distance matrix in clustering order, with its dendrogram; returns the Figure.

    Rows and columns are sorted by the leaf order of the average-linkage
    dendrogram drawn on the left (its leaves line up with the rows); values
    are written in the cells for up to 12 specimens; at most
    :data:`MAX_TICK_LABELS` names are written along each axis (every
    :func:`label_stride`-th row beyond that).
    """
    n = len(labels)
    order = clustering.order
    ordered = np.asarray(distances, dtype=float)[np.ix_(order, order)]
    stride = label_stride(n)
    shown = np.arange(0, n, stride)
    fs = label_fontsize(len(shown))
    with report_rc():
        fig = new_figure(style)
        grid = fig.add_gridspec(1, 3, width_ratios=[1.0, 4.0, 0.18])
        ax_d = fig.add_subplot(grid[0, 0])
        ax_h = fig.add_subplot(grid[0, 1])
        ax_c = fig.add_subplot(grid[0, 2])
        if n >= 2:
            hierarchy.dendrogram(
                clustering.linkage, ax=ax_d, orientation="left", no_labels=True,
                link_color_func=lambda _k: "#444444",
            )
        # dendrogram leaves sit at y = 5, 15, ...; flip so leaf 0 is the top row.
        ax_d.set_ylim(10 * n, 0)
        ax_d.set_yticks([])
        ax_d.set_xlabel("linkage distance")
        for side in ("left", "top", "right"):
            ax_d.spines[side].set_visible(False)
        image = ax_h.imshow(ordered, cmap=SEQUENTIAL, extent=(0, n, n, 0), interpolation="nearest", aspect="auto")
        ordered_labels = [labels[order[k]] for k in shown]
        ax_h.set_xticks(shown + 0.5, ordered_labels, rotation=90, fontsize=fs)
        ax_h.set_yticks(shown + 0.5, ordered_labels, fontsize=fs)
        ax_h.yaxis.tick_right()
        ax_h.tick_params(length=2 if stride > 1 else 0)
        for side in ax_h.spines.values():
            side.set_visible(False)
        if n <= 12:
            top = float(ordered.max()) if ordered.size else 1.0
            for r in range(n):
                for c in range(n):
                    value = ordered[r, c]
                    # light text on the dark (low) end of viridis
                    colour = "white" if value < 0.55 * top else "black"
                    ax_h.text(c + 0.5, r + 0.5, f"{value:.3f}", ha="center", va="center", fontsize=7.5, color=colour)
        bar = fig.colorbar(image, cax=ax_c)
        bar.set_label("Procrustes distance $\\sqrt{E}$")
        every = f" (one name in {stride} shown)" if stride > 1 else ""
        fig.suptitle(f"Pairwise distances, ordered by average-linkage clustering{every}")
        return fig


def distance_figure(distances, labels, clustering, style, path) -> None:
    """:func:`draw_distances` written to ``path``."""
    save_figure(draw_distances(distances, labels, clustering, style), path)


#: Up to this many specimens the MDS names them all; beyond, only those that matter.
MDS_ALL_LABELS = 30
#: Most names written in a larger collection's MDS.
MDS_FEW_LABELS = 12


def mds_label_order(xy: np.ndarray, reference: int, outliers: list[int], mirrored: list[bool]) -> list[int]:
    """Which points the MDS names, most important first: all up to :data:`MDS_ALL_LABELS`; beyond, the
    reference, the outliers and the points on the convex hull (the extremes), at most
    :data:`MDS_FEW_LABELS`."""
    n = len(xy)
    first = [reference] + [i for i in outliers if i != reference]
    if n <= MDS_ALL_LABELS:
        return first + [i for i in range(n) if i not in first]
    hull = [i for i in hull_points(xy) if i not in first]
    return (first + hull)[:MDS_FEW_LABELS]


def draw_mds(
    mds: MDSResult,
    labels: list[str],
    tree_edges: list[tuple[int, int]],
    reference: str,
    mirrored: list[bool],
    style: FigureStyle,
    outliers: list[str] = (),
):
    """Classical MDS scatter with the minimum spanning tree and names that avoid each other; returns the Figure.

    The reference is a black diamond; specimens are blue circles and
    mirrored ones vermillion triangles, each with a white rim and the same
    size, so neither hides the other; the tree's edges are grey lines. Names
    (:func:`mds_label_order`) are placed by :func:`place_labels`.
    """
    xy = mds.coordinates[:, :2]
    n = len(labels)
    ref = labels.index(reference) if reference in labels else 0
    size = float(np.clip(1800.0 / max(n, 1), 14.0, 46.0))
    with report_rc():
        fig = new_figure(style)
        ax = fig.add_subplot()
        for i, j in tree_edges:
            ax.plot(xy[[i, j], 0], xy[[i, j], 1], color="#aaaaaa", linewidth=0.8, zorder=1)
        plain = [i for i in range(n) if not mirrored[i] and i != ref]
        flipped = [i for i in range(n) if mirrored[i] and i != ref]
        rim = dict(edgecolors="white", linewidths=0.6, zorder=3)
        ax.scatter(xy[plain, 0], xy[plain, 1], s=size, marker="o", color=OKABE_ITO["blue"], label="specimen", **rim)
        if flipped:
            ax.scatter(xy[flipped, 0], xy[flipped, 1], s=size * 1.15, marker="^", color=FLAG_COLOUR,
                       label="mirrored relative to the reference", **rim)
        ax.scatter(xy[[ref], 0], xy[[ref], 1], s=size * 1.6, marker="D", color=REFERENCE_COLOUR,
                   label=f"reference ({reference})", edgecolors="white", linewidths=0.6, zorder=4)
        ax.plot([], [], color="#aaaaaa", label="minimum spanning tree")
        span = float(max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1e-12))
        ax.update_datalim(np.vstack([xy.min(axis=0) - 0.12 * span, xy.max(axis=0) + 0.12 * span]))
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.set_xlabel(f"MDS 1 ({100 * mds.explained[0]:.0f}% of variance)")
        ax.set_ylabel(f"MDS 2 ({100 * mds.explained[1]:.0f}% of variance)")
        named = "" if n <= MDS_ALL_LABELS else f" (named: the reference, outliers and the extremes of {n})"
        ax.set_title(f"Classical MDS of Procrustes distances{named}")
        # below the axes, where it cannot cover a point or a label
        fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=4, fontsize=8.5, frameon=False)
        order = mds_label_order(xy, ref, [labels.index(o) for o in outliers if o in labels], mirrored)
        place_labels(ax, xy, labels, order, fontsize=8.0 if n <= 15 else 7.0, point_size=size * 1.6)
        return fig


def mds_figure(mds, labels, tree_edges, reference, mirrored, style, path, outliers=()) -> None:
    """:func:`draw_mds` written to ``path``."""
    save_figure(draw_mds(mds, labels, tree_edges, reference, mirrored, style, outliers), path)


# ---------------------------------------------------------------- landmarks and synchronisation


#: Landmarks named by number in the landmarks figure (the first farthest-point samples, spread out).
NAMED_LANDMARKS = 6


def landmark_colours(reference_points: np.ndarray, view: View) -> np.ndarray:
    """RGB colour of each landmark from its place on the reference (as seen in ``view``): hue the angle
    around the centre, saturation the distance from it. Landmarks in correspondence share a colour, so a
    specimen whose landmarks are mismatched shows it as a break in the colour pattern. Shape (k, 3)."""
    xy = view.project(reference_points)
    hue = (np.arctan2(xy[:, 1], xy[:, 0]) / (2 * np.pi)) % 1.0
    radius = np.hypot(xy[:, 0], xy[:, 1])
    saturation = 0.25 + 0.75 * radius / max(float(radius.max()), 1e-12)
    return hsv_to_rgb(np.column_stack([hue, saturation, np.full(len(xy), 0.85)]))


def draw_landmarks(
    landmarks: dict[str, np.ndarray],
    shown: list[str],
    reference: str,
    view: View,
    half_extent: float,
    style: FigureStyle,
):
    """Pseudo-landmarks of a few specimens by index, as exported; returns the Figure.

    One panel per specimen in ``shown`` (the reference first), all seen in
    ``view`` at one scale; each landmark is coloured by its place on the
    reference (:func:`landmark_colours`) and landmarks 1 to
    :data:`NAMED_LANDMARKS` carry their number, so the same number and
    colour should sit on the same part of every specimen.

    Parameters
    ----------
    landmarks : dict of str -> ndarray, shape (k, 3)
        In the common frame, unit centroid size, in landmark order.
    """
    colours = landmark_colours(landmarks[reference], view)
    columns = 1 if len(shown) == 1 else 2
    rows = math.ceil(len(shown) / columns)
    with report_rc():
        fig = new_figure(style)
        axes = fig.subplots(rows, columns, squeeze=False).ravel()
        for ax in axes[len(shown):]:
            ax.axis("off")
        for ax, sid in zip(axes, shown):
            xy = view.project(landmarks[sid])
            ax.scatter(xy[:, 0], xy[:, 1], s=14, c=colours, edgecolors="#333333", linewidths=0.3, zorder=2)
            for k in range(min(NAMED_LANDMARKS, len(xy))):
                ax.annotate(str(k + 1), xy[k], xytext=(3, 3), textcoords="offset points", fontsize=8,
                            fontweight="bold", zorder=3)
            _view_axes(ax, view, half_extent)
            ax.set_title(sid + (" (reference)" if sid == reference else ""), fontsize=10)
        fig.suptitle(f"Pseudo-landmarks by index, 1\u2013{NAMED_LANDMARKS} numbered (colour: place on the reference)")
        return fig


def landmarks_figure(landmarks, shown, reference, view, half_extent, style, path) -> None:
    """:func:`draw_landmarks` written to ``path``."""
    save_figure(draw_landmarks(landmarks, shown, reference, view, half_extent, style), path)


def draw_residuals(
    residuals: dict[str, float],
    edge_residuals: dict[tuple[str, str], float],
    threshold: float,
    outliers: list[str],
    style: FigureStyle,
):
    """Synchronisation residuals in degrees against the outlier threshold; returns the Figure.

    Left: every specimen's residual, sorted, with the threshold (dashed)
    and the outliers in vermillion, named. Right: the histogram of the
    pairs' disagreements with the synchronised frames.
    """
    names = sorted(residuals, key=lambda s: (residuals[s], s))
    values = np.array([residuals[s] for s in names], dtype=float)
    flagged = np.array([s in outliers for s in names])
    top = max(float(values.max(initial=0.0)), threshold) * 1.15 + 1e-9
    with report_rc():
        fig = new_figure(style)
        ax_s, ax_e = fig.subplots(1, 2, width_ratios=[1.4, 1.0])
        rank = np.arange(1, len(values) + 1)
        ax_s.scatter(rank[~flagged], values[~flagged], s=14, color=OKABE_ITO["blue"], linewidths=0, label="specimen")
        if flagged.any():
            ax_s.scatter(rank[flagged], values[flagged], s=30, marker="X", color=FLAG_COLOUR, label="outlier")
        ax_s.axhline(threshold, color="#666666", linestyle="--", linewidth=1,
                     label=f"outlier threshold ({threshold:.3g}\u00b0)")
        ax_s.set_ylim(0, top)
        ax_s.set_xlabel("specimens, by residual")
        ax_s.set_ylabel("residual (degrees)")
        ax_s.set_title("each specimen: median disagreement of its closest pairs")
        ax_s.xaxis.set_major_locator(MaxNLocator(6, integer=True))
        ax_s.legend(fontsize=8, frameon=False, loc="upper left")
        order = [int(k) for k in np.flatnonzero(flagged)[::-1]][:10]
        if order:
            place_labels(ax_s, np.column_stack([rank, values]), names, order, fontsize=7.5, point_size=30)
        edges = np.array(list(edge_residuals.values()), dtype=float)
        if edges.size:
            ax_e.hist(edges, bins=np.linspace(0.0, 180.0, 37), color=OKABE_ITO["sky blue"], edgecolor="white")
            ax_e.set_yscale("log")
        ax_e.axvline(threshold, color="#666666", linestyle="--", linewidth=1)
        ax_e.set_xlim(0, 180)
        ax_e.xaxis.set_major_locator(MaxNLocator(6))
        ax_e.set_xlabel("a pair's disagreement (degrees)")
        ax_e.set_ylabel("pairs")
        ax_e.set_title("every pair")
        fig.suptitle("Synchronisation residuals")
        return fig


def residuals_figure(residuals, edge_residuals, threshold, outliers, style, path) -> None:
    """:func:`draw_residuals` written to ``path``."""
    save_figure(draw_residuals(residuals, edge_residuals, threshold, outliers, style), path)


# ---------------------------------------------------------------- certificates


def _history(alignment: PairAlignment) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not alignment.history:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    h = np.asarray(alignment.history, dtype=float).reshape(-1, 3)
    return h[:, 0], h[:, 1], h[:, 2]


def _decades(ax, axes: str = "xy", floor: float | None = None) -> None:
    """Logarithmic ``axes`` spanning whole decades around the data, labelled
    at the decades only, so short ranges do not fill up with minor labels.
    ``floor`` is the smallest meaningful value (1 for counts drawn as bars,
    whose bases sit at 0)."""
    for name in axes:
        getattr(ax, f"set_{name}scale")("log")
        lo, hi = getattr(ax.dataLim, f"interval{name}")
        if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= 0:
            continue
        # a little room, so data on a decade (a gap of 1, the tolerance) is not on the frame
        if floor is not None:
            lo = max(lo, floor)
            a = math.floor(math.log10(lo))
        else:
            lo = max(lo, hi * 1e-15, 1e-300)
            a = math.floor(math.log10(lo / 1.1))
        b = math.ceil(math.log10(hi * 1.1))
        if b <= a:
            a, b = a - 1, b + 1
        axis = getattr(ax, f"{name}axis")
        getattr(ax, f"set_{name}lim")(10.0**a, 10.0**b)
        axis.set_minor_formatter(NullFormatter())


def log_gap(upper, lower) -> np.ndarray:
    """:func:`morphoalign.registration.result.relative_gap` of each ``(U, L)``, for log axes: clipped below at
    :data:`GAP_FLOOR`, and an infinite gap (a positive gap at zero energy) drawn at 1."""
    gaps = np.array([relative_gap(u - lo, u) for u, lo in zip(np.asarray(upper, float), np.asarray(lower, float))])
    return np.clip(np.nan_to_num(gaps, nan=1.0, posinf=1.0), GAP_FLOOR, None)


def convergence_pair_figure(
    alignment: PairAlignment,
    names: tuple[str, str],
    rtol: float | None,
    style: FigureStyle,
    path: Path,
) -> None:
    """Certificate of one pair: bounds against evaluations, the gap, and
    evaluations per round, the seed's first (as in Figure 1 of Dym & Kovalsky 2019)."""
    evals, upper, lower = _history(alignment)
    a, b = names
    with report_rc():
        fig = new_figure(style)
        grid = fig.add_gridspec(2, 2)
        ax_b = fig.add_subplot(grid[0, 0])
        ax_g = fig.add_subplot(grid[0, 1])
        ax_e = fig.add_subplot(grid[1, :])
        if len(evals):
            x = np.maximum(evals, 1)
            ax_b.plot(x, upper, "-o", color=OKABE_ITO["vermillion"], markersize=3, label="upper bound (best E)")
            ax_b.plot(x, lower, "-s", color=OKABE_ITO["blue"], markersize=3, label="lower bound")
            _decades(ax_b, "x")
            ax_b.legend(fontsize=8, frameon=False, loc="center right")
            ax_g.plot(x, log_gap(upper, lower), "-o", color=OKABE_ITO["bluish green"], markersize=3)
            if rtol:
                ax_g.axhline(rtol, color="#666666", linestyle="--", linewidth=1)
                ax_g.annotate("tolerance", (x.min(), rtol), fontsize=8, color="#444444", va="bottom")
            _decades(ax_g)
        else:
            for ax in (ax_b, ax_g):
                ax.text(0.5, 0.5, f"no convergence history\n(method: {alignment.method})", ha="center",
                        va="center", transform=ax.transAxes, fontsize=9)
        ax_b.set_xlabel("evaluations of F (cumulative)")
        ax_b.set_ylabel("energy E")
        ax_b.set_title("bounds on the global minimum")
        ax_g.set_xlabel("evaluations of F (cumulative)")
        ax_g.set_ylabel("relative gap (U - L) / U")
        ax_g.set_title("certificate gap")
        per_round = np.asarray(alignment.evaluations_per_depth, dtype=float)
        seed = int(getattr(alignment, "seed_evaluations", 0))
        final = int(getattr(alignment, "final_evaluations", 0))
        if len(per_round):
            rounds = np.arange(len(per_round))
            ax_e.bar(rounds, np.maximum(per_round, 1.0), color=OKABE_ITO["blue"], width=0.7)
            ticks = list(rounds if len(rounds) <= 30 else rounds[:: math.ceil(len(rounds) / 30)])
            labels = [str(k) for k in ticks]
            if seed:
                # The seed's evaluations come before round 0: its own bar, so the bars add up to the total.
                ax_e.bar([-1], [seed], color=OKABE_ITO["orange"], width=0.7)
                ticks, labels = [-1] + ticks, ["seed"] + labels
            _decades(ax_e, "y", floor=1.0)
            ax_e.set_xticks(ticks)
            ax_e.set_xticklabels(labels)
        ax_e.set_xlabel("round of the search")
        ax_e.set_ylabel("evaluations of F in the round")
        extra = ", ".join(part for part in (f"seed {seed}" if seed else "", f"after the last round {final}"
                                            if final else "") if part)
        ax_e.set_title("evaluations per round" + (f" ({extra})" if extra else ""))
        status = "certified" if alignment.certified else "NOT certified"
        fig.suptitle(_pair_title(a, b, f"E = {alignment.energy:.5g}, lower bound = {alignment.lower_bound:.5g}, "
                                       f"{alignment.evaluations} evaluations ({status})"))
        save_figure(fig, path)


def convergence_summary_figure(
    alignments: list[PairAlignment],
    rtol: float | None,
    style: FigureStyle,
    path: Path,
) -> None:
    """Certificates over all pairs: relative gap against evaluations (one
    line per pair, uncertified in vermillion), evaluations per depth (each
    pair in grey, the median in blue) and each pair's final gap against its
    total evaluations."""
    with report_rc():
        fig = new_figure(style)
        grid = fig.add_gridspec(2, 2)
        ax_g = fig.add_subplot(grid[0, 0])
        ax_e = fig.add_subplot(grid[0, 1])
        ax_s = fig.add_subplot(grid[1, :])
        alpha = max(0.15, min(0.8, 8.0 / math.sqrt(max(len(alignments), 1))))
        for certified_pass in (True, False):
            for al in alignments:
                if al.certified != certified_pass:
                    continue
                evals, upper, lower = _history(al)
                if len(evals):
                    # a marker per depth when there are few, so a one-entry
                    # history (a local method) still shows
                    ax_g.plot(np.maximum(evals, 1), log_gap(upper, lower), marker="o" if len(evals) < 3 else "",
                              markersize=4, color=OKABE_ITO["blue"] if al.certified else FLAG_COLOUR,
                              alpha=alpha if al.certified else 0.9, linewidth=0.9)
        if rtol:
            ax_g.axhline(rtol, color="#666666", linestyle="--", linewidth=1)
        _decades(ax_g)
        ax_g.set_xlabel("evaluations of F (cumulative)")
        ax_g.set_ylabel("relative gap (U - L) / U")
        ax_g.set_title("gap against work, every pair")
        depths = [np.asarray(al.evaluations_per_depth, dtype=float) for al in alignments]
        longest = max((len(d) for d in depths), default=0)
        for d in depths:
            if len(d):
                ax_e.plot(np.arange(len(d)), np.maximum(d, 1.0), color="#999999", alpha=alpha, linewidth=0.8)
        if longest:
            padded = np.full((len(depths), longest), np.nan)
            for r, d in enumerate(depths):
                padded[r, : len(d)] = d
            counts = np.sum(~np.isnan(padded), axis=0)
            median = np.array([np.nanmedian(padded[:, k]) if counts[k] else np.nan for k in range(longest)])
            ax_e.plot(np.arange(longest), np.maximum(median, 1.0), color=OKABE_ITO["blue"], linewidth=2.2,
                      marker="o" if longest < 3 else "", label="median")
            ax_e.legend(fontsize=8, frameon=False, loc="upper right")
            ax_e.set_xticks(np.arange(longest) if longest <= 15 else np.arange(0, longest, math.ceil(longest / 15)))
            _decades(ax_e, "y", floor=1.0)
        ax_e.set_xlabel("round of the search")
        ax_e.set_ylabel("evaluations of F in the round")
        ax_e.set_title("evaluations per round")
        total = np.array([max(al.evaluations, 1) for al in alignments], dtype=float)
        final = log_gap([al.energy for al in alignments], [al.lower_bound for al in alignments])
        ok = np.array([al.certified for al in alignments], dtype=bool)
        if ok.any():
            ax_s.scatter(total[ok], final[ok], s=18, c=OKABE_ITO["blue"], label="certified")
        if (~ok).any():
            ax_s.scatter(total[~ok], final[~ok], s=40, marker="X", c=FLAG_COLOUR, label="not certified")
        if rtol:
            ax_s.axhline(rtol, color="#666666", linestyle="--", linewidth=1, label="tolerance")
        _decades(ax_s)
        ax_s.set_xlabel("total evaluations of F")
        ax_s.set_ylabel("final relative gap")
        ax_s.set_title("final certificate of each pair")
        ax_s.legend(fontsize=8, frameon=False, loc="upper right")
        n_bad = int((~ok).sum())
        fig.suptitle(f"Certificates over {len(alignments)} pairs: {len(alignments) - n_bad} certified, {n_bad} not")
        save_figure(fig, path)
