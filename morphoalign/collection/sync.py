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
    (each specimen in turn takes the sign and the rotation that best agree
    with its weighted neighbours). Weights ``w_ij = exp(-d_ij^2 / median(d)^2)``
    favour close pairs, whose alignments are the most reliable; a few
    reweighted solves then discount edges that disagree with the rest.
"""

from __future__ import annotations

from typing import Iterable, Mapping

import networkx as nx
import numpy as np

from morphoalign.collection.result import SyncResult
from morphoalign.errors import MorphoalignError
from morphoalign.registration.result import PairAlignment

SYNC_METHODS = ("spectral", "mst")


def alignment_graph(specimens: Iterable[str], pairs: Mapping[tuple[str, str], PairAlignment]) -> nx.Graph:
    """The graph of a collection: one node per specimen, one edge per aligned pair.

    Edge attributes: ``source`` (the specimen the stored alignment starts
    from), ``rotation`` (3x3, taking ``source`` onto the other end),
    ``permutation`` (same direction), ``energy`` and ``distance`` (``sqrt``
    of the energy). Nodes and edges are inserted in sorted order so that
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
            permutation=np.asarray(alignment.permutation, dtype=np.int64),
            energy=energy,
            distance=float(np.sqrt(energy)),
        )
    return graph


def edge_rotation(graph: nx.Graph, i: str, j: str) -> np.ndarray:
    """``R_ij``: the orthogonal matrix of edge ``{i, j}`` taking ``i`` onto ``j``."""
    data = graph.edges[i, j]
    return data["rotation"] if data["source"] == i else data["rotation"].T


def edge_permutation(graph: nx.Graph, i: str, j: str) -> np.ndarray:
    """``pi_ij``: point ``k`` of ``i`` corresponds to point ``pi_ij[k]`` of ``j``."""
    data = graph.edges[i, j]
    if data["source"] == i:
        return data["permutation"]
    inverse = np.empty_like(data["permutation"])
    inverse[data["permutation"]] = np.arange(len(data["permutation"]))
    return inverse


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
    transforms = {reference: np.eye(3)}
    for child, parent in tree_parents(tree, reference):
        transforms[child] = transforms[parent] @ edge_rotation(graph, child, parent)
    return transforms


def edge_weights(graph: nx.Graph) -> dict[tuple[str, str], float]:
    """``w_ij = exp(-d_ij^2 / median(d)^2)`` for every edge (1 when all distances are 0)."""
    distances = np.array([d for _, _, d in graph.edges(data="distance")], dtype=float)
    scale = float(np.median(distances)) if distances.size else 0.0
    weights = {}
    for i, j, d in graph.edges(data="distance"):
        weights[(i, j)] = float(np.exp(-((d / scale) ** 2))) if scale > 0 else 1.0
    return weights


def _spectral_frames(
    nodes: list[str], edges: list[tuple[str, str, np.ndarray]], weights: np.ndarray
) -> dict[str, np.ndarray]:
    """One spectral solve: ``T_i = s_i Q_i`` in an arbitrary common gauge.

    ``edges`` holds ``(i, j, R_ij)``, ``weights`` one non-negative weight per edge.
    """
    index = {v: k for k, v in enumerate(nodes)}
    n = len(nodes)
    signs_matrix = np.zeros((n, n))
    blocks = np.zeros((3 * n, 3 * n))
    degree = np.zeros(n)
    for (i, j, r_ij), w in zip(edges, weights):
        s_ij = 1.0 if np.linalg.det(r_ij) > 0 else -1.0
        a, b = index[i], index[j]
        # Sign synchronisation: s_i s_j ~ det(R_ij).
        signs_matrix[a, b] = signs_matrix[b, a] = w * s_ij
        q_ij = s_ij * r_ij  # in SO(3)
        # H_ji = Q_j^T Q_i = Q_ij, H_ij = Q_ij^T.
        blocks[3 * b : 3 * b + 3, 3 * a : 3 * a + 3] = w * q_ij
        blocks[3 * a : 3 * a + 3, 3 * b : 3 * b + 3] = w * q_ij.T
        degree[a] += w
        degree[b] += w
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
    top = vectors[:, -3:].copy()
    # The eigenvectors recover Y up to one orthogonal O; if det O = -1 every
    # block is improper, so flip one column to make them proper together.
    dets = np.array([np.linalg.det(top[3 * k : 3 * k + 3]) for k in range(n)])
    if np.sum(dets) < 0:
        top[:, 0] *= -1
    frames = [signs[k] * project_orthogonal(top[3 * k : 3 * k + 3], proper=True).T for k in range(n)]
    return dict(zip(nodes, _refine_frames(n, [(index[i], index[j], r, w) for (i, j, r), w in
                                                 zip(edges, weights)], frames)))


def _refine_frames(n: int, edges: list, frames: list[np.ndarray], *, sweeps: int = 50) -> list[np.ndarray]:
    """Block coordinate ascent on ``sum_ij w_ij <T_i, T_j R_ij>`` from a spectral start.

    The leading eigenvectors localise on the most tightly knit group when a
    collection holds several weakly linked groups (species), and then the
    other groups' signs and rotations are noise. Sweeping over specimens and
    giving each the orthogonal matrix nearest to ``M_i = sum_j w_ij T_j R_ij``
    (the sign first, ``s_i = sign`` of the agreement of ``+Q`` vs ``-Q``)
    never lowers the objective, so each specimen ends up agreeing with its
    closest neighbours. Deterministic: fixed sweep order, at most ``sweeps``.
    """
    neighbours: list[list[tuple[int, np.ndarray, float]]] = [[] for _ in range(n)]
    for a, b, r_ab, w in edges:
        neighbours[a].append((b, r_ab, w))  # T_a ~ T_b R_ab
        neighbours[b].append((a, r_ab.T, w))  # T_b ~ T_a R_ab^T
    frames = [f.copy() for f in frames]
    for _ in range(sweeps):
        changed = 0.0
        for a in range(n):
            if not neighbours[a]:
                continue
            m = sum(w * frames[b] @ r for b, r, w in neighbours[a])
            # best of the two components of O(3): argmax <T, M> over det = +-1
            plus = project_orthogonal(m, proper=True)
            minus = project_orthogonal(m, proper=False)
            best = plus if np.sum(plus * m) >= np.sum(minus * m) else minus
            changed = max(changed, float(np.linalg.norm(best - frames[a])))
            frames[a] = best
        if changed < 1e-12:
            break
    return frames


def synchronise_spectral(graph: nx.Graph, reference: str, *, reweightings: int = 4) -> dict[str, np.ndarray]:
    """O(3) synchronisation of all edges at once (sign, then SO(3), by eigenvectors).

    The first solve uses the distance weights of :func:`edge_weights`.
    Each of ``reweightings`` further solves multiplies them by a Cauchy
    factor ``1 / (1 + (r_ij / sigma)^2)`` of the edge's residual
    ``r_ij = ||T_i - T_j R_ij||_F`` under the previous solution, with
    ``sigma = 2 median(r)``: a wrong pairwise alignment (a local minimum, a
    flipped symmetric shape) then stops pulling on its two specimens even
    when it is a close pair, as long as most edges agree.

    Returns ``T_i`` into ``reference``'s frame. Cost per solve: one ``N x N``
    and one ``3N x 3N`` symmetric eigendecomposition, ``O(N^3)``.
    """
    _check_reference(graph, reference)
    if not nx.is_connected(graph):
        raise MorphoalignError("the alignment graph is not connected; some pairs are missing")
    nodes = sorted(graph.nodes)
    distance_weights = edge_weights(graph)
    edges = [(i, j, edge_rotation(graph, i, j)) for i, j in distance_weights]
    base = np.array([distance_weights[(i, j)] for i, j, _ in edges])
    frames = _spectral_frames(nodes, edges, base)
    for _ in range(reweightings):
        r = np.array([np.linalg.norm(frames[i] - frames[j] @ r_ij) for i, j, r_ij in edges])
        sigma = max(2.0 * float(np.median(r)), 1e-9)
        frames = _spectral_frames(nodes, edges, base / (1.0 + (r / sigma) ** 2))
    # Gauge T_ref = I: T_i <- T_ref^T T_i. The reference is set to I exactly
    # (ref.T @ ref is I only to rounding) so that its exported transform is the identity.
    ref = frames[reference]
    transforms = {v: ref.T @ frames[v] for v in nodes}
    transforms[reference] = np.eye(3)
    return transforms


def consistency_residuals(graph: nx.Graph, transforms: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Mean over each specimen's edges of ``||T_i - T_j R_ij||_F`` (in [0, 2 sqrt(3)])."""
    totals = {v: 0.0 for v in graph.nodes}
    counts = {v: 0 for v in graph.nodes}
    for i, j in graph.edges:
        r = float(np.linalg.norm(transforms[i] - transforms[j] @ edge_rotation(graph, i, j)))
        totals[i] += r
        totals[j] += r
        counts[i] += 1
        counts[j] += 1
    return {v: totals[v] / counts[v] if counts[v] else 0.0 for v in sorted(graph.nodes)}


def flag_outliers(residuals: Mapping[str, float], *, mads: float = 3.0, floor: float = 0.25) -> list[str]:
    """Specimens whose residual exceeds ``median + mads * MAD`` and ``floor``.

    ``MAD`` is the median absolute deviation scaled by 1.4826 (the normal
    standard deviation). The absolute ``floor`` (Frobenius units; 0.25 is
    about a 10 degree disagreement) keeps a tightly consistent collection
    from having outliers at the level of rounding noise.
    """
    ids = sorted(residuals)
    values = np.array([residuals[i] for i in ids], dtype=float)
    if values.size == 0:
        return []
    median = float(np.median(values))
    mad = 1.4826 * float(np.median(np.abs(values - median)))
    threshold = max(median + mads * mad, floor)
    return [i for i, v in zip(ids, values) if v > threshold]


def synchronise(graph: nx.Graph, reference: str, method: str = "spectral") -> SyncResult:
    """Synchronise the graph into ``reference``'s frame and report per specimen.

    Parameters
    ----------
    graph : networkx.Graph
        From :func:`alignment_graph`; must be connected.
    reference : str
        The specimen whose frame everything is expressed in.
    method : {"spectral", "mst"}

    Returns
    -------
    SyncResult
        Transforms ``T_i`` (3x3 orthogonal, ``x_ref = T_i x_i``), whether each
        is mirrored (``det T_i < 0``), consistency residuals and outliers.
    """
    if method == "spectral":
        transforms = synchronise_spectral(graph, reference)
    elif method == "mst":
        transforms = synchronise_mst(graph, reference)
    else:
        raise MorphoalignError(f"--sync must be one of {', '.join(SYNC_METHODS)}, not {method!r}")
    transforms = {v: transforms[v] for v in sorted(transforms)}
    residuals = consistency_residuals(graph, transforms)
    return SyncResult(
        method=method,
        reference=reference,
        transforms=transforms,
        mirrored={v: bool(np.linalg.det(t) < 0) for v, t in transforms.items()},
        residuals=residuals,
        outliers=flag_outliers(residuals),
    )


def _check_reference(graph: nx.Graph, reference: str) -> None:
    if reference not in graph:
        raise MorphoalignError(
            f"--reference {reference!r} is not a specimen (have: {', '.join(sorted(map(str, graph.nodes)))})"
        )
