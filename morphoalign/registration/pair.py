"""``align_pair``: the certified (or local) orthogonal alignment of two point clouds."""

from __future__ import annotations

import time

import numpy as np

from morphoalign.errors import ParameterError
from morphoalign.registration.bijective.bounds import BOUND_NAMES, singular_values
from morphoalign.registration.bijective.local import align_local, refine, seed_alignment
from morphoalign.registration.bijective.qbnb import RESOLUTION, qbnb_search
from morphoalign.registration.geometry import matched_energy, normalising_scale
from morphoalign.registration.partial.align import matches_for
from morphoalign.registration.partial.search import align_partial
from morphoalign.registration.procrustes import best_orthogonal_fit, procrustes_rotation
from morphoalign.registration.result import PairAlignment, SolverResult, certify
from morphoalign.registration.rpm_htb.linear import rpm_htb_linear
from morphoalign.registration.rpm_htb.rigid import MAX_DEPTH, align_rpm_htb
from morphoalign.registration.search import Budget, check_search_options

#: Pairwise methods of :func:`align_pair` (the first is the default).
METHODS = ("qbnb", "local", "rpm-htb")
#: How the correspondence of :func:`align_pair` is found (the first is the default).  ``"search"``: the
#: optimal permutation is searched with the rotation (outlines, semilandmarks, unordered points, meshes);
#: ``"given"``: point ``i`` of ``P`` is point ``i`` of ``Q`` (homologous landmarks in one order, as geomorph
#: and tpsDig keep them) and only the orthogonal map is fitted, in closed form.
CORRESPONDENCES = ("search", "given")
#: Transformation families of :func:`align_pair` (the first is the default).  ``"rigid"``: orthogonal
#: ``R`` and ``t``; ``"similarity"`` and ``"affine"``: 2-D, by RPM-HTB only.
TRANSFORMS = ("rigid", "similarity", "affine")

#: Unit roundoff of float64.
_U = 2.0**-53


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

    Each is reduced by a bound on its float64 rounding, ``8 (n + 4) u
    (||P||^2 + ||Q||^2)`` (``u = 2^-53``; sums of ``n`` terms each within
    ``4 u`` of exact), so the result never exceeds the true minimum.
    ``O(n log n)``.
    """
    a = np.sort(np.linalg.norm(P, axis=1))
    b = np.sort(np.linalg.norm(Q, axis=1))
    sum_sq = float(np.sum(P * P) + np.sum(Q * Q))
    margin = 8.0 * (len(P) + 4) * _U * sum_sq
    norms = float(np.sum((a - b) ** 2))
    sp = singular_values(P)
    sq = singular_values(Q)
    spectra = sum_sq - 2.0 * float(np.dot(sp, sq))
    return max(max(norms, spectra) - margin, 0.0)


def _check_cloud(name: str, X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (n, 2) or (n, 3), got {X.shape}")
    if len(X) < 1:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return X


def align_pair(P, Q, *, method: str = "qbnb", bound: str = "tight", rtol: float = 1e-4,
               atol: float | None = None, reflection: bool = True, max_evaluations: int | None = None,
               time_limit: float | None = None, max_boxes: int | None = None,
               initial_rotation=None, workers: int = 1, matches: int | None = None,
               overlap: float | None = None, transform: str = "rigid",
               max_depth: int | None = None, correspondence: str = "search") -> PairAlignment:
    """Globally optimal (certified) or local alignment of two clouds, all points or ``n_p`` of them matched.

    Minimises ``E(R, t, pi) = sum_i ||R p_i + t - q_pi(i)||^2`` over orthogonal
    ``R`` (``det = +1`` or, with ``reflection``, ``-1``), translations ``t``
    and permutations ``pi``.  For fixed ``R`` and ``pi`` the optimal ``t``
    matches the centroids, so the clouds are centred first and
    ``t = mean(Q) - R mean(P)``.

    With ``matches`` (or ``overlap``) below the number of points, only
    ``n_p`` pairs are matched, one to one, and the rest of both clouds is
    left unmatched (damaged or partially overlapping specimens):
    ``E(R, t, M) = sum_{(i, j) in M} ||R p_i + t - q_j||^2`` over partial
    matchings ``M`` of ``n_p`` pairs.  The centroids no longer fix ``t``,
    which is searched with ``R``
    (:func:`morphoalign.registration.partial.search.align_partial`).  With
    ``method="rpm-htb"`` the same problem is solved by Lian and Zuo's
    branch and bound, and in 2-D for ``transform="similarity"`` or
    ``"affine"`` maps ``x -> A x + t``
    (:func:`morphoalign.registration.rpm_htb.linear.rpm_htb_linear`).

    Which solver runs:

    ==============  =========  ==========================  ===========================
    ``method``      ``d``      ``transform``               problem
    ==============  =========  ==========================  ===========================
    qbnb, local     2, 3       rigid                       bijective (``n_p = n = m``)
    qbnb            3          rigid                       partial (``n_p < n`` or ``n != m``)
    rpm-htb         3          rigid                       partial (any ``n_p``)
    rpm-htb         2          similarity, affine          partial (any ``n_p``)
    ==============  =========  ==========================  ===========================

    ``overlap=1`` (or ``matches=n``) with ``qbnb`` on equal sizes is the
    bijective problem and runs the bijective search, so it returns what the
    call without them returns.

    Parameters
    ----------
    P, Q : array_like, shape (n, d), (m, d)
        Point clouds of dimension ``d`` = 2 or 3 (units of length;
        typically normalised to unit centroid size, so that ``E`` lies in
        ``[0, 4]``); ``n == m`` unless ``matches`` or ``overlap`` is given.
        Any scale is accepted: the solver works on a copy rescaled by a
        power of two.
    method : {"qbnb", "local", "rpm-htb"}
        ``"qbnb"``: quasi branch and bound over exponential coordinates (one
        angle in 2-D; with the translation for partial problems), seeded
        with a local result (the bijective search: the principal-axis
        starts refined on ``SEED_SUBSAMPLE``-point subsamples, see
        :func:`morphoalign.registration.bijective.local.seed_alignment`), certified
        to the tolerance.  ``"local"``:
        auto3dgm's principal-axis starts with alternating assignment /
        Procrustes (bijective only; no certificate; ``lower_bound`` is a
        cheap invariant bound).  ``"rpm-htb"``: Lian and Zuo's branch and
        bound on convex envelopes, stopped at ``max_depth`` (certified only
        when its gap closes).
    bound : {"tight", "paper", "lipschitz"}
        Cube bound for the bijective qBnB (see
        :mod:`morphoalign.registration.bijective.bounds`); partial searches have their
        own bound and refuse another value than the default.
    rtol, atol : float
        The result is certified when ``energy - lower_bound <= max(atol,
        rtol * energy)`` (``atol`` in the units of ``E``).  The default
        ``atol`` is the assignment kernel's resolution, ``1e-8 (||P - p̄||^2 +
        ||Q - q̄||^2)``: below it a gap cannot be closed, so pairs whose
        optimum is near zero (a specimen and its copy) are certified to that
        absolute tolerance.  A smaller ``atol`` is honoured; the search then
        runs until it meets it or stops at the resolution of the cubes, and
        ``certified`` is true only for the tolerance asked for
        (:attr:`PairAlignment.tolerance` states it).
    reflection : bool
        Allow ``det R = -1``.
    max_evaluations : int, optional
        qBnB budget in assignment solves; exceeded -> ``certified=False``.
    time_limit : float, optional
        Seconds for the whole call (local seed included); exceeded ->
        ``certified=False`` with the gap reached.
    max_boxes : int, optional
        Cap on the live cubes of the search (default: what fits in 512 MiB
        of warm-start state); exceeded -> ``certified=False``.
    initial_rotation : array_like, shape (d, d), optional
        A starting guess, orthogonal (e.g. the rotation of the same pair
        certified at fewer points, or a stored result): the local method
        then refines from it alone instead of from the principal-axis
        starts, and qBnB starts from that refinement.  With
        ``method="local"`` this is "the exact assignment at that rotation
        followed by alternating assignment / Procrustes".
    workers : int
        Threads for the evaluations of one depth of the bijective qBnB (1
        inside collection runs).
    matches : int, optional
        ``n_p``, the number of matched pairs, ``1 <= n_p <= min(n, m)``.
    overlap : float, optional
        Instead of ``matches``: the matched fraction ``F`` in ``(0, 1]``,
        ``n_p = round(F min(n, m))``.  At most one of the two; neither means
        every point (``n_p = n``, or ``min(n, m)`` for ``"rpm-htb"``).
    transform : {"rigid", "similarity", "affine"}
        The family of maps; ``"similarity"`` (rotation and scale) and
        ``"affine"`` are 2-D and ``method="rpm-htb"`` only.
    max_depth : int, optional
        ``"rpm-htb"`` only: boxes this many bisections below the root are not
        split (the paper's stopping rule; default 10).
    correspondence : {"search", "given"}
        ``"search"``: the permutation is part of the optimum (the problem
        above).  ``"given"``: ``p_i`` corresponds to ``q_i`` (homologous
        landmarks in one order), and only ``R`` (and ``t``) are fitted: the
        ordinary Procrustes problem ``min_R sum_i ||R p_i + t - q_i||^2``
        over ``O(d)`` (``SO(d)`` without ``reflection``), solved in closed
        form by the SVD of the cross-covariance
        (:func:`morphoalign.registration.procrustes.best_orthogonal_fit`),
        both determinants tried, so a mirrored specimen is detected from
        ``det R = -1`` rather than absorbed by a free permutation.  Exact,
        so ``lower_bound = energy`` and the result is certified;
        ``method`` and ``bound`` are not used (``method`` of the result is
        ``"procrustes"``).  Needs ``n == m`` and every point matched.

    Returns
    -------
    PairAlignment
        Every field filled; ``evaluations_per_depth`` and ``history`` list the
        rounds of the search (one entry for ``"local"``).  ``energy`` is
        recomputed from the returned ``(A, t, pi)``; ``translation`` and
        ``matrix`` (homogeneous, ``(d+1) x (d+1)``) map ``P`` into ``Q``'s
        frame; ``permutation[i]`` is ``-1`` for a point left unmatched.

    Raises
    ------
    ValueError
        Bad shapes, different sizes without ``matches`` or ``overlap``,
        non-finite coordinates or bad option values, each naming the
        parameter.
    ParameterError
        Options that do not go together (``matches`` with ``overlap``,
        ``"local"`` with a partial matching, ``"similarity"`` in 3-D, a
        partial ``"qbnb"`` in 2-D, ``bound``, ``initial_rotation`` or
        ``max_depth`` where the solver chosen has no use for them), a
        nonsensical tolerance or budget (negative, ``NaN``, a depth below
        0: :func:`~morphoalign.registration.search.check_search_options`),
        or, for a partial matching, a cloud whose points all coincide;
        naming the parameter.

    Notes
    -----
    Bijective qBnB: one assignment per cube evaluation, an integer auction,
    ``O(n^2)`` per scaling phase; a certified pair at ``n = 200`` takes a
    few thousand evaluations (see ``benchmarks/results/pairs.txt``).  The
    partial search evaluates boxes of rotation and translation, one
    ``n_p``-cardinality assignment each, and needs many more of them (see
    ``benchmarks/results/partial.txt``).
    """
    start = time.perf_counter()
    deadline = Budget.start(time_limit=time_limit, now=start).deadline
    P = _check_cloud("P", P)
    Q = _check_cloud("Q", Q)
    if P.shape[1] != Q.shape[1]:
        raise ValueError(f"P and Q must have the same dimension, got {P.shape[1]} and {Q.shape[1]}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if transform not in TRANSFORMS:
        raise ParameterError("transform", f"must be one of {', '.join(TRANSFORMS)}, not {transform!r}")
    check_search_options(rtol=rtol, atol=atol, max_evaluations=max_evaluations, time_limit=time_limit,
                         max_boxes=max_boxes, max_depth=max_depth)
    if correspondence not in CORRESPONDENCES:
        raise ParameterError("correspondence", f"must be one of {', '.join(CORRESPONDENCES)}, not {correspondence!r}")
    k = _matched_count(matches, overlap, len(P), len(Q))
    problem = problem_of(method, transform, correspondence, k, len(P), len(Q))
    check_compatible(problem, P, Q, matches=k, method=method, bound=bound, transform=transform, max_depth=max_depth,
                     initial_rotation=initial_rotation, workers=workers, reflection=reflection,
                     given="overlap" if overlap is not None else "matches")
    return SOLVERS[problem](P, Q, start, matches=k, method=method, bound=bound, rtol=rtol, atol=atol,
                            reflection=reflection, max_evaluations=max_evaluations, time_limit=time_limit,
                            deadline=deadline, max_boxes=max_boxes, initial_rotation=initial_rotation,
                            workers=workers, transform=transform, max_depth=max_depth)


#: The problems :func:`align_pair` tells apart, each solved by one entry of :data:`SOLVERS`.
PROBLEMS = ("bijective", "given", "partial", "rpm-htb rigid", "rpm-htb linear")


def problem_of(method: str, transform: str, correspondence: str, matches: int | None, n: int, m: int) -> str:
    """Which of :data:`PROBLEMS` a request is (the table of :func:`align_pair`)."""
    if correspondence == "given":
        return "given"
    if method == "rpm-htb" or transform != TRANSFORMS[0]:
        return "rpm-htb linear" if transform != TRANSFORMS[0] else "rpm-htb rigid"
    if matches is not None and (matches < n or n != m):
        return "partial"
    return "bijective"


def check_compatible(problem: str, P, Q, *, matches, method, bound, transform, max_depth, initial_rotation, workers,
                     reflection, given) -> None:
    """Refuse the options that do not go with ``problem`` (each error names its parameter), once."""
    d = P.shape[1]
    if problem in ("partial", "rpm-htb rigid", "rpm-htb linear"):
        if method == "local":
            raise ParameterError("method", "'local' solves the bijective problem only (every point matched); "
                                           "use 'qbnb' or 'rpm-htb' for a partial matching")
        if transform != "rigid" and method != "rpm-htb":
            raise ParameterError("transform", f"{transform!r} is solved by method 'rpm-htb' only, not {method!r}")
        if transform != "rigid" and d != 2:
            raise ParameterError("transform", f"{transform!r} needs 2-D clouds, not {d}-D; in 3-D use 'rigid'")
        if transform == "rigid" and d != 3:
            if method == "rpm-htb":
                raise ParameterError("transform", "method 'rpm-htb' with 'rigid' needs 3-D clouds; in 2-D use "
                                                  "'similarity' or 'affine'")
            raise ParameterError(given, "a partial matching by qbnb needs 3-D clouds; in 2-D use method 'rpm-htb' "
                                        "with transform 'similarity' or 'affine'")
        if bound != BOUND_NAMES[0]:
            raise ParameterError("bound", f"applies to the bijective qbnb search only; partial searches use their "
                                          f"own bound, not {bound!r}")
        if initial_rotation is not None:
            raise ParameterError("initial_rotation", "is used by the bijective searches only (every point matched)")
        if max_depth is not None and method != "rpm-htb":
            raise ParameterError("max_depth", f"applies to method 'rpm-htb' only, not {method!r}")
        return
    if problem == "given":
        _check_given(P, Q, matches=matches, method=method, transform=transform, max_depth=max_depth)
        return
    if len(P) != len(Q):
        raise ValueError(f"P and Q must have the same number of points, got {len(P)} and {len(Q)}; "
                         "give matches or overlap to match only some of them")
    if max_depth is not None:
        raise ParameterError("max_depth", f"applies to method 'rpm-htb' only, not {method!r}")
    if bound not in BOUND_NAMES:
        raise ValueError(f"unknown bound {bound!r}; choose one of {', '.join(BOUND_NAMES)}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if initial_rotation is not None:
        initial_rotation = np.asarray(initial_rotation, dtype=np.float64)
        if initial_rotation.shape != (P.shape[1],) * 2 or not np.all(np.isfinite(initial_rotation)) or \
                not np.allclose(initial_rotation.T @ initial_rotation, np.eye(P.shape[1]), atol=1e-6):
            raise ValueError(f"initial_rotation must be an orthogonal {P.shape[1]}x{P.shape[1]} matrix")
        if not reflection and np.linalg.det(initial_rotation) < 0:
            raise ValueError("initial_rotation is a reflection but reflection=False")


def _bijective(P, Q, start, *, method, bound, rtol, atol, reflection, max_evaluations, deadline, max_boxes,
               initial_rotation, workers, **_) -> PairAlignment:
    """The rigid-bijective problem: certified qBnB over rotations (or the local method), from a local seed."""
    if initial_rotation is not None:
        initial_rotation = np.asarray(initial_rotation, dtype=np.float64)
    d = P.shape[1]
    n = len(P)
    centroid_p = P.mean(axis=0)
    centroid_q = Q.mean(axis=0)
    Pc = P - centroid_p
    Qc = Q - centroid_q
    scale = normalising_scale(Pc, Qc)
    if scale == 0.0:
        # Every point at its centroid: every map is optimal, with energy 0.
        rotation, permutation = np.eye(d), np.arange(n, dtype=np.int64)
        found = certify(None, 0.0, lower=0.0, rtol=rtol, atol=atol or 0.0, stop_reason="certified", per_round=[0])
        return _result(P, Q, centroid_p, centroid_q, rotation, permutation, found, 1.0, reflection,
                       method, "none" if method == "local" else bound, [(0, 0.0, 0.0)], start)
    Pn, Qn = Pc / scale, Qc / scale
    energy_unit = scale * scale
    floor = RESOLUTION * float(np.sum(Pn * Pn) + np.sum(Qn * Qn))
    atol_n = floor if atol is None else atol / energy_unit

    if initial_rotation is None and method == "local":
        local = align_local(Pn, Qn, reflection=reflection, deadline=deadline)
    elif initial_rotation is None:
        # The search only needs a first incumbent: the cheaper seed.
        local = seed_alignment(Pn, Qn, reflection=reflection, deadline=deadline)
    else:
        local = refine(Pn, Qn, initial_rotation, deadline=deadline)
    invariant = invariant_lower_bound(Pn, Qn)
    if method == "local":
        rotation, permutation = local.rotation, local.permutation
        lower = invariant
        seed_evaluations, final_evaluations, per_round = 0, 0, [local.evaluations]
        history = None
        stop_reason = "local"
        bound_name = "none"
    else:
        search = qbnb_search(Pn, Qn, bound=bound, rtol=rtol, atol=atol_n, reflection=reflection,
                             incumbent_rotation=local.rotation, max_evaluations=max_evaluations,
                             deadline=deadline, max_boxes=max_boxes, workers=workers)
        if search.energy <= local.energy:
            rotation, permutation = search.rotation, search.permutation
        else:
            rotation, permutation = local.rotation, local.permutation
        lower = max(search.lower_bound, invariant)
        # The local seed and the search's incumbent come before the first round.
        seed_evaluations = local.evaluations + search.seed_evaluations
        final_evaluations = search.final_evaluations
        per_round = list(search.evaluations_per_round)
        history = [(local.evaluations + e, upper * energy_unit, low * energy_unit) for e, upper, low in search.history]
        stop_reason = search.stop_reason
        bound_name = bound
    energy_n = float(matched_energy(Pn, Qn, np.asarray(rotation)[None], np.asarray(permutation)[None])[0])
    # In the normalised units (energy_unit is a power of two: stating the result in the input's units is exact).
    found = certify(None, energy_n, lower=lower, rtol=rtol, atol=atol_n, stop_reason=stop_reason, per_round=per_round,
                    seed_evaluations=seed_evaluations, final_evaluations=final_evaluations)
    if history is None:
        history = [(found.evaluations, energy_n * energy_unit, found.lower_bound * energy_unit)]
    return _result(P, Q, centroid_p, centroid_q, rotation, permutation, found, energy_unit, reflection, method,
                   bound_name, history, start)


def _check_given(P, Q, *, method, transform, max_depth, matches=None) -> None:
    """What a given correspondence refuses: clouds of different sizes, a partial matching, RPM-HTB."""
    n = len(P)
    if len(Q) != n:
        raise ParameterError("correspondence", f"'given' pairs point i of P with point i of Q, so both need the same "
                                               f"number of points, not {n} and {len(Q)}")
    if matches is not None and matches < n:
        raise ParameterError("correspondence", "'given' matches every point in order; it does not go with a "
                                               "partial matching (matches or overlap below 1)")
    if method == "rpm-htb" or transform != TRANSFORMS[0] or max_depth is not None:
        raise ParameterError("correspondence", "'given' fits a rigid map (method qbnb or local, transform rigid); "
                                               "use 'search' for rpm-htb and its transforms")


def _align_given(P, Q, start, *, rtol, atol, reflection, **_) -> PairAlignment:
    """Ordinary Procrustes for the given correspondence ``p_i <-> q_i`` (see :func:`align_pair`).

    The optimal ``t`` matches the centroids, and for the centred clouds the
    best orthogonal ``R`` of each determinant is ``U diag(1, .., +-1) V^T``
    from the SVD of ``Qc^T Pc`` (von Neumann's trace inequality); the better
    of the two is returned, ties to the rotation.  ``O(n d^2)``.
    """
    n = len(P)
    d = P.shape[1]
    centroid_p, centroid_q = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - centroid_p, Q - centroid_q
    identity = np.arange(n, dtype=np.int64)
    scale = normalising_scale(Pc, Qc)
    if scale == 0.0:
        found = certify(None, 0.0, lower=0.0, rtol=rtol, atol=atol or 0.0, stop_reason="certified", per_round=[1])
        return _result(P, Q, centroid_p, centroid_q, np.eye(d), identity, found, 1.0, reflection, "procrustes", "none",
                       [(1, 0.0, 0.0)], start)
    Pn, Qn = Pc / scale, Qc / scale
    rotation = best_orthogonal_fit(Pn, Qn, reflection=reflection).rotation
    energy_n = float(matched_energy(Pn, Qn, rotation[None], identity[None])[0])
    energy_unit = scale * scale
    atol_n = RESOLUTION * float(np.sum(Pn * Pn) + np.sum(Qn * Qn)) if atol is None else atol / energy_unit
    energy = energy_n * energy_unit
    # Closed form: the energy reached is the minimum (to rounding), so the bound is the energy itself.
    found = certify(None, energy_n, lower=energy_n, rtol=rtol, atol=atol_n, stop_reason="certified", per_round=[1])
    return _result(P, Q, centroid_p, centroid_q, rotation, identity, found, energy_unit, reflection, "procrustes",
                   "none", [(1, energy, energy)], start)


def _result(P, Q, centroid_p, centroid_q, rotation, permutation, found: SolverResult, unit: float, reflection,
            method, bound_name, history, start) -> PairAlignment:
    """The :class:`PairAlignment` of a rigid map and a certificate ``found`` stated in units of ``unit`` (a power
    of two: exact)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    return PairAlignment(
        rotation=rotation,
        translation=centroid_q - rotation @ centroid_p,
        permutation=np.asarray(permutation, dtype=np.int64),
        energy=float(found.energy * unit),
        lower_bound=float(found.lower_bound * unit),
        gap=float(found.gap * unit),
        certified=bool(found.certified),
        is_reflection=bool(np.linalg.det(rotation) < 0),
        evaluations=int(found.evaluations),
        evaluations_per_depth=[int(x) for x in found.evaluations_per_round],
        seconds=time.perf_counter() - start,
        method=method,
        bound=bound_name,
        history=[(int(e), float(u), float(lo)) for e, u, lo in history],
        stop_reason=found.stop_reason,
        tolerance=float(found.tolerance * unit),
        reflection_allowed=bool(reflection),
        seed_evaluations=found.seed_evaluations,
        final_evaluations=found.final_evaluations,
    )


def _matched_count(matches, overlap, n: int, m: int) -> int | None:
    """``n_p`` from ``matches`` or ``overlap`` (None when neither is given), or a ParameterError naming it."""
    if matches is not None and overlap is not None:
        raise ParameterError("overlap", "give matches or overlap, not both")
    if overlap is not None:
        if isinstance(overlap, bool) or not isinstance(overlap, (int, float, np.integer, np.floating)) \
                or not 0.0 < float(overlap) <= 1.0:
            raise ParameterError("overlap", f"must be a fraction in (0, 1], not {overlap!r}")
        return matches_for(float(overlap), min(n, m))
    if matches is not None:
        if isinstance(matches, bool) or not isinstance(matches, (int, np.integer)) or not 1 <= matches <= min(n, m):
            raise ParameterError("matches", f"must be a whole number in [1, {min(n, m)}] (the smaller cloud's size), "
                                            f"not {matches!r}")
        return int(matches)
    return None


def _partial(P, Q, start, *, matches, rtol, atol, reflection, max_evaluations, time_limit, max_boxes,
             **_) -> PairAlignment:
    """A rigid partial matching by the certified qBnB (:func:`~morphoalign.registration.partial.search.align_partial`)."""
    return align_partial(P, Q, matches=matches if matches is not None else min(len(P), len(Q)), rtol=rtol, atol=atol,
                         reflection=reflection, max_evaluations=max_evaluations, time_limit=time_limit,
                         max_boxes=max_boxes)


def _rpm_htb_rigid(P, Q, start, *, matches, rtol, atol, reflection, max_evaluations, time_limit, max_depth,
                   **_) -> PairAlignment:
    """A rigid partial matching by RPM-HTB (:func:`~morphoalign.registration.rpm_htb.rigid.align_rpm_htb`)."""
    return align_rpm_htb(P, Q, matches=matches if matches is not None else min(len(P), len(Q)), rtol=rtol, atol=atol,
                         reflection=reflection, max_evaluations=max_evaluations, time_limit=time_limit,
                         max_depth=max_depth)


def _linear_result(P, Q, start, *, matches, transform, rtol, atol, max_depth, max_evaluations, time_limit,
                   **_) -> PairAlignment:
    """RPM-HTB case one (2-D similarity or affine) as a :class:`PairAlignment`; ``rotation`` is the polar factor
    of the linear part, with its sign of the determinant."""
    if atol is None:
        # The resolution floor of the bijective search, in the units of E (those of Q: the map carries the scale).
        Qc = Q - Q.mean(axis=0)
        atol = RESOLUTION * float(np.sum(Qc * Qc))
    found = rpm_htb_linear(P, Q, transform=transform, matches=matches, max_depth=MAX_DEPTH if max_depth is None else max_depth,
                           rtol=rtol, atol=atol, max_evaluations=max_evaluations,
                           time_limit=time_limit)
    linear = found.linear
    negative = found.is_reflection
    rotation = procrustes_rotation(np.eye(2), linear.T, -1 if negative else 1)
    return PairAlignment(
        rotation=rotation, translation=found.translation, permutation=found.permutation, energy=found.energy,
        lower_bound=found.lower_bound, gap=found.gap, certified=found.certified, is_reflection=negative,
        evaluations=found.evaluations, evaluations_per_depth=list(found.evaluations_per_round),
        seconds=time.perf_counter() - start, method="rpm-htb", bound="envelopes", history=list(found.history),
        stop_reason=found.stop_reason, tolerance=found.tolerance, reflection_allowed=transform == "affine",
        target_size=len(Q), linear=linear, transform=transform, seed_evaluations=found.seed_evaluations,
        final_evaluations=found.final_evaluations)


#: The solver of each of :data:`PROBLEMS`: ``solver(P, Q, start, **options)`` (the options of :func:`align_pair`,
#: ``matches`` for the matched count, ``deadline`` for ``time_limit`` from ``start``).
SOLVERS = {
    "bijective": _bijective,
    "given": _align_given,
    "partial": _partial,
    "rpm-htb rigid": _rpm_htb_rigid,
    "rpm-htb linear": _linear_result,
}
