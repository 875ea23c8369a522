"""The pairs of a collection, the request each is solved under, and the matrices built from them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from itertools import combinations
from typing import TYPE_CHECKING, Iterable, Mapping

import numpy as np

from morphoalign.errors import MorphoalignError
from morphoalign.registration.bijective.qbnb import RESOLUTION
from morphoalign.registration.result import PairAlignment, tolerance_of

if TYPE_CHECKING:
    from morphoalign.collection.execution import PairOptions
    from morphoalign.collection.store import StoredPair


def all_pairs(ids: Iterable[str]) -> list[tuple[str, str]]:
    """The ``N(N-1)/2`` unordered pairs ``(a, b)``, ``a < b``, in sorted order.

    The reverse alignment of each pair follows from
    :meth:`PairAlignment.reversed` (``R_ba = R_ab^T``, ``pi_ba = pi_ab^-1``),
    so it is never computed.
    """
    return list(combinations(sorted(ids), 2))


def pending_pairs(ids: Iterable[str], finished: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """Pairs of ``ids`` not in ``finished``, in sorted order."""
    done = set(finished)
    return [p for p in all_pairs(ids) if p not in done]


@dataclass
class PairMatrices:
    """Square matrices over the specimens in ``ids`` order.

    Attributes
    ----------
    ids : list of str
    energies : ndarray, shape (N, N)
        Optimal energies ``E`` (unit centroid size; in [0, 4]); zero diagonal.
    distances : ndarray, shape (N, N)
        Procrustes distances ``sqrt(E)``; for pairs matching ``n_p`` of ``n``
        points, ``sqrt(E n / n_p)``
        (:func:`morphoalign.registration.result.matched_distance`).
    """

    ids: list[str]
    energies: np.ndarray
    distances: np.ndarray


def pair_matrices(ids: list[str], pairs: Mapping[tuple[str, str], PairAlignment]) -> PairMatrices:
    """Symmetric energy and distance matrices from one alignment per pair.

    Raises
    ------
    MorphoalignError
        When a pair is missing.
    """
    n = len(ids)
    energies = np.zeros((n, n))
    distances = np.zeros((n, n))
    for (i, a), (j, b) in combinations(enumerate(ids), 2):
        key = (a, b) if (a, b) in pairs else (b, a)
        if key not in pairs:
            raise MorphoalignError(f"pair {a}-{b} has no stored alignment")
        energies[i, j] = energies[j, i] = max(float(pairs[key].energy), 0.0)
        distances[i, j] = distances[j, i] = pairs[key].distance
    return PairMatrices(ids=list(ids), energies=energies, distances=distances)


def medoid(ids: list[str], distances: np.ndarray) -> str:
    """The specimen with the least total distance to all others (first on ties)."""
    return ids[int(np.argmin(np.asarray(distances).sum(axis=1)))]


def effective_atol(atol: float | None) -> float:
    """The absolute tolerance a pair of the collection is certified to: ``atol``, or when None the assignment
    kernel's resolution ``RESOLUTION (||P||^2 + ||Q||^2)``, which is ``2 RESOLUTION`` for clouds of unit
    centroid size."""
    return 2.0 * RESOLUTION if atol is None else float(atol)


def restate(alignment: PairAlignment, rtol: float, atol: float | None) -> PairAlignment:
    """The same alignment, certified (or not) for the tolerance ``max(atol, rtol * energy)`` of the study.

    A certificate is a statement about the gap: ``certified`` exactly when
    ``gap <= tolerance``. A pair solved under a tighter request is certified
    for a looser one as it stands; one solved under a looser request is
    certified for a tighter one only when its gap already meets it.
    """
    tolerance = tolerance_of(float(alignment.energy), float(rtol), effective_atol(atol))
    certified = bool(alignment.gap <= tolerance)
    stop = "certified" if certified and alignment.method != "local" else alignment.stop_reason
    return dataclasses.replace(alignment, tolerance=tolerance, certified=certified, stop_reason=stop)


def needs_solving(stored: "StoredPair", request: "PairOptions") -> bool:
    """Whether a stored pair must be solved again to meet ``request``.

    Only when it does not meet the request's tolerance and a new solve could
    get further: it was certified to a looser tolerance than asked for now,
    or it stopped at a time limit that the request lifts or extends. A pair
    stopped by the solver's resolution or a budget the request does not
    change, and a local (uncertified) method's pair, would come back the same.
    """
    p = stored.alignment
    # (RPM-HTB stops at its depth limit: solved again, it comes back the same)
    if request.method in ("local", "rpm-htb") or restate(p, request.rtol, request.atol).certified:
        return False
    looser = (stored.rtol is None or stored.rtol > request.rtol
              or effective_atol(stored.atol) > effective_atol(request.atol))
    more_time = p.stop_reason == "time limit" and (
        request.time_limit is None or (stored.time_limit is not None and request.time_limit > stored.time_limit))
    return bool((p.certified and looser) or more_time)
