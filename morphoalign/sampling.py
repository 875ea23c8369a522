"""Farthest-point sampling of specimen surfaces into point clouds, and normalisation.

Surface sampling draws a dense, area-weighted random sample of the triangles
(seeded, so it is reproducible) and then runs Euclidean farthest-point
sampling (FPS) on it, so that unevenly meshed specimens are sampled evenly
over their area. Vertex sampling runs FPS on the mesh vertices directly.

FPS is greedy: each new point is the one farthest from those already chosen.
Two consequences used by the rest of the package:

* **Nested resolutions.** The first ``k1`` points of a ``k2``-point sample are
  exactly the ``k1``-point sample (the dense sample does not depend on ``k``).
* **Covering guarantee.** The covering radius of a ``k``-point FPS sample is at
  most twice the best possible over all ``k``-subsets (Gonzalez, 1985).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from morphoalign.errors import MorphoalignError, ParameterError
from morphoalign.io.meshes import Specimen
from morphoalign.io.pointfiles import PointSpecimen

#: Size of the dense area-weighted surface sample FPS runs on. It does not
#: depend on the number of points requested, which keeps samples nested.
DENSE_SURFACE_POINTS = 20000

#: Sampling modes of :func:`sample_specimen`: farthest points over an
#: area-weighted surface sample, or over the mesh vertices.
SAMPLING_MODES = ("surface", "vertices")
#: Points sampled from each mesh when none are asked for (point files default to their own count).
DEFAULT_POINTS = 200


@dataclass
class SampledCloud:
    """A normalised point cloud and the map back to the original coordinates.

    ``raw = points * scale + centroid`` recovers the sample in the mesh's units.

    Attributes
    ----------
    points : ndarray, shape (k, d)
        Centred, unit centroid size (Frobenius norm 1); ``d`` = 3 for meshes,
        2 or 3 for point files.
    centroid : ndarray, shape (d,)
        Mean of the raw sample.
    scale : float
        Centroid size of the raw sample, ``||raw - centroid||_F``.
    """

    points: np.ndarray
    centroid: np.ndarray
    scale: float

    @property
    def raw(self) -> np.ndarray:
        """The sample in the original coordinates, shape (k, 3)."""
        return self.points * self.scale + self.centroid


@njit(cache=True)
def _fps_kernel(points, k, start):
    m = points.shape[0]
    chosen = np.empty(k, dtype=np.int64)
    nearest = np.empty(m, dtype=np.float64)
    chosen[0] = start
    sx, sy, sz = points[start, 0], points[start, 1], points[start, 2]
    for j in range(m):
        dx = points[j, 0] - sx
        dy = points[j, 1] - sy
        dz = points[j, 2] - sz
        nearest[j] = dx * dx + dy * dy + dz * dz
    for i in range(1, k):
        best = 0
        best_d = -1.0
        for j in range(m):
            if nearest[j] > best_d:
                best_d = nearest[j]
                best = j
        chosen[i] = best
        sx, sy, sz = points[best, 0], points[best, 1], points[best, 2]
        for j in range(m):
            dx = points[j, 0] - sx
            dy = points[j, 1] - sy
            dz = points[j, 2] - sz
            d = dx * dx + dy * dy + dz * dz
            if d < nearest[j]:
                nearest[j] = d
    return chosen


def farthest_point_sampling(points, k: int, *, start: int | None = None) -> np.ndarray:
    """Indices of a ``k``-point farthest-point sample of ``points``.

    Parameters
    ----------
    points : array_like, shape (m, 3)
    k : int
        Number of points, ``1 <= k <= m``.
    start : int, optional
        Index of the first point. Default: the point farthest from the
        centroid (lowest index on ties), which does not depend on the order
        of the rotation or the orientation of the input.

    Returns
    -------
    ndarray of int64, shape (k,)
        Indices into ``points``, in the order chosen.

    Notes
    -----
    ``O(m k)`` time, ``O(m)`` memory. Ties are broken by the lowest index, so
    the result is deterministic.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (m, 3), got {points.shape}")
    m = points.shape[0]
    if not 1 <= k <= m:
        raise ValueError(f"cannot sample {k} points from {m}")
    if start is None:
        d = np.sum((points - points.mean(axis=0)) ** 2, axis=1)
        start = int(np.argmax(d))
    if not 0 <= start < m:
        raise ValueError(f"start index {start} outside 0..{m - 1}")
    return _fps_kernel(points, int(k), int(start))


def dense_surface_sample(vertices, faces, count: int = DENSE_SURFACE_POINTS, *, seed: int = 0) -> np.ndarray:
    """Area-weighted uniform random points on a triangle mesh.

    Each point picks a triangle with probability proportional to its area and
    a uniform position in it (``sqrt`` trick on barycentric coordinates).

    Parameters
    ----------
    vertices : ndarray, shape (V, 3)
    faces : ndarray of int, shape (F, 3)
    count : int
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same points.

    Returns
    -------
    ndarray, shape (count, 3)
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("mesh has zero surface area")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(areas)
    cdf /= cdf[-1]
    tri = np.searchsorted(cdf, rng.random(count), side="right")
    tri = np.minimum(tri, len(faces) - 1)
    r1 = np.sqrt(rng.random(count))
    r2 = rng.random(count)
    w_a = 1.0 - r1
    w_b = r1 * (1.0 - r2)
    w_c = r1 * r2
    return w_a[:, None] * a[tri] + w_b[:, None] * b[tri] + w_c[:, None] * c[tri]


def sample_surface(vertices, faces, k: int, *, seed: int = 0, dense: int = DENSE_SURFACE_POINTS) -> np.ndarray:
    """``k`` evenly spread points on the surface: FPS over a dense area-weighted sample.

    Parameters
    ----------
    vertices : ndarray, shape (V, 3)
    faces : ndarray of int, shape (F, 3)
    k : int
        Number of points, at most ``dense``.
    seed : int
        Seed of the dense sample.
    dense : int
        Size of the dense sample; keep it fixed across ``k`` for nested samples.

    Returns
    -------
    ndarray, shape (k, 3)

    Notes
    -----
    ``O(F + dense * k)`` time.
    """
    if k > dense:
        raise ValueError(f"cannot take {k} points from a dense sample of {dense}")
    cloud = dense_surface_sample(vertices, faces, dense, seed=seed)
    return cloud[farthest_point_sampling(cloud, k)]


def sample_vertices(vertices, k: int) -> np.ndarray:
    """``k`` mesh vertices chosen by FPS, shape (k, 3)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    return vertices[farthest_point_sampling(vertices, k)]


def normalise(points) -> SampledCloud:
    """Centre ``points`` and scale them to unit centroid size.

    Parameters
    ----------
    points : array_like, shape (k, 3)

    Returns
    -------
    SampledCloud
        ``points`` with mean 0 and Frobenius norm 1, the centroid and the
        centroid size (scale).
    """
    points = np.asarray(points, dtype=np.float64)
    centroid = points.mean(axis=0)
    centred = points - centroid
    scale = float(np.linalg.norm(centred))
    if scale == 0.0:
        raise ValueError("cannot normalise a cloud of coincident points")
    return SampledCloud(points=centred / scale, centroid=centroid, scale=scale)


def check_sample_size(k: int, mode: str) -> None:
    """Refuse a sample size or mode that no specimen could satisfy.

    ``k`` must be at least 4 (three points span a plane only); surface
    sampling takes at most :data:`DENSE_SURFACE_POINTS` points, whatever the
    mesh's vertex count; vertex sampling at most the vertex count (checked
    per mesh, see :func:`required_vertices`).

    Raises
    ------
    ParameterError
        Naming ``points`` or ``mode``.
    """
    if mode not in SAMPLING_MODES:
        raise ParameterError("mode", f"must be one of {', '.join(SAMPLING_MODES)}, not {mode!r}")
    if k < 4:
        raise ParameterError("points", f"must be at least 4, not {k}")
    if mode == "surface" and k > DENSE_SURFACE_POINTS:
        raise ParameterError("points", f"surface sampling takes at most {DENSE_SURFACE_POINTS} points, not {k}")


def required_vertices(k: int, mode: str) -> int:
    """Fewest mesh vertices a ``k``-point sample in ``mode`` needs: ``k`` for vertex sampling, none for surface
    sampling (it samples the triangles, not the vertices)."""
    return int(k) if mode == "vertices" else 0


def sample_given_points(points, k: int, *, keep_order: bool = True) -> np.ndarray:
    """``k`` of a point set's own points: all of them, as given, when there are exactly ``k`` (and
    ``keep_order``), else their farthest-point sample. Shape (k, d).

    A landmark or outline file holds the specimen itself, not a surface to
    sample: its points are taken as they are, and only thinned (FPS, which
    is deterministic) when there are more than ``k``.

    Raises
    ------
    ValueError
        Fewer than ``k`` points.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < k:
        raise ValueError(f"only {len(points)} points, fewer than the requested sample size {k}")
    if len(points) == k and keep_order:
        return points.copy()
    # A plane set is sampled as its embedding at z = 0: the same distances, the same sample.
    embedded = np.column_stack([points, np.zeros(len(points))]) if points.shape[1] == 2 else points
    return points[farthest_point_sampling(embedded, k)]


def sample_points(specimen: Specimen | PointSpecimen, k: int, *, mode: str = "surface", seed: int = 0,
                  keep_order: bool = True) -> np.ndarray:
    """A specimen's ``k``-point farthest-point sample in the file's coordinates, shape (k, d).

    Samples of meshes are nested: the first ``k1`` points of a ``k2``-point
    sample (same mode and seed) are the ``k1``-point sample, bit for bit.
    A point-set specimen (:class:`~morphoalign.io.pointfiles.PointSpecimen`,
    2D or 3D) is sampled from its own points whatever the mode
    (:func:`sample_given_points`); nested too, unless exactly ``k2`` points
    are kept in their given order (``keep_order=False`` orders them by FPS).

    Raises
    ------
    MorphoalignError
        As :func:`sample_specimen`.
    """
    try:
        if isinstance(specimen, PointSpecimen):
            if mode not in SAMPLING_MODES:
                raise ParameterError("mode", f"must be one of {', '.join(SAMPLING_MODES)}, not {mode!r}")
            return sample_given_points(specimen.points, k, keep_order=keep_order)
        if mode == "surface":
            if specimen.n_faces == 0:
                raise ValueError("surface sampling needs faces")
            return sample_surface(specimen.vertices, specimen.faces, k, seed=seed)
        if mode == "vertices":
            return sample_vertices(specimen.vertices, k)
        raise ParameterError("mode", f"must be one of {', '.join(SAMPLING_MODES)}, not {mode!r}")
    except ValueError as exc:
        raise MorphoalignError(f"{specimen.path}: cannot sample {k} points ({exc})") from None


def sample_specimen(specimen: Specimen, k: int, *, mode: str = "surface", seed: int = 0) -> SampledCloud:
    """Sample a specimen into a normalised ``k``-point cloud.

    Parameters
    ----------
    specimen : Specimen
    k : int
    mode : {"surface", "vertices"}
        Surface FPS (even over the area) or FPS over the vertices.
    seed : int
        Seed of the dense surface sample (unused for ``"vertices"``).

    Returns
    -------
    SampledCloud

    Raises
    ------
    MorphoalignError
        Naming the mesh file when it cannot give ``k`` points (no faces for
        surface sampling, too few vertices, zero area).
    """
    raw = sample_points(specimen, k, mode=mode, seed=seed)
    try:
        return normalise(raw)
    except ValueError as exc:
        raise MorphoalignError(f"{specimen.path}: cannot sample {k} points ({exc})") from None


def sample_specimens(specimens, k: int, *, mode: str = "surface", seed: int = 0,
                     keep_size: bool = False) -> list[SampledCloud]:
    """:func:`sample_specimen` for every specimen, in order (the one loop every command uses).

    With ``keep_size`` each cloud is centred but keeps the specimen's units
    (``scale = 1``; :func:`in_own_units`).  Cost ``O(N (F + DENSE_SURFACE_POINTS k))``
    for surface sampling.
    """
    clouds = [sample_specimen(s, k, mode=mode, seed=seed) for s in specimens]
    return [in_own_units(c) for c in clouds] if keep_size else clouds


def in_own_units(cloud: SampledCloud) -> SampledCloud:
    """The same sample centred, in the specimen's own units (``scale = 1``).

    Partial matching compares specimens of which a part is missing or is
    debris: their centroid size is not their size, so scaling each to unit
    centroid size would change their sizes relative to each other and no
    rigid motion would fit the part they share.  Distances between such
    clouds are in the specimens' units (form, not shape).
    """
    return SampledCloud(points=cloud.points * cloud.scale, centroid=cloud.centroid, scale=1.0)
