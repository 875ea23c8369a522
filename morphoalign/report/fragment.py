"""The figure of a fitted fragment: its sample drawn over the complete model, off-screen.

The model is rendered as a shaded surface with the report's off-screen VTK
path (:func:`morphoalign.report.backend.probe_offscreen`,
:func:`morphoalign.report.render.render_tiles`); where no OpenGL path works,
or the model has no triangles, it is drawn as a grey cloud instead, so the
figure is made on any headless machine.  The fragment's points go on top.
"""

from __future__ import annotations

import io

import numpy as np

from morphoalign.io.meshes import atomic_write_bytes
from morphoalign.report.geometry import principal_frame, standard_views
from morphoalign.report.style import FLAG_COLOUR, FigureStyle, new_figure, report_rc, save_figure

#: Views drawn side by side (names of :func:`standard_views`).
FRAGMENT_VIEWS = ("axis 3", "axis 2")
#: Model points drawn when the model is shown as a cloud (a spread subsample beyond this).
MODEL_CLOUD_POINTS = 6000


def fragment_figure(model, model_points: np.ndarray, placed: np.ndarray, fit, path, *,
                    style: FigureStyle = FigureStyle(dpi=120, size=(9.0, 4.8)), backend=None) -> None:
    """Write a PNG of the fragment's sample ``placed`` (n, 3, model frame) over the model.

    Parameters
    ----------
    model : morphoalign.collection.fragments.Shape
        The model as read (its triangles are rendered when it has some).
    model_points : ndarray, shape (m, 3)
        The model cloud the fragment was fitted to (drawn without rendering).
    placed : ndarray, shape (n, 3)
    fit : FragmentFit
        Its energy, RMSE and certificate go in the title, and a second line
        when the fit warns that the fragment may not be part of the model.
    path : path-like
    backend : RenderBackend, optional
        Default: :func:`probe_offscreen` (a child process, once per process).

    Notes
    -----
    Both panels share one orthographic camera centred on the model's
    centroid, looking down its least and middle principal axes; the same
    inputs give the same bytes.
    """
    from morphoalign.report.backend import probe_offscreen

    centre = model_points.mean(axis=0)
    frame = principal_frame(model_points - centre)
    views = [v for v in standard_views(frame) if v.name in FRAGMENT_VIEWS]
    reach = np.concatenate([model_points - centre, placed - centre])
    half = 1.05 * max(float(np.max(np.abs(np.concatenate([v.project(reach) for v in views])))), 1e-12)
    width, height = style.pixels
    tile = (int(width / 2), int(height * 0.85))
    found = (backend or probe_offscreen()) if model.faces is not None else None
    images = None
    if found is not None and found.available:
        from morphoalign.report.render import TileMesh, render_tiles

        surface = TileMesh(vertices=model.points - centre, faces=model.faces)
        images = next(render_tiles([surface], views, parallel_scale=half, sizes=[tile] * len(views)))
    with report_rc():
        fig = new_figure(style)
        axes = fig.subplots(1, len(views))
        for panel, (ax, view) in enumerate(zip(axes, views)):
            if images is not None:
                aspect = tile[0] / tile[1]
                ax.imshow(images[panel], extent=(-half * aspect, half * aspect, -half, half), interpolation="bilinear")
            else:
                stride = max(1, len(model_points) // MODEL_CLOUD_POINTS)
                xy = view.project(model_points[::stride] - centre)
                ax.scatter(xy[:, 0], xy[:, 1], s=1.5, color="#9a9a9a", linewidths=0)
            xy = view.project(placed - centre)
            ax.scatter(xy[:, 0], xy[:, 1], s=7, color=FLAG_COLOUR, linewidths=0, label="fragment")
            ax.set_xlim(-half, half)
            ax.set_ylim(-half, half)
            ax.set_aspect("equal")
            ax.set_title(f"view along the model's {view.name}", fontsize=9)
            ax.tick_params(labelsize=7)
        state = "certified" if fit.certified else (
            "no bound yet, best found" if fit.lower_bound <= 0 else f"not proven, gap {fit.gap:.3g}")
        mirrored = ", mirrored" if fit.is_reflection else ""
        drawn = "surface" if images is not None else "points"
        doubt = "\nmay not be part of this model: farther from it than a piece of it would lie" if fit.warning else ""
        fig.suptitle(f"fragment over the model ({drawn}): RMSE {fit.rmse:.4g} model units, {state}{mirrored}{doubt}",
                     color=FLAG_COLOUR if fit.warning else None)
        buffer = io.BytesIO()
        save_figure(fig, buffer)
    atomic_write_bytes(path, buffer.getvalue())  # whole or not at all
