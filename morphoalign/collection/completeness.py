r"""Which specimens of a partial study are complete: coverage of each specimen by its partners' surfaces.

In a study with overlap below 1, a damaged specimen (a broken cusp, a
plane cut) lacks surface that its partners have.  After pair ``(p, c)``'s
rigid motion, a point of ``p`` that lands more than ``SPACING_FACTOR``
sample spacings from every point of ``c`` is surface that ``c`` does not
have.  The *coverage* of ``c`` is the median over its partners ``p`` of the
fraction of ``p``'s points that land on ``c`` (within that distance):
near 1 for a complete specimen (whatever its partners lack, its own surface
is there), about the kept fraction for a damaged one (every complete partner
has points where it has none).  The sample spacing of a cloud is the median
distance from a point to its nearest other point (a farthest-point sample
of ``n`` points on a surface of area ``a`` has spacing about
``sqrt(a / n)``).

A specimen is taken as complete when its coverage is within
:data:`COVERAGE_MARGIN` of the study's highest.  Complete specimens are
preferred as the reference, and damaged ones are leaves of the tree that
pseudo-landmarks are composed along (:func:`prefer_complete`): a landmark a
damaged specimen lacks is then missing there alone, never passed on to the
specimens composed through it.

Cost: ``O(N^2 n log n)`` for ``N`` specimens of ``n`` points (a k-d tree per
specimen, one query per partner).
"""

from __future__ import annotations

from typing import Mapping

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree

from morphoalign.collection.pairs import medoid
from morphoalign.collection.sync import edge_rotation, edge_translation

#: A point lands on a specimen's surface when it lies within this many of its sample spacings.
SPACING_FACTOR = 2.0
#: Specimens whose coverage is within this of the study's highest are complete.
COVERAGE_MARGIN = 0.05
#: Added to the weight of each tree edge per damaged end: damaged specimens become leaves wherever they can.
DAMAGED_PENALTY = 1e6


def sample_spacing(cloud: np.ndarray) -> float:
    """Median distance from a point of ``cloud`` (``n x d``) to its nearest other point."""
    cloud = np.asarray(cloud, dtype=float)
    if len(cloud) < 2:
        return 0.0
    distances, _ = cKDTree(cloud).query(cloud, k=2)
    return float(np.median(distances[:, 1]))


def landing_distances(graph: nx.Graph, clouds: Mapping[str, np.ndarray], source: str, target: str) -> np.ndarray:
    """Distances from each point of ``source``, moved by the pair's motion, to the nearest point of ``target``."""
    moved = np.asarray(clouds[source], dtype=float) @ edge_rotation(graph, source, target).T
    moved = moved + edge_translation(graph, source, target)
    return cKDTree(np.asarray(clouds[target], dtype=float)).query(moved)[0]


def coverage(graph: nx.Graph, clouds: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Per specimen, the median over its partners of the fraction of their points landing on its surface.

    ``graph`` holds the pairs (edges with ``rotation``, ``translation`` and
    ``source``, as :func:`morphoalign.collection.sync.edge_rotation` reads
    them); ``clouds`` the specimens' clouds in the frames the pairs map
    between.  A specimen without partners has coverage 1.
    """
    spacing = {v: SPACING_FACTOR * sample_spacing(clouds[v]) for v in graph.nodes}
    result = {}
    for target in sorted(graph.nodes):
        fractions = [float(np.mean(landing_distances(graph, clouds, source, target) <= spacing[target]))
                     for source in sorted(graph.neighbors(target))]
        result[target] = float(np.median(fractions)) if fractions else 1.0
    return result


def damaged_specimens(covered: Mapping[str, float], margin: float = COVERAGE_MARGIN) -> list[str]:
    """Specimens whose coverage is more than ``margin`` below the highest, sorted."""
    if not covered:
        return []
    best = max(covered.values())
    return sorted(v for v, c in covered.items() if c < best - margin)


def prefer_complete(graph: nx.Graph, damaged) -> nx.Graph:
    """A copy of ``graph`` whose edge ``distance`` grows by :data:`DAMAGED_PENALTY` per damaged end.

    Every spanning tree has at least one edge at each specimen, so a minimum
    spanning tree of the copy gives each damaged specimen exactly one edge
    when the complete ones are connected among themselves: damaged
    specimens are leaves, each hung on its nearest complete specimen.
    """
    damaged = set(damaged)
    weighted = graph.copy()
    for a, b, data in weighted.edges(data=True):
        data["distance"] = float(data["distance"]) + DAMAGED_PENALTY * ((a in damaged) + (b in damaged))
    return weighted


def preferred_reference(ids: list[str], distances: np.ndarray, damaged) -> str:
    """The medoid of the complete specimens (least total distance to all specimens; first on ties)."""
    damaged = set(damaged)
    rows = [r for r, v in enumerate(ids) if v not in damaged] or list(range(len(ids)))
    return medoid([ids[r] for r in rows], np.asarray(distances, dtype=float)[rows])
