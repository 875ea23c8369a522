"""Pseudo-landmarks: one shared point order for every specimen.

As in auto3dgm, correspondences to the reference are composed along the
minimum spanning tree: landmark ``l`` is point ``l`` of the reference's
cloud, and for a tree edge from parent ``p`` to child ``c``
``sigma_c = pi_pc[sigma_p]`` where ``pi_pc`` is the pairwise bijection from
``p``'s points to ``c``'s. Composition along the tree (rather than a direct
pair to the reference) follows each specimen's chain of nearest neighbours,
where bijections are most reliable.

Pairs that match only ``n_p`` of their points leave the others unmatched
(``-1``); a landmark then follows the pair's rigid motion to the nearest
point of the child (:func:`complete_matching`).  Where that point is as
close as the pair's matched points are to theirs it is kept as the
landmark; where it is farther (the child has no surface there: damage) the
landmark is *missing* on the child and its descendants (``filled``),
reported as NA.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import networkx as nx
import numpy as np

from morphoalign.assignment.partial import partial_assignment
from morphoalign.collection.sync import (
    edge_permutation,
    edge_rotation,
    edge_translation,
    minimum_spanning_tree,
    tree_parents,
    with_poses,
)
from morphoalign.errors import AdvisedError


@dataclass
class Correspondences:
    """Landmark orders and the tree they were composed along.

    Attributes
    ----------
    order : dict of str -> ndarray of int, shape (k,)
        ``order[i][l]`` is the index of the point of specimen ``i``'s cloud
        that is landmark ``l`` (identity for the reference).
    tree_edges : list of (str, str)
        Edges of the minimum spanning tree, each sorted, in sorted order.
    filled : dict of str -> ndarray of bool, shape (k,)
        ``filled[i][l]``: landmark ``l`` is missing on specimen ``i``: some
        pair on the tree path from the reference to ``i`` left it unmatched
        where that pair's specimen has no surface (see
        :func:`tree_correspondences`); its point is a nearest-point
        placeholder, not a correspondence.  All false for bijections.
    """

    order: dict[str, np.ndarray]
    tree_edges: list[tuple[str, str]]
    filled: dict[str, np.ndarray] = field(default_factory=dict)


def complete_matching(permutation, source, target, rotation, translation) -> np.ndarray:
    """A partial matching from ``source`` to ``target`` with every unmatched point sent to its nearest target.

    ``permutation[i] = -1`` becomes the index of the point of ``target``
    nearest to ``R source[i] + t``; matched entries are kept.  The result is
    a map, not necessarily one to one.  ``O(k log k)`` (a k-d tree).
    """
    permutation = np.array(permutation, dtype=np.int64)
    unmatched = permutation < 0
    if unmatched.any():
        from scipy.spatial import cKDTree

        moved = np.asarray(source, dtype=float)[unmatched] @ np.asarray(rotation, dtype=float).T + translation
        permutation[unmatched] = cKDTree(np.asarray(target, dtype=float)).query(moved)[1]
    return permutation


def matching_at_pose(source, target, rotation, translation, matches: int) -> np.ndarray:
    """The cheapest ``matches`` one-to-one pairs of ``R source + t`` and ``target`` (squared distances).

    Returns ``permutation`` (n,) with ``permutation[i]`` the matched row of
    ``target``, ``-1`` for the unmatched rows: the partial matching of a pose
    found without one.  ``O(k n m)`` at most (:func:`partial_assignment`).
    """
    moved = np.asarray(source, dtype=float) @ np.asarray(rotation, dtype=float).T + np.asarray(translation, dtype=float)
    cost = np.sum((moved[:, None, :] - np.asarray(target, dtype=float)[None, :, :]) ** 2, axis=2)
    found = partial_assignment(cost, matches)
    return np.asarray(found.row_to_col, dtype=np.int64)


def graph_at_poses(graph: nx.Graph, poses: Mapping[tuple[str, str], int], clouds: Mapping[str, np.ndarray]) -> nx.Graph:
    """``graph`` with each edge of ``poses`` (``SyncResult.other_poses``) at the pose the frames gave it.

    Its rotation and translation are those of the pose (:func:`~morphoalign.collection.sync.with_poses`), and its
    matching is recomputed there with the pair's number of matches (:func:`matching_at_pose`), so that landmarks
    composed across it agree with the frames.
    """
    posed = with_poses(graph, poses)
    for a, b in poses:
        data = posed.edges[a, b]
        source = data["source"]
        other = b if source == a else a
        matches = int(np.count_nonzero(np.asarray(data["permutation"]) >= 0))
        data["permutation"] = matching_at_pose(clouds[source], clouds[other], data["rotation"], data["translation"],
                                               matches)
    return posed


def tree_correspondences(graph: nx.Graph, reference: str, dense: nx.Graph | None = None,
                         clouds: Mapping[str, np.ndarray] | None = None,
                         on_surface: bool = False) -> Correspondences:
    """Compose pairwise bijections along the minimum spanning tree from ``reference``.

    The tree is that of ``graph`` (the certified pairs); the bijections
    composed along it are ``graph``'s, or those of ``dense`` (the same
    specimens' dense pseudo-landmark correspondences, one edge per tree edge
    at least) when given.  Partial matchings are completed by
    :func:`complete_matching` on ``clouds`` (required for them).  With
    ``on_surface`` a completed landmark is marked filled (missing) only
    where its nearest point is farther than every matched point of that
    pair is from its match (the pair's largest inlier residual): the
    specimen has no surface there, or only debris; otherwise every
    completed landmark is marked.  A landmark missing in a parent is missing
    in its children.  Cost
    ``O(N k)`` after the tree (``O(N k log k)`` for partial matchings).

    Raises
    ------
    MorphoalignError
        When ``dense`` lacks a tree edge.
    """
    tree = minimum_spanning_tree(graph)
    source = graph if dense is None else dense
    missing = [e for e in tree.edges if not source.has_edge(*e)]
    if missing:
        a, b = sorted(missing[0])
        raise AdvisedError(f"the dense correspondence of {a} and {b} is not computed", "align again")
    k = len(next(iter(source.edges(data="permutation")))[2]) if source.number_of_edges() else 0
    order = {reference: np.arange(k, dtype=np.int64)}
    filled = {reference: np.zeros(k, dtype=bool)}
    for child, parent in tree_parents(tree, reference):
        step = edge_permutation(source, parent, child)
        unmatched = step < 0
        lacking = unmatched
        if clouds is not None and np.any(unmatched):
            R, t = edge_rotation(source, parent, child), edge_translation(source, parent, child)
            step = complete_matching(step, clouds[parent], clouds[child], R, t)
            if on_surface:
                # The nearest point stands in where it is as close as the pair's own matched points are; where
                # it is farther the child has no surface (or only debris) there, and the landmark is missing.
                moved = np.asarray(clouds[parent], dtype=float) @ np.asarray(R, dtype=float).T + t
                gaps = np.linalg.norm(moved - np.asarray(clouds[child], dtype=float)[step], axis=1)
                reach = float(np.max(gaps[~unmatched])) if np.any(~unmatched) else 0.0
                lacking = unmatched & (gaps > reach)
        order[child] = step[order[parent]]
        filled[child] = filled[parent] | lacking[order[parent]]
    edges = sorted(tuple(sorted(e)) for e in tree.edges)
    return Correspondences(order={v: order[v] for v in sorted(order)}, tree_edges=edges,
                           filled={v: filled[v] for v in sorted(filled)})


def landmarks_in_common_frame(
    clouds: Mapping[str, np.ndarray],
    transforms: Mapping[str, np.ndarray],
    order: Mapping[str, np.ndarray],
    translations: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """``T_i @ cloud_i[order_i] (+ u_i)`` for every specimen: shape (k, 3), normalised units."""
    placed = {i: clouds[i][order[i]] @ np.asarray(transforms[i]).T for i in sorted(order)}
    if translations is not None:
        placed = {i: x + np.asarray(translations[i], dtype=float) for i, x in placed.items()}
    return placed
