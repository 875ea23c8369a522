"""Typed results of aligning a collection, as read back from a results store, and the frame convention.

The common frame: a specimen's original mesh coordinates ``x`` map into the
reference's frame at unit centroid size by ``x_common = R (x - centroid) /
scale + u`` (:func:`to_common_frame`), with ``R`` its synchronised orthogonal
transform, ``u`` its synchronised translation (zero, and left out, unless the
pairs match only some of their points) and ``centroid``, ``scale`` those of
its sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from morphoalign.registration.result import PairAlignment, homogeneous_matrix


def to_common_frame(points, rotation, centroid, scale: float = 1.0, translation=None) -> np.ndarray:
    """``R (x - centroid) / scale + translation`` for each row ``x`` of ``points``, shape (m, 3).

    Parameters
    ----------
    points : array_like, shape (m, 3)
        Original coordinates (mesh units).
    rotation : array_like, shape (3, 3)
        The specimen's synchronised orthogonal transform ``R``.
    centroid : array_like, shape (3,)
        Centroid of its sample.
    scale : float
        Its centroid size; 1 keeps the original size (the aligned meshes and
        landmark files).
    translation : array_like, shape (3,), optional
        Its synchronised translation in the units of the result (times the
        centroid size at original size); None adds nothing.

    Cost ``O(m)``.
    """
    centred = np.asarray(points, dtype=float) - np.asarray(centroid, dtype=float)
    moved = centred @ np.asarray(rotation, dtype=float).T / float(scale)
    return moved if translation is None else moved + np.asarray(translation, dtype=float)


def orient_faces(faces, rotation) -> np.ndarray:
    """Triangles of a mesh moved by the orthogonal ``rotation``, wound so that its normals still point outwards.

    A reflection (``det < 0``) turns every triangle's winding, so normals
    computed from it would point inwards (inside-out shading, wrong signs of
    curvature and other normal-based measures); the vertex order of each
    triangle is then reversed, as auto3dgm does. Shape (F, 3).
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return faces[:, ::-1].copy() if np.linalg.det(np.asarray(rotation, dtype=float)) < 0 else faces


@dataclass
class SyncResult:
    """One consistent frame for a collection.

    Attributes
    ----------
    method : str
        ``"spectral"`` or ``"mst"``.
    reference : str
        Specimen whose frame everything is expressed in.
    transforms : dict of str -> ndarray, shape (3, 3)
        Orthogonal matrix taking specimen ``i``'s normalised cloud into the
        reference frame: ``x_ref = transforms[i] @ x_i`` (``+
        translations[i]`` when set).
    mirrored : dict of str -> bool
        True when ``det(transforms[i]) < 0`` (mirrored relative to the reference).
    residuals : dict of str -> float
        Degrees: the (lower) median of the edge residuals over specimen
        ``i``'s closest certified edges (see
        :func:`morphoalign.collection.sync.consistency_residuals`).
    outliers : list of str
        Specimens whose residual exceeds ``threshold``.
    edge_residuals : dict of (str, str) -> float
        Degrees, per pair ``(a, b)``, ``a < b``: the geodesic angle of
        ``T_a^T T_b R_ab`` (the pairwise ``R_ab`` takes ``a`` onto ``b``),
        180 when the pair and the frames disagree on mirroring.
    threshold : float
        Degrees: residuals above it make an outlier.
    connectivity : float
        Algebraic connectivity of the weighted graph of the spectral method
        (NaN for ``"mst"``).
    warnings : list of str
        One line per problem found (weak connectivity, outliers).
    translations : dict of str -> ndarray, shape (3,), optional
        Translation after ``transforms[i]`` (normalised units), for pairs that
        match only some of their points; None when the frames have none
        (bijective pairs of centred clouds).
    other_poses : dict of (str, str) -> int
        Pairs ``(a, b)``, ``a < b``, whose near-equal other pose the frames
        took instead of the pair's best: the pose's place in
        ``PairAlignment.alternatives``, from 1 (see
        :func:`morphoalign.collection.sync.edge_poses`).  Their
        ``edge_residuals`` are those of the pose used.
    """

    method: str
    reference: str
    transforms: dict[str, np.ndarray]
    mirrored: dict[str, bool]
    residuals: dict[str, float]
    outliers: list[str] = field(default_factory=list)
    edge_residuals: dict[tuple[str, str], float] = field(default_factory=dict)
    threshold: float = float("nan")
    connectivity: float = float("nan")
    warnings: list[str] = field(default_factory=list)
    translations: dict[str, np.ndarray] | None = None
    other_poses: dict[tuple[str, str], int] = field(default_factory=dict)

    def translation(self, specimen: str) -> np.ndarray | None:
        """``translations[specimen]``, or None when the frames have no translations."""
        return None if self.translations is None else np.asarray(self.translations[specimen], dtype=float)

    def place(self, specimen: str, points) -> np.ndarray:
        """``T_i x + u_i`` for each row ``x`` of ``points`` (normalised units of ``specimen``), shape (m, 3)."""
        moved = np.asarray(points, dtype=float) @ np.asarray(self.transforms[specimen], dtype=float).T
        u = self.translation(specimen)
        return moved if u is None else moved + u

    def matrix(self, specimen: str) -> np.ndarray:
        """The homogeneous ``(d+1) x (d+1)`` matrix of :meth:`place`."""
        u = self.translation(specimen)
        rotation = np.asarray(self.transforms[specimen], dtype=float)
        return homogeneous_matrix(rotation, np.zeros(len(rotation)) if u is None else u)


@dataclass
class CollectionResult:
    """Everything a finished ``align`` run produced.

    Attributes
    ----------
    specimens : list of str
        Specimen IDs in a fixed (sorted) order; matrices use this order.
    parameters : dict
        The run's parameters (points, method, rtol, reflection, ...).
    clouds : dict of str -> ndarray, shape (k, d)
        Normalised (centred, unit centroid size) sampled clouds; ``d`` = 3, or
        2 for a study of plane point files (transforms are then d x d too).
    centroids : dict of str -> ndarray, shape (3,)
    scales : dict of str -> float
        Centroid size of the raw sample: ``raw = cloud * scale + centroid``.
    mesh_paths : dict of str -> str
    pairs : dict of (str, str) -> PairAlignment
        One entry per unordered pair, keyed ``(a, b)`` with ``a`` before ``b``
        in ``specimens``; the alignment takes ``clouds[a]`` onto ``clouds[b]``.
    energies, distances : ndarray, shape (N, N)
        Symmetric matrices of optimal energies and ``sqrt(energy)``.
    sync : SyncResult
    landmarks : dict of str -> ndarray, shape (k, 3)
        Pseudo-landmarks in the common frame (normalised units), all in the
        reference's landmark order.
    mst_edges : list of (str, str)
        Edges of the minimum spanning tree on ``distances``.
    correspondences : dict of str -> ndarray of int, shape (k,)
        ``correspondences[i][l]`` is the index in ``landmark_clouds[i]`` of
        landmark ``l`` (the identity for the reference), composed along the tree.
    landmark_clouds : dict of str -> ndarray, shape (k, 3)
        The clouds the pseudo-landmarks are taken from, in the normalised
        frame of ``clouds`` (``clouds`` themselves unless dense landmarks
        were asked for: then a larger nested sample whose first points are
        ``clouds``).
    filled_landmarks : dict of str -> ndarray of bool, shape (k,)
        With overlap below 1: the landmarks missing on each specimen (left
        unmatched where it has no surface, their points nearest-point
        placeholders; :class:`morphoalign.collection.landmarks.Correspondences`);
        empty for bijective studies.
    coverage : dict of str -> float
        With overlap below 1: per specimen, the median fraction of its
        partners' points landing on its surface
        (:func:`morphoalign.collection.completeness.coverage`); empty otherwise.
    damaged : list of str
        With overlap below 1: the specimens whose coverage is well below the
        highest (:func:`morphoalign.collection.completeness.damaged_specimens`),
        never the default reference and leaves of the landmark tree.
    """

    specimens: list[str]
    parameters: dict[str, Any]
    clouds: dict[str, np.ndarray]
    centroids: dict[str, np.ndarray]
    scales: dict[str, float]
    mesh_paths: dict[str, str]
    pairs: dict[tuple[str, str], PairAlignment]
    energies: np.ndarray
    distances: np.ndarray
    sync: SyncResult
    landmarks: dict[str, np.ndarray]
    mst_edges: list[tuple[str, str]]
    correspondences: dict[str, np.ndarray] = field(default_factory=dict)
    landmark_clouds: dict[str, np.ndarray] = field(default_factory=dict)
    filled_landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    coverage: dict[str, float] = field(default_factory=dict)
    damaged: list[str] = field(default_factory=list)

    @property
    def dimension(self) -> int:
        """``d`` of the specimens' points: 3, or 2 for a plane study."""
        return int(np.shape(next(iter(self.clouds.values())))[1]) if self.clouds else 3

    def common_frame_faces(self, specimen: str, faces) -> np.ndarray:
        """:func:`orient_faces` of ``specimen``'s mesh triangles for the common frame."""
        return orient_faces(faces, self.sync.transforms[specimen])

    def common_frame(self, specimen: str, points, *, original_size: bool = False) -> np.ndarray:
        """:func:`to_common_frame` of ``points`` (original coordinates of ``specimen``), at unit centroid
        size, or at the specimen's own size with ``original_size``."""
        scale = 1.0 if original_size else self.scales[specimen]
        u = self.sync.translation(specimen)
        if u is not None and original_size:
            u = u * self.scales[specimen]
        return to_common_frame(points, self.sync.transforms[specimen], self.centroids[specimen], scale, u)
