"""Damaged and partially overlapping copies of a specimen cloud, with the truth that made them.

Two generators over a sampled specimen ``points`` (``n x 3``, e.g. a
farthest-point sample of a molar at unit centroid size):

* :func:`damaged_copy`: the specimen under a known rigid motion with a patch
  (the ``removed`` fraction of points nearest to a random surface point)
  replaced by outliers, either *separate* from the specimen (a cluster beside
  it) or *mixed* into it (uniform in its bounding box): a worn or broken
  specimen and debris.
* :func:`protocol_pair`: the five 3D synthetic tests of Lian & Zuo (RPM-HTB,
  Section 6.2.1): deformation, noise, mixed outliers, separate outliers,
  occlusion plus outliers.

Every result is a :class:`PartialPair`: the two clouds, the rigid motion
``y = R x + t`` relating the model to the scene, and the true partner of
each model point (``-1`` for outliers and occluded points).  The scene's
points are shuffled, so an index never reveals a correspondence.  Lengths
are in the units of ``points``; the levels below are relative to the
cloud's RMS radius.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from morphoalign.synthetic.crowns import random_rotation

__all__ = [
    "OUTLIER_KINDS",
    "PROTOCOL_TESTS",
    "PartialPair",
    "damaged_copy",
    "size_preserving_damaged_copy",
    "protocol_pair",
]

#: Placement of the points that replace a removed patch.
OUTLIER_KINDS = ("separate", "mixed")
#: The tests of the paper's 3D synthetic protocol, with their level's meaning.
PROTOCOL_TESTS = {
    "deformation": "amplitude of a smooth random displacement field (RMS radii)",
    "noise": "standard deviation of Gaussian noise per coordinate (RMS radii)",
    "mixed": "outlier-to-data ratio, outliers uniform in the bounding box of both clouds",
    "separate": "outlier-to-data ratio, outliers beside the shape on opposite sides in the two clouds",
    "occlusion": "fraction of each cloud occluded (different patches), plus separate outliers at ratio 0.5",
}


@dataclass
class PartialPair:
    """Two clouds and the truth relating them.

    Attributes
    ----------
    model : ndarray, shape (n_x, 3)
    scene : ndarray, shape (n_y, 3)
    rotation : ndarray, shape (3, 3)
        True rotation: a model inlier ``x_i`` corresponds to ``rotation @ x_i + translation``
        (up to the deformation and noise of the test).
    translation : ndarray, shape (3,)
    correspondence : ndarray of int64, shape (n_x,)
        Index of the true partner of ``x_i`` in ``scene``, ``-1`` if none.
    """

    model: np.ndarray
    scene: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    correspondence: np.ndarray

    @property
    def inliers(self) -> int:
        """Number of true pairs (the true overlap)."""
        return int(np.count_nonzero(self.correspondence >= 0))

    def registration_error(self, rotation, translation) -> float:
        """RMS distance of the transformed model inliers to their true partners (the paper's error)."""
        rows = np.flatnonzero(self.correspondence >= 0)
        moved = self.model[rows] @ np.asarray(rotation, dtype=np.float64).T + np.asarray(translation, dtype=np.float64)
        return float(np.sqrt(np.mean(np.sum((moved - self.scene[self.correspondence[rows]]) ** 2, axis=1))))

    def rotation_error(self, rotation) -> float:
        """Angle (radians) of ``rotation^T R_true``; for reflections compare like with like."""
        M = np.asarray(rotation, dtype=np.float64).T @ self.rotation
        return float(np.arccos(np.clip((np.trace(M) - 1.0) / 2.0, -1.0, 1.0)))


def _rms_radius(points: np.ndarray) -> float:
    centred = points - points.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(centred * centred, axis=1))))


def _patch(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of the ``fraction`` of points nearest to a random one of them (a surface patch)."""
    count = int(round(fraction * len(points)))
    seed = points[rng.integers(len(points))]
    return np.argsort(np.linalg.norm(points - seed, axis=1), kind="stable")[:count]


def _outliers(points: np.ndarray, count: int, kind: str, rng: np.random.Generator, side=None) -> np.ndarray:
    """``count`` outliers: uniform in the bounding box (mixed) or in a box beside it (separate)."""
    low, high = points.min(axis=0), points.max(axis=0)
    if kind == "mixed":
        return low + rng.random((count, 3)) * (high - low)
    if side is None:
        side = rng.normal(size=3)
    side = np.asarray(side, dtype=np.float64) / np.linalg.norm(side)
    extent = high - low
    # A box of the shape's size whose centre lies one shape diameter away along ``side``.
    centre = 0.5 * (low + high) + side * float(np.linalg.norm(extent))
    return centre + (rng.random((count, 3)) - 0.5) * extent


def _assemble(model, scene_local, model_rows, scene_rows, rng, rotation=None, translation=None) -> PartialPair:
    """Move ``scene_local`` by a random rigid motion, shuffle it, and record ``model_rows[k] <-> scene_rows[k]``."""
    radius = _rms_radius(model)
    R = random_rotation(rng) if rotation is None else rotation
    t = rng.normal(size=3) * radius if translation is None else translation
    order = rng.permutation(len(scene_local))
    position = np.empty(len(order), dtype=np.int64)
    position[order] = np.arange(len(order))
    scene = (scene_local @ R.T + t)[order]
    correspondence = np.full(len(model), -1, dtype=np.int64)
    correspondence[np.asarray(model_rows, dtype=np.int64)] = position[np.asarray(scene_rows, dtype=np.int64)]
    return PartialPair(model=np.array(model, dtype=np.float64), scene=scene, rotation=R, translation=t,
                       correspondence=correspondence)


def damaged_copy(points, rng: np.random.Generator, *, removed: float = 0.25, outliers: str = "separate",
                 noise: float = 0.0) -> PartialPair:
    """The specimen and a damaged copy of it under a random rigid motion.

    Parameters
    ----------
    points : array_like, shape (n, 3)
        The specimen's sample (the model).
    rng : numpy.random.Generator
    removed : float
        Fraction of the points in the removed patch, in ``[0, 1)``.
    outliers : {"separate", "mixed"}
        Where the replacement points go (module docstring); as many as were removed.
    noise : float
        Gaussian noise added to the kept points (RMS radii).

    Returns
    -------
    PartialPair
        ``inliers == n - round(removed n)``; both clouds have ``n`` points.
    """
    model = np.asarray(points, dtype=np.float64)
    if not 0.0 <= removed < 1.0:
        raise ValueError(f"removed must be in [0, 1), got {removed}")
    if outliers not in OUTLIER_KINDS:
        raise ValueError(f"unknown outliers {outliers!r}; choose one of {', '.join(OUTLIER_KINDS)}")
    n = len(model)
    patch = _patch(model, removed, rng)
    kept = np.setdiff1d(np.arange(n), patch)
    radius = _rms_radius(model)
    scene_local = np.empty_like(model)
    scene_local[: len(kept)] = model[kept] + noise * radius * rng.normal(size=(len(kept), 3))
    scene_local[len(kept):] = _outliers(model, len(patch), outliers, rng)
    return _assemble(model, scene_local, kept, np.arange(len(kept)), rng)


def size_preserving_damaged_copy(points, rng: np.random.Generator, *, removed: float = 0.25,
                                 shift: float = 0.06) -> PartialPair:
    """:func:`damaged_copy` with mixed outliers, placed so that the copy keeps the specimen's centroid size
    about a centroid moved by ``shift`` RMS radii in a random direction.

    A collection normalises every specimen to unit centroid size about its
    own centroid; a damaged copy then still holds its kept points exactly as
    the specimen does, under a rigid motion whose translation is the moved
    centroid: a partial match of energy zero exists and is the truth (a
    plain :func:`damaged_copy` changes the size, so no rigid motion fits).
    The outliers are moved as a group and scaled about their mean until both
    moments match; draws that cannot be matched (the kept points alone
    already exceed the size) are drawn again from ``rng``.

    Returns
    -------
    PartialPair
        As :func:`damaged_copy` (``scene`` holds the placed outliers).
    """
    model = np.asarray(points, dtype=np.float64)
    centred = model - model.mean(axis=0)
    second_moment = float(np.sum(centred * centred))
    radius = _rms_radius(model)
    while True:
        pair = damaged_copy(model, rng, removed=removed, outliers="mixed")
        scene = pair.scene
        inliers = pair.correspondence[pair.correspondence >= 0]
        debris = np.setdiff1d(np.arange(len(scene)), inliers)
        direction = rng.normal(size=3)
        centre = model.mean(axis=0) @ pair.rotation.T + pair.translation + shift * radius * direction / np.linalg.norm(
            direction)
        mean = (len(scene) * centre - scene[inliers].sum(axis=0)) / len(debris)
        spread = scene[debris] - scene[debris].mean(axis=0)
        need = second_moment - float(np.sum((scene[inliers] - centre) ** 2)) - len(debris) * float(
            np.sum((mean - centre) ** 2))
        if need > 0 and len(debris):
            scene[debris] = mean + spread * np.sqrt(need / float(np.sum(spread * spread)))
            return pair


def _smooth_field(points: np.ndarray, amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth random displacement: Gaussian bumps of width one RMS radius at 5 random points."""
    radius = _rms_radius(points)
    centres = points[rng.choice(len(points), 5, replace=False)]
    weights = rng.normal(size=(5, 3)) * amplitude * radius
    d2 = np.sum((points[:, None, :] - centres[None]) ** 2, axis=-1)
    return np.exp(-0.5 * d2 / radius**2) @ weights


def protocol_pair(points, rng: np.random.Generator, test: str, level: float) -> PartialPair:
    """One instance of the paper's 3D synthetic protocol, built on a specimen sample.

    Parameters
    ----------
    points : array_like, shape (n, 3)
        The specimen's sample; both clouds have ``n`` points.  For the outlier
        tests the inliers are its first ``n_in = round(n / (1 + ratio))``
        points (for a farthest-point sample, an even subsample).
    rng : numpy.random.Generator
    test : str
        One of :data:`PROTOCOL_TESTS`.
    level : float
        The test's level (see :data:`PROTOCOL_TESTS`).

    Returns
    -------
    PartialPair
    """
    base = np.asarray(points, dtype=np.float64)
    n = len(base)
    radius = _rms_radius(base)
    if test == "deformation":
        scene = base + _smooth_field(base, level, rng)
        return _assemble(base, scene, np.arange(n), np.arange(n), rng)
    if test == "noise":
        scene = base + level * radius * rng.normal(size=base.shape)
        return _assemble(base, scene, np.arange(n), np.arange(n), rng)
    if test in ("mixed", "separate"):
        n_in = int(round(n / (1.0 + level)))
        shape = base[:n_in]
        side = rng.normal(size=3)
        model = np.r_[shape, _outliers(shape, n - n_in, test, rng, side)]
        scene = np.r_[shape, _outliers(shape, n - n_in, test, rng, -side)]
        return _assemble(model, scene, np.arange(n_in), np.arange(n_in), rng)
    if test == "occlusion":
        n_in = int(round(n / 1.5))
        shape = base[:n_in]
        gone_model = _patch(shape, level, rng)
        gone_scene = _patch(shape, level, rng)
        keep_model = np.setdiff1d(np.arange(n_in), gone_model)
        keep_scene = np.setdiff1d(np.arange(n_in), gone_scene)
        side = rng.normal(size=3)
        model = np.r_[shape[keep_model], _outliers(shape, n - len(keep_model), "separate", rng, side)]
        scene = np.r_[shape[keep_scene], _outliers(shape, n - len(keep_scene), "separate", rng, -side)]
        common = np.intersect1d(keep_model, keep_scene)
        return _assemble(model, scene, np.searchsorted(keep_model, common), np.searchsorted(keep_scene, common), rng)
    raise ValueError(f"unknown test {test!r}; choose one of {', '.join(PROTOCOL_TESTS)}")
