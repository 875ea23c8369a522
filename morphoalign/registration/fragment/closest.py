r"""Closest points on a model cloud: exact queries and a certified distance transform.

For a model cloud ``Q = {q_1, ..., q_m}`` (rows of an ``m x 3`` array) the
closest-point distance of a query ``y`` is ``d(y) = min_j ||y - q_j||``.  The
rigid closest-point energy of :mod:`morphoalign.registration.fragment.fit` sums
``d^2`` over the transformed fragment, so every evaluation is ``n`` queries.

Two structures, both built once per model (:func:`build_model_index`):

**Exact**: a static k-d tree (median splits on the widest axis, leaves of at
most :data:`LEAF_SIZE` points) queried from numba code, seeded with a
candidate point so that only the ball of that candidate's distance is searched.
``scipy.spatial.cKDTree`` is kept as the independent reference
(:func:`reference_distances`).

**Distance transform (grid)**: the nodes ``g = origin + s (a, b, c)`` of a
cubic grid (``size^3`` nodes, spacing ``s``) covering the model's bounding box
widened by :data:`GRID_MARGIN` of its largest extent on every side.  Each node
stores ``D(g)``, the exact distance ``d(g)`` rounded *down* to float32, and the
index ``J(g)`` of a closest model point.  For a query ``y`` with nearest node
``g`` (clamped to the grid when ``y`` lies outside it):

.. math::

    \ell(y) = \max(D(g) - \|y - g\|, \; 0) \;\le\; d(y) \;\le\; \|y - q_{J(g)}\| = u(y).

*Proof.*  ``d`` is 1-Lipschitz (``d(y) >= d(g) - ||y - g||`` by the triangle
inequality applied to the closest point of ``y``) and ``D(g) <= d(g)``; the
upper bound is the distance to an actual model point.  Nothing requires ``y``
to lie inside the grid, so the bracket holds everywhere, and inside the grid
``||y - g|| <= s sqrt(3) / 2``, so ``d(y) - \ell(y) <= s sqrt(3)`` and
``u(y) - d(y) <= s sqrt(3)`` (``||y - q_J|| <= ||y - g|| + d(g)``).  Unlike
Go-ICP's transform (whose correction term is left out), the bracket is what
the search uses, so a certificate computed from it holds for exact distances.

**Cells**: the grid also holds the model's points sorted by their nearest node
(each node's cell is the cube of half-edge ``s / 2`` about it).  A query whose
candidate lies at ``u(y)`` needs only the points within ``u(y)``, which lie in
the cells whose node indices are ``floor((y -+ u(y) - origin) / s + 1/2)`` per
axis: for ``u(y)`` of a few spacings scanning those cells
(:func:`nearest_in_cells_nb`) is exact and cheaper than a descent of the tree.

Memory: 12 bytes per node (``size = 128``: 25 MB; ``300``: 324 MB) and the sorted
model (32 bytes per point).  Build:
one seeded exact query per node, visited in raster order so that the previous
node's closest point seeds the next (``O(size^3 log m)``; measured in
``benchmarks/bench_closest_point.py``).

Numba use follows :mod:`morphoalign.assignment.square`: ``@njit(cache=True,
nogil=True)`` kernels on C-contiguous float64 / int64 arrays; the ``*_nb``
functions can be called from other jitted code.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

__all__ = [
    "LEAF_SIZE",
    "GRID_SIZE",
    "GRID_MARGIN",
    "KDTree",
    "DistanceGrid",
    "ModelIndex",
    "build_kdtree",
    "build_distance_grid",
    "build_model_index",
    "exact_distances",
    "grid_brackets",
    "reference_distances",
    "nearest_nb",
    "grid_bracket_nb",
]

#: Largest number of points in a k-d tree leaf.
LEAF_SIZE = 8
#: Default number of grid nodes per axis.
GRID_SIZE = 128
#: Margin of the grid around the model's bounding box, as a fraction of its largest extent (per side).
GRID_MARGIN = 0.5
#: Depth of the explicit traversal stack (a balanced tree of 2^60 leaves needs 60).
_STACK = 128
#: Relative slack subtracted from grid lower bounds to absorb float64 rounding of ``||y - g||``.
_ROUNDING = 1e-12


@dataclass(frozen=True)
class KDTree:
    """A static k-d tree over a cloud, as flat arrays for numba.

    Attributes
    ----------
    points : ndarray, shape (m, 3)
        The cloud reordered so that every node's points are contiguous.
    index : ndarray of int64, shape (m,)
        ``points[k]`` is row ``index[k]`` of the original cloud.
    start, end : ndarray of int64, shape (nodes,)
        Range of each node's points in ``points``.
    split_axis : ndarray of int64, shape (nodes,)
        Splitting axis, ``-1`` for leaves.
    split_value : ndarray, shape (nodes,)
        Coordinate of the splitting plane (left child ``<=``, right child ``>=``).
    left, right : ndarray of int64, shape (nodes,)
        Children (``-1`` for leaves).
    box : ndarray, shape (nodes, 6)
        Bounding box of each node's points: ``(min x, min y, min z, max x, max y, max z)``.
    """

    points: np.ndarray
    index: np.ndarray
    start: np.ndarray
    end: np.ndarray
    split_axis: np.ndarray
    split_value: np.ndarray
    left: np.ndarray
    right: np.ndarray
    box: np.ndarray

    @property
    def arrays(self) -> tuple:
        """The arrays in the order the ``*_nb`` kernels take them."""
        return (self.points, self.index, self.start, self.end, self.left, self.right, self.box)


def build_kdtree(points: np.ndarray, leaf_size: int = LEAF_SIZE) -> KDTree:
    """Median-split k-d tree of ``points`` (``m x 3``); ``O(m log m)`` time, ``O(m)`` memory."""
    X = np.ascontiguousarray(points, dtype=np.float64)
    m = len(X)
    order = np.arange(m, dtype=np.int64)
    start, end, axis, value, left, right = [], [], [], [], [], []
    stack = [(0, m, -1, 0)]  # (start, end, parent, which child)
    while stack:
        a, b, parent, side = stack.pop()
        node = len(start)
        start.append(a)
        end.append(b)
        axis.append(-1)
        value.append(0.0)
        left.append(-1)
        right.append(-1)
        if parent >= 0:
            (left if side == 0 else right)[parent] = node
        if b - a <= leaf_size:
            continue
        block = X[order[a:b]]
        k = int(np.argmax(np.ptp(block, axis=0)))
        mid = (b - a) // 2
        part = np.argpartition(block[:, k], mid)
        order[a:b] = order[a:b][part]
        axis[node] = k
        value[node] = float(X[order[a + mid], k])
        stack.append((a + mid, b, node, 1))
        stack.append((a, a + mid, node, 0))
    as_int = lambda v: np.asarray(v, dtype=np.int64)  # noqa: E731
    ordered = np.ascontiguousarray(X[order])
    box = np.empty((len(start), 6))
    for node, (a, b) in enumerate(zip(start, end)):
        box[node, :3] = ordered[a:b].min(axis=0)
        box[node, 3:] = ordered[a:b].max(axis=0)
    return KDTree(points=ordered, index=order, start=as_int(start), end=as_int(end),
                  split_axis=as_int(axis), split_value=np.asarray(value, dtype=np.float64),
                  left=as_int(left), right=as_int(right), box=box)


@njit(cache=True, nogil=True, inline="always")
def _box_distance2(box, node, y0, y1, y2):
    a = max(box[node, 0] - y0, 0.0, y0 - box[node, 3])
    b = max(box[node, 1] - y1, 0.0, y1 - box[node, 4])
    c = max(box[node, 2] - y2, 0.0, y2 - box[node, 5])
    return a * a + b * b + c * c


@njit(cache=True, nogil=True, inline="always")
def _scan_nb(points, index, first, last, y0, y1, y2, best2, best):
    """The nearest of rows ``first:last`` of ``points`` if nearer than ``best2``: ``(d^2, index)``."""
    for p in range(first, last):
        a = points[p, 0] - y0
        b = points[p, 1] - y1
        c = points[p, 2] - y2
        d2 = a * a + b * b + c * c
        if d2 < best2:
            best2 = d2
            best = index[p]
    return best2, best


@njit(cache=True, nogil=True)
def nearest_nb(tree_points, tree_index, start, end, left, right, box,
               y0, y1, y2, best2, best, stack_node, stack_bound):
    """Exact closest point of ``y`` given a candidate: returns ``(d^2, original index)``.

    ``best2`` must be the squared distance to model point ``best`` (or
    ``inf`` and ``-1``); only the ball of that radius is searched.  A node is
    skipped when the squared distance from ``y`` to its bounding box is at
    least the best so far; the nearer child is searched first.
    """
    top = 0
    stack_node[0] = 0
    stack_bound[0] = _box_distance2(box, 0, y0, y1, y2)
    while top >= 0:
        node = stack_node[top]
        bound = stack_bound[top]
        top -= 1
        if bound >= best2:
            continue
        lo = left[node]
        if lo < 0:
            best2, best = _scan_nb(tree_points, tree_index, start[node], end[node], y0, y1, y2, best2, best)
            continue
        hi = right[node]
        bl = _box_distance2(box, lo, y0, y1, y2)
        bh = _box_distance2(box, hi, y0, y1, y2)
        if bl > bh:
            lo, hi = hi, lo
            bl, bh = bh, bl
        if bh < best2:
            top += 1
            stack_node[top] = hi
            stack_bound[top] = bh
        if bl < best2:
            top += 1
            stack_node[top] = lo
            stack_bound[top] = bl
    return best2, best


@njit(cache=True, nogil=True)
def _exact_kernel(queries, model, tree_points, tree_index, start, end, left, right, box,
                  seeds, out_d2, out_index):
    stack_node = np.empty(_STACK, dtype=np.int64)
    stack_bound = np.empty(_STACK)
    for i in range(queries.shape[0]):
        y0, y1, y2 = queries[i, 0], queries[i, 1], queries[i, 2]
        s = seeds[i]
        best2 = np.inf
        if s >= 0:
            a = model[s, 0] - y0
            b = model[s, 1] - y1
            c = model[s, 2] - y2
            best2 = a * a + b * b + c * c
        d2, j = nearest_nb(tree_points, tree_index, start, end, left, right, box,
                           y0, y1, y2, best2, s, stack_node, stack_bound)
        out_d2[i] = d2
        out_index[i] = j


@dataclass(frozen=True)
class DistanceGrid:
    """Certified distance transform of a model cloud (see the module docstring).

    Attributes
    ----------
    origin : ndarray, shape (3,)
        Position of node ``(0, 0, 0)``.
    spacing : float
        Distance ``s`` between neighbouring nodes (model units).
    size : int
        Nodes per axis.
    distance : ndarray of float32, shape (size, size, size)
        ``D(g) <= d(g)``: the exact node distance rounded down to float32.
    nearest : ndarray of int32, shape (size, size, size)
        Index of a closest model point of each node.
    build_seconds : float
        Wall-clock time of the build.
    cell_start : ndarray of int32, shape (size^3 + 1,)
        The model's points by the node nearest to them (each node's cell is the
        cube of half-edge ``s / 2`` about it): those of node ``f`` (flat index)
        are rows ``cell_start[f]:cell_start[f + 1]`` of ``cell_points``.
    cell_points : ndarray, shape (m, 3)
    cell_index : ndarray of int64, shape (m,)
        Each row's index in the model.
    """

    origin: np.ndarray
    spacing: float
    size: int
    distance: np.ndarray
    nearest: np.ndarray
    build_seconds: float
    cell_start: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int32))
    cell_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cell_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def nbytes(self) -> int:
        """Memory of the node arrays and the cells (bytes)."""
        return int(self.distance.nbytes + self.nearest.nbytes + self.cell_start.nbytes + self.cell_points.nbytes
                   + self.cell_index.nbytes)

    @property
    def cells(self) -> tuple:
        """``(cell_start, cell_points, cell_index)`` in the order :func:`nearest_in_cells_nb` takes them."""
        return (self.cell_start, self.cell_points, self.cell_index)

    @property
    def arrays(self) -> tuple:
        """``(origin, spacing, distance, nearest)`` in the order the ``*_nb`` kernels take them."""
        return (self.origin, float(self.spacing), self.distance, self.nearest)


@njit(cache=True, nogil=True)
def _grid_kernel(model, origin, spacing, size, tree_points, tree_index, start, end, left, right, box,
                 distance, nearest):
    stack_node = np.empty(_STACK, dtype=np.int64)
    stack_bound = np.empty(_STACK)
    seed = 0
    for a in range(size):
        for b in range(size):
            # Serpentine order: consecutive nodes are neighbours, so the previous
            # closest point is within d + s and prunes the search to a thin ball.
            for cc in range(size):
                c = cc if b % 2 == 0 else size - 1 - cc
                y0 = origin[0] + spacing * a
                y1 = origin[1] + spacing * b
                y2 = origin[2] + spacing * c
                u = model[seed, 0] - y0
                v = model[seed, 1] - y1
                w = model[seed, 2] - y2
                d2, j = nearest_nb(tree_points, tree_index, start, end, left, right, box,
                                   y0, y1, y2, u * u + v * v + w * w, seed, stack_node, stack_bound)
                distance[a, b, c] = np.sqrt(d2)
                nearest[a, b, c] = j
                seed = j


def build_distance_grid(model: np.ndarray, tree: KDTree, *, size: int = GRID_SIZE,
                        margin: float = GRID_MARGIN) -> DistanceGrid:
    """The certified distance transform of ``model`` on ``size^3`` nodes.

    Parameters
    ----------
    model : ndarray, shape (m, 3)
    tree : KDTree
        :func:`build_kdtree` of ``model``.
    size : int
        Nodes per axis (at least 2).
    margin : float
        Extra extent on each side, as a fraction of the model's largest extent.

    Returns
    -------
    DistanceGrid
    """
    if size < 2:
        raise ValueError(f"size must be at least 2, got {size}")
    if not margin >= 0:
        raise ValueError(f"margin must be non-negative, got {margin}")
    t0 = time.perf_counter()
    model = np.ascontiguousarray(model, dtype=np.float64)
    lo, hi = model.min(axis=0), model.max(axis=0)
    extent = float(np.max(hi - lo))
    if extent <= 0:
        extent = 1.0
    width = extent * (1.0 + 2.0 * margin)
    spacing = width / (size - 1)
    origin = 0.5 * (lo + hi) - 0.5 * width
    exact = np.empty((size, size, size))
    nearest = np.empty((size, size, size), dtype=np.int32)
    _grid_kernel(model, origin, spacing, size, *tree.arrays, exact, nearest)
    distance = exact.astype(np.float32)
    # float32 rounding may round up; the bound needs D <= d.
    up = distance.astype(np.float64) > exact
    distance[up] = np.nextafter(distance[up], np.float32(-np.inf))
    # The points by their nearest node (clamped: every point is inside the grid's box anyway).
    node = np.clip(np.floor((model - origin) / spacing + 0.5).astype(np.int64), 0, size - 1)
    flat = (node[:, 0] * size + node[:, 1]) * size + node[:, 2]
    order = np.argsort(flat, kind="stable")
    cell_start = np.searchsorted(flat[order], np.arange(size**3 + 1)).astype(np.int32)
    return DistanceGrid(origin=origin, spacing=float(spacing), size=int(size), distance=distance,
                        nearest=nearest, build_seconds=time.perf_counter() - t0, cell_start=cell_start,
                        cell_points=np.ascontiguousarray(model[order]), cell_index=order.astype(np.int64))


@njit(cache=True, nogil=True)
def nearest_in_cells_nb(cell_start, cell_points, cell_index, origin, spacing, size, y0, y1, y2, best2, best):
    """Exact closest point of ``y`` within the ball of squared radius ``best2`` (candidate ``best``), by cells.

    Every model point within ``r = sqrt(best2)`` of ``y`` lies in a node cell
    whose index range per axis is ``floor((y -+ r - origin) / s + 1/2)``
    (clamped to the grid): those cells are scanned.  Returns ``(d^2, index)``
    as :func:`nearest_nb`; ``O(((2 r / s) + 2)^3)`` cells, so meant for
    ``r`` of a few spacings (the k-d tree serves the rest).
    """
    r = np.sqrt(best2) * (1.0 + 1e-12)
    inv = 1.0 / spacing
    a0 = min(max(int(np.floor((y0 - r - origin[0]) * inv + 0.5)), 0), size - 1)
    a1 = min(max(int(np.floor((y0 + r - origin[0]) * inv + 0.5)), 0), size - 1)
    b0 = min(max(int(np.floor((y1 - r - origin[1]) * inv + 0.5)), 0), size - 1)
    b1 = min(max(int(np.floor((y1 + r - origin[1]) * inv + 0.5)), 0), size - 1)
    c0 = min(max(int(np.floor((y2 - r - origin[2]) * inv + 0.5)), 0), size - 1)
    c1 = min(max(int(np.floor((y2 + r - origin[2]) * inv + 0.5)), 0), size - 1)
    for a in range(a0, a1 + 1):
        for b in range(b0, b1 + 1):
            row = (a * size + b) * size
            best2, best = _scan_nb(cell_points, cell_index, cell_start[row + c0], cell_start[row + c1 + 1],
                                   y0, y1, y2, best2, best)
    return best2, best


@njit(cache=True, nogil=True)
def grid_bracket_nb(model, origin, spacing, distance, nearest, y0, y1, y2):
    """``(lower, upper, candidate)`` with ``lower <= d(y) <= upper = ||y - q_candidate||``."""
    size = distance.shape[0]
    inv = 1.0 / spacing
    a = int(np.floor((y0 - origin[0]) * inv + 0.5))
    b = int(np.floor((y1 - origin[1]) * inv + 0.5))
    c = int(np.floor((y2 - origin[2]) * inv + 0.5))
    a = min(max(a, 0), size - 1)
    b = min(max(b, 0), size - 1)
    c = min(max(c, 0), size - 1)
    e0 = y0 - (origin[0] + spacing * a)
    e1 = y1 - (origin[1] + spacing * b)
    e2 = y2 - (origin[2] + spacing * c)
    offset = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    lower = distance[a, b, c] - offset * (1.0 + _ROUNDING)
    if lower < 0.0:
        lower = 0.0
    j = nearest[a, b, c]
    f0 = y0 - model[j, 0]
    f1 = y1 - model[j, 1]
    f2 = y2 - model[j, 2]
    return lower, np.sqrt(f0 * f0 + f1 * f1 + f2 * f2), j


@njit(cache=True, nogil=True)
def _bracket_kernel(queries, model, origin, spacing, distance, nearest, lower, upper, candidate):
    for i in range(queries.shape[0]):
        lo, up, j = grid_bracket_nb(model, origin, spacing, distance, nearest,
                                    queries[i, 0], queries[i, 1], queries[i, 2])
        lower[i] = lo
        upper[i] = up
        candidate[i] = j


@dataclass(frozen=True)
class ModelIndex:
    """Everything closest-point queries on one model need (built once per model).

    Attributes
    ----------
    points : ndarray, shape (m, 3)
        The model cloud.
    tree : KDTree
        Exact structure.
    grid : DistanceGrid or None
        Certified distance transform (``None`` when built without one).
    """

    points: np.ndarray
    tree: KDTree
    grid: DistanceGrid | None


def build_model_index(model, *, grid_size: int | None = GRID_SIZE, margin: float = GRID_MARGIN) -> ModelIndex:
    """k-d tree and (unless ``grid_size`` is None) distance transform of ``model`` (``m x 3``)."""
    points = np.ascontiguousarray(model, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"model must have shape (m, 3) with m >= 1, got {points.shape}")
    tree = build_kdtree(points)
    grid = None if grid_size is None else build_distance_grid(points, tree, size=grid_size, margin=margin)
    return ModelIndex(points=points, tree=tree, grid=grid)


def grid_brackets(index: ModelIndex, queries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lower, upper, candidate)`` per query from the distance transform (``O(1)`` each)."""
    if index.grid is None:
        raise ValueError("index was built without a distance grid (grid_size=None)")
    Y = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    lower = np.empty(len(Y))
    upper = np.empty(len(Y))
    candidate = np.empty(len(Y), dtype=np.int64)
    _bracket_kernel(Y, index.points, *index.grid.arrays, lower, upper, candidate)
    return lower, upper, candidate


def exact_distances(index: ModelIndex, queries, seeds=None) -> tuple[np.ndarray, np.ndarray]:
    """Exact squared closest-point distances and indices of ``queries`` (``k x 3``) by the k-d tree.

    ``seeds`` (optional, ``k`` model indices) are candidates that bound each
    search (for example the grid's); ``O(log m)`` per query near the model.
    """
    Y = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    if seeds is None:
        seeds = np.full(len(Y), -1, dtype=np.int64)
    seeds = np.ascontiguousarray(seeds, dtype=np.int64)
    d2 = np.empty(len(Y))
    which = np.empty(len(Y), dtype=np.int64)
    _exact_kernel(Y, index.points, *index.tree.arrays, seeds, d2, which)
    return d2, which


def reference_distances(model, queries) -> np.ndarray:
    """Squared closest-point distances by ``scipy.spatial.cKDTree`` (the independent reference)."""
    d, _ = cKDTree(np.asarray(model, dtype=np.float64)).query(np.asarray(queries, dtype=np.float64))
    return np.asarray(d, dtype=np.float64) ** 2
