"""Synchronising pairwise orthogonal transforms into one frame.

The collection is a :mod:`networkx` graph: nodes are specimen IDs, and the
edge ``{i, j}`` carries the pairwise alignment (orthogonal ``R_ij`` taking
``i``'s cloud onto ``j``'s, permutation, energy, Procrustes distance). The
functions take such a graph and return plain data.

Synchronisation looks for one orthogonal ``T_i`` per specimen, taking its
normalised cloud into the reference frame (``x_ref = T_i x_i``), with

.. math:: T_i \\approx T_j R_{ij} \\quad \\text{for every edge } (i, j),
          \\qquad T_{\\mathrm{ref}} = I .

Two methods:

``mst``
    auto3dgm's: compose ``R`` along the paths of the minimum spanning tree on
    the distances. Exact on a tree, but one bad edge on a path corrupts every
    specimen behind it.
``spectral``
    Uses every edge at once. Every ``T`` in O(3) is ``s Q`` with
    ``s = det T = +-1`` and ``Q`` in SO(3), and ``T_i = T_j R_ij`` splits into
    ``s_i = s_j det(R_ij)`` and ``Q_i = Q_j (det(R_ij) R_ij)``. Signs come from
    the leading eigenvector of the weighted sign matrix
    ``S_ij = w_ij det(R_ij)``; rotations from the top three eigenvectors of the
    ``3N x 3N`` block matrix ``H_ji = w_ij Q_ij`` (``H = Y Y^T`` for consistent
    data, with block ``j`` of ``Y`` equal to ``Q_j^T``), each ``3 x 3`` block
    projected onto SO(3) by SVD, then refined by block coordinate ascent
    (each specimen in turn takes the orthogonal matrix that best agrees with
    its weighted neighbours). A few reweighted solves then discount edges that
    disagree with the rest.

Plane studies (``d = 2``) synchronise over O(2) with the same two methods.
There ``-I`` is a rotation, so the determinant does not split off as a
sign: the spectral start takes the top two eigenvectors of the ``2N x 2N``
block matrix of the ``R_ij`` themselves (``H = Y Y^T`` again for consistent
data, block ``j`` of ``Y`` equal to ``T_j^T``) and projects each block onto
O(2), either determinant; the refinement, reweighting and residuals are
those of O(3) (a plane rotation by ``theta`` has ``||M - I||_F = 2 sqrt(2)
sin(theta / 2)`` too).

Weights and connectivity
------------------------
The distance weights ``1 / (1 + (d_ij / s)^2)`` favour close pairs,
whose alignments are the most reliable. The kernel is heavy-tailed and its
scale ``s`` is at least the longest edge of the minimum spanning tree (the
distance at which the collection first becomes connected), so every tree edge
keeps a distance weight of at least 1/2 and no specimen can lose all its weight, however
unevenly the distances are spread (near-duplicate copies beside one odd
copy; two well-separated taxa).  Each is multiplied by what the pair's own
result proves about its pose (:func:`edge_reliability`, in ``[MIN_RELIABILITY,
1]``): 1 for a certified pose no other pose comes near; less for a pose that
is not proven (the share of its energy the lower bound reaches) and for one
whose best other pose is nearly as good (the pair barely prefers it).  Only
ratios of weights matter, so a study whose pairs are all alike is weighted
by distance alone. For consistent data the spectral gap of the
normalised block matrix is the algebraic connectivity ``lambda_2`` of the
weighted graph (the second-smallest eigenvalue of its normalised Laplacian
``I - D^-1/2 W D^-1/2``), which bounds how well the eigenvectors pin the
relative frames of weakly linked parts down. Below
:data:`MIN_CONNECTIVITY` the eigenvector start is not trusted: a warning is
recorded and the refinement starts from the composition along the minimum
spanning tree instead.

Near-equal poses
----------------
A pair of near-symmetric or damaged shapes may have several poses of
nearly the same energy (:attr:`PairAlignment.alternatives`, listed by the
partial-overlap search); which of them is the pair's optimum then says little
about the frames.  The spectral method lets such an edge take whichever of
its poses within :data:`NEAR_EQUAL_POSE` of its best energy agrees best with
the frames of the previous solve (:func:`edge_poses`), at each reweighting:
an edge is one relation among a few, chosen by the rest of the collection.
The pose each edge was given is reported (``SyncResult.other_poses``, a
warning names the edges not given their best), and the residuals and
translations are those of the poses used.

Translations
------------
Pairs that match only some of their points (``overlap < 1``) carry a
translation too: ``x_j ~ R_ij x_i + t_ij``.  The frames then are rigid
motions ``x_ref = T_i x_i + u_i``, and ``T_i x + u_i = T_j (R_ij x + t_ij) +
u_j`` asks, once the ``T`` are fixed, for ``u_i - u_j = T_j t_ij`` on every
edge.  :func:`synchronise_translations` solves that in least squares with
the distance weights (``u_ref = 0``): a linear system in the weighted graph
Laplacian, ``O(N^3)``; on a tree it is the composition along the tree, which
the ``mst`` method uses.  Bijective pairs of centred clouds have no
translation to synchronise.

Residuals
---------
Each edge's disagreement with the frames is the geodesic angle, in degrees,
of ``T_i^T T_j R_ij`` (180 when it is a reflection: no rotation reaches it).
A specimen's residual is the (lower) median over its ``max(3, ceil(sqrt N))``
closest certified edges (closest edges when none is certified), so a specimen
placed against most of its most reliable edges is blamed, not the neighbours
whose other edges agree; it is flagged as an
outlier above ``max(median + 3 MAD, OUTLIER_FLOOR_DEGREES)`` over the
collection.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Iterable, Mapping

import networkx as nx
import numpy as np

from morphoalign.collection.result import SyncResult
from morphoalign.errors import MorphoalignError, MorphoalignWarning, ParameterError
from morphoalign.registration.geometry import rotation_angle
from morphoalign.registration.procrustes import generalised_procrustes
from morphoalign.registration.result import PairAlignment, inverse_permutation

SYNC_METHODS = ("spectral", "mst")
#: The frames of a study whose correspondence is given (homologous landmarks in one order): generalised
#: Procrustes of the clouds themselves, not a synchronisation of the pairs (see :func:`synchronise`).
PROCRUSTES_SYNC = "procrustes"

#: Algebraic connectivity of the weighted graph below which the eigenvector
#: start is not trusted (the spectral gap of consistent data is this value;
#: a complete graph of equal weights has ``N / (N - 1)``).
MIN_CONNECTIVITY = 0.05

#: Smallest median disagreement, in degrees, that can make a specimen an
#: outlier: sampling and the variation within a species move pairwise optima
#: by up to some 20 degrees (the synthetic species at 64 points); a specimen
#: placed in a wrong basin is off by far more (a flip, a mirror: 90-180).
OUTLIER_FLOOR_DEGREES = 30.0


#: An edge's other pose may stand in for its best one in the frames when its energy is at most this fraction above
#: the best's: the pair itself barely prefers its best (see the module notes on near-equal poses).
NEAR_EQUAL_POSE = 0.1
#: The smallest factor :func:`edge_reliability` gives a pair: a pose that is not proven at all, or a best pose
#: with another as good, still counts a tenth of a certified, unambiguous one (so no specimen loses its edges).
MIN_RELIABILITY = 0.1


class SynchronisationWarning(MorphoalignWarning):
    """The frames may be unreliable: a weakly connected graph, or specimens placed against their edges."""


def alignment_graph(specimens: Iterable[str], pairs: Mapping[tuple[str, str], PairAlignment]) -> nx.Graph:
    """The graph of a collection: one node per specimen, one edge per aligned pair.

    Edge attributes: ``source`` (the specimen the stored alignment starts
    from), ``rotation`` (d x d, taking ``source`` onto the other end),
    ``translation`` (d,) applied after it, ``permutation`` (same direction;
    ``-1`` for unmatched points), ``energy``, ``distance``
    (:attr:`PairAlignment.distance`: ``sqrt`` of the energy when every point
    is matched), ``certified``, ``lower_bound`` and ``alternatives`` (the
    pair's other poses as ``(rotation, translation, energy)`` in the same
    direction, lowest energy first). Nodes and edges are inserted in sorted order so that
    tree algorithms break ties the same way every time.
    """
    graph = nx.Graph()
    graph.add_nodes_from(sorted(specimens))
    for (a, b) in sorted(pairs):
        alignment = pairs[(a, b)]
        energy = max(float(alignment.energy), 0.0)
        graph.add_edge(
            a,
            b,
            source=a,
            rotation=np.asarray(alignment.rotation, dtype=float),
            translation=np.asarray(alignment.translation, dtype=float),
            permutation=np.asarray(alignment.permutation, dtype=np.int64),
            energy=energy,
            distance=alignment.distance,
            certified=bool(alignment.certified),
            lower_bound=max(float(alignment.lower_bound), 0.0),
            alternatives=[(np.asarray(o.rotation, dtype=float), np.asarray(o.translation, dtype=float),
                           float(o.energy)) for o in alignment.alternatives],
        )
    return graph


def edge_rotation(graph: nx.Graph, i: str, j: str) -> np.ndarray:
    """``R_ij``: the orthogonal matrix of edge ``{i, j}`` taking ``i`` onto ``j``."""
    data = graph.edges[i, j]
    return data["rotation"] if data["source"] == i else data["rotation"].T


def edge_translation(graph: nx.Graph, i: str, j: str) -> np.ndarray:
    """``t_ij``: the translation of edge ``{i, j}`` from ``i`` to ``j`` (``x_j = R_ij x_i + t_ij``)."""
    data = graph.edges[i, j]
    return data["translation"] if data["source"] == i else -data["rotation"].T @ data["translation"]


def edge_permutation(graph: nx.Graph, i: str, j: str) -> np.ndarray:
    """``pi_ij``: point ``k`` of ``i`` corresponds to point ``pi_ij[k]`` of ``j``."""
    data = graph.edges[i, j]
    return data["permutation"] if data["source"] == i else inverse_permutation(data["permutation"])


def edge_poses(graph: nx.Graph, i: str, j: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The poses edge ``{i, j}`` may lend the frames, as ``(R_ij, t_ij)`` from ``i`` onto ``j``.

    The pair's best pose first, then each of its other poses whose energy is
    at most :data:`NEAR_EQUAL_POSE` above the best's, lowest energy first.
    """
    data = graph.edges[i, j]
    energy = float(data.get("energy", 0.0))
    # a graph of rotations alone (no translations) is synchronised as one of centred clouds
    rotation = np.asarray(data["rotation"])
    poses = [(rotation, np.asarray(data.get("translation", np.zeros(len(rotation)))))]
    poses += [(r, t) for r, t, e in data.get("alternatives", ()) if e <= (1.0 + NEAR_EQUAL_POSE) * energy]
    if data["source"] == i:
        return poses
    return [(r.T, -r.T @ t) for r, t in poses]


def edge_reliability(data: Mapping) -> float:
    """What a pair's result proves about its pose, as a weight factor in ``[MIN_RELIABILITY, 1]``.

    The product of two factors, each clipped to ``[MIN_RELIABILITY, 1]``:

    * proof: 1 when ``certified``, else ``lower_bound / energy`` (the share of
      the energy the certified lower bound reaches; 0 when nothing is proven);
    * distinctness: ``(E_other / E - 1) / NEAR_EQUAL_POSE`` for the pair's best
      other pose (:attr:`PairAlignment.alternatives`): 1 once the other pose
      is :data:`NEAR_EQUAL_POSE` worse, less as it comes nearer.

    ``data`` is an edge's attribute dict (:func:`alignment_graph`).
    """
    energy = float(data.get("energy", 0.0))
    proof = 1.0
    if not data.get("certified", True):
        proof = float(data.get("lower_bound", 0.0)) / energy if energy > 0 else 0.0
    distinct = 1.0
    others = [e for _, _, e in data.get("alternatives", ())]
    if others and energy > 0:
        distinct = (min(others) / energy - 1.0) / NEAR_EQUAL_POSE
    clip = lambda x: min(max(x, MIN_RELIABILITY), 1.0)  # noqa: E731
    return clip(proof) * clip(distinct)


def minimum_spanning_tree(graph: nx.Graph) -> nx.Graph:
    """Kruskal's minimum spanning tree on the Procrustes distances.

    Raises
    ------
    MorphoalignError
        When the graph is not connected.
    """
    if graph.number_of_nodes() == 0 or not nx.is_connected(graph):
        raise MorphoalignError("the alignment graph is not connected; some pairs are missing")
    return nx.minimum_spanning_tree(graph, weight="distance", algorithm="kruskal")


def tree_parents(tree: nx.Graph, reference: str) -> list[tuple[str, str]]:
    """``(child, parent)`` for every non-reference node, parents before children.

    Breadth-first from ``reference``, visiting neighbours in sorted order.
    """
    order: list[tuple[str, str]] = []
    seen = {reference}
    frontier = [reference]
    while frontier:
        nxt = []
        for parent in frontier:
            for child in sorted(tree.neighbors(parent)):
                if child not in seen:
                    seen.add(child)
                    order.append((child, parent))
                    nxt.append(child)
        frontier = nxt
    return order


def project_orthogonal(matrix: np.ndarray, *, proper: bool | None = None) -> np.ndarray:
    """Nearest orthogonal matrix in Frobenius norm (polar factor by SVD).

    With ``proper=True`` the nearest rotation (``det = +1``), with
    ``proper=False`` the nearest reflection (``det = -1``); by default the
    nearest of either.
    """
    u, _, vt = np.linalg.svd(matrix)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    if proper is None:
        return u @ vt
    want = 1.0 if proper else -1.0
    if d != want:
        u = u.copy()
        u[:, -1] *= -1
    return u @ vt


def synchronise_mst(graph: nx.Graph, reference: str) -> dict[str, np.ndarray]:
    """Transforms into ``reference``'s frame composed along the minimum spanning tree.

    ``T_ref = I`` and ``T_c = T_p R_cp`` for each tree edge from parent ``p``
    to child ``c``. Cost ``O(E log E)`` for the tree plus ``O(N)`` products.
    """
    _check_reference(graph, reference)
    tree = minimum_spanning_tree(graph)
    transforms = {reference: np.eye(_dimension(graph))}
    for child, parent in tree_parents(tree, reference):
        transforms[child] = transforms[parent] @ edge_rotation(graph, child, parent)
    return transforms


def edge_weights(graph: nx.Graph) -> dict[tuple[str, str], float]:
    """``w_ij = r_ij / (1 + (d_ij / s)^2)`` for every edge, keyed as ``graph.edges`` lists them.

    ``s`` is the larger of the median distance and the longest edge of the
    minimum spanning tree, so that every tree edge has a distance factor of at
    least 1/2: the weighted graph stays connected whatever the spread of
    distances. ``r_ij`` is :func:`edge_reliability` (1 for a certified pose
    with no near rival). The distance factors are all 1 when every distance
    is 0. Cost ``O(E log E)``.
    """
    distances = np.array([d for _, _, d in graph.edges(data="distance")], dtype=float)
    scale = float(np.median(distances)) if distances.size else 0.0
    if graph.number_of_edges() and nx.is_connected(graph):
        tree = minimum_spanning_tree(graph)
        scale = max(scale, max((d for _, _, d in tree.edges(data="distance")), default=0.0))
    weights = {}
    for i, j, data in graph.edges(data=True):
        d = data["distance"]
        weights[(i, j)] = edge_reliability(data) * (1.0 / (1.0 + (d / scale) ** 2) if scale > 0 else 1.0)
    return weights


def algebraic_connectivity(nodes: list[str], edges: list[tuple[str, str]], weights: np.ndarray) -> float:
    """Second-smallest eigenvalue of the normalised Laplacian ``I - D^-1/2 W D^-1/2``.

    ``lambda_2`` lies in ``[0, N / (N - 1)]``: 0 exactly when the weighted
    graph falls apart, ``N / (N - 1)`` for a complete graph of equal weights.
    It is the spectral gap of the synchronisation matrices for consistent
    data. Cost ``O(N^3)``.
    """
    n = len(nodes)
    if n < 2:
        return 1.0
    index = {v: k for k, v in enumerate(nodes)}
    w = np.zeros((n, n))
    for (i, j), weight in zip(edges, weights):
        w[index[i], index[j]] = w[index[j], index[i]] = weight
    degree = w.sum(axis=1)
    if np.any(degree <= 0):
        return 0.0
    inv_sqrt = 1.0 / np.sqrt(degree)
    laplacian = np.eye(n) - w * inv_sqrt[:, None] * inv_sqrt[None, :]
    return float(np.linalg.eigvalsh(laplacian)[1])


def _spectral_frames(index: np.ndarray, rotations: np.ndarray, weights: np.ndarray, n: int) -> np.ndarray:
    """One spectral solve: ``T_i = s_i Q_i`` in an arbitrary common gauge, shape (N, 3, 3).

    ``index`` (E, 2) holds each edge's ends ``(i, j)`` as node positions,
    ``rotations`` (E, 3, 3) its ``R_ij`` and ``weights`` (E,) a positive weight.
    """
    if rotations.shape[-1] == 2:
        return _plane_frames(index, rotations, weights, n)
    a, b = index[:, 0], index[:, 1]
    s_ij = np.where(np.linalg.det(rotations) > 0, 1.0, -1.0)
    # Sign synchronisation: s_i s_j ~ det(R_ij).
    signs_matrix = np.zeros((n, n))
    signs_matrix[a, b] = signs_matrix[b, a] = weights * s_ij
    degree = np.bincount(a, weights, n) + np.bincount(b, weights, n)
    # H_ji = Q_j^T Q_i = Q_ij with Q_ij = det(R_ij) R_ij in SO(3), H_ij = Q_ij^T.
    q = (weights * s_ij)[:, None, None] * rotations
    blocks = np.zeros((n, 3, n, 3))
    blocks[b, :, a, :] = q
    blocks[a, :, b, :] = q.transpose(0, 2, 1)
    blocks = blocks.reshape(3 * n, 3 * n)
    # Symmetric normalisation keeps well and poorly connected specimens on
    # one scale; it rescales eigenvector blocks by positive factors, which
    # neither the signs nor the polar projection see.
    inv_sqrt = 1.0 / np.sqrt(np.maximum(degree, 1e-300))
    signs_matrix = signs_matrix * inv_sqrt[:, None] * inv_sqrt[None, :]
    _, vectors = np.linalg.eigh(signs_matrix)
    signs = np.where(vectors[:, -1] >= 0, 1.0, -1.0)

    scale3 = np.repeat(inv_sqrt, 3)
    blocks = blocks * scale3[:, None] * scale3[None, :]
    _, vectors = np.linalg.eigh(blocks)
    top = vectors[:, -3:].reshape(n, 3, 3).copy()
    # The eigenvectors recover Y up to one orthogonal O; if det O = -1 every
    # block is improper, so flip one column to make them proper together.
    if np.sum(np.linalg.det(top)) < 0:
        top[:, :, 0] *= -1
    proper = np.stack([project_orthogonal(block, proper=True).T for block in top])
    return signs[:, None, None] * proper


def _plane_frames(index: np.ndarray, rotations: np.ndarray, weights: np.ndarray, n: int) -> np.ndarray:
    """One spectral solve over O(2): ``T_i`` in an arbitrary common gauge, shape (N, 2, 2).

    As :func:`_spectral_frames`, without the sign split (in the plane ``-R``
    has the determinant of ``R``): ``H_ji = w_ij R_ij``, symmetrically
    normalised; its top two eigenvectors hold ``T_j^T O`` for one orthogonal
    ``O`` (the gauge), each block projected onto O(2).
    """
    a, b = index[:, 0], index[:, 1]
    blocks = np.zeros((n, 2, n, 2))
    blocks[b, :, a, :] = weights[:, None, None] * rotations
    blocks[a, :, b, :] = (weights[:, None, None] * rotations).transpose(0, 2, 1)
    degree = np.bincount(a, weights, n) + np.bincount(b, weights, n)
    scale = np.repeat(1.0 / np.sqrt(np.maximum(degree, 1e-300)), 2)
    blocks = blocks.reshape(2 * n, 2 * n) * scale[:, None] * scale[None, :]
    _, vectors = np.linalg.eigh(blocks)
    top = vectors[:, -2:].reshape(n, 2, 2)
    return np.stack([project_orthogonal(block).T for block in top])


def _refine_frames(
    index: np.ndarray, rotations: np.ndarray, weights: np.ndarray, frames: np.ndarray, *, sweeps: int = 50
) -> np.ndarray:
    """Block coordinate ascent on ``sum_ij w_ij <T_i, T_j R_ij>`` from a start ``frames`` (N, d, d).

    The leading eigenvectors localise on the most tightly knit group when a
    collection holds several weakly linked groups (species), and then the
    other groups' signs and rotations are noise. Sweeping over specimens and
    giving each the orthogonal matrix nearest to ``M_i = sum_j w_ij T_j R_ij``
    (its polar factor, the maximiser of ``<T, M_i>`` over all of O(3), so the
    sign comes with it) never lowers the objective, so each specimen ends up
    agreeing with its closest neighbours. Only the ratios of a specimen's own
    weights matter to its update, so a specimen whose every edge is weak is
    placed as well as one whose edges are strong. Deterministic: fixed sweep
    order, at most ``sweeps``. Cost ``O(E)`` per sweep.
    """
    frames = np.array(frames, dtype=float, copy=True)
    n = len(frames)
    # Both directions of every edge: T_a ~ T_b R_ab and T_b ~ T_a R_ab^T.
    own = np.concatenate([index[:, 0], index[:, 1]])
    other = np.concatenate([index[:, 1], index[:, 0]])
    oriented = np.concatenate([rotations, rotations.transpose(0, 2, 1)])
    both = np.concatenate([weights, weights])
    order = np.argsort(own, kind="stable")
    starts = np.searchsorted(own[order], np.arange(n + 1))
    packed = []
    for a in range(n):
        rows = order[starts[a] : starts[a + 1]]
        w = both[rows]
        packed.append((other[rows], oriented[rows], w / w.max() if len(w) else w))
    for _ in range(sweeps):
        changed = 0.0
        for a, (others, rs, w) in enumerate(packed):
            if not len(others):
                continue
            m = np.einsum("k,kab,kbc->ac", w, frames[others], rs)
            u, _, vt = np.linalg.svd(m)
            best = u @ vt
            changed = max(changed, float(np.abs(best - frames[a]).max()))
            frames[a] = best
        if changed < 1e-12:
            break
    return frames


def _disagreements(frames: np.ndarray, index: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """Degrees, per edge: :func:`rotation_angle` of ``T_i^T T_j R_ij``, shape (E,)."""
    m = np.einsum("kba,kbc,kcd->kad", frames[index[:, 0]], frames[index[:, 1]], rotations)
    half = np.linalg.norm(m - np.eye(m.shape[-1]), axis=(1, 2)) / (2.0 * np.sqrt(2.0))
    angles = np.degrees(2.0 * np.arcsin(np.minimum(half, 1.0)))
    return np.where(np.linalg.det(m) < 0, 180.0, angles)


@dataclass
class _Solution:
    frames: dict[str, np.ndarray]
    connectivity: float
    warnings: list[str]
    #: The pose each edge with near-equal poses was given (index into :func:`edge_poses`), keyed ``(i, j)`` as
    #: ``graph.edges`` lists them; edges with one pose are left out.
    poses: dict[tuple[str, str], int]


def _choose_poses(frames: np.ndarray, index: np.ndarray, candidates: list[np.ndarray], rotations: np.ndarray,
                  choice: np.ndarray) -> None:
    """Give each edge with several poses the one that agrees best with ``frames`` (in place; ties: the best pose)."""
    for e, poses in enumerate(candidates):
        if len(poses) > 1:
            k = len(poses)
            angles = _disagreements(frames, np.repeat(index[e : e + 1], k, axis=0), poses)
            choice[e] = int(np.argmin(angles))
            rotations[e] = poses[choice[e]]


def _spectral_solution(graph: nx.Graph, reference: str, *, reweightings: int, min_connectivity: float) -> _Solution:
    nodes = sorted(graph.nodes)
    position = {v: k for k, v in enumerate(nodes)}
    distance_weights = edge_weights(graph)
    pairs = list(distance_weights)
    index = np.array([(position[i], position[j]) for i, j in pairs], dtype=np.int64).reshape(-1, 2)
    d = _dimension(graph)
    candidates = [np.array([r for r, _ in edge_poses(graph, i, j)]).reshape(-1, d, d) for i, j in pairs]
    rotations = np.array([poses[0] for poses in candidates]).reshape(-1, d, d)
    choice = np.zeros(len(pairs), dtype=np.int64)
    base = np.array([distance_weights[p] for p in pairs])
    messages: list[str] = []
    connectivity = algebraic_connectivity(nodes, pairs, base)
    weights = base
    if connectivity >= min_connectivity:
        frames = _spectral_frames(index, rotations, weights, len(nodes))
    else:
        messages.append(
            f"the distance-weighted alignment graph is weakly connected (algebraic connectivity "
            f"{connectivity:.2g} < {min_connectivity:g}): frames start from the minimum spanning tree"
        )
        tree = synchronise_mst(graph, reference)
        frames = np.stack([tree[v] for v in nodes])
    frames = _refine_frames(index, rotations, weights, frames)
    for _ in range(reweightings):
        # Each edge with near-equal poses lends the one the rest of the collection agrees with.
        _choose_poses(frames, index, candidates, rotations, choice)
        r = np.radians(_disagreements(frames, index, rotations))
        # Edges that agree to within a degree are never played off against each other.
        sigma = max(2.0 * float(np.median(r)), np.radians(1.0))
        weights = base / (1.0 + (r / sigma) ** 2)
        # A reweighted graph that falls apart keeps the frames it has: the
        # refinement below needs no connectivity to improve them.
        if algebraic_connectivity(nodes, pairs, weights) >= min_connectivity:
            frames = _spectral_frames(index, rotations, weights, len(nodes))
        frames = _refine_frames(index, rotations, weights, frames)
    _choose_poses(frames, index, candidates, rotations, choice)
    poses = {p: int(c) for p, c, poses in zip(pairs, choice, candidates) if len(poses) > 1}
    return _Solution(frames=dict(zip(nodes, frames)), connectivity=connectivity, warnings=messages, poses=poses)


def synchronise_spectral(
    graph: nx.Graph, reference: str, *, reweightings: int = 4, min_connectivity: float | None = None
) -> dict[str, np.ndarray]:
    """O(3) synchronisation of all edges at once (sign, then SO(3), by eigenvectors).

    The first solve uses the distance weights of :func:`edge_weights`.
    Each of ``reweightings`` further solves multiplies them by a Cauchy
    factor ``1 / (1 + (r_ij / sigma)^2)`` of the edge's disagreement
    ``r_ij`` (the angle of ``T_i^T T_j R_ij``) under the previous solution,
    with ``sigma = max(2 median(r), 1 degree)``: a wrong pairwise alignment
    (a local minimum, a flipped symmetric shape) then stops pulling on its two
    specimens even when it is a close pair, as long as most edges agree.
    Each solve is refined by block coordinate ascent (see the module notes
    on weights and connectivity, and ``min_connectivity``, default
    :data:`MIN_CONNECTIVITY`).

    Returns ``T_i`` into ``reference``'s frame. Cost per solve: one ``N x N``
    and one ``3N x 3N`` symmetric eigendecomposition, ``O(N^3)``.
    """
    return _gauge(_spectral(graph, reference, reweightings, min_connectivity).frames, reference)


def _spectral(graph: nx.Graph, reference: str, reweightings: int, min_connectivity: float | None) -> _Solution:
    _check_reference(graph, reference)
    if not nx.is_connected(graph):
        raise MorphoalignError("the alignment graph is not connected; some pairs are missing")
    threshold = MIN_CONNECTIVITY if min_connectivity is None else float(min_connectivity)
    return _spectral_solution(graph, reference, reweightings=reweightings, min_connectivity=threshold)


def _gauge(frames: Mapping[str, np.ndarray], reference: str) -> dict[str, np.ndarray]:
    # Gauge T_ref = I: T_i <- T_ref^T T_i. The reference is set to I exactly
    # (ref.T @ ref is I only to rounding) so that its exported transform is the identity.
    ref = frames[reference]
    transforms = {v: ref.T @ frames[v] for v in sorted(frames)}
    transforms[reference] = np.eye(len(ref))
    return transforms


def synchronise_translations(graph: nx.Graph, transforms: Mapping[str, np.ndarray], reference: str,
                             method: str = "spectral") -> dict[str, np.ndarray]:
    """Translations ``u_i`` of the frames ``x_ref = T_i x_i + u_i``, given the orthogonal ``T_i``.

    ``"mst"``: composed along the minimum spanning tree, ``u_c = T_p t_cp +
    u_p``.  ``"spectral"``: the weighted least-squares solution of
    ``u_i - u_j = T_j t_ij`` over every edge (weights of
    :func:`edge_weights`), ``u_ref = 0``: the normal equations are the
    weighted graph Laplacian with the reference's row and column removed,
    positive definite for a connected graph.  Cost ``O(E + N^3)``.
    """
    d = len(np.asarray(transforms[reference]))
    if method == "mst":
        tree = minimum_spanning_tree(graph)
        out = {reference: np.zeros(d)}
        for child, parent in tree_parents(tree, reference):
            out[child] = np.asarray(transforms[parent]) @ edge_translation(graph, child, parent) + out[parent]
        return {v: out[v] for v in sorted(out)}
    nodes = sorted(graph.nodes)
    position = {v: k for k, v in enumerate(nodes)}
    laplacian = np.zeros((len(nodes), len(nodes)))
    rhs = np.zeros((len(nodes), d))
    for (i, j), w in edge_weights(graph).items():
        a, b = position[i], position[j]
        target = np.asarray(transforms[j]) @ edge_translation(graph, i, j)  # u_i - u_j
        laplacian[a, a] += w
        laplacian[b, b] += w
        laplacian[a, b] -= w
        laplacian[b, a] -= w
        rhs[a] += w * target
        rhs[b] -= w * target
    keep = np.array([v != reference for v in nodes])
    solved = np.zeros((len(nodes), d))
    if keep.any():
        solved[keep] = np.linalg.solve(laplacian[np.ix_(keep, keep)], rhs[keep])
    return {v: (np.zeros(d) if v == reference else solved[position[v]]) for v in nodes}


def edge_residuals(graph: nx.Graph, transforms: Mapping[str, np.ndarray]) -> dict[tuple[str, str], float]:
    """Disagreement in degrees of every edge with the frames: the angle of ``T_i^T T_j R_ij``.

    Keyed ``(i, j)`` with ``i < j``, sorted; 0 when ``T_i = T_j R_ij``
    exactly, 180 when the edge and the frames disagree on mirroring.
    """
    nodes = sorted(graph.nodes)
    position = {v: k for k, v in enumerate(nodes)}
    pairs = sorted((min(i, j), max(i, j)) for i, j in graph.edges)
    index = np.array([(position[a], position[b]) for a, b in pairs], dtype=np.int64).reshape(-1, 2)
    d = _dimension(graph)
    rotations = np.array([edge_rotation(graph, a, b) for a, b in pairs]).reshape(-1, d, d)
    frames = np.array([transforms[v] for v in nodes], dtype=float).reshape(-1, d, d)
    return dict(zip(pairs, (float(x) for x in _disagreements(frames, index, rotations))))


def consistency_residuals(graph: nx.Graph, transforms: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Each specimen's residual in degrees: the (lower) median disagreement of its nearest certified edges.

    The edges are the specimen's :func:`residual_neighbours` closest
    certified pairs (its closest pairs when none is certified): the most
    reliable, since optimal alignments between very different shapes need
    not agree with each other. The median blames the specimen that is placed
    against most of them, not its neighbours, whose other edges agree with
    them; of an even number of edges the lower of the two middle values is
    taken.
    """
    return _specimen_residuals(graph, edge_residuals(graph, transforms))


def residual_neighbours(n: int) -> int:
    """How many of a specimen's nearest pairs its residual looks at: ``max(3, ceil(sqrt(N)))``."""
    return max(3, math.ceil(math.sqrt(n)))


def _specimen_residuals(graph: nx.Graph, residuals: Mapping[tuple[str, str], float]) -> dict[str, float]:
    nearest = residual_neighbours(graph.number_of_nodes())
    out = {}
    for v in sorted(graph.nodes):
        own = sorted((graph.edges[v, u]["distance"], u, residuals[(min(v, u), max(v, u))],
                      bool(graph.edges[v, u].get("certified", True))) for u in graph.neighbors(v))
        # Certified pairs first; the closest ones, whose alignments are the most
        # reliable (between very different shapes optimal alignments need not agree).
        chosen = [r for _, _, r, ok in own if ok][:nearest] or [r for _, _, r, _ in own][:nearest]
        chosen = np.sort(chosen)
        # The lower median: a specimen scores high only when most of those
        # edges, not just half of them, disagree with its frame.
        out[v] = float(chosen[(len(chosen) - 1) // 2]) if len(chosen) else 0.0
    return out


def outlier_threshold(residuals: Mapping[str, float], *, mads: float = 3.0, floor: float | None = None) -> float:
    """``max(median + mads * MAD, floor)`` over the residuals, in degrees.

    ``MAD`` is the median absolute deviation scaled by 1.4826 (the normal
    standard deviation). The absolute ``floor`` (default
    :data:`OUTLIER_FLOOR_DEGREES`) keeps a tightly consistent collection from
    having outliers at the level of rounding noise.
    """
    values = np.array(list(residuals.values()), dtype=float)
    floor = OUTLIER_FLOOR_DEGREES if floor is None else float(floor)
    if values.size == 0:
        return floor
    median = float(np.median(values))
    mad = 1.4826 * float(np.median(np.abs(values - median)))
    return max(median + mads * mad, floor)


def flag_outliers(residuals: Mapping[str, float], *, mads: float = 3.0, floor: float | None = None) -> list[str]:
    """Specimens whose residual exceeds :func:`outlier_threshold`, sorted."""
    threshold = outlier_threshold(residuals, mads=mads, floor=floor)
    return [i for i in sorted(residuals) if residuals[i] > threshold]


def synchronise(
    graph: nx.Graph, reference: str, method: str = "spectral", *, min_connectivity: float | None = None,
    translations: bool = False, clouds: Mapping[str, np.ndarray] | None = None, reflection: bool = True,
) -> SyncResult:
    """Synchronise the graph into ``reference``'s frame and report per specimen.

    Parameters
    ----------
    graph : networkx.Graph
        From :func:`alignment_graph`; must be connected.
    reference : str
        The specimen whose frame everything is expressed in.
    method : {"spectral", "mst", "procrustes"}
        ``"procrustes"`` (:data:`PROCRUSTES_SYNC`): for clouds in one
        landmark order (a given correspondence), the frames are those of
        generalised Procrustes analysis of ``clouds``
        (:func:`morphoalign.registration.procrustes.generalised_procrustes`,
        over O(d) when ``reflection``, started from the reference), as
        geomorph's ``gpagen`` rotates them, with mirrored specimens found
        from the determinant; the pairs then only give the residuals.
    min_connectivity : float, optional
        Algebraic connectivity of the weighted graph below which the spectral
        start is replaced by the tree composition (default
        :data:`MIN_CONNECTIVITY`).
    translations : bool
        Also synchronise the pairs' translations
        (:func:`synchronise_translations`, after the rotations), for pairs
        that match only some of their points; otherwise the frames have none.

    Returns
    -------
    SyncResult
        Transforms ``T_i`` (d x d orthogonal, ``x_ref = T_i x_i``, plus
        ``translations[i]`` when asked for), whether each
        is mirrored (``det T_i < 0``), residuals in degrees (per edge and per
        specimen), the outlier threshold and outliers, the algebraic
        connectivity and any warning.

    Warns
    -----
    SynchronisationWarning
        When the weighted graph is weakly connected (the frames then start
        from the minimum spanning tree) or a specimen is an outlier; the same
        lines are in ``SyncResult.warnings``.
    """
    connectivity = float("nan")
    messages: list[str] = []
    other_poses: dict[tuple[str, str], int] = {}
    if method == "spectral":
        solution = _spectral(graph, reference, 4, min_connectivity)
        transforms = _gauge(solution.frames, reference)
        connectivity, messages = solution.connectivity, list(solution.warnings)
        other_poses = {(min(i, j), max(i, j)): k for (i, j), k in sorted(solution.poses.items()) if k}
        if other_poses:
            graph = with_poses(graph, other_poses)
            messages.append(f"{len(other_poses)} pair(s) placed at a near-equal other pose (energy within "
                            f"{100 * NEAR_EQUAL_POSE:.0f}% of the pair's best), the one the rest of the collection "
                            "agrees with: " + ", ".join(f"{a}-{b}" for a, b in sorted(other_poses)))
    elif method == "mst":
        transforms = synchronise_mst(graph, reference)
    elif method == PROCRUSTES_SYNC and clouds is not None:
        transforms = _procrustes_frames(clouds, reference, reflection)
    else:
        raise ParameterError("method", f"must be one of {', '.join(SYNC_METHODS)}, not {method!r}")
    transforms = {v: transforms[v] for v in sorted(transforms)}
    per_edge = edge_residuals(graph, transforms)
    residuals = _specimen_residuals(graph, per_edge)
    threshold = outlier_threshold(residuals)
    outliers = flag_outliers(residuals)
    if outliers:
        # A specimen none of whose pairs is proven may be placed right against wrong pairs: the words say so.
        unproven = {i for i in outliers if not any(graph.edges[i, u].get("certified", True) for u in graph.neighbors(i))}
        messages.append(
            "placed against their own pairwise alignments (median disagreement above "
            f"{threshold:.3g} degrees): " + ", ".join(
                f"{i} ({residuals[i]:.3g} degrees" + ("; none of its pairs is proven, so they may be wrong rather "
                                                       "than its frame)" if i in unproven else ")") for i in outliers)
        )
    for message in messages:
        warnings.warn(f"synchronisation: {message}", SynchronisationWarning, stacklevel=2)
    return SyncResult(
        method=method,
        reference=reference,
        transforms=transforms,
        translations=synchronise_translations(graph, transforms, reference, method) if translations else None,
        mirrored={v: bool(np.linalg.det(t) < 0) for v, t in transforms.items()},
        residuals=residuals,
        outliers=outliers,
        edge_residuals=per_edge,
        threshold=threshold,
        connectivity=connectivity,
        warnings=messages,
        other_poses=dict(sorted(other_poses.items())),
    )


def with_poses(graph: nx.Graph, poses: Mapping[tuple[str, str], int]) -> nx.Graph:
    """A copy of ``graph`` whose edge ``(a, b)`` carries the rotation and translation of its pose ``poses[(a, b)]``
    of :func:`edge_poses` (``SyncResult.other_poses``); the other attributes are kept."""
    posed = graph.copy()
    for (a, b), k in poses.items():
        data = posed.edges[a, b]
        rotation, translation = edge_poses(graph, data["source"], b if data["source"] == a else a)[k]
        posed.edges[a, b].update(rotation=rotation, translation=translation)
    return posed


def _procrustes_frames(clouds: Mapping[str, np.ndarray], reference: str, reflection: bool) -> dict[str, np.ndarray]:
    """``T_i = R_ref^T R_i`` from generalised Procrustes: ``R_i`` takes specimen ``i`` onto the consensus, so
    ``T_i`` takes it into the reference's frame and ``T_ref = I``."""
    ids = sorted(clouds)
    fit = generalised_procrustes([clouds[i] for i in ids], reflection=reflection, start=ids.index(reference))
    back = fit.rotations[ids.index(reference)].T
    frames = {i: back @ r for i, r in zip(ids, fit.rotations)}
    frames[reference] = np.eye(len(back))
    return frames


def _dimension(graph: nx.Graph) -> int:
    """``d`` of the edges' d x d orthogonal matrices (3 for a graph without edges)."""
    for _, _, rotation in graph.edges(data="rotation"):
        return int(np.shape(rotation)[-1])
    return 3


def _check_reference(graph: nx.Graph, reference: str) -> None:
    if reference not in graph:
        raise ParameterError("reference", f"{reference!r} is not a specimen (have: {', '.join(sorted(map(str, graph.nodes)))})")


def errors_against_truth(result, truth: Mapping[str, tuple[np.ndarray, Mapping[int, np.ndarray]]]) -> tuple[float, float]:
    """How far a synchronised collection is from a known truth: ``(degrees, rms)``.

    ``truth[i] = (Q_i, points_i)``: specimen ``i`` is the template under the
    orthogonal ``Q_i``, and ``points_i`` maps a template point's index to its
    position in the specimen's file (only the points the specimen kept).
    ``degrees`` is the largest :func:`rotation_angle` between two specimens'
    frames composed with their truth (0 when the frames agree up to one
    common rotation); ``rms`` the largest RMS distance, in the common frame
    of ``result`` (a :class:`CollectionResult`), between two specimens'
    images of the template points both kept.  ``O(N^2 k)``.
    """
    ids = result.specimens
    frames = {i: np.asarray(result.sync.transforms[i]) @ truth[i][0] for i in ids}
    angle = max(rotation_angle(frames[a] @ frames[b].T) for a in ids for b in ids)
    worst = 0.0
    for a in ids:
        for b in ids:
            shared = sorted(set(truth[a][1]) & set(truth[b][1]))
            pa = result.common_frame(a, np.array([truth[a][1][j] for j in shared]))
            pb = result.common_frame(b, np.array([truth[b][1][j] for j in shared]))
            worst = max(worst, float(np.sqrt(np.mean(np.sum((pa - pb) ** 2, axis=1)))))
    return angle, worst
