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
from matplotlib.colors import Normalize
from matplotlib.patches import Rectangle
from matplotlib.ticker import NullFormatter
from scipy.cluster import hierarchy

from morphoalign.registration.result import PairAlignment, relative_gap
from morphoalign.report.geometry import Clustering, MDSResult, View
from morphoalign.report.style import (
    FLAG_COLOUR,
    OKABE_ITO,
    REFERENCE_COLOUR,
    SEQUENTIAL,
    FigureStyle,
    category_style,
    new_figure,
    report_rc,
    save_figure,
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


def gallery_layout(
    n: int, half_widths: list[float], half_height: float, style: FigureStyle, min_tile_in: float = 1.0
) -> GalleryLayout:
    """Layout for ``n`` specimens, one tile per view.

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


# ---------------------------------------------------------------- clouds


def _square_limits(ax, half: float) -> None:
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")


def overlay_figure(
    clouds: list[np.ndarray],
    labels: list[str],
    reference: str,
    views: list[View],
    half_extent: float,
    style: FigureStyle,
    path: Path,
) -> None:
    """All sampled clouds superimposed in the common frame.

    One orthographic panel per standard view (same limits in all), each
    cloud coloured and shaped by specimen (Okabe-Ito colours, markers cycled
    beyond seven); the reference is drawn last, in black.

    Parameters
    ----------
    clouds : list of ndarray, shape (k, 3)
        ``T_i x`` for each specimen's normalised cloud.
    half_extent : float
        Axis limits are ``[-half_extent, half_extent]`` (normalised units).
    """
    with report_rc():
        fig = new_figure(style)
        axes = fig.subplots(2, 2).ravel()
        order = [i for i, s in enumerate(labels) if s != reference] + [i for i, s in enumerate(labels) if s == reference]
        marker_size = max(2.0, 14.0 / math.sqrt(max(len(labels), 1)))
        handles = {}
        for ax, view in zip(axes, views):
            for colour_index, i in enumerate(order):
                xy = view.project(clouds[i])
                if labels[i] == reference:
                    colour, marker = REFERENCE_COLOUR, "o"
                else:
                    colour, marker = category_style(colour_index)
                h = ax.scatter(xy[:, 0], xy[:, 1], s=marker_size, c=colour, marker=marker,
                               linewidths=0, alpha=0.75 if labels[i] != reference else 0.9)
                handles.setdefault(i, h)
            _square_limits(ax, half_extent)
            ax.set_title(f"view along {view.name}")
            ax.tick_params(labelsize=8)
        legend_ax = axes[len(views)] if len(views) < 4 else None
        if legend_ax is not None:
            legend_ax.axis("off")
            names = [labels[i] + (" (reference)" if labels[i] == reference else "") for i in order]
            ncol = 1 if len(order) <= 12 else 2 if len(order) <= 28 else 3
            legend = legend_ax.legend(
                [handles[i] for i in order], names, loc="center", ncol=ncol, markerscale=2.5,
                fontsize=label_fontsize(len(order) / ncol, 9.0, 6.0), frameon=False,
                title="specimen",
            )
            for handle in legend.legend_handles:
                handle.set_alpha(1.0)  # full colour in the key, whatever the points' alpha
        fig.suptitle("Sampled clouds in the common frame (normalised units)")
        save_figure(fig, path)


def pair_figure(
    moved: np.ndarray,
    matched: np.ndarray,
    names: tuple[str, str],
    alignment: PairAlignment,
    views: list[View],
    style: FigureStyle,
    path: Path,
) -> None:
    """Side-by-side view of one pair with correspondence lines.

    Left: ``R p_i`` (the first specimen aligned onto the second); right:
    ``q_pi(i)``, shifted sideways; each line joins a point to its match and
    is coloured by the residual ``||R p_i - q_pi(i)||`` (viridis), the
    largest drawn on top. Both clouds are shown in the common frame (the
    second specimen's synchronised transform applied to both), so the
    panels line up with the gallery.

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
        axes = fig.subplots(len(views), 1)
        axes = np.atleast_1d(axes)
        for ax, view in zip(axes, views):
            p = view.project(moved)
            q = view.project(matched)
            shift = (p[:, 0].max() - q[:, 0].min()) + 0.4 * (np.ptp(p[:, 0]) + 1e-12)
            q = q + np.array([shift, 0.0])
            segments = np.stack([p[order], q[order]], axis=1)
            lines = LineCollection(segments, cmap=SEQUENTIAL, norm=norm, linewidths=0.6, alpha=0.85)
            lines.set_array(residual[order])
            ax.add_collection(lines)
            ax.scatter(p[:, 0], p[:, 1], s=5, c=OKABE_ITO["blue"], linewidths=0, zorder=3, label=f"{a} aligned")
            ax.scatter(q[:, 0], q[:, 1], s=5, c=OKABE_ITO["orange"], linewidths=0, zorder=3, label=b)
            ax.set_aspect("equal")
            ax.autoscale_view()
            ax.set_title(f"view along {view.name}: {a} (left, aligned) and {b} (right)")
            ax.set_yticks([])
            ax.set_xticks([])
            for side in ("left", "bottom"):
                ax.spines[side].set_visible(False)
        bar = fig.colorbar(lines, ax=list(axes), shrink=0.8, location="right")
        bar.set_label("residual $\\|R p_i - q_{\\pi(i)}\\|$ (normalised units)")
        status = "certified" if alignment.certified else "NOT certified"
        mirror = ", reflection" if alignment.is_reflection else ""
        fig.suptitle(
            f"{a} \u2192 {b}: E = {alignment.energy:.4g}, distance = {alignment.distance:.4g}, "
            f"gap = {alignment.gap:.2g} ({status}{mirror})"
        )
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=2, fontsize=9,
                   markerscale=2.5, frameon=False)
        save_figure(fig, path)


# ---------------------------------------------------------------- distances


def distance_figure(
    distances: np.ndarray,
    labels: list[str],
    clustering: Clustering,
    style: FigureStyle,
    path: Path,
) -> None:
    """Heatmap of the distance matrix in clustering order, with its dendrogram.

    Rows and columns are sorted by the leaf order of the average-linkage
    dendrogram drawn on the left (its leaves line up with the rows); values
    are written in the cells for up to 12 specimens.
    """
    n = len(labels)
    order = clustering.order
    ordered = np.asarray(distances, dtype=float)[np.ix_(order, order)]
    fs = label_fontsize(n)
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
        ticks = np.arange(n) + 0.5
        ordered_labels = [labels[i] for i in order]
        ax_h.set_xticks(ticks, ordered_labels, rotation=90, fontsize=fs)
        ax_h.set_yticks(ticks, ordered_labels, fontsize=fs)
        ax_h.yaxis.tick_right()
        ax_h.tick_params(length=0)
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
        fig.suptitle("Pairwise distances, ordered by average-linkage clustering")
        save_figure(fig, path)


def _spread_labels(xy: np.ndarray, span: float, steps: int = 60) -> np.ndarray:
    """Label anchor offsets that keep labels off each other and off points.

    A few deterministic repulsion steps in data units: each label starts
    just above-right of its point and is pushed away from nearby labels and
    points, with a spring back to its point. Cost: O(steps N^2).
    """
    n = len(xy)
    base = np.array([0.02, 0.02]) * span
    pos = xy + base
    radius = 0.06 * span
    for _ in range(steps):
        force = np.zeros_like(pos)
        for others, weight, same in ((pos, 1.0, True), (xy, 0.6, False)):
            diff = pos[:, None, :] - others[None, :, :]
            dist = np.linalg.norm(diff, axis=2)
            if same:
                np.fill_diagonal(dist, np.inf)
            overlap = np.clip(radius - dist, 0.0, None)
            push = diff / np.maximum(dist, 1e-9)[..., None] * overlap[..., None]
            force += weight * push.sum(axis=1)
        force += 0.1 * (xy + base - pos)
        pos = pos + 0.3 * force
    return pos if n else xy


def mds_figure(
    mds: MDSResult,
    labels: list[str],
    tree_edges: list[tuple[int, int]],
    reference: str,
    mirrored: list[bool],
    style: FigureStyle,
    path: Path,
) -> None:
    """Classical MDS scatter with the minimum spanning tree and point labels.

    The reference is a black diamond; mirrored specimens are hollow
    vermillion circles; the tree's edges are grey lines.
    """
    xy = mds.coordinates[:, :2]
    with report_rc():
        fig = new_figure(style)
        ax = fig.add_subplot()
        for i, j in tree_edges:
            ax.plot(xy[[i, j], 0], xy[[i, j], 1], color="#888888", linewidth=1.0, zorder=1)
        for i, label in enumerate(labels):
            if label == reference:
                ax.scatter(*xy[i], s=60, marker="D", c=REFERENCE_COLOUR, zorder=3)
            elif mirrored[i]:
                ax.scatter(*xy[i], s=50, marker="o", facecolors="white", edgecolors=FLAG_COLOUR, linewidths=1.8, zorder=3)
            else:
                ax.scatter(*xy[i], s=45, marker="o", c=OKABE_ITO["blue"], zorder=3)
        span = float(max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1e-12))
        anchors = _spread_labels(xy, span)
        fs = label_fontsize(len(labels), 9.0, 6.0)
        for i, label in enumerate(labels):
            ax.annotate(label, xy[i], xytext=anchors[i], textcoords="data", fontsize=fs,
                        ha="left", va="bottom", zorder=4,
                        arrowprops=dict(arrowstyle="-", color="#bbbbbb", linewidth=0.5, shrinkA=0, shrinkB=2))
        # room for the labels, which extend right of and above their anchors
        pad = 0.12 * span
        ax.update_datalim(np.vstack([anchors + [2 * pad, pad], xy - pad]))
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.set_xlabel(f"MDS 1 ({100 * mds.explained[0]:.0f}% of variance)")
        ax.set_ylabel(f"MDS 2 ({100 * mds.explained[1]:.0f}% of variance)")
        handles = [
            ax.scatter([], [], s=60, marker="D", c=REFERENCE_COLOUR, label=f"reference ({reference})"),
            ax.scatter([], [], s=45, marker="o", c=OKABE_ITO["blue"], label="specimen"),
        ]
        if any(mirrored):
            handles.append(ax.scatter([], [], s=50, marker="o", facecolors="white", edgecolors=FLAG_COLOUR,
                                      linewidths=1.8, label="mirrored"))
        handles.append(ax.plot([], [], color="#888888", label="minimum spanning tree")[0])
        # below the axes, where it cannot cover a point or a label
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8.5, frameon=False)
        ax.set_title("Classical MDS of Procrustes distances")
        save_figure(fig, path)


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
    evaluations per breadth-first depth (as in Figure 1 of Dym & Kovalsky 2019)."""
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
            ax_b.legend(fontsize=8, frameon=False)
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
        per_depth = np.asarray(alignment.evaluations_per_depth, dtype=float)
        if len(per_depth):
            depth = np.arange(len(per_depth))
            ax_e.bar(depth, np.maximum(per_depth, 1.0), color=OKABE_ITO["blue"], width=0.7)
            _decades(ax_e, "y", floor=1.0)
            ax_e.set_xticks(depth if len(depth) <= 30 else depth[:: math.ceil(len(depth) / 30)])
        ax_e.set_xlabel("depth of the breadth-first search")
        ax_e.set_ylabel("evaluations at depth")
        ax_e.set_title("evaluations per depth")
        status = "certified" if alignment.certified else "NOT certified"
        fig.suptitle(
            f"{a} \u2192 {b}: E = {alignment.energy:.5g}, lower bound = {alignment.lower_bound:.5g}, "
            f"{alignment.evaluations} evaluations ({status})"
        )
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
            ax_e.legend(fontsize=8, frameon=False)
            ax_e.set_xticks(np.arange(longest) if longest <= 15 else np.arange(0, longest, math.ceil(longest / 15)))
            _decades(ax_e, "y", floor=1.0)
        ax_e.set_xlabel("depth of the breadth-first search")
        ax_e.set_ylabel("evaluations at depth")
        ax_e.set_title("evaluations per depth")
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
        ax_s.legend(fontsize=8, frameon=False)
        n_bad = int((~ok).sum())
        fig.suptitle(f"Certificates over {len(alignments)} pairs: {len(alignments) - n_bad} certified, {n_bad} not")
        save_figure(fig, path)
