"""``align_pair``: the certified (or local) orthogonal alignment of two point clouds."""

from __future__ import annotations

import time

import numpy as np

from morphoalign.registration.bounds import BOUND_NAMES, singular_values
from morphoalign.registration.local import align_local
from morphoalign.registration.qbnb import RESOLUTION, qbnb_search
from morphoalign.registration.result import PairAlignment

METHODS = ("qbnb", "local")


def invariant_lower_bound(P: np.ndarray, Q: np.ndarray) -> float:
    """A cheap certified lower bound on ``min_{R, pi} E(R, pi)`` for centred ``P``, ``Q``.

    Two bounds, the larger returned:

    * norms: ``||R p - q|| >= | ||p|| - ||q|| |`` and the sorted matching
      minimises ``sum_i (a_i - b_pi(i))^2`` (rearrangement), so
      ``E >= sum_k (|p|_(k) - |q|_(k))^2``;
    * spectra: ``E = ||P||^2 + ||Q||^2 - 2 tr(R^T Q_pi^T P)`` and by von Neumann
      and Horn ``tr(R^T K) <= sum_k s_k(K) <= sum_k s_k(P) s_k(Q)``; for
      ``SO(3)`` only, ``k_1 + k_2 - k_3`` could be used, the sum is kept for
      simplicity (still valid).

    ``O(n log n)``.
    """
    a = np.sort(np.linalg.norm(P, axis=1))
    b = np.sort(np.linalg.norm(Q, axis=1))
    norms = float(np.sum((a - b) ** 2))
    sp = singular_values(P)
    sq = singular_values(Q)
    spectra = float(np.sum(P * P) + np.sum(Q * Q) - 2.0 * np.dot(sp, sq))
    return max(norms, spectra, 0.0)


def _check_cloud(name: str, X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {X.shape}")
    if len(X) < 1:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return X


def align_pair(P, Q, *, method: str = "qbnb", bound: str = "tight", rtol: float = 1e-4,
               atol: float = 0.0, reflection: bool = True, max_evaluations: int | None = None,
               time_limit: float | None = None, workers: int = 1) -> PairAlignment:
    """Globally optimal (certified) or local orthogonal alignment of two equal-size clouds.

    Minimises ``E(R, t, pi) = sum_i ||R p_i + t - q_pi(i)||^2`` over orthogonal
    ``R`` (``det = +1`` or, with ``reflection``, ``-1``), translations ``t``
    and permutations ``pi``.  For fixed ``R`` and ``pi`` the optimal ``t``
    matches the centroids, so the clouds are centred first and
    ``t = mean(Q) - R mean(P)``.

    Parameters
    ----------
    P, Q : array_like, shape (n, 3)
        Point clouds of the same size ``n`` (units of length; typically
        normalised to unit centroid size, so that ``E`` lies in ``[0, 4]``).
    method : {"qbnb", "local"}
        ``"qbnb"``: quasi branch and bound over exponential coordinates,
        seeded with the local result, certified to the tolerance.
        ``"local"``: auto3dgm's 8 principal-axis starts with alternating
        assignment / Procrustes (no certificate; ``lower_bound`` is a cheap
        invariant bound).
    bound : {"tight", "paper", "lipschitz"}
        Cube bound for qBnB (see :mod:`morphoalign.registration.bounds`).
    rtol, atol : float
        qBnB stops when ``energy - lower_bound <= max(atol, rtol * energy)``.
    reflection : bool
        Allow ``det R = -1``.
    max_evaluations : int, optional
        qBnB budget in assignment solves; exceeded -> ``certified=False``.
    time_limit : float, optional
        qBnB budget in seconds; exceeded -> ``certified=False``.
    workers : int
        Threads for the evaluations of one depth (1 inside collection runs).

    Returns
    -------
    PairAlignment
        Every field filled; ``evaluations_per_depth`` and ``history`` list the
        breadth-first depths (one entry for ``"local"``).

    Raises
    ------
    ValueError
        Bad shapes, different sizes, non-finite coordinates or bad options.
    """
    start = time.perf_counter()
    P = _check_cloud("P", P)
    Q = _check_cloud("Q", Q)
    if len(P) != len(Q):
        raise ValueError(f"P and Q must have the same number of points, got {len(P)} and {len(Q)}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if bound not in BOUND_NAMES:
        raise ValueError(f"unknown bound {bound!r}; choose one of {', '.join(BOUND_NAMES)}")
    if not (rtol >= 0 and atol >= 0):
        raise ValueError(f"rtol and atol must be non-negative, got rtol={rtol}, atol={atol}")
    if max_evaluations is not None and max_evaluations < 1:
        raise ValueError(f"max_evaluations must be at least 1, got {max_evaluations}")
    if time_limit is not None and not time_limit > 0:
        raise ValueError(f"time_limit must be positive, got {time_limit}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")

    centroid_p = P.mean(axis=0)
    centroid_q = Q.mean(axis=0)
    Pc = P - centroid_p
    Qc = Q - centroid_q
    tolerance_energy_scale = float(np.sum(Pc * Pc) + np.sum(Qc * Qc))

    local = align_local(Pc, Qc, reflection=reflection)
    if method == "local":
        lower = min(invariant_lower_bound(Pc, Qc), local.energy)
        gap = max(local.energy - lower, 0.0)
        rotation, permutation, energy = local.rotation, local.permutation, local.energy
        certified = gap <= max(atol, rtol * energy, RESOLUTION * tolerance_energy_scale)
        evaluations = local.evaluations
        per_depth = [local.evaluations]
        history = [(local.evaluations, float(energy), float(lower))]
        bound_name = "none"
    else:
        search = qbnb_search(Pc, Qc, bound=bound, rtol=rtol, atol=atol, reflection=reflection,
                             incumbent_rotation=local.rotation, max_evaluations=max_evaluations,
                             time_limit=time_limit, workers=workers)
        if search.energy <= local.energy:
            rotation, permutation, energy = search.rotation, search.permutation, search.energy
        else:
            rotation, permutation, energy = local.rotation, local.permutation, local.energy
        lower = max(search.lower_bound, invariant_lower_bound(Pc, Qc))
        lower = min(lower, energy)
        gap = max(energy - lower, 0.0)
        certified = search.certified or gap <= max(atol, rtol * energy)
        evaluations = local.evaluations + search.evaluations
        per_depth = list(search.evaluations_per_depth)
        history = [(local.evaluations + e, upper, lower) for e, upper, lower in search.history]
        bound_name = bound

    rotation = np.asarray(rotation, dtype=np.float64)
    translation = centroid_q - rotation @ centroid_p
    return PairAlignment(
        rotation=rotation,
        translation=translation,
        permutation=np.asarray(permutation, dtype=np.int64),
        energy=float(energy),
        lower_bound=float(lower),
        gap=float(gap),
        certified=bool(certified),
        reflection=bool(np.linalg.det(rotation) < 0),
        evaluations=int(evaluations),
        evaluations_per_depth=[int(x) for x in per_depth],
        seconds=time.perf_counter() - start,
        method=method,
        bound=bound_name,
        history=history,
    )
