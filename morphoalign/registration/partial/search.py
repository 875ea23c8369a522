r"""Certified rigid alignment of partially overlapping clouds by quasi branch and bound.


Problem
-------
For clouds ``X`` (``n_x x 3``) and ``Y`` (``n_y x 3``) and a number of matches
``k <= min(n_x, n_y)``, minimise

.. math:: E(R, t, M) = \sum_{(i, j) \in M} \| R x_i + t - y_j \|^2

over orthogonal ``R`` (``SO(3)``, or ``O(3)`` with reflections), translations
``t`` and partial matchings ``M`` (``k`` pairs, every point used at most
once).  With ``k = n_x = n_y`` it is the rigid-bijective problem of
:mod:`morphoalign.registration.bijective.qbnb`.  Both clouds are centred on their own
means here (``sum_i x_i = 0``, ``sum_j y_j = 0``); the caller's translation
is recovered from the centroids.

Quasi-optimisability (Dym & Kovalsky 2019, Definition 1).  For fixed
``(R, t)`` the best ``M`` is a ``k``-cardinality assignment on the costs
``C_ij = ||R x_i + t - y_j||^2`` (:mod:`morphoalign.assignment.partial`), and
for fixed ``M`` the energy is a smooth least-squares function of
``(r, t)`` (``R = exp([r])``): the search runs over ``x = (r, t)`` in a box
and ``F(r, t) = min_M E(R_r, t, M)`` is evaluated at box centres.


The modules of the family: :mod:`~morphoalign.registration.partial.fit` (a fixed matching's fit),
:mod:`~morphoalign.registration.partial.bounds` (the quasi-lower bound, proved there),
:mod:`~morphoalign.registration.partial.evaluate` (boxes), :mod:`~morphoalign.registration.partial.problem`
(the engine's problem), :mod:`~morphoalign.registration.partial.seed` (first incumbents) and this driver.

Algorithm
---------
When ``k < min(n_x, n_y)`` (:data:`NESTED`) :func:`partial_search` runs the nested search of
:mod:`~morphoalign.registration.partial.nested`: rotation cubes bounded by
the rotation-only bound ``4 sin^2(theta/2) B`` (no coupling to the
translation), each evaluated by a translation search at its centre that
starts from its parent's leaves; on real damaged molars it certifies pairs
the six-dimensional search below leaves at a lower bound of 0 (measured in
``benchmarks/results/partial_nested.txt``).  With a full match, or
``nested=False``, it runs
the shared engine (:mod:`morphoalign.registration.search`) over :class:`PartialProblem`:
6-dimensional boxes of ``(r, t)`` (the translation in units scaled so that
a unit of it weighs in ``Delta`` about as much as a radian), one copy per
component of ``O(3)``, breadth first, each round bisecting every live box
along its longest edge.  A box costs one ``k``-cardinality assignment at its
centre (:func:`evaluate_boxes`): children are first screened with the dual
bound of their parent's prices, solves stop once they certify a discard,
and a solved box offers its matching's own best motion as an incumbent.
The incumbent is seeded by alternating matching and fit from 24 (48) starts
(:func:`seed_partial`: principal-axis starts and translation votes over a
rotation grid) and polished from each round's best box.  The
search stops when ``upper - lower <= max(atol, rtol * upper)``.


Complexity and what it costs
----------------------------
Each box is ``O(n_x n_y)`` plus its assignment.  As for every qBnB, the
number of boxes per round stays bounded once the boxes are small enough for
the quadratic bound to bite (linear convergence, Dym & Kovalsky Theorem 2),
but before that the six-dimensional frontier grows by up to a factor two
per round: on damaged molars at ``n = 20-30`` the search evaluates a few
hundred thousand boxes, nearly all in that early phase (see
``benchmarks/results/partial.txt``).  A box that holds no minimiser is
never discarded unless ``F(centre) - Delta`` exceeds the incumbent, and the
partial energy is flat over wide ranges of motions (the matching picks the
best ``k`` pairs for each), so the early phase is long.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from morphoalign.registration.partial.align import solve_partial
from morphoalign.registration.partial.nested import nested_search, other_poses

#: Unit roundoff of float64.
from morphoalign.registration.partial.problem import PartialProblem
from morphoalign.registration.partial.seed import seed_partial
from morphoalign.registration.result import PairAlignment, SolverResult, certify, deprecated_alias


@dataclass(kw_only=True)
class PartialSearch(SolverResult):
    """Result of :func:`partial_search` and of RPM-HTB's search (units of their input).

    A :class:`~morphoalign.registration.result.SolverResult` (energy, lower
    bound, gap, tolerance, certificate, stop reason and evaluations, the
    seed's in ``seed_evaluations``) and the pose.

    Attributes
    ----------
    rotation, translation : ndarray
        Best motion found, ``x -> R x + t``.
    permutation : ndarray of int64, shape (n_x,)
        The column matched to each row, ``-1`` when unmatched.
    screened : int
        Boxes discarded by a parent's dual bound without a solve.
    history : list of (int, float, float)
        ``(evaluations, upper, lower)`` after each round.
    alternatives : list of (float, ndarray, ndarray, float)
        ``(energy, R, t, degrees)`` of the best other distinct poses met
        (:func:`~morphoalign.registration.partial.nested.other_poses`; the nested search only).
    """

    rotation: np.ndarray
    translation: np.ndarray
    permutation: np.ndarray
    screened: int = 0
    history: list[tuple[int, float, float]] = field(default_factory=list)
    alternatives: list = field(default_factory=list)

    row_to_col = deprecated_alias("row_to_col", "permutation")


#: Memory allowed for the live boxes' state (bytes); the default ``max_boxes`` follows from it.
FRONTIER_MEMORY = 1 << 30
#: Search rotation cubes, each with its translation search, rather than six-dimensional boxes: ``None`` decides by
#: the matches (nested below ``min(n_x, n_y)``, where it certified real damaged molars the six-dimensional search
#: did not; six-dimensional for a full match, 1.5x faster there: ``benchmarks/results/partial_nested.txt``).
NESTED: bool | None = None


def partial_search(X, Y, k: int, *, rtol: float = 1e-4, atol: float = 0.0, reflection: bool = True,
                   max_evaluations: int | None = None, deadline: float | None = None,
                   max_boxes: int | None = None, polish_iterations: int = 20,
                   nested: bool | None = None) -> PartialSearch:
    """Certified minimum of the partial energy by qBnB over ``(r, t)`` (module docstring).

    Seeded with :func:`seed_partial`; the search is
    :func:`morphoalign.registration.search.search` over
    :class:`PartialProblem`, breadth first, splitting the longest edge of
    each box (in coordinates where rotation and translation weigh alike in
    the bound), until ``upper - lower <= max(atol, rtol * upper)``.

    Parameters
    ----------
    X, Y : ndarray, shape (n_x, 3), (n_y, 3)
        Centred clouds.
    k : int
    rtol, atol : float
    reflection : bool
    max_evaluations : int, optional
    deadline : float, optional
        A ``time.perf_counter()`` value.
    max_boxes : int, optional
        Live boxes at most (default: what fits in :data:`FRONTIER_MEMORY`).
    polish_iterations : int
        Alternation steps from each round's best box (0: off).
    nested : bool, optional
        Search rotation cubes with an inner translation search each
        (:mod:`~morphoalign.registration.partial.nested`) rather than
        six-dimensional boxes; default :data:`NESTED`, or, where that is
        ``None``, nested when ``k < min(n_x, n_y)``.

    Returns
    -------
    PartialSearch
    """
    from morphoalign.registration.search import search

    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    seed = seed_partial(X, Y, k, reflection=reflection, deadline=deadline)
    if nested is None:
        nested = NESTED if NESTED is not None else k < min(len(X), len(Y))
    if nested:
        budget = None if max_evaluations is None else max(max_evaluations - seed.evaluations, 1)
        result, context = nested_search(X, Y, k, seed, rtol=rtol, atol=atol, reflection=reflection,
                                        max_evaluations=budget, deadline=deadline,
                                        polish_iterations=polish_iterations)
        found = _result(result, seed, rtol, atol, screened=context.inner_screened)
        better, found.alternatives, spent = other_poses(context, found.energy, found.rotation, found.translation,
                                                        deadline=deadline)
        found.evaluations += spent
        found.final_evaluations += spent
        if better is not None:
            # A refined candidate below the incumbent (a search stopped early): it is the answer.
            found.rotation, found.translation = better.rotation, better.translation
            found.permutation = better.row_to_col.copy()
        return found
    problem = PartialProblem(X, Y, k, reflection=reflection, polish_iterations=polish_iterations, deadline=deadline)
    if max_boxes is None:
        max_boxes = max(1024, FRONTIER_MEMORY // (8 * (len(X) + len(Y)) + 256))
    state = {"row_to_col": seed.row_to_col[None], "prices": np.zeros((1, len(Y))),
             "rotation": seed.rotation[None], "translation": seed.translation[None]}
    result = search(problem, rtol=rtol, atol=atol, max_evaluations=None if max_evaluations is None else
                    max(max_evaluations - seed.evaluations, 0), deadline=deadline, max_boxes=max_boxes,
                    selection="breadth", split="longest", chunk=256, incumbent=seed.energy, incumbent_state=state)
    return _result(result, seed, rtol, atol, screened=result.screened)


def _result(result, seed, rtol: float, atol: float, *, screened: int) -> PartialSearch:
    """The engine's result as a :class:`PartialSearch` (state ``rotation``, ``translation``, ``row_to_col``)."""
    best = result.best_state
    found = certify(result, float(result.upper[0]), rtol=rtol, atol=atol, trust_engine=True,
                    seed_evaluations=seed.evaluations)
    history = [(seed.evaluations + e, float(u[0]), float(lo[0])) for e, u, lo in result.history]
    return PartialSearch(**found.solver_fields(), rotation=best["rotation"][0].copy(),
                         translation=best["translation"][0].copy(), permutation=best["row_to_col"][0].copy(),
                         screened=screened, history=history)


#: Methods of :func:`align_partial`.


def align_partial(P, Q, *, matches: int | None = None, overlap: float | None = None, rtol: float = 1e-4,
                  atol: float | None = None, reflection: bool = True, max_evaluations: int | None = None,
                  time_limit: float | None = None, max_boxes: int | None = None) -> PairAlignment:
    """Certified rigid alignment of two clouds with ``matches`` one-to-one correspondences (partial overlap).

    Minimises ``E(R, t, M) = sum_{(i,j) in M} ||R p_i + t - q_j||^2`` over
    orthogonal ``R``, translations ``t`` and partial matchings ``M`` of
    ``matches`` pairs (module docstring) by quasi branch and bound over
    ``(r, t)`` (:func:`partial_search`), to ``max(atol, rtol * energy)``;
    what is common to the rigid partial solvers (checks, normalisation, the
    result) is :func:`~morphoalign.registration.partial.align.solve_partial`.

    Parameters
    ----------
    P, Q : array_like, shape (n, 3), (m, 3)
        The clouds (any sizes; units of length).
    matches : int, optional
        ``k``, with ``1 <= k <= min(n, m)``.
    overlap : float, optional
        Instead of ``matches``: ``k = round(overlap * min(n, m))``, ``0 < overlap <= 1``.
        Exactly one of the two must be given.
    rtol, atol : float
        ``atol`` in the units of ``E``; default ``1e-8 (||P - pbar||^2 + ||Q - qbar||^2)``.
    reflection : bool
        Allow ``det R = -1``.
    max_evaluations : int, optional
        Budget in assignment solves.
    time_limit : float, optional
        Seconds for the whole call.
    max_boxes : int, optional
        Cap on live boxes.

    Returns
    -------
    PairAlignment
        ``permutation[i]`` is the partner of ``p_i`` in ``Q`` or ``-1``;
        ``target_size`` is ``m``; ``energy`` is recomputed from the returned
        ``(R, t, M)``; ``translation`` and ``matrix`` map ``P`` onto ``Q``.

    Raises
    ------
    ValueError
        Bad shapes, non-finite coordinates or bad options, naming the parameter.
    ParameterError
        A cloud whose points all coincide
        (:func:`~morphoalign.registration.partial.align.check_spread`), or a
        nonsensical budget or tolerance.
    """
    def solver(Pn, Qn, k, atol_n, deadline):
        return partial_search(Pn, Qn, k, rtol=rtol, atol=atol_n, reflection=reflection,
                              max_evaluations=max_evaluations, deadline=deadline, max_boxes=max_boxes)

    return solve_partial(P, Q, solver, matches=matches, overlap=overlap, rtol=rtol, atol=atol, reflection=reflection,
                         time_limit=time_limit, method="qbnb", bound="partial", max_evaluations=max_evaluations,
                         max_boxes=max_boxes)
