"""Typed result of a pairwise alignment."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass
class PairAlignment:
    """The optimal orthogonal alignment of two equal-size point clouds.

    For clouds ``P`` and ``Q`` of ``n`` points each, the alignment is the
    orthogonal matrix ``R`` (``det R = +1`` or ``-1``), translation ``t`` and
    permutation ``pi`` that minimise

    .. math:: E(R, \\pi) = \\sum_i \\| R p_i + t - q_{\\pi(i)} \\|^2 .

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Orthogonal matrix taking ``P`` onto ``Q``; a reflection when
        ``reflection`` is true (``det = -1``).
    translation : ndarray, shape (3,)
        Translation applied after ``rotation`` (zero for centred clouds).
    permutation : ndarray of int, shape (n,)
        ``permutation[i]`` is the index of the point of ``Q`` matched to ``p_i``.
    energy : float
        ``E`` at the returned ``(R, pi)``, the best upper bound found.
    lower_bound : float
        A certified lower bound on the global minimum of ``E``.
    gap : float
        ``energy - lower_bound`` (non-negative).
    certified : bool
        True when the gap met the requested tolerance.
    reflection : bool
        True when ``det(rotation) < 0``.
    evaluations : int
        Number of linear-assignment evaluations of ``F(R) = min_pi E(R, pi)``.
    evaluations_per_depth : list of int
        Evaluations at each breadth-first depth (one entry for local methods).
    seconds : float
        Wall-clock time of the solve.
    method : str
        ``"qbnb"`` or ``"local"``.
    bound : str
        Name of the quasi-lower bound used (``"tight"``, ``"paper"``,
        ``"lipschitz"``), or ``"none"`` for the local method.
    history : list of tuple
        ``(evaluations, upper_bound, lower_bound)`` after each depth, for
        convergence plots.
    """

    rotation: np.ndarray
    translation: np.ndarray
    permutation: np.ndarray
    energy: float
    lower_bound: float
    gap: float
    certified: bool
    reflection: bool
    evaluations: int
    evaluations_per_depth: list[int]
    seconds: float
    method: str
    bound: str
    history: list[tuple[int, float, float]] = field(default_factory=list)

    @property
    def distance(self) -> float:
        """Procrustes distance ``sqrt(energy)``."""
        return float(np.sqrt(max(self.energy, 0.0)))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["rotation"] = np.asarray(self.rotation, dtype=float).tolist()
        d["translation"] = np.asarray(self.translation, dtype=float).tolist()
        d["permutation"] = np.asarray(self.permutation, dtype=np.int64).tolist()
        d["evaluations_per_depth"] = [int(x) for x in self.evaluations_per_depth]
        d["history"] = [[int(e), float(upper), float(lower)] for e, upper, lower in self.history]
        d["energy"] = float(self.energy)
        d["lower_bound"] = float(self.lower_bound)
        d["gap"] = float(self.gap)
        d["certified"] = bool(self.certified)
        d["reflection"] = bool(self.reflection)
        d["evaluations"] = int(self.evaluations)
        d["seconds"] = float(self.seconds)
        d["distance"] = self.distance
        return d

    def to_json(self, **kwargs: Any) -> str:
        """Serialise to a JSON string (all arrays as nested lists)."""
        return json.dumps(self.to_dict(), **kwargs)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PairAlignment":
        return cls(
            rotation=np.asarray(d["rotation"], dtype=float).reshape(3, 3),
            translation=np.asarray(d["translation"], dtype=float).reshape(3),
            permutation=np.asarray(d["permutation"], dtype=np.int64),
            energy=float(d["energy"]),
            lower_bound=float(d["lower_bound"]),
            gap=float(d["gap"]),
            certified=bool(d["certified"]),
            reflection=bool(d["reflection"]),
            evaluations=int(d["evaluations"]),
            evaluations_per_depth=[int(x) for x in d["evaluations_per_depth"]],
            seconds=float(d["seconds"]),
            method=str(d["method"]),
            bound=str(d["bound"]),
            history=[(int(e), float(upper), float(lower)) for e, upper, lower in d.get("history", [])],
        )

    @classmethod
    def from_json(cls, text: str) -> "PairAlignment":
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))

    def reversed(self) -> "PairAlignment":
        """The alignment of ``Q`` onto ``P``: ``R^T``, ``-R^T t``, ``pi^-1``."""
        inverse = np.empty_like(self.permutation)
        inverse[self.permutation] = np.arange(len(self.permutation))
        rt = np.asarray(self.rotation).T
        return PairAlignment(
            rotation=rt,
            translation=-rt @ np.asarray(self.translation),
            permutation=inverse,
            energy=self.energy,
            lower_bound=self.lower_bound,
            gap=self.gap,
            certified=self.certified,
            reflection=self.reflection,
            evaluations=self.evaluations,
            evaluations_per_depth=list(self.evaluations_per_depth),
            seconds=self.seconds,
            method=self.method,
            bound=self.bound,
            history=list(self.history),
        )
