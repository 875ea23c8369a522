"""Array geometry behind the report's figures: frames, views, MDS, orderings.

Everything here is plain numpy/scipy on arrays, independent of any plotting
library, so that it can be tested against exact answers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.cluster import hierarchy
from scipy.spatial.distance import squareform


@dataclass(frozen=True)
class View:
    """An orthographic camera looking at the origin.

    Attributes
    ----------
    name : str
        Short label, e.g. ``"axis 3"`` (looking down the reference's third
        principal axis).
    direction : ndarray, shape (3,)
        Unit vector from the origin towards the camera.
    up : ndarray, shape (3,)
        Unit vector drawn pointing up on screen (orthogonal to ``direction``).
    right : ndarray, shape (3,)
        Unit vector drawn pointing right on screen: ``up x direction``, so the
        screen basis ``(right, up, direction)`` is right-handed and a view
        never mirrors the scene.
    axis_labels : (str, str)
        What the screen's horizontal and vertical axes are, e.g.
        ``("axis 1", "axis 2")``.
    """

    name: str
    direction: np.ndarray
    up: np.ndarray
    right: np.ndarray
    axis_labels: tuple[str, str] = ("", "")

    def project(self, points: np.ndarray) -> np.ndarray:
        """Screen coordinates ``(x . right, x . up)`` of ``points`` (m, 3) -> (m, 2)."""
        points = np.asarray(points, dtype=float)
        return np.column_stack([points @ self.right, points @ self.up])


@dataclass(frozen=True)
class PrincipalFrame:
    """Principal axes of a centred point cloud.

    Attributes
    ----------
    axes : ndarray, shape (3, 3)
        Rows ``e_1, e_2, e_3``: orthonormal eigenvectors of the second-moment
        matrix ``X^T X`` in decreasing order of eigenvalue, with
        ``e_3 = e_1 x e_2`` (a rotation, never a reflection).
    variances : ndarray, shape (3,)
        The eigenvalues ``sum_i (x_i . e_k)^2``, decreasing.
    """

    axes: np.ndarray
    variances: np.ndarray


def principal_frame(points: np.ndarray, toward: np.ndarray | None = None) -> PrincipalFrame:
    """Principal axes of ``points`` (m, 3) about the origin, with fixed signs.

    The eigenvector signs are not defined by the eigenproblem; they are fixed
    so that the third moment ``sum_i (x_i . e_k)^3`` is non-negative along
    ``e_1`` and ``e_2`` (the heavier tail points the positive way), falling
    back to the largest coordinate being positive for symmetric clouds, and
    ``e_3 = e_1 x e_2``. When ``toward`` (3,) is given and not orthogonal to
    ``e_3``, ``e_2`` and ``e_3`` are both negated if needed so that
    ``toward . e_3 > 0`` (still a rotation). The same cloud therefore always
    gives the same views. Cost: O(m).
    """
    x = np.asarray(points, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) < 3:
        raise ValueError(f"expected an (m, 3) array with m >= 3, got shape {x.shape}")
    values, vectors = np.linalg.eigh(x.T @ x)
    order = np.argsort(values)[::-1]
    values = values[order]
    axes = vectors[:, order].T.copy()
    scale = max(float(np.abs(x).max()), 1e-300)
    for k in range(2):
        skew = float(np.sum((x @ axes[k] / scale) ** 3))
        if abs(skew) > 1e-9 * len(x):
            sign = np.sign(skew)
        else:
            sign = np.sign(axes[k][np.argmax(np.abs(axes[k]))])
        axes[k] *= sign
    axes[2] = np.cross(axes[0], axes[1])
    if toward is not None:
        toward = np.asarray(toward, dtype=float)
        along = float(toward @ axes[2])
        if abs(along) > 1e-9 * max(float(np.linalg.norm(toward)), 1e-300) and along < 0:
            axes[1] *= -1.0
            axes[2] *= -1.0
    return PrincipalFrame(axes=axes, variances=values)


def open_side(vertices: np.ndarray, faces: np.ndarray, threshold: float = 0.05) -> np.ndarray | None:
    """Direction the outer side of an open surface faces, or None.

    The area-weighted sum of the oriented triangle normals,
    ``n = sum_f (v1 - v0) x (v2 - v0) / 2``, vanishes for a closed surface
    and, for an open one with outward normals (a scanned tooth crown without
    its base), points away from the opening (for a crown: occlusally). It is
    returned when ``|n|`` exceeds ``threshold`` times the total area, else
    None. Cost: O(F).
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    if f.size == 0:
        return None
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    total = 0.5 * float(np.linalg.norm(cross, axis=1).sum())
    net = 0.5 * cross.sum(axis=0)
    if total <= 0 or float(np.linalg.norm(net)) < threshold * total:
        return None
    return net


def standard_views(frame: PrincipalFrame) -> list[View]:
    """The three standard views along the reference's principal axes.

    * ``axis 3``: looking down ``e_3`` (least spread), ``e_1`` right, ``e_2`` up:
      the view that shows the largest silhouette (occlusal view of a tooth);
    * ``axis 2``: looking down ``e_2``, ``e_1`` right, ``e_3`` up;
    * ``axis 1``: looking down ``e_1``, ``e_2`` right, ``e_3`` up.

    For every view the screen basis is right-handed, so none is a mirror image.
    """
    e1, e2, e3 = frame.axes
    # (camera direction, up, the axes seen across and up); right = up x direction keeps the basis proper:
    # e2 x e3 = e1, e3 x -e2 = e1, e3 x e1 = e2.
    specs = [("axis 3", e3, e2, ("axis 1", "axis 2")), ("axis 2", -e2, e3, ("axis 1", "axis 3")),
             ("axis 1", e1, e3, ("axis 2", "axis 3"))]
    views = []
    for name, direction, up, labels in specs:
        right = np.cross(up, direction)
        views.append(View(name=name, direction=direction.copy(), up=up.copy(), right=right, axis_labels=labels))
    return views


def plane_view() -> View:
    """The one view of a plane study: its own ``x`` right and ``y`` up (no camera to place, nothing mirrored).

    ``right`` and ``up`` are 2-vectors, so :meth:`View.project` takes ``(m, 2)`` points as they are.
    """
    return View(name="", direction=np.array([0.0, 0.0, 1.0]), up=np.array([0.0, 1.0]), right=np.array([1.0, 0.0]),
                axis_labels=("x", "y"))


def is_outline(points: np.ndarray) -> bool:
    """Whether ``points`` (m, d) in file order trace a curve: consecutive points are nearly as close as nearest
    neighbours (median step at most twice the median nearest-neighbour distance), as on an outline and
    unlike landmarks listed in an arbitrary order. Cost ``O(m log m)``."""
    from scipy.spatial import cKDTree

    x = np.asarray(points, dtype=float)
    if len(x) < 4:
        return False
    nearest = cKDTree(x).query(x, k=2)[0][:, 1]
    steps = np.linalg.norm(np.diff(x, axis=0), axis=1)
    return bool(np.median(steps) <= 2.0 * max(float(np.median(nearest)), 1e-300))


def classical_mds(distances: np.ndarray, dims: int = 2) -> "MDSResult":
    """Classical (Torgerson) multidimensional scaling of a distance matrix.

    With ``J = I - 11^T / N`` and ``B = -J D^(2) J / 2`` (``D^(2)`` the
    element-wise squared distances), the coordinates are
    ``X = V_d diag(sqrt(lambda_d))`` for the ``d`` largest eigenpairs of
    ``B``; negative eigenvalues (non-Euclidean distances) give zero columns.
    For distances between points of a ``d``-dimensional Euclidean set the
    embedding reproduces them exactly (up to an orthogonal transform).
    Each column's sign is fixed so that its largest-magnitude entry is
    positive. Cost: O(N^3).

    Parameters
    ----------
    distances : ndarray, shape (N, N)
        Symmetric, zero diagonal.
    dims : int
        Embedding dimension ``d``.

    Returns
    -------
    MDSResult
    """
    d = np.asarray(distances, dtype=float)
    n = d.shape[0]
    if d.ndim != 2 or d.shape[1] != n:
        raise ValueError(f"expected a square matrix, got shape {d.shape}")
    j = np.eye(n) - 1.0 / n
    b = -0.5 * j @ (d**2) @ j
    b = 0.5 * (b + b.T)
    values, vectors = np.linalg.eigh(b)
    order = np.argsort(values)[::-1]
    values, vectors = values[order], vectors[:, order]
    coords = np.zeros((n, dims))
    m = min(dims, n)
    kept = np.clip(values[:m], 0.0, None)
    coords[:, :m] = vectors[:, :m] * np.sqrt(kept)
    for k in range(m):
        col = coords[:, k]
        if np.any(col != 0) and col[np.argmax(np.abs(col))] < 0:
            coords[:, k] = -col
    positive = np.clip(values, 0.0, None).sum()
    explained = np.zeros(dims)
    if positive > 0:
        explained[:m] = kept / positive
    return MDSResult(coordinates=coords, explained=explained, eigenvalues=values)


@dataclass
class MDSResult:
    """Classical MDS embedding.

    Attributes
    ----------
    coordinates : ndarray, shape (N, d)
    explained : ndarray, shape (d,)
        Share of the positive eigenvalue mass carried by each axis.
    eigenvalues : ndarray, shape (N,)
        All eigenvalues of the double-centred matrix, decreasing.
    """

    coordinates: np.ndarray
    explained: np.ndarray
    eigenvalues: np.ndarray


@dataclass
class Clustering:
    """Average-linkage (UPGMA) clustering of a distance matrix.

    Attributes
    ----------
    linkage : ndarray, shape (N-1, 4)
        scipy linkage matrix.
    order : ndarray of int, shape (N,)
        Leaf order (optimal leaf ordering: adjacent leaves are similar).
    """

    linkage: np.ndarray
    order: np.ndarray


def cluster_order(distances: np.ndarray) -> Clustering:
    """Hierarchical clustering (average linkage) with optimal leaf ordering.

    Uses :func:`scipy.cluster.hierarchy.linkage` on the condensed
    ``distances`` (N, N), with ``optimal_ordering=True`` so that the leaf
    order, used to sort the heatmap, puts similar specimens next to each
    other. Deterministic. Cost: O(N^3) at most.
    """
    d = np.asarray(distances, dtype=float)
    n = d.shape[0]
    if n < 2:
        return Clustering(linkage=np.zeros((0, 4)), order=np.arange(n))
    sym = 0.5 * (d + d.T)
    np.fill_diagonal(sym, 0.0)
    condensed = squareform(np.clip(sym, 0.0, None), checks=False)
    if n == 2:
        z = np.array([[0.0, 1.0, float(condensed[0]), 2.0]])
    else:
        z = hierarchy.linkage(condensed, method="average", optimal_ordering=True)
    return Clustering(linkage=z, order=np.asarray(hierarchy.leaves_list(z), dtype=int))



def spread_choice(distances: np.ndarray, start: int, count: int) -> list[int]:
    """``count`` indices spread over a collection: farthest-point selection on ``distances`` (N, N) from
    ``start`` (each next one the farthest from those chosen; the lowest index on ties). Deterministic;
    ``O(N count)``."""
    d = np.asarray(distances, dtype=float)
    n = d.shape[0]
    chosen = [int(start)]
    nearest = d[start].copy()
    while len(chosen) < min(count, n):
        nearest[chosen] = -1.0
        nxt = int(np.argmax(nearest))
        chosen.append(nxt)
        nearest = np.minimum(nearest, d[nxt])
    return chosen


def hull_points(xy: np.ndarray) -> list[int]:
    """Indices of the points of ``xy`` (N, 2) on its convex hull, in counter-clockwise order (all points
    when fewer than three or collinear)."""
    from scipy.spatial import ConvexHull, QhullError

    xy = np.asarray(xy, dtype=float)
    if len(xy) < 3:
        return list(range(len(xy)))
    try:
        return [int(i) for i in ConvexHull(xy).vertices]
    except QhullError:
        return list(range(len(xy)))
