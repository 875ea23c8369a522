"""Typed result of a pairwise alignment, and the few facts every solver shares about it.

One place for: the stop reasons of a search (:data:`STOP_REASONS`), the
tolerance of a certificate (:func:`tolerance_of`), the certificate itself
(:func:`certify`, giving the :class:`SolverResult` every solver returns or
embeds), the relative gap (:func:`relative_gap`), the inverse of a (partial) permutation
(:func:`inverse_permutation`), the homogeneous matrix of an affine map
(:func:`homogeneous_matrix`) and the distance of a partial matching
(:func:`matched_distance`).
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

#: Why a search stopped.  ``"certified"``: the gap met the tolerance;
#: ``"evaluation budget"``/``"time limit"``/``"box limit"``: a budget ran out
#: (``max_evaluations``, ``time_limit``, the cap on live boxes);
#: ``"resolution"``: boxes too small to refine (the gap is at the solver's
#: numerical resolution); ``"max depth"``: the depth limit of a search that
#: stops by depth (RPM-HTB); ``"local"``: a local method (no search).
STOP_REASONS = ("certified", "evaluation budget", "time limit", "box limit", "resolution", "max depth", "local")


def relative_gap(gap: float, energy: float) -> float:
    """``gap / energy``: the optimality gap relative to the energy reached.

    ``0`` when the gap is zero, ``inf`` when a positive gap meets a zero energy.
    """
    gap = max(float(gap), 0.0)
    if gap == 0.0:
        return 0.0
    return gap / float(energy) if energy > 0 else float("inf")


#: How a search that did not certify its result stopped, in words (keys: :data:`STOP_REASONS`).
STOPPED_BY = {"evaluation budget": "stopped by the evaluation budget", "time limit": "stopped by the time limit",
              "box limit": "stopped by the cap on live boxes", "resolution": "stopped at the solver's resolution",
              "max depth": "stopped at the depth limit"}
#: The verdict on a result whose lower bound is 0: nothing is proven about its pose.
NO_BOUND = "no bound yet: this pose is the best found, not proven"


def verdict(energy: float, lower_bound: float, tolerance: float, stop_reason: str = "certified") -> str:
    """What a result proves, in words: certified; the interval holding the global minimum; or nothing yet.

    A search stopped by a budget still returns its best pose.  With a lower
    bound of 0 (or one that leaves a gap at least the energy itself) nothing
    is known about how far that pose is from the optimum, and "not
    certified" alone would read as "nearly": :data:`NO_BOUND` says so.
    """
    gap = max(float(energy) - float(lower_bound), 0.0)
    why = f" ({STOPPED_BY[stop_reason]})" if stop_reason in STOPPED_BY else ""
    if stop_reason == "local":
        return "not proven: a local method proves nothing (this pose is the best it found)"
    if gap <= tolerance:
        return f"certified: no pose has an energy below this one's by more than {tolerance:.3g}"
    if lower_bound <= 0.0 or gap >= energy:
        return NO_BOUND + why
    return (f"not proven: the global minimum lies in [{float(lower_bound):.6g}, {float(energy):.6g}] "
            f"(gap {100.0 * relative_gap(gap, energy):.3g}% of the energy){why}")


def tolerance_of(energy, rtol: float, atol):
    """``max(atol, rtol * energy)``: the gap a certificate asks for (``inf`` for ``energy = inf``).

    The one place this tolerance is written; scalars or arrays (the engine's groups).
    """
    with np.errstate(invalid="ignore"):
        return np.maximum(atol, rtol * np.asarray(energy, dtype=np.float64)) if np.ndim(energy) or np.ndim(atol) \
            else max(float(atol), float(rtol) * float(energy))


def deprecated_alias(old: str, new: str):
    """A read-only property ``old`` that warns (:class:`DeprecationWarning`) and returns ``self.new``."""
    def getter(self):
        warnings.warn(f"{type(self).__name__}.{old} is deprecated; use {new}", DeprecationWarning, stacklevel=2)
        return getattr(self, new)
    getter.__doc__ = f"Deprecated alias of :attr:`{new}` (kept for one release)."
    return property(getter)


@dataclass(kw_only=True)
class SolverResult:
    """What every solver reports about its certificate and its work.

    Attributes
    ----------
    energy : float
        The energy reached (an upper bound on the minimum).
    lower_bound : float
        Certified lower bound on the minimum, in ``[0, energy]``.
    gap : float
        ``energy - lower_bound`` (non-negative).
    tolerance : float
        ``max(atol, rtol * energy)`` (:func:`tolerance_of`).
    certified : bool
        ``gap <= tolerance`` (finite energies only).
    stop_reason : str
        One of :data:`STOP_REASONS`.
    evaluations : int
        Evaluations of ``F`` over the whole call:
        ``seed_evaluations + sum(evaluations_per_round) + final_evaluations``.
    evaluations_per_round : list of int
        Evaluations at each round of the search.
    seed_evaluations : int
        Evaluations spent before the first round (the seed's incumbent).
    final_evaluations : int
        Evaluations spent after the last round (a polish, a final matching).
    seconds : float
    """

    energy: float
    lower_bound: float
    gap: float
    tolerance: float
    certified: bool
    stop_reason: str
    evaluations: int
    evaluations_per_round: list[int] = field(default_factory=list)
    seed_evaluations: int = 0
    final_evaluations: int = 0
    seconds: float = 0.0

    def __post_init__(self) -> None:
        counted = self.seed_evaluations + sum(self.evaluations_per_round) + self.final_evaluations
        if self.evaluations != counted:
            raise ValueError(f"evaluations ({self.evaluations}) must be the seed's, the rounds' and the final ones "
                             f"({counted})")

    @property
    def evaluations_per_depth(self) -> list[int]:
        """Deprecated alias of :attr:`evaluations_per_round` (kept for one release)."""
        warnings.warn(f"{type(self).__name__}.evaluations_per_depth is deprecated; use evaluations_per_round",
                      DeprecationWarning, stacklevel=2)
        return self.evaluations_per_round

    @classmethod
    def of(cls, result: Any, per_round: list[int]) -> "SolverResult":
        """The :class:`SolverResult` of a public result (same field names) whose rounds are ``per_round``."""
        return cls(energy=float(result.energy), lower_bound=float(result.lower_bound), gap=float(result.gap),
                   tolerance=float(result.tolerance), certified=bool(result.certified),
                   stop_reason=str(result.stop_reason), evaluations=int(result.evaluations),
                   evaluations_per_round=[int(x) for x in per_round],
                   seed_evaluations=int(result.seed_evaluations), final_evaluations=int(result.final_evaluations),
                   seconds=float(result.seconds))

    def solver_fields(self) -> dict[str, Any]:
        """The :class:`SolverResult` fields of this result (to build a subclass from it)."""
        return {f.name: getattr(self, f.name) for f in fields(SolverResult)}


def certify(engine: Any, energy: float, *, rtol: float, atol: float, lower: float | None = None,
            stop_reason: str | None = None, per_round: list[int] | None = None, seed_evaluations: int = 0,
            final_evaluations: int = 0, trust_engine: bool = False, seconds: float = 0.0) -> SolverResult:
    """The certificate of ``energy``: the one place a lower bound, a gap, a tolerance and a verdict are derived.

    ``engine`` is a :class:`~morphoalign.registration.search.SearchResult`
    (its group 0), or None when ``lower``, ``stop_reason`` and ``per_round``
    are all given.

    ``lower`` (default: the engine's bound of group 0) is clamped to
    ``[0, energy]`` (``E >= 0`` whatever the bound says); certified when the
    energy is finite and ``gap <= max(atol, rtol * energy)``, or, with
    ``trust_engine``, when the engine certified its group.  The stop reason
    (default: the engine's) becomes ``"certified"`` when certified, except
    ``"local"``; it is never demoted.  ``evaluations`` counts the seed's, the
    rounds' (default: the engine's) and the final ones.
    """
    energy = float(energy)
    bound = float(engine.lower[0]) if lower is None else float(lower)
    lb = min(max(bound, 0.0), energy)
    gap = max(energy - lb, 0.0)
    tol = float(tolerance_of(energy, rtol, atol))
    certified = bool(math.isfinite(energy) and (gap <= tol or (trust_engine and bool(engine.certified[0]))))
    reason = stop_reason if stop_reason is not None else str(engine.stop_reason[0])
    stop = reason if reason == "local" else ("certified" if certified else reason)
    rounds = [int(x) for x in (engine.evaluations_per_round if per_round is None else per_round)]
    return SolverResult(energy=energy, lower_bound=lb, gap=gap, tolerance=tol, certified=certified, stop_reason=stop,
                        evaluations=int(seed_evaluations) + sum(rounds) + int(final_evaluations),
                        evaluations_per_round=rounds, seed_evaluations=int(seed_evaluations),
                        final_evaluations=int(final_evaluations), seconds=float(seconds))


def inverse_permutation(permutation: np.ndarray, size: int | None = None) -> np.ndarray:
    """Inverse of a (partial) one-to-one map ``i -> permutation[i]``.

    Parameters
    ----------
    permutation : ndarray of int, shape (n,)
        ``permutation[i]`` is the index matched to ``i``, or ``-1`` when ``i``
        is unmatched; matched indices are distinct.
    size : int, optional
        Number of targets (default ``n``: a bijection).

    Returns
    -------
    ndarray of int64, shape (size,)
        ``inverse[permutation[i]] = i``; ``-1`` for targets matched to nothing.
        ``O(n + size)``.
    """
    permutation = np.asarray(permutation, dtype=np.int64)
    size = len(permutation) if size is None else int(size)
    inverse = np.full(size, -1, dtype=np.int64)
    matched = permutation >= 0
    inverse[permutation[matched]] = np.flatnonzero(matched)
    return inverse


def matched_distance(energy: float, size: int, matches: int) -> float:
    """``sqrt(E n / n_p)``: the distance of an alignment matching ``n_p`` of ``n`` points with energy ``E``.

    The mean squared distance of the matched pairs times ``n``, so that at
    unit centroid size a full matching (``n_p = n``) gives the Procrustes
    distance ``sqrt(E)`` exactly (computed as such, not as ``E n / n``).
    For ``n_p < n`` it is no metric: the best ``n_p`` pairs of each pair of
    specimens need not be the same points, so the triangle inequality can
    fail.
    """
    energy = max(float(energy), 0.0)
    if matches >= size or matches <= 0:
        return float(np.sqrt(energy))
    return float(np.sqrt(energy * size / matches))


def homogeneous_matrix(linear: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``[[A, t], [0, 1]]``: the ``(d+1) x (d+1)`` matrix of ``x -> A x + t``."""
    linear = np.asarray(linear, dtype=np.float64)
    d = linear.shape[0]
    matrix = np.eye(d + 1)
    matrix[:d, :d] = linear
    matrix[:d, d] = np.asarray(translation, dtype=np.float64).reshape(d)
    return matrix


@dataclass(eq=False)
class OtherPose:
    """Another pose a search met, distinct from the one it returned (:attr:`PairAlignment.alternatives`).

    Attributes
    ----------
    rotation : ndarray, shape (d, d)
    translation : ndarray, shape (d,)
        The map ``x -> R x + t`` of ``P`` onto ``Q``, in the input's units.
    energy : float
        ``E`` of that motion with the matching it was found with (``>=`` the
        best energy at that motion).
    angle : float
        Degrees from the returned rotation (opposite handedness compared as shapes).
    """

    rotation: np.ndarray
    translation: np.ndarray
    energy: float
    angle: float

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, OtherPose):
            return NotImplemented
        return (np.array_equal(self.rotation, other.rotation) and np.array_equal(self.translation, other.translation)
                and self.energy == other.energy and self.angle == other.angle)

    __hash__ = None

    @property
    def is_reflection(self) -> bool:
        """True when this pose reverses orientation (``det < 0``)."""
        return bool(np.linalg.det(self.rotation) < 0)

    def to_dict(self) -> dict[str, Any]:
        return {"rotation": np.asarray(self.rotation, dtype=float).tolist(),
                "translation": np.asarray(self.translation, dtype=float).tolist(),
                "energy": float(self.energy), "angle": float(self.angle)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "OtherPose":
        rotation = np.asarray(d["rotation"], dtype=float)
        return cls(rotation=rotation, translation=np.asarray(d["translation"], dtype=float).reshape(len(rotation)),
                   energy=float(d["energy"]), angle=float(d["angle"]))


@dataclass(eq=False, repr=False)
class PairAlignment:
    """The optimal alignment of point cloud ``P`` onto point cloud ``Q``.

    For clouds ``P`` (``n x d``) and ``Q`` (``m x d``), ``d`` = 2 or 3, the
    alignment is the map ``x -> A x + t`` and the one-to-one correspondence
    ``pi`` (all of ``P`` when ``n == m``; ``k`` matches of a partial problem)
    minimising

    .. math:: E(A, t, \\pi) = \\sum_{i \\,\\text{matched}} \\| A p_i + t - q_{\\pi(i)} \\|^2 .

    For rigid alignments ``A`` is the orthogonal :attr:`rotation`
    (``det = -1`` for a reflection); :attr:`linear` holds a general ``A``
    (similarity or affine transforms) and is ``None`` otherwise.

    Attributes
    ----------
    rotation : ndarray, shape (d, d)
        Orthogonal matrix taking ``P`` onto ``Q`` (for non-rigid transforms,
        the orthogonal polar factor of :attr:`linear`).
    translation : ndarray, shape (d,)
        Applied after the linear part.
    permutation : ndarray of int64, shape (n,)
        ``permutation[i]`` is the index of the point of ``Q`` matched to
        ``p_i``, or ``-1`` when ``p_i`` is unmatched (partial problems).
    energy : float
        ``E`` at the returned solution, computed directly from it.
    lower_bound : float
        Certified lower bound on the global minimum of ``E`` (never above
        ``energy``).
    gap : float
        ``energy - lower_bound`` (non-negative).
    certified : bool
        True when ``gap <= tolerance``.
    tolerance : float
        The gap the certificate was asked for: ``max(atol, rtol * energy)``
        (energy units).  ``certified`` is never true for a larger gap.
    is_reflection : bool
        True when the returned map reverses orientation (``det < 0``).
    reflection_allowed : bool
        True when the search covered both components of ``O(d)``.
    evaluations : int
        Evaluations of ``F`` (assignment solves) over the whole call.
    evaluations_per_depth : list of int
        Evaluations at each round of the search (one entry for local methods).
    seconds : float
        Wall-clock time of the solve.
    method : str
        ``"qbnb"``, ``"local"`` or ``"rpm-htb"``; ``"procrustes"`` for a
        given correspondence (closed form, no search).
    bound : str
        Name of the cube bound used, or ``"none"``.
    history : list of tuple
        ``(evaluations, upper_bound, lower_bound)`` after each round.
    stop_reason : str
        One of :data:`STOP_REASONS`.
    target_size : int, optional
        ``m``, the number of points of ``Q`` (default: ``n``).
    linear : ndarray, shape (d, d), optional
        General linear part for similarity and affine transforms.
    transform : str
        ``"rigid"``, ``"similarity"`` or ``"affine"``.
    seed_evaluations : int
        Evaluations spent before the first round (the seed), not in
        ``evaluations_per_depth``.
    final_evaluations : int
        Evaluations spent after the last round (a polish, a final matching):
        ``seed_evaluations + sum(evaluations_per_depth) + final_evaluations
        == evaluations`` for every solver.
    alternatives : list of OtherPose
        The best other poses the search met, each more than
        :data:`~morphoalign.registration.geometry.DISTINCT_ANGLE` degrees from
        the returned one and from each other, lowest energy first (partial
        matching's nested search; empty for the other solvers).  An energy
        near :attr:`energy` says the answer is one of several near-equal poses.
    """

    rotation: np.ndarray
    translation: np.ndarray
    permutation: np.ndarray
    energy: float
    lower_bound: float
    gap: float
    certified: bool
    is_reflection: bool
    evaluations: int
    evaluations_per_depth: list[int]
    seconds: float
    method: str
    bound: str
    history: list[tuple[int, float, float]] = field(default_factory=list)
    stop_reason: str = "certified"
    tolerance: float = 0.0
    reflection_allowed: bool = True
    target_size: int | None = None
    linear: np.ndarray | None = None
    transform: str = "rigid"
    seed_evaluations: int = 0
    final_evaluations: int = 0
    alternatives: list[OtherPose] = field(default_factory=list)

    # -- derived quantities -------------------------------------------------
    @property
    def dimension(self) -> int:
        """``d``, 2 or 3."""
        return int(np.asarray(self.rotation).shape[0])

    @property
    def distance(self) -> float:
        """:func:`matched_distance`: ``sqrt(energy)`` (the Procrustes distance) when every point is matched,
        ``sqrt(energy n / n_p)`` for ``n_p`` matches of ``n`` points."""
        return matched_distance(self.energy, len(self.permutation), self.matches)

    @property
    def relative_gap(self) -> float:
        """:func:`relative_gap` of this result."""
        return relative_gap(self.gap, self.energy)

    @property
    def matches(self) -> int:
        """Number of matched points (``n`` for a bijection)."""
        return int(np.count_nonzero(np.asarray(self.permutation) >= 0))

    @property
    def evaluations_per_round(self) -> list[int]:
        """:attr:`evaluations_per_depth`, by the name the solvers use."""
        return self.evaluations_per_depth

    @property
    def solver(self) -> SolverResult:
        """The certificate and the work of this result as a :class:`SolverResult`."""
        return SolverResult.of(self, self.evaluations_per_depth)

    @property
    def linear_part(self) -> np.ndarray:
        """``A``: :attr:`linear` when set, else :attr:`rotation`."""
        return np.asarray(self.rotation if self.linear is None else self.linear, dtype=np.float64)

    @property
    def matrix(self) -> np.ndarray:
        """The homogeneous ``(d+1) x (d+1)`` matrix of ``x -> A x + t``."""
        return homogeneous_matrix(self.linear_part, self.translation)

    def apply(self, points) -> np.ndarray:
        """``A x + t`` for each row ``x`` of ``points`` (shape ``(k, d)``)."""
        points = np.asarray(points, dtype=np.float64)
        return points @ self.linear_part.T + np.asarray(self.translation, dtype=np.float64)

    # -- comparison and display ------------------------------------------------
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PairAlignment):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if a is None or b is None or not np.array_equal(np.asarray(a), np.asarray(b)):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # mutable, with array fields

    def __repr__(self) -> str:
        n = len(self.permutation)
        size = f"n={n}" if self.matches == n and self.target_size in (None, n) else \
            f"n={n}, m={self.target_size}, matches={self.matches}"
        return (f"PairAlignment({size}, d={self.dimension}, energy={self.energy:.6g}, "
                f"lower_bound={self.lower_bound:.6g}, gap={self.gap:.3g}, certified={self.certified}, "
                f"is_reflection={self.is_reflection}, stop_reason={self.stop_reason!r}, "
                f"evaluations={self.evaluations}, method={self.method!r})")

    # -- serialisation -------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form (lists and scalars); :meth:`from_dict` inverts it exactly."""
        return {
            "rotation": np.asarray(self.rotation, dtype=float).tolist(),
            "translation": np.asarray(self.translation, dtype=float).tolist(),
            "permutation": np.asarray(self.permutation, dtype=np.int64).tolist(),
            "energy": float(self.energy),
            "lower_bound": float(self.lower_bound),
            "gap": float(self.gap),
            "certified": bool(self.certified),
            "tolerance": float(self.tolerance),
            "is_reflection": bool(self.is_reflection),
            "reflection_allowed": bool(self.reflection_allowed),
            "evaluations": int(self.evaluations),
            "evaluations_per_depth": [int(x) for x in self.evaluations_per_depth],
            "seconds": float(self.seconds),
            "method": str(self.method),
            "bound": str(self.bound),
            "history": [[int(e), float(upper), float(lower)] for e, upper, lower in self.history],
            "stop_reason": str(self.stop_reason),
            "target_size": None if self.target_size is None else int(self.target_size),
            "linear": None if self.linear is None else np.asarray(self.linear, dtype=float).tolist(),
            "transform": str(self.transform),
            "distance": self.distance,
            "alternatives": [pose.to_dict() for pose in self.alternatives],
            "seed_evaluations": int(self.seed_evaluations),
            "final_evaluations": int(self.final_evaluations),
        }

    def to_json(self, **kwargs: Any) -> str:
        """Serialise to a JSON string (all arrays as nested lists)."""
        return json.dumps(self.to_dict(), **kwargs)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PairAlignment":
        """Inverse of :meth:`to_dict`; also reads the first store format (``reflection`` key)."""
        rotation = np.asarray(d["rotation"], dtype=float)
        dim = rotation.shape[0]
        certified = bool(d["certified"])
        linear = d.get("linear")
        return cls(
            rotation=rotation.reshape(dim, dim),
            translation=np.asarray(d["translation"], dtype=float).reshape(dim),
            permutation=np.asarray(d["permutation"], dtype=np.int64),
            energy=float(d["energy"]),
            lower_bound=float(d["lower_bound"]),
            gap=float(d["gap"]),
            certified=certified,
            is_reflection=bool(d["is_reflection"] if "is_reflection" in d else d["reflection"]),
            evaluations=int(d["evaluations"]),
            evaluations_per_depth=[int(x) for x in d["evaluations_per_depth"]],
            seconds=float(d["seconds"]),
            method=str(d["method"]),
            bound=str(d["bound"]),
            history=[(int(e), float(upper), float(lower)) for e, upper, lower in d.get("history", [])],
            stop_reason=str(d.get("stop_reason", "certified" if certified else "evaluation budget")),
            tolerance=float(d.get("tolerance", 0.0)),
            reflection_allowed=bool(d.get("reflection_allowed", True)),
            target_size=None if d.get("target_size") is None else int(d["target_size"]),
            linear=None if linear is None else np.asarray(linear, dtype=float).reshape(dim, dim),
            transform=str(d.get("transform", "rigid")),
            seed_evaluations=int(d.get("seed_evaluations", 0)),
            final_evaluations=int(d.get("final_evaluations", 0)),
            alternatives=[OtherPose.from_dict(pose) for pose in d.get("alternatives", [])],
        )

    @classmethod
    def from_json(cls, text: str) -> "PairAlignment":
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))

    def reversed(self) -> "PairAlignment":
        """The alignment of ``Q`` onto ``P``: ``A^-1``, ``-A^-1 t``, ``pi^-1``.

        Energies and bounds are those of the same problem (rigid alignments:
        ``E`` is symmetric).  Not defined for similarity and affine results,
        whose energy is not symmetric.
        """
        if self.transform != "rigid":
            raise ValueError(f"the reverse of a {self.transform} alignment is a different problem; solve it")
        rt = np.asarray(self.rotation).T
        n = len(self.permutation)
        target = n if self.target_size is None else self.target_size
        return PairAlignment(
            rotation=rt,
            translation=-rt @ np.asarray(self.translation),
            permutation=inverse_permutation(self.permutation, target),
            energy=self.energy,
            lower_bound=self.lower_bound,
            gap=self.gap,
            certified=self.certified,
            is_reflection=self.is_reflection,
            evaluations=self.evaluations,
            evaluations_per_depth=list(self.evaluations_per_depth),
            seconds=self.seconds,
            method=self.method,
            bound=self.bound,
            history=list(self.history),
            stop_reason=self.stop_reason,
            tolerance=self.tolerance,
            reflection_allowed=self.reflection_allowed,
            target_size=None if self.target_size is None else n,
            transform=self.transform,
            seed_evaluations=self.seed_evaluations,
            final_evaluations=self.final_evaluations,
        )
