"""What a study asks: one value carried from the caller to the run, the store, the pairs, the exports and the report.

A :class:`StudyRequest` holds the choices that decide a study's results
(points, method, bound, tolerances, reflections, overlap, sampling, seed,
correspondence) and the study's own choices kept beside them (reference,
synchronisation, landmark frame and count).  :meth:`StudyRequest.validate`
checks every value and every rule between values once;
:meth:`StudyRequest.for_study` gives the defaults that depend on the inputs
(the points of a point file, the correspondence of a landmark set) and
checks the rules that need them.  The results store keeps
:meth:`StudyRequest.result_parameters`; :meth:`StudyRequest.from_parameters`
reads them back, and :func:`is_partial_study` answers, for a stored study,
whether its pairs match only some of their points.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from morphoalign.collection.execution import PairOptions
from morphoalign.collection.inputs import StudyInput, choose_correspondence
from morphoalign.collection.sync import SYNC_METHODS
from morphoalign.errors import ParameterError
from morphoalign.registration.bijective.bounds import BOUND_NAMES
from morphoalign.registration.pair import METHODS
from morphoalign.sampling import DEFAULT_POINTS, SAMPLING_MODES, check_sample_size

#: Frames the landmark files can be written in (``landmark_frame``; the first is the default; see
#: :func:`morphoalign.collection.export.landmark_coordinates`).
LANDMARK_FRAMES = ("common", "original")


@dataclass(frozen=True)
class StudyRequest:
    """What a study asks (the parameters of :func:`~morphoalign.collection.run.align_collection` that decide
    its results, and the study's choices kept with them).

    Attributes
    ----------
    points : int, optional
        Cloud size per specimen; None: the default for the inputs (see :meth:`for_study`).
    method, bound : str
        The pairwise method and the cube bound of the bijective qBnB search.
    rtol, atol : float
        The certificate's tolerances (``atol=None``: the assignment kernel's resolution).
    reflection : bool
        Search all of O(d); False: rotations only.
    seed : int
    sampling : {"surface", "vertices"}
    time_limit : float, optional
        Seconds per pair.
    overlap : float
        Fraction of each specimen's points matched in every pair; below 1 the study is partial.
    correspondence : {"search", "given"}, optional
        None: the default for the inputs (see :meth:`for_study`).
    landmarks : int, optional
        Pseudo-landmarks per specimen; None: ``points``.
    certify_landmarks : bool
    reference : str, optional
    sync : {"spectral", "mst"}
    landmark_frame : {"common", "original"}, optional
        None: the stored choice, else ``"common"``.
    """

    points: int | None = None
    method: str = "qbnb"
    bound: str = "tight"
    rtol: float = 1e-4
    atol: float | None = None
    reflection: bool = True
    seed: int = 0
    sampling: str = "surface"
    time_limit: float | None = None
    overlap: float = 1.0
    correspondence: str | None = None
    landmarks: int | None = None
    certify_landmarks: bool = False
    reference: str | None = None
    sync: str = "spectral"
    landmark_frame: str | None = None

    @property
    def is_partial(self) -> bool:
        """Whether each pair matches only some of its points (``overlap`` below 1)."""
        return self.overlap < 1.0

    @property
    def searches_correspondence(self) -> bool:
        """Whether the request is one whose pairs search their correspondence by definition: a partial
        matching, or RPM-HTB."""
        return self.is_partial or self.method == "rpm-htb"

    def validate(self) -> "StudyRequest":
        """Refuse bad values and values that do not go together, each error naming its parameter; returns the
        request.  Checks what the values alone decide; :meth:`for_study` checks what needs the inputs.

        Raises
        ------
        ParameterError
        """
        choices = (("sampling", self.sampling, SAMPLING_MODES), ("method", self.method, METHODS),
                   ("bound", self.bound, BOUND_NAMES), ("sync", self.sync, SYNC_METHODS),
                   ("landmark_frame", self.landmark_frame or LANDMARK_FRAMES[0], LANDMARK_FRAMES))
        for name, value, allowed in choices:
            if value not in allowed:
                raise ParameterError(name, f"must be one of {', '.join(allowed)}, not {value!r}")
        if self.points is not None:
            check_sample_size(self.points, self.sampling)
        if not self.rtol >= 0:
            raise ParameterError("rtol", f"must be non-negative, not {self.rtol}")
        if self.atol is not None and not self.atol >= 0:
            raise ParameterError("atol", f"must be non-negative, not {self.atol}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ParameterError("time_limit", f"must be positive, not {self.time_limit}")
        overlap = self.overlap
        if isinstance(overlap, bool) or not isinstance(overlap, (int, float)) or not 0.0 < overlap <= 1.0:
            raise ParameterError("overlap", f"must be a fraction in (0, 1], not {overlap!r}")
        if self.is_partial and self.method == "local":
            raise ParameterError("method", "'local' matches every point; with overlap below 1 use 'qbnb' or 'rpm-htb'")
        if self.searches_correspondence and self.bound != BOUND_NAMES[0]:
            raise ParameterError("bound", f"applies to the bijective qbnb search only; the partial searches use "
                                          f"their own bound, not {self.bound!r}")
        # (checked again by for_study once the inputs have given points its default)
        self._check_dense_landmarks(DEFAULT_POINTS if self.points is None else self.points)
        return self

    def for_study(self, study: StudyInput, stored_correspondence: str | None = None) -> "StudyRequest":
        """The request for the specimens of ``study``: ``points`` as the inputs default it, the correspondence
        chosen (the request's, else ``stored_correspondence``, a continued study's, else the inputs' default:
        :func:`~morphoalign.collection.inputs.choose_correspondence`) and ``landmarks`` counted; with the rules
        that need the inputs checked.

        Raises
        ------
        ParameterError
            Naming its parameter.
        """
        points = study.points
        check_sample_size(points, self.sampling)
        self._check_dense_landmarks(points)
        correspondence = choose_correspondence(study, self.correspondence or stored_correspondence,
                                               partial=self.searches_correspondence)
        if correspondence == "given" and self.is_partial:
            raise ParameterError("overlap", "a given correspondence matches every landmark; overlap below 1 needs "
                                            "correspondence 'search'")
        if correspondence == "given" and self.landmarks not in (None, points):
            raise ParameterError("landmarks", f"the landmarks of a given correspondence are the specimens' own "
                                              f"{points} points; leave it unset")
        landmarks = self._landmark_count(points)
        if study.dimension == 2 and self.searches_correspondence:
            # the partial searches of a collection are rigid: 3-D (2-D RPM-HTB fits similarity and affine maps)
            raise ParameterError("overlap" if self.is_partial else "method",
                                 "partial matching in a collection needs 3-D specimens; these are 2-D")
        return dataclasses.replace(self, points=points, correspondence=correspondence, landmarks=landmarks)

    def _check_dense_landmarks(self, points: int) -> None:
        """Dense pseudo-landmarks (more than ``points``) are refused below full overlap."""
        if self.is_partial and self.landmarks is not None and self.landmarks > points:
            raise ParameterError("landmarks", f"dense pseudo-landmarks (more than points, {points}) need overlap 1, "
                                              f"not {self.overlap:g}")

    def _landmark_count(self, points: int) -> int:
        if self.landmarks is None:
            return int(points)
        if self.landmarks < points:
            raise ParameterError("landmarks", f"must be at least points ({points}), not {self.landmarks}")
        check_sample_size(self.landmarks, self.sampling)
        return int(self.landmarks)

    def result_parameters(self) -> dict[str, Any]:
        """The parameters that determine the pairwise results, as the store keeps them (see
        ``store.RESULT_PARAMETERS``); the request must have its ``points`` and ``correspondence``
        (:meth:`for_study`)."""
        if self.points is None or self.correspondence is None:
            raise ValueError("the request's points and correspondence are chosen by for_study first")
        return {
            "correspondence": self.correspondence,
            "overlap": float(self.overlap),
            "points": int(self.points),
            "method": self.method,
            "bound": self.bound,
            "rtol": float(self.rtol),
            "atol": None if self.atol is None else float(self.atol),
            "reflection": bool(self.reflection),
            "seed": int(self.seed),
            "sampling": self.sampling,
            "time_limit": None if self.time_limit is None else float(self.time_limit),
        }

    def choice_parameters(self) -> dict[str, Any]:
        """The study's choices that the store keeps beside :meth:`result_parameters` (no pair depends on them)."""
        return {"reference": self.reference, "sync": self.sync, "landmark_frame": self.landmark_frame,
                "landmarks": self.landmarks, "certify_landmarks": bool(self.certify_landmarks)}

    def pair_options(self) -> PairOptions:
        """What every pair of the study is solved with (:func:`~morphoalign.registration.pair.align_pair`'s
        options); the request must have its correspondence (:meth:`for_study`)."""
        return PairOptions(method=self.method, bound=self.bound, rtol=self.rtol, atol=self.atol,
                           reflection=self.reflection, time_limit=self.time_limit, overlap=float(self.overlap),
                           correspondence=self.correspondence or "search")

    @classmethod
    def from_parameters(cls, parameters: Mapping[str, Any]) -> "StudyRequest":
        """The request of a stored study, from its parameters (a store's, or :meth:`result_parameters`'s);
        what a parameter dict lacks keeps its default."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in parameters.items() if k in names})


def is_partial_study(parameters: Mapping[str, Any]) -> bool:
    """Whether the stored study of ``parameters`` matched only some of each pair's points
    (:attr:`StudyRequest.is_partial`); stores older than the ``overlap`` parameter matched every point."""
    return StudyRequest(overlap=float(parameters.get("overlap", 1.0))).is_partial
