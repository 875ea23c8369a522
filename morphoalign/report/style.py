"""Shared look of the report: colour-blind-safe palettes, fonts, figure sizes."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import matplotlib
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

#: Okabe & Ito (2008) categorical colours, safe for the common colour-vision
#: deficiencies. Black is reserved for the reference specimen and yellow
#: comes last because it is faint on white.
OKABE_ITO = {
    "blue": "#0072B2",
    "orange": "#E69F00",
    "bluish green": "#009E73",
    "vermillion": "#D55E00",
    "reddish purple": "#CC79A7",
    "sky blue": "#56B4E9",
    "yellow": "#F0E442",
    "black": "#000000",
}
CATEGORY_COLOURS = [OKABE_ITO[k] for k in ("blue", "orange", "bluish green", "vermillion", "reddish purple", "sky blue", "yellow")]
REFERENCE_COLOUR = OKABE_ITO["black"]
FLAG_COLOUR = OKABE_ITO["vermillion"]
#: Sequential maps: perceptually uniform and readable in grey and by
#: colour-blind readers.
SEQUENTIAL = "viridis"
SEQUENTIAL_ALT = "cividis"
MESH_COLOUR = "#d9d4c7"
BACKGROUND = "white"

_RC = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "figure.titlesize": 12,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "savefig.facecolor": "white",
    "figure.facecolor": "white",
    "image.cmap": SEQUENTIAL,
}


@dataclass(frozen=True)
class FigureStyle:
    """Output geometry shared by all figures.

    Attributes
    ----------
    dpi : int
        Pixels per inch of the PNG files.
    size : tuple of float
        ``(width, height)`` of a single-panel figure in inches; the PNG is
        ``round(width * dpi) x round(height * dpi)`` pixels. Fonts are in
        points, so they keep their printed size at any dpi.
    """

    dpi: int = 150
    size: tuple[float, float] = (8.0, 6.0)

    @property
    def pixels(self) -> tuple[int, int]:
        """``(width, height)`` in pixels of a single-panel figure."""
        return round(self.size[0] * self.dpi), round(self.size[1] * self.dpi)


def specimen_colours(n: int) -> list[str]:
    """``n`` distinct colours for specimens drawn one by one (black is kept for the reference).

    Okabe-Ito up to seven, which stay apart for the common colour-vision
    deficiencies; up to twenty matplotlib's ``tab20``; beyond, evenly spaced
    hues, which no longer stay distinct: the figures draw at most a few
    specimens one by one and the rest as a density or by name.
    """
    if n <= len(CATEGORY_COLOURS):
        return CATEGORY_COLOURS[:n]
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    if n <= 20:
        return [to_hex(c) for c in colormaps["tab20"].colors[:n]]
    return [to_hex(colormaps["hsv"](k / n)) for k in range(n)]


@contextmanager
def report_rc():
    """Temporarily apply the report's font sizes and colours to matplotlib."""
    with matplotlib.rc_context(_RC):
        yield


def new_figure(style: FigureStyle, size: tuple[float, float] | None = None, layout: str | None = "constrained") -> Figure:
    """A figure of ``size`` inches on an Agg canvas, without pyplot.

    No window and no global figure registry: nothing to leak between
    figures, and the caller's own matplotlib backend (a notebook's, say) is
    left alone.
    """
    fig = Figure(figsize=size or style.size, dpi=style.dpi, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path) -> None:
    """Write ``fig`` as PNG at its own size and dpi (no tight cropping, so the
    pixel size is exactly ``size * dpi``), with fixed metadata so that the
    same inputs give the same bytes."""
    fig.savefig(path, format="png", dpi=fig.dpi, metadata={"Software": None})
