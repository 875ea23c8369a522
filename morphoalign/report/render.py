"""Off-screen mesh rendering with pyvista (VTK), one reused plotter.

Call :func:`morphoalign.report.backend.probe_offscreen` first: importing this
module creates no window, but rendering on a broken GL stack can kill the
process, which the probe rules out in a child process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterable, Iterator

import numpy as np

from morphoalign.report.geometry import View
from morphoalign.report.style import BACKGROUND, MESH_COLOUR

# Off-screen without an X server; must precede the first VTK window.
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

#: Meshes above this many triangles are decimated before rendering: a tile
#: is a few hundred pixels wide, so finer detail cannot show, and rendering
#: time stays bounded for dense scans.
MAX_RENDER_FACES = 150_000


@dataclass
class TileMesh:
    """A surface (or, lacking faces, a point set) to draw in one gallery row.

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        In the common frame (normalised units).
    faces : ndarray of int, shape (F, 3), or None
        Triangles wound for the common frame (see
        :func:`morphoalign.collection.result.orient_faces`); ``None`` draws
        ``vertices`` as points.
    """

    vertices: np.ndarray
    faces: np.ndarray | None


def _polydata(tile: TileMesh):
    import pyvista as pv

    vertices = np.ascontiguousarray(tile.vertices, dtype=float)
    if tile.faces is None or len(tile.faces) == 0:
        return pv.PolyData(vertices), False
    faces = np.asarray(tile.faces, dtype=np.int64)
    mesh = pv.PolyData.from_regular_faces(vertices, faces)
    if mesh.n_cells > MAX_RENDER_FACES:
        mesh = mesh.decimate(1.0 - MAX_RENDER_FACES / mesh.n_cells)
    return mesh, True


def render_tiles(
    tiles: Iterable[TileMesh],
    views: list[View],
    *,
    parallel_scale: float,
    sizes: list[tuple[int, int]],
) -> Iterator[list[np.ndarray]]:
    """Render each mesh from each view with one plotter, reused throughout.

    All tiles share one orthographic camera model: focal point at the common
    frame's origin (each specimen's sample centroid), the same
    ``parallel_scale`` (half the visible height, normalised units) and the
    same tile height, hence the same pixels per unit in every tile; the same
    light kit and colour, so sizes and shading are comparable across
    specimens. Memory is bounded by one plotter plus one row of tiles.

    Parameters
    ----------
    tiles : iterable of TileMesh
    views : list of View
    parallel_scale : float
        Half-height of the visible region in normalised units.
    sizes : list of (int, int)
        ``(width, height)`` in pixels of each view's tile; all heights equal.

    Yields
    ------
    list of ndarray of uint8, shape (height, width_k, 3)
        One RGB tile per view, for each mesh in input order.

    Notes
    -----
    Cost: one render per (mesh, view); O(F) each.
    """
    import pyvista as pv

    if len(sizes) != len(views) or len({h for _, h in sizes}) != 1:
        raise ValueError("render_tiles needs one (width, height) per view, all of one height")
    height = sizes[0][1]
    plotter = pv.Plotter(off_screen=True, window_size=sizes[0], lighting="light_kit")
    try:
        plotter.set_background(BACKGROUND)
        plotter.enable_parallel_projection()
        try:
            # FXAA is not supported off-screen (EGL/OSMesa); supersampling is.
            plotter.enable_anti_aliasing("ssaa")
        except Exception:  # anti-aliasing is cosmetic; some GL stacks lack it
            pass
        distance = 10.0 * max(parallel_scale, 1e-9)
        for tile in tiles:
            mesh, is_surface = _polydata(tile)
            if is_surface:
                plotter.add_mesh(
                    mesh, name="specimen", color=MESH_COLOUR, smooth_shading=True,
                    specular=0.2, reset_camera=False,
                )
            else:
                plotter.add_mesh(
                    mesh, name="specimen", color="#5a5a5a", render_points_as_spheres=True,
                    point_size=max(2.0, height / 60.0), reset_camera=False,
                )
            row = []
            for view, (width, h) in zip(views, sizes):
                plotter.window_size = (width, h)
                camera = plotter.camera
                camera.focal_point = (0.0, 0.0, 0.0)
                camera.position = tuple(distance * view.direction)
                camera.up = tuple(view.up)
                camera.parallel_scale = parallel_scale
                plotter.renderer.reset_camera_clipping_range()
                # screenshot() does not re-render after a camera change.
                plotter.render()
                image = np.asarray(plotter.screenshot(return_img=True))
                row.append(np.ascontiguousarray(image[:h, :width, :3], dtype=np.uint8))
            yield row
    finally:
        plotter.close()
        plotter.deep_clean()
