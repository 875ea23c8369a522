r"""RPM-HTB, case one: partial point matching under 2D similarity and affine maps (Lian & Zuo, Section 4).

Problem.  Model points ``x_i`` (``n_x``), scene points ``y_j`` (``n_y``) in the
plane, a map linear in its parameters, ``T(x) = J(x) theta``, and a number
``n_p`` of matches.  Minimise

.. math:: E(P, \theta) = \sum_{ij} p_{ij} \| y_j - J(x_i) \theta \|^2

over partial matchings ``P`` (0/1, at most one match per row and per column,
exactly ``n_p`` ones; the relaxation to ``P >= 0`` has the same extreme
points) and ``theta`` in a box ``[lo_0, hi_0]``.  The families
(:data:`TRANSFORMS`):

* ``"similarity"``, ``theta = (a, b, t_1, t_2)``, ``T(x) = [[a, -b], [b, a]] x + t``
  (scale ``sqrt(a^2 + b^2)``, angle ``atan2(b, a)``);
* ``"affine"``, ``theta = (a_11, a_12, a_21, a_22, t_1, t_2)``, ``T(x) = A x + t``.

Reformulation (the paper's Eqs. 5-7).  Expanding the square,

.. math:: E = \theta^T M(r) \theta - 2 \theta^T a(P) + \rho^T p, \qquad
          M(r) = \sum_i r_i J_i^T J_i, \quad a(P) = \sum_{ij} p_{ij} J_i^T y_j,
          \quad \rho_{ij} = \|y_j\|^2,

with row sums ``r_i = sum_j p_ij``.  ``J_i^T J_i = C_0 + sum_k phi_k(x_i) G_k``
(a constant pattern plus feature-weighted patterns: the distinct non-constant
entries, the rows ``B_2`` of the paper's ``B``), so ``M(r) = n_p C_0 + sum_k
s_k G_k`` with ``s_k = sum_i r_i phi_k(x_i)`` (``B_2 p``).  With ``d_k`` the
value of ``s_k`` at the fuzziest correspondence ``p_0 = n_p / (n_x n_y)``,
``D = sum_k d_k G_k`` and ``w_k = s_k - d_k`` (whose range contains 0),

.. math:: E = \theta^T H \theta + \sum_k w_k \, \theta^T G_k \theta
          + \sum_a \theta_a v_a + \rho^T p, \qquad H = n_p C_0 + D, \quad v = -2 a(P).

``H = M(r_0)`` is positive semi-definite (Proposition 2).  The ranges of
``w_k`` (sums of the ``n_p`` smallest / largest ``phi_k``) and of ``v_a``
(two ``n_p``-cardinality assignments each) over all matchings are computed once.

Lower bound on a box (Section 4.3).  Each trilinear monomial ``c theta_a
theta_b w_k`` is replaced by the average of the facets of its convex envelope
over ``[theta_a] x [theta_b] x [w_k]`` and each bilinear ``theta_a v_a`` by
the average of its two McCormick facets
(:func:`morphoalign.registration.rpm_htb.envelopes.monomial_minorants`, certified at
the vertices); both are affine, so the bound function is

.. math:: E_l = \theta^T H \theta + m_0^T \theta + m_1^T p + m_2 \le E

on the box, and its minimum separates into an ``n_p``-cardinality linear
assignment over ``p`` (cost ``m_1``) plus a box-constrained convex QP over
``theta`` (:class:`BoxQuadratic`, certified by its linearisation).  Only ``theta``
is branched: as the box shrinks the facets converge to the monomials.

Upper bound (Section 4.4).  The assignment's matching ``P``, with ``theta``
eliminated by least squares (``H_P theta = a(P)``, inside the root box), gives
a feasible ``(P, theta)`` and its energy.

Search (Algorithm 1, Section 4.5).  The shared engine
(:mod:`morphoalign.registration.search`) splits the box of lowest lower
bound by bisecting its longest edge and stops at a maximum depth (the
paper's rule, 10; :class:`RpmHtbSearch` supplies the evaluation).  The
averaged McCormick facets leave a slack of about ``h_a width(v_a) / 2``
per parameter whatever ``P`` is, with ``v``'s range over *all* matchings,
so at the paper's depth the bound rarely prunes and the gap stays open:
the result is the best upper bound found, which a final local descent
from the best few boxes refines (``refine``; ``0`` for the paper's upper
bound alone).

Both point sets are centred and scaled to unit RMS radius first (the paper
rescales to unit size) and results are mapped back.  The root box is the
paper's ``[-3, 3]`` per parameter, widened to hold the box of
:func:`optimum_box`, which provably contains an optimum; a fixed box does
*not* fit every pair (a partial match between subsets of very different
spread has its scale far above 3).  Where no such box can be proven (affine
maps, or ``n_p`` coincident model points) or the caller's ``bounds`` do not
contain it, the search is over that box only, and the result says so
(``box_proven`` False): its lower bound then holds for the maps of the box
alone, and ``certified`` only where the energy is within the tolerance of 0
(``E >= 0`` for every map).

The ``n_p``-cardinality assignments go through :func:`best_partial_matching`,
which picks the fastest exact kernel of the package for each shape of problem.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from morphoalign.registration.result import SolverResult, certify, deprecated_alias, homogeneous_matrix

# --------------------------------------------------------------------------------------------------
# Transformation families
# --------------------------------------------------------------------------------------------------
from morphoalign.registration.rpm_htb.families import TRANSFORMS, LinearFamily
from morphoalign.registration.rpm_htb.linear_problem import RpmHtbProblem, rpm_htb_problem
from morphoalign.registration.search import Boxes, Evaluation, check_search_options, search

#: Default number of best distinct upper bounds refined after the search (``refine``).
REFINED_STARTS = 20


#: Most alternations of one local refinement (``refine``); they stop earlier once ``E`` stops falling.
REFINE_STEPS = 50


#: Half-width of the default root box in every parameter (normalised coordinates), as in the paper.
ROOT_HALF_WIDTH = 3.0


@dataclass(kw_only=True)
class RpmHtbAlignment(SolverResult):
    """Result of :func:`rpm_htb_linear`: a map of the model into the scene's frame and ``n_p`` matches.

    A :class:`~morphoalign.registration.result.SolverResult` (squared scene
    units) and the map.

    Attributes
    ----------
    matrix : ndarray, shape (3, 3)
        Homogeneous matrix ``[[A, t], [0, 1]]`` of ``x -> A x + t`` taking the
        model ``X`` into the scene ``Y``'s frame (input units).
    permutation : ndarray of int64, shape (n_x,)
        Index of the scene point matched to each model point, ``-1`` when
        unmatched (exactly ``matches`` entries are ``>= 0``).
    energy : float
        ``sum ||y_j - A x_i - t||^2`` over the matched pairs (squared scene units).
    lower_bound : float
        Lower bound on the minimum of that energy over all ``n_p``-matchings
        and all maps: the bound over the root box when it holds a proven
        optimum (``box_proven``), else 0 (``E >= 0``).
    box_lower_bound : float
        The bound over the maps of the root box only (clamped to ``[0, energy]``).
    gap : float
        ``energy - lower_bound`` (non-negative).
    certified : bool
        True when the gap met ``max(atol, rtol * energy)``.
    transform : str
        ``"similarity"`` or ``"affine"``.
    matches : int
        ``n_p``.
    parameters : ndarray, shape (m,)
        ``theta`` in the normalised coordinates the search ran in.
    iterations : int
        Rounds of the search (boxes split one at a time: ``selection="best"``).
    evaluations : int
        Assignments solved: ``2 m`` for the ranges of ``v`` (``seed_evaluations``),
        one per bounded box (``evaluations_per_round``), those of the final
        refinement and the final matching (``final_evaluations``).
    seconds : float
    stop_reason : str
        One of :data:`morphoalign.registration.result.STOP_REASONS` (``"max depth"`` when the depth
        limit ended the search, ``"certified"`` when the gap closed).
    history : list of (int, float, float)
        ``(evaluations so far, upper, lower)`` after each round (squared scene
        units; the box's bound).
    box_proven : bool
        The searched box holds a proven global optimum (:func:`optimum_box`).
        When False, ``lower_bound`` is 0 and the result is ``certified`` only
        by ``E >= 0`` (an energy within the tolerance of 0).
    """

    matrix: np.ndarray
    permutation: np.ndarray
    transform: str
    matches: int
    parameters: np.ndarray
    iterations: int
    history: list[tuple[int, float, float]] = field(default_factory=list)
    box_proven: bool = True
    box_lower_bound: float = 0.0

    correspondence = deprecated_alias("correspondence", "permutation")

    @property
    def linear(self) -> np.ndarray:
        """``A`` (2 x 2)."""
        return self.matrix[:2, :2].copy()

    @property
    def translation(self) -> np.ndarray:
        """``t`` (2,)."""
        return self.matrix[:2, 2].copy()

    @property
    def is_reflection(self) -> bool:
        """True when the map reverses orientation (``det A < 0``)."""
        return bool(np.linalg.det(self.matrix[:2, :2]) < 0)

    def apply(self, points) -> np.ndarray:
        """``A x + t`` for each row of ``points`` (``(n, 2)``)."""
        return np.asarray(points, dtype=np.float64) @ self.matrix[:2, :2].T + self.matrix[:2, 2]

    def transform_points(self, X: np.ndarray) -> np.ndarray:
        """Deprecated alias of :meth:`apply` (kept for one release)."""
        warnings.warn("RpmHtbAlignment.transform_points is deprecated; use apply", DeprecationWarning, stacklevel=2)
        return self.apply(X)


@dataclass
class Normalisation:
    """Centre and RMS radius of a point set: ``normalised = (X - centre) / scale``."""

    centre: np.ndarray
    scale: float


def normalisation(X: np.ndarray) -> Normalisation:
    """Centroid and RMS distance to it (1 for a single point or coincident points)."""
    centre = X.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((X - centre) ** 2, axis=1))))
    return Normalisation(centre=centre, scale=scale if scale > 0 else 1.0)


class RpmHtbSearch:
    """:class:`RpmHtbProblem` as a problem of the shared engine (:mod:`morphoalign.registration.search`).

    One group; boxes of ``theta``; the evaluation of a box is
    :meth:`RpmHtbProblem.bound_boxes`; the state of a box is the
    least-squares ``theta`` of its matching (:meth:`RpmHtbProblem.settle`
    turns it back into a matching at least as good).
    """

    groups = 1

    def __init__(self, problem: RpmHtbProblem, keep: int = 0):
        self.problem = problem
        self.dimension = problem.family.size
        self.keep = keep
        self.values = np.zeros(0)
        self.thetas = np.zeros((0, problem.family.size))

    def roots(self) -> Boxes:
        p = self.problem
        return Boxes.roots(0.5 * (p.root_lo + p.root_hi), 0.5 * (p.root_hi - p.root_lo))

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance) -> Evaluation:
        bounds = self.problem.bound_boxes(boxes.centres - boxes.half_widths, boxes.centres + boxes.half_widths)
        if self.keep:
            # the best few distinct upper bounds seen, as starts for the final refinement
            values = np.concatenate([self.values, bounds.upper])
            thetas = np.concatenate([self.thetas, bounds.theta])
            _, first = np.unique(np.round(thetas, 9), axis=0, return_index=True)
            order = first[np.lexsort((first, values[first]))][: self.keep]
            self.values, self.thetas = values[order], thetas[order]
        # theta alone reconstructs the value (the matching is re-derived from it at the end)
        return Evaluation(lower=bounds.lower, value=bounds.upper, evaluations=len(boxes), state={"theta": bounds.theta})


def _points(name: str, X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n, 2), got {X.shape}")
    if len(X) == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return X


def rpm_htb_linear(X, Y, *, transform: str = "similarity", matches: int | None = None, max_depth: int = 10,
                   bounds=None, refine: int = REFINED_STARTS, rtol: float = 1e-4, atol: float = 0.0,
                   max_evaluations: int | None = None, time_limit: float | None = None) -> RpmHtbAlignment:
    """Align a 2D model onto a partially overlapping scene with ``n_p`` matches (RPM-HTB, Lian & Zuo).

    Minimises ``E(P, theta) = sum_ij p_ij ||y_j - T_theta(x_i)||^2`` over
    ``n_p``-matchings ``P`` and similarity or affine maps ``T_theta`` by
    branch and bound over ``theta`` alone (best first, bisecting the longest
    edge; the shared engine), with the convex-envelope lower bound and the
    eliminated-``theta`` upper bound of the module docstring.  As in the
    paper the search stops at a maximum depth: the result is then the best
    matching found (locally refined, see ``refine``), with the remaining
    gap; it is certified only when the gap closes to the tolerance, which
    the paper's bound does not reach at depth 10 on real data.

    Parameters
    ----------
    X : array_like, shape (n_x, 2)
        Model points.
    Y : array_like, shape (n_y, 2)
        Scene points.
    transform : {"similarity", "affine"}
    matches : int, optional
        ``n_p``, the number of matched pairs, ``1 <= n_p <= min(n_x, n_y)``
        (default ``min(n_x, n_y)``).
    max_depth : int
        Boxes this many bisections below the root are not split (the paper's
        stopping rule; 10 in its experiments).
    refine : int
        After the search, the ``refine`` best distinct upper bounds found
        (their least-squares ``theta``) start a local descent alternating the
        best ``n_p``-matching and least squares (each step never increases
        ``E``), and the best result is returned.  ``0`` returns the paper's
        upper bound alone.  The bound cannot prune at the paper's depth, so the
        search's upper bounds are those of boxes some 0.4-0.75 wide in the
        normalised parameters: the refinement is what reaches the bottom of
        the basin (see ``benchmarks/results/rpm2d.txt``).
    bounds : float or array_like, shape (m,) or (2, m), optional
        Root box of ``theta`` in normalised coordinates (both sets centred,
        unit RMS radius): a half-width for every parameter, one per
        parameter, or ``(lower, upper)`` rows.  Parameters in the order of
        ``TRANSFORMS[transform].parameters``.  Default: ``[-3, 3]`` per
        parameter (:data:`ROOT_HALF_WIDTH`, the paper's) widened to hold
        :func:`optimum_box`.  A box that does not hold that proven box (or
        any box where none is proven) gives ``box_proven`` False.
    rtol, atol : float
        Certified when ``energy - lower_bound <= max(atol, rtol * energy)``
        (``atol`` in squared scene units).
    max_evaluations : int, optional
        Budget of bounded boxes.
    time_limit : float, optional
        Seconds.

    Returns
    -------
    RpmHtbAlignment

    Raises
    ------
    ValueError
        Bad shapes, non-finite coordinates, an unknown ``transform``,
        ``matches`` out of range, or bad ``bounds``, ``max_depth``, budgets or tolerances.

    Notes
    -----
    Each box costs one ``n_p``-cardinality assignment on the ``n_x x n_y``
    costs plus an ``m``-dimensional box QP.  At most ``2^(max_depth+1) - 1``
    boxes are evaluated, and as many are whenever the bound prunes nothing
    (the usual case at depth 10: the bound's slack is about
    ``h_a width(v_a) / 2`` per parameter, with ``v``'s range taken over all
    matchings).  The refinement adds up to ``refine * 50`` assignments.
    """
    start = time.perf_counter()
    X = _points("X", X)
    Y = _points("Y", Y)
    family, matches = _check_options(X, Y, transform, matches, max_depth, refine, rtol, atol, max_evaluations,
                                     time_limit)
    nx, ny = normalisation(X), normalisation(Y)
    Xn, Yn = (X - nx.centre) / nx.scale, (Y - ny.centre) / ny.scale
    proven = optimum_box(Xn, Yn, family, matches)
    root_lo, root_hi = _root_box(ROOT_HALF_WIDTH if bounds is None else bounds, family)
    if bounds is None and proven is not None:
        root_lo, root_hi = np.minimum(root_lo, proven[0]), np.maximum(root_hi, proven[1])
    box_proven = proven is not None and bool(np.all(root_lo <= proven[0]) and np.all(proven[1] <= root_hi))
    problem = rpm_htb_problem(Xn, Yn, family, matches, root_lo, root_hi)
    energy_scale = ny.scale ** 2
    searched = RpmHtbSearch(problem, keep=int(refine))
    result = search(searched, rtol=rtol, atol=atol / energy_scale, max_depth=int(max_depth),
                    max_evaluations=max_evaluations, time_limit=time_limit, selection="best", split="longest",
                    batch=1)
    # (a time limit can end the search before its first evaluation: start from the identity then)
    theta = result.best_state["theta"][0] if result.best_state else np.clip(family.identity, root_lo, root_hi)
    refined = 0
    if refine:
        best = np.inf
        for start_theta in searched.thetas:
            energy, candidate, solved = problem.refine(start_theta, REFINE_STEPS)
            refined += solved
            if energy < best:
                best, theta = energy, candidate
    rows, cols, theta = problem.settle(theta)

    # back to input units: y = s_y T((x - c_x) / s_x) + c_y
    A, t = family.linear_part(theta)
    linear = (ny.scale / nx.scale) * A
    translation = ny.centre + ny.scale * t - linear @ nx.centre
    correspondence = np.full(len(X), -1, dtype=np.int64)
    correspondence[rows] = cols
    diff = Y[cols] - (X[rows] @ linear.T + translation)
    energy = float(np.sum(diff * diff))
    # E >= 0 for every map: a bound below zero says nothing more; a bound for the box alone is none for the
    # problem unless the box holds an optimum (E >= 0 for every map certifies a fit within the tolerance of 0
    # whatever the box)
    box_lower = min(max(float(result.lower[0]) * energy_scale, 0.0), energy)
    seed_evaluations = 2 * family.size
    found = certify(result, energy, lower=box_lower if box_proven else 0.0, rtol=rtol, atol=atol,
                    trust_engine=box_proven, seed_evaluations=seed_evaluations, final_evaluations=refined + 1,
                    seconds=time.perf_counter() - start)
    history = [(seed_evaluations + int(e), float(u[0]) * energy_scale, float(low[0]) * energy_scale)
               for e, u, low in result.history]
    return RpmHtbAlignment(**found.solver_fields(), matrix=homogeneous_matrix(linear, translation),
                           permutation=correspondence, transform=family.name, matches=matches, parameters=theta,
                           iterations=int(result.rounds), history=history, box_proven=box_proven,
                           box_lower_bound=box_lower)


def _check_options(X, Y, transform, matches, max_depth, refine, rtol, atol, max_evaluations,
                   time_limit) -> tuple[LinearFamily, int]:
    """The family and ``n_p`` of a call of :func:`rpm_htb_linear`, or a ``ValueError`` naming the parameter."""
    if transform not in TRANSFORMS:
        raise ValueError(f"unknown transform {transform!r}; choose one of {', '.join(TRANSFORMS)}")
    limit = min(len(X), len(Y))
    matches = limit if matches is None else matches
    if isinstance(matches, bool) or not isinstance(matches, (int, np.integer)) or not 1 <= matches <= limit:
        raise ValueError(f"matches must be a whole number in [1, {limit}] (min of the set sizes), got {matches!r}")
    for name, value in (("max_depth", max_depth), ("refine", refine)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ValueError(f"{name} must be a non-negative whole number, got {value!r}")
    check_search_options(rtol=rtol, atol=atol, max_evaluations=max_evaluations, time_limit=time_limit)
    return TRANSFORMS[transform], int(matches)


def optimum_box(X, Y, family: LinearFamily, matches: int) -> tuple[np.ndarray, np.ndarray] | None:
    r"""A box of ``theta`` that provably holds a global optimum, or None where none is proven.

    For the similarity family, ``X``, ``Y`` any point sets (here the
    normalised ones) and ``k = matches``.  Let ``(P^*, \theta^*)`` be
    optimal, ``S`` its matched rows, ``\bar x``, ``\bar y`` the means of
    the matched points and ``\tilde x_i = x_i - \bar x``, ``\tilde y =
    y - \bar y`` (matched pairs).  With ``A = s Q`` (``s = \sqrt{a^2 +
    b^2}``, ``Q`` a rotation):

    1. ``E^* \le U``, the sum of the ``k`` smallest ``\|y_j\|^2`` (the
       map ``\theta = 0`` with those ``k`` scene points);
    2. the optimal translation for the matching is ``t^* = \bar y - A^*
       \bar x`` (normal equations in ``t``), so ``E^* = \sum \|A^*
       \tilde x_i - \tilde y_i\|^2`` and, by the triangle inequality in
       the Frobenius norm, ``s^* \|\tilde X\|_F \le \sqrt{E^*} +
       \|\tilde Y\|_F \le \sqrt U + \sqrt L`` with ``L`` the sum of
       the ``k`` largest ``\|y_j\|^2`` (centring does not increase a sum
       of squares);
    3. ``\|\tilde X\|_F^2 = \frac{1}{2k} \sum_{i, l \in S} \|x_i -
       x_l\|^2 \ge \frac{1}{2k} \sum_{i \in S} g_i \ge \sigma^2 :=
       \frac{1}{2k} (\text{sum of the } k \text{ smallest } g_i)``, where
       ``g_i`` is the sum of the ``k - 1`` smallest ``\|x_i - x_l\|^2``,
       ``l \ne i`` (a row of ``S`` meets ``k - 1`` others);
    4. hence ``|a^*|, |b^*| \le s^* \le s_{max} = (\sqrt U + \sqrt
       L) / \sigma`` and ``|t^*_c| \le \max_j |y_{jc}| + s_{max} \max_i
       \|x_i\|`` (``\|\bar x\| \le \max_i \|x_i\|``).

    With ``k = 1`` the map ``A = 0``, ``t = y_j`` is optimal (energy 0),
    inside ``a = b = 0``, ``|t_c| \le \max_j |y_{jc}|``.  A relative margin
    of ``10^{-9}`` covers the rounding of these sums.  ``sigma = 0`` (``k``
    coincident model points) proves nothing: None.  For the affine family
    ``||A \tilde X||_F`` is not bounded below by ``||A||`` (a collinear
    subset leaves a direction of ``A`` free), so no box is proven: None.
    ``O(n_x k \log n_x + n_y \log n_y)`` (a k-d tree).

    Returns
    -------
    (lower, upper) : ndarrays, shape (m,), or None
    """
    if family.name != "similarity":
        return None
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    k = int(matches)
    y_reach = np.max(np.abs(Y), axis=0)
    if k == 1:
        s_max = 0.0
    else:
        squares = np.sort(np.sum(Y * Y, axis=1))
        U, L = float(np.sum(squares[:k])), float(np.sum(squares[-k:]))
        from scipy.spatial import cKDTree

        # The k nearest points of each x_i, itself first (distance 0) or, among duplicates, k at
        # distance 0: either way the k - 1 largest of the k are its k - 1 nearest others.
        near, _ = cKDTree(X).query(X, k=k)
        g = np.sum(np.sort(near * near, axis=1)[:, 1:], axis=1)
        sigma = float(np.sqrt(np.sum(np.sort(g)[:k]) / (2 * k)))
        if not sigma > 0:
            return None
        s_max = (np.sqrt(U) + np.sqrt(L)) / sigma
    t_max = y_reach + s_max * float(np.max(np.linalg.norm(X, axis=1)))
    half = np.r_[s_max, s_max, t_max] * (1.0 + 1e-9)
    return -half, half


def _root_box(bounds, family: LinearFamily) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(bounds, dtype=np.float64)
    m = family.size
    if b.ndim == 0 or b.shape == (m,):
        half = np.broadcast_to(b, (m,))
        lo, hi = -half, half.copy()
    elif b.shape == (2, m):
        lo, hi = b[0].copy(), b[1].copy()
    else:
        raise ValueError(f"bounds must be a number, {m} half-widths or a (2, {m}) array of lower and upper "
                         f"bounds for {', '.join(family.parameters)}; got shape {b.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise ValueError("bounds must be finite with every upper bound above its lower bound")
    return np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)
