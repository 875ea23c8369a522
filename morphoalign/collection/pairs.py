"""The pairs of a collection and the matrices built from them."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from typing import Iterable, Mapping

import numpy as np

from morphoalign.errors import MorphoalignError
from morphoalign.registration.result import PairAlignment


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
        Procrustes distances ``sqrt(E)``.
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
    for (i, a), (j, b) in combinations(enumerate(ids), 2):
        key = (a, b) if (a, b) in pairs else (b, a)
        if key not in pairs:
            raise MorphoalignError(f"pair {a}-{b} has no stored alignment")
        energies[i, j] = energies[j, i] = max(float(pairs[key].energy), 0.0)
    return PairMatrices(ids=list(ids), energies=energies, distances=np.sqrt(energies))


def medoid(ids: list[str], distances: np.ndarray) -> str:
    """The specimen with the least total distance to all others (first on ties)."""
    return ids[int(np.argmin(np.asarray(distances).sum(axis=1)))]
