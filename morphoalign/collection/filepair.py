"""Aligning two files: a mesh or a point file each, loaded, sampled and aligned as a study of two.

:func:`align_files` is what the ``pair`` command runs: it loads both
specimens (:func:`~morphoalign.collection.inputs.load_one`), gives ``points``
its default for them, chooses the correspondence as a study would
(:func:`~morphoalign.collection.inputs.choose_correspondence`), samples the
clouds (:func:`~morphoalign.collection.inputs.sample_clouds`: a partial
matching keeps the specimens' sizes) and calls
:func:`~morphoalign.registration.pair.align_pair`, which checks the options.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from morphoalign.collection.inputs import choose_correspondence, load_one, pair_study, sample_clouds
from morphoalign.io.meshes import atomic_write_text
from morphoalign.registration.pair import TRANSFORMS, align_pair
from morphoalign.registration.result import PairAlignment, verdict
from morphoalign.sampling import SampledCloud, check_sample_size


@dataclass
class FilePair:
    """Two files aligned by :func:`align_files`.

    Attributes
    ----------
    a, b : str
        The files, as given.
    clouds : tuple of SampledCloud
        Their samples (normalised to unit centroid size, or centred in their
        own units for a partial matching); ``alignment`` maps ``clouds[0]``
        onto ``clouds[1]``.
    points : int
        Points per specimen (the request, or its default for the files).
    correspondence : {"search", "given"}
    kind : {"meshes", "points"}
        Point files if both are, else meshes.
    alignment : PairAlignment
    sampling, seed, overlap, transform, rtol, atol, reflection
        The request the pair was aligned under.
    """

    a: str
    b: str
    clouds: tuple[SampledCloud, SampledCloud]
    points: int
    correspondence: str
    kind: str
    alignment: PairAlignment
    sampling: str
    seed: int
    overlap: float
    transform: str
    rtol: float
    atol: float | None
    reflection: bool

    @property
    def centroids(self) -> tuple[np.ndarray, np.ndarray]:
        """The centroids of the two samples in their files' coordinates (the motion acts on the centred
        clouds: ``b - centroid_b = R (a - centroid_a) + translation``)."""
        return self.clouds[0].centroid, self.clouds[1].centroid

    @property
    def partial(self) -> bool:
        """Whether only some of the points are matched."""
        return self.alignment.matches < self.points

    def summary(self) -> dict[str, Any]:
        """The result in a flat dictionary: the inputs, the energy, distance, bound and verdict, the work; with
        the matches, translation and centroids of a partial matching and the matrix of a non-rigid map."""
        result = self.alignment
        summary = {
            "a": str(self.a),
            "b": str(self.b),
            "points": self.points,
            "sampling": self.sampling,
            "correspondence": self.correspondence,
            "method": result.method,
            "bound": result.bound,
            "energy": result.energy,
            "distance": result.distance,
            "lower_bound": result.lower_bound,
            "gap": result.gap,
            "certified": result.certified,
            "verdict": verdict(result.energy, result.lower_bound, result.tolerance, result.stop_reason),
            "stop_reason": result.stop_reason,
            "reflection": result.is_reflection,
            "evaluations": result.evaluations,
            "seconds": result.seconds,
        }
        if self.partial:
            centroid_a, centroid_b = self.centroids
            summary.update(overlap=self.overlap, matches=result.matches, translation=result.translation.tolist(),
                           centroid_a=centroid_a.tolist(), centroid_b=centroid_b.tolist())
        if self.transform != TRANSFORMS[0]:
            summary.update(transform=self.transform, matrix=result.matrix.tolist())
        return summary

    def document(self) -> dict[str, Any]:
        """:meth:`summary` with the full alignment (rotation, permutation, bounds, history) and the request."""
        return dict(self.summary(), alignment=self.alignment.to_dict(), rtol=self.rtol, atol=self.atol,
                    seed=self.seed, reflection_allowed=self.reflection)

    def write_document(self, path: str | Path) -> None:
        """Write :meth:`document` as indented JSON, atomically."""
        atomic_write_text(path, json.dumps(self.document(), indent=2))


def align_files(a: str | Path, b: str | Path, *, points: int | None = None, correspondence: str | None = None,
                method: str = "qbnb", bound: str = "tight", rtol: float = 1e-4, atol: float | None = None,
                reflection: bool = True, overlap: float = 1.0, transform: str = "rigid", seed: int = 0,
                sampling: str = "surface", time_limit: float | None = None, workers: int = 1) -> FilePair:
    """Align the specimen of file ``a`` onto that of file ``b``.

    Each is a mesh, sampled into ``points`` points (farthest-point sampling
    over its surface, or over its vertices with ``sampling="vertices"``), or
    a point file of one specimen (TPS, CSV or text, 2D or 3D), whose own
    points are used, farthest-point sampled down to ``points`` when there are
    more.  The clouds are centred and scaled to unit centroid size, except
    for a partial matching (``overlap`` below 1), which keeps their sizes.

    Parameters
    ----------
    a, b : path-like
    points : int, optional
        Default: :data:`~morphoalign.sampling.DEFAULT_POINTS` for meshes, the
        fewer points of the two for point files.
    correspondence : {"search", "given"}, optional
        Default: ``"given"`` for two point files of ``points`` points each,
        unless the request is partial (``overlap`` below 1, ``"rpm-htb"`` or
        a non-rigid ``transform``), else ``"search"``
        (:func:`~morphoalign.collection.inputs.choose_correspondence`).
    method, bound, rtol, atol, reflection, overlap, transform, time_limit, workers
        As :func:`~morphoalign.registration.pair.align_pair`.
    seed : int
        Seed of the surface sampling.
    sampling : {"surface", "vertices"}

    Returns
    -------
    FilePair

    Raises
    ------
    MorphoalignError
        A file that cannot be used (naming it), or bad options (a
        :class:`~morphoalign.errors.ParameterError` naming the parameter).
    """
    if points is not None:
        check_sample_size(points, sampling)
    specimens = [load_one(path, points=points, sampling=sampling) for path in (a, b)]
    study = pair_study(specimens, points)
    check_sample_size(study.points, sampling)
    correspondence = choose_correspondence(
        study, correspondence, partial=overlap < 1.0 or method == "rpm-htb" or transform != TRANSFORMS[0])
    clouds = sample_clouds(specimens, study.points, sampling=sampling, seed=seed, partial=overlap < 1.0)
    alignment = align_pair(clouds[0].points, clouds[1].points, method=method, bound=bound, rtol=rtol, atol=atol,
                           reflection=reflection, time_limit=time_limit, workers=workers, overlap=overlap,
                           transform=transform, correspondence=correspondence)
    return FilePair(a=str(a), b=str(b), clouds=(clouds[0], clouds[1]), points=study.points,
                    correspondence=correspondence, kind=study.kind, alignment=alignment, sampling=sampling, seed=seed,
                    overlap=overlap, transform=transform, rtol=rtol, atol=atol, reflection=reflection)
