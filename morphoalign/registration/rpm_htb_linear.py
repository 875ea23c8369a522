"""RPM-HTB, case one: partial point matching under 2D similarity and affine maps (Lian & Zuo, Section 4).

Problem.  Model points ``x_i`` (``n_x``), scene points ``y_j`` (``n_y``) in the
plane, a map linear in its parameters, ``T(x) = J(x) theta``, and a number
``n_p`` of matches.  Minimise

.. math:: E(P, \\theta) = \\sum_{ij} p_{ij} \\| y_j - J(x_i) \\theta \\|^2

over partial matchings ``P`` (0/1, at most one match per row and per column,
exactly ``n_p`` ones; the relaxation to ``P >= 0`` has the same extreme
points) and ``theta`` in a box ``[lo_0, hi_0]``.  The families
(:data:`TRANSFORMS`):

* ``"similarity"``, ``theta = (a, b, t_1, t_2)``, ``T(x) = [[a, -b], [b, a]] x + t``
  (scale ``sqrt(a^2 + b^2)``, angle ``atan2(b, a)``);
* ``"affine"``, ``theta = (a_11, a_12, a_21, a_22, t_1, t_2)``, ``T(x) = A x + t``.

Reformulation (the paper's Eqs. 5-7).  Expanding the square,

.. math:: E = \\theta^T M(r) \\theta - 2 \\theta^T a(P) + \\rho^T p, \\qquad
          M(r) = \\sum_i r_i J_i^T J_i, \\quad a(P) = \\sum_{ij} p_{ij} J_i^T y_j,
          \\quad \\rho_{ij} = \\|y_j\\|^2,

with row sums ``r_i = sum_j p_ij``.  ``J_i^T J_i = C_0 + sum_k phi_k(x_i) G_k``
(a constant pattern plus feature-weighted patterns: the distinct non-constant
entries, the rows ``B_2`` of the paper's ``B``), so ``M(r) = n_p C_0 + sum_k
s_k G_k`` with ``s_k = sum_i r_i phi_k(x_i)`` (``B_2 p``).  With ``d_k`` the
value of ``s_k`` at the fuzziest correspondence ``p_0 = n_p / (n_x n_y)``,
``D = sum_k d_k G_k`` and ``w_k = s_k - d_k`` (whose range contains 0),

.. math:: E = \\theta^T H \\theta + \\sum_k w_k \\, \\theta^T G_k \\theta
          + \\sum_a \\theta_a v_a + \\rho^T p, \\qquad H = n_p C_0 + D, \\quad v = -2 a(P).

``H = M(r_0)`` is positive semi-definite (Proposition 2).  The ranges of
``w_k`` (sums of the ``n_p`` smallest / largest ``phi_k``) and of ``v_a``
(two ``n_p``-cardinality assignments each) over all matchings are computed once.

Lower bound on a box (Section 4.3).  Each trilinear monomial ``c theta_a
theta_b w_k`` is replaced by the average of the facets of its convex envelope
over ``[theta_a] x [theta_b] x [w_k]`` and each bilinear ``theta_a v_a`` by
the average of its two McCormick facets
(:func:`morphoalign.registration.envelopes.monomial_minorants`, certified at
the vertices); both are affine, so the bound function is

.. math:: E_l = \\theta^T H \\theta + m_0^T \\theta + m_1^T p + m_2 \\le E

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
from dataclasses import dataclass, field
from itertools import product

import numpy as np
from scipy.optimize import linear_sum_assignment

from morphoalign.assignment import RELATIVE_RESOLUTION, linear_assignment
from morphoalign.partial_assignment import partial_assignment
from morphoalign.registration.envelopes import monomial_minorants
from morphoalign.registration.result import homogeneous_matrix
from morphoalign.registration.search import Boxes, Evaluation, check_search_options, search

# --------------------------------------------------------------------------------------------------
# Transformation families
# --------------------------------------------------------------------------------------------------


def _unit(n: int, pairs) -> np.ndarray:
    """Symmetric ``n x n`` pattern with ``value`` at ``(a, b)`` and ``(b, a)`` for each ``(a, b, value)``."""
    G = np.zeros((n, n))
    for a, b, value in pairs:
        G[a, b] = value
        G[b, a] = value
    return G


@dataclass(frozen=True)
class LinearFamily:
    """A 2D transformation family linear in its parameters, ``T(x) = J(x) theta``.

    Attributes
    ----------
    name : str
    parameters : tuple of str
        Names of the entries of ``theta``.
    constant : ndarray, shape (m, m)
        ``C_0``, the part of ``J(x)^T J(x)`` that does not depend on ``x``.
    patterns : ndarray, shape (K, m, m)
        ``G_k``: ``J(x)^T J(x) = C_0 + sum_k phi_k(x) G_k``.
    identity : ndarray, shape (m,)
        ``theta`` of the identity map.
    """

    name: str
    parameters: tuple[str, ...]
    constant: np.ndarray
    patterns: np.ndarray
    identity: np.ndarray

    @property
    def size(self) -> int:
        return len(self.parameters)

    def jacobians(self, X: np.ndarray) -> np.ndarray:
        """``J(x_i)`` for each row of ``X`` (``(n, 2)``), shape ``(n, 2, m)``."""
        x1, x2 = X[:, 0], X[:, 1]
        one, zero = np.ones_like(x1), np.zeros_like(x1)
        if self.name == "similarity":
            rows = [[x1, -x2, one, zero], [x2, x1, zero, one]]
        else:
            rows = [[x1, x2, zero, zero, one, zero], [zero, zero, x1, x2, zero, one]]
        return np.moveaxis(np.array(rows), -1, 0)

    def features(self, X: np.ndarray) -> np.ndarray:
        """``phi_k(x_i)``, shape ``(n, K)``."""
        x1, x2 = X[:, 0], X[:, 1]
        if self.name == "similarity":
            return np.column_stack([x1 * x1 + x2 * x2, x1, x2])
        return np.column_stack([x1 * x1, x1 * x2, x2 * x2, x1, x2])

    def linear_part(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, t)`` with ``T(x) = A x + t``; ``theta`` of shape ``(m,)``."""
        theta = np.asarray(theta, dtype=np.float64)
        if self.name == "similarity":
            a, b, t1, t2 = theta
            return np.array([[a, -b], [b, a]]), np.array([t1, t2])
        return theta[:4].reshape(2, 2).copy(), theta[4:6].copy()

    def apply(self, theta: np.ndarray, X: np.ndarray) -> np.ndarray:
        """``T(x_i)`` for each row of ``X``."""
        A, t = self.linear_part(theta)
        return X @ A.T + t


SIMILARITY = LinearFamily(
    name="similarity",
    parameters=("a", "b", "t1", "t2"),
    constant=_unit(4, [(2, 2, 1.0), (3, 3, 1.0)]),
    patterns=np.array([
        _unit(4, [(0, 0, 1.0), (1, 1, 1.0)]),                # |x|^2
        _unit(4, [(0, 2, 1.0), (1, 3, 1.0)]),                # x_1
        _unit(4, [(0, 3, 1.0), (1, 2, -1.0)]),               # x_2
    ]),
    identity=np.array([1.0, 0.0, 0.0, 0.0]),
)

AFFINE = LinearFamily(
    name="affine",
    parameters=("a11", "a12", "a21", "a22", "t1", "t2"),
    constant=_unit(6, [(4, 4, 1.0), (5, 5, 1.0)]),
    patterns=np.array([
        _unit(6, [(0, 0, 1.0), (2, 2, 1.0)]),                # x_1^2
        _unit(6, [(0, 1, 1.0), (2, 3, 1.0)]),                # x_1 x_2
        _unit(6, [(1, 1, 1.0), (3, 3, 1.0)]),                # x_2^2
        _unit(6, [(0, 4, 1.0), (2, 5, 1.0)]),                # x_1
        _unit(6, [(1, 4, 1.0), (3, 5, 1.0)]),                # x_2
    ]),
    identity=np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0]),
)

#: The transformation families, by the name the ``transform`` argument takes.
TRANSFORMS = {"similarity": SIMILARITY, "affine": AFFINE}


def trilinear_terms(family: LinearFamily) -> np.ndarray:
    """Rows ``(k, a, b, c)``: ``sum_k w_k theta^T G_k theta = sum c theta_a theta_b w_k`` (``a <= b``)."""
    rows = []
    for k, G in enumerate(family.patterns):
        for a in range(family.size):
            for b in range(a, family.size):
                c = G[a, a] if a == b else G[a, b] + G[b, a]
                if c != 0.0:
                    rows.append((k, a, b, c))
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


# --------------------------------------------------------------------------------------------------
# Kernels: partial assignment, box QP
# --------------------------------------------------------------------------------------------------

#: Largest square assignment given to the auction kernel (its resolution is 1e-9 of the cost spread up to ~1100).
_AUCTION_SIZE = 1000


@dataclass
class PartialMatching:
    """An optimal ``k``-cardinality matching: ``rows[t]`` matched to ``cols[t]``.

    ``value`` is its cost; ``lower`` a certified lower bound on the minimum
    (``value`` itself for an exact solver, less its resolution otherwise).
    """

    rows: np.ndarray
    cols: np.ndarray
    value: float
    lower: float


def best_partial_matching(cost: np.ndarray, matches: int) -> PartialMatching:
    """Minimum-cost matching of exactly ``matches`` pairs in an ``m x n`` cost matrix.

    ``min sum_ij c_ij p_ij`` over 0/1 ``p`` with at most one 1 per row and per
    column and ``sum p = k``, by the fastest exact kernel for the case
    (measured on RPM-HTB's costs, ``benchmarks/results/rpm2d.txt``):

    * ``k = m = n``: the auction of :func:`morphoalign.assignment.linear_assignment`
      (exact to ``RELATIVE_RESOLUTION`` of the cost spread, which ``lower`` subtracts);
    * ``k = min(m, n) < max(m, n)``: scipy's rectangular shortest augmenting path;
    * ``k < min(m, n)``: :func:`morphoalign.partial_assignment.partial_assignment`
      (successive shortest paths, certified ``lower``).
    """
    cost = np.asarray(cost, dtype=np.float64)
    m, n = cost.shape
    if not 0 <= matches <= min(m, n):
        raise ValueError(f"matches must lie in [0, {min(m, n)}], got {matches}")
    if matches == 0:
        return PartialMatching(np.zeros(0, np.int64), np.zeros(0, np.int64), 0.0, 0.0)
    if m == n == matches and m <= _AUCTION_SIZE:
        solved = linear_assignment(cost)
        value = float(solved.cost)
        spread = float(cost.max() - cost.min())
        return PartialMatching(np.arange(m, dtype=np.int64), solved.permutation.astype(np.int64), value,
                               value - 2.0 * RELATIVE_RESOLUTION * spread)
    if matches < min(m, n):
        solved = partial_assignment(cost, matches)
        rows = np.flatnonzero(solved.row_to_col >= 0)
        return PartialMatching(rows.astype(np.int64), solved.row_to_col[rows].astype(np.int64), float(solved.cost),
                               min(float(solved.lower), float(solved.cost)))
    rows, cols = linear_sum_assignment(cost)
    value = float(cost[rows, cols].sum())
    return PartialMatching(rows.astype(np.int64), cols.astype(np.int64), value, value)


@dataclass
class BoxQP:
    """Solutions of ``min theta^T H theta + g^T theta`` over boxes.

    Attributes
    ----------
    theta : ndarray, shape (N, m)
        Minimisers (feasible).
    value : ndarray, shape (N,)
        Objective at ``theta``.
    lower : ndarray, shape (N,)
        Certified lower bounds on the minima: the objective's linearisation at
        ``theta`` minimised over the box (equal to ``value`` at an exact
        minimiser; by convexity never above the minimum).
    """

    theta: np.ndarray
    value: np.ndarray
    lower: np.ndarray


def _components(H: np.ndarray) -> list[np.ndarray]:
    """Index sets of the blocks of ``H`` (connected components of its pattern of non-negligible entries).

    Entries below ``1e-12`` of the largest diagonal entry (rounding, e.g. the
    first moments of a centred model) do not couple coordinates.
    """
    m = len(H)
    label = list(range(m))
    negligible = 1e-12 * max(float(np.max(np.abs(np.diag(H)))), 1e-300)
    for a in range(m):
        for b in range(a + 1, m):
            if abs(H[a, b]) > negligible:
                old, new = label[b], label[a]
                label = [new if x == old else x for x in label]
    return [np.array([i for i in range(m) if label[i] == c]) for c in sorted(set(label))]


class BoxQuadratic:
    """Exact minimiser of the convex quadratic ``q(theta) = theta^T H theta + g^T theta`` over boxes, ``H`` fixed.

    ``H`` (``m x m``, positive semi-definite) is split into its blocks
    (:func:`_components`).  On a block of size ``s`` each of the ``3^s``
    active sets (every coordinate free, at its lower or at its upper bound)
    gives one candidate: the free coordinates solve the stationarity
    equations ``2 H_FF t_F = -g_F - 2 H_FX t_X`` (pseudo-inverse when
    singular).  A candidate is linear in ``(g, lo, hi)``, so its map is
    computed once here; the minimum is the best feasible candidate (the
    optimal active set is among them).  Blocks are small: ``s = 1`` for the
    similarity and ``s <= 2`` for the affine family on a centred model,
    ``s <= 6`` always.  ``solve`` certifies its lower bound by the
    linearisation at the returned point, whatever the rounding.
    """

    def __init__(self, H: np.ndarray):
        self.H = np.asarray(H, dtype=np.float64)
        blocks = _components(self.H)
        # 1 x 1 blocks have a closed form (clip the vertex, or the bound the slope points to)
        self.singles = np.array([b[0] for b in blocks if len(b) == 1], dtype=np.int64)
        self.curvature = np.diag(self.H)[self.singles]
        self.blocks = []
        for block in (b for b in blocks if len(b) > 1):
            s = len(block)
            Hb = self.H[np.ix_(block, block)]
            patterns = np.array(list(product((0, 1, 2), repeat=s)))          # 0 free, 1 at lo, 2 at hi
            # candidate = maps @ (g, lo, hi) of the block
            maps = np.zeros((len(patterns), s, 3 * s))
            for p, state in enumerate(patterns):
                free = np.flatnonzero(state == 0)
                for a in np.flatnonzero(state == 1):
                    maps[p, a, s + a] = 1.0
                for a in np.flatnonzero(state == 2):
                    maps[p, a, 2 * s + a] = 1.0
                if len(free):
                    inverse = np.linalg.pinv(2.0 * Hb[np.ix_(free, free)])
                    fixed = maps[p][np.flatnonzero(state != 0)]                # rows giving t_X
                    coupling = 2.0 * Hb[np.ix_(free, np.flatnonzero(state != 0))]
                    rhs = -np.eye(3 * s)[free] - coupling @ fixed             # -g_F - 2 H_FX t_X
                    maps[p, free] = inverse @ rhs
            self.blocks.append((block, Hb, maps))

    def solve(self, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> BoxQP:
        """Minimise over the boxes ``[lo, hi]`` (``(N, m)`` each, with ``g``)."""
        g = np.atleast_2d(np.asarray(g, dtype=np.float64))
        lo = np.broadcast_to(np.asarray(lo, dtype=np.float64), g.shape)
        hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), g.shape)
        theta = np.empty_like(g)
        if len(self.singles):
            c, gs = self.curvature, g[:, self.singles]
            flat = c <= 0
            vertex = -gs / (2.0 * np.where(flat, 1.0, c))
            edge = np.where(gs > 0, lo[:, self.singles], hi[:, self.singles])
            theta[:, self.singles] = np.clip(np.where(flat, edge, vertex), lo[:, self.singles], hi[:, self.singles])
        for block, Hb, maps in self.blocks:
            lb, ub = lo[:, block], hi[:, block]
            data = np.concatenate([g[:, block], lb, ub], axis=1)               # (N, 3 s)
            cand = np.einsum("psk,nk->nps", maps, data)                        # (N, P, s)
            span = 1e-12 * (np.abs(lb) + np.abs(ub))[:, None, :]
            feasible = np.all((cand >= lb[:, None, :] - span) & (cand <= ub[:, None, :] + span), axis=2)
            cand = np.clip(cand, lb[:, None, :], ub[:, None, :])
            value = np.einsum("npi,ij,npj->np", cand, Hb, cand) + np.einsum("ni,npi->np", g[:, block], cand)
            value = np.where(feasible, value, np.inf)
            best = np.argmin(value, axis=1)
            theta[:, block] = cand[np.arange(len(g)), best]
        value = np.einsum("ni,ij,nj->n", theta, self.H, theta) + np.sum(g * theta, axis=1)
        grad = 2.0 * theta @ self.H + g
        lower = value + np.sum(np.minimum(grad * (lo - theta), grad * (hi - theta)), axis=1)
        return BoxQP(theta=theta, value=value, lower=np.minimum(lower, value))


# --------------------------------------------------------------------------------------------------
# The problem: constants computed once, bounds of a batch of boxes
# --------------------------------------------------------------------------------------------------


@dataclass
class BoxBounds:
    """Lower and upper bounds of a batch of ``N`` parameter boxes.

    Attributes
    ----------
    lower : ndarray, shape (N,)
        ``min E_l`` over the box: a lower bound on ``E`` over every matching
        and every ``theta`` in the box.
    upper : ndarray, shape (N,)
        ``E(P, theta)`` of the feasible pair below.
    rows, cols : ndarray of int64, shape (N, n_p)
        The lower bound's matching (model ``rows[t]`` to scene ``cols[t]``),
        which the upper bound reuses.
    theta : ndarray, shape (N, m)
        Least-squares parameters of that matching (inside the root box).
    theta_lower : ndarray, shape (N, m)
        The lower bound's own ``theta`` (the QP minimiser).
    """

    lower: np.ndarray
    upper: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    theta: np.ndarray
    theta_lower: np.ndarray


@dataclass
class RpmHtbProblem:
    """The constants of one RPM-HTB instance (normalised coordinates) and its box bounds.

    Build with :func:`rpm_htb_problem`.

    Attributes
    ----------
    family : LinearFamily
    model, scene : ndarray, shapes (n_x, 2) and (n_y, 2)
    matches : int
        ``n_p``.
    root_lo, root_hi : ndarray, shape (m,)
        The root box of ``theta``.
    jacobians : ndarray, shape (n_x, 2, m)
    features : ndarray, shape (n_x, K)
        ``phi_k(x_i)``.
    H : ndarray, shape (m, m)
        ``n_p C_0 + D``.
    d : ndarray, shape (K,)
        ``s_k`` at ``p_0``.
    terms : ndarray, shape (T, 4)
        The trilinear monomials ``c theta_a theta_b w_k`` as rows ``(k, a, b, c)``,
        without those whose ``w_k`` is constant (e.g. every ``w_k`` when
        ``n_p = n_x``: all row sums are then 1).
    w_range : ndarray, shape (K, 2)
        Range of ``w_k`` over all matchings (0 inside, Proposition 1).
    v_range : ndarray, shape (m, 2)
        Range of ``v_a = -2 a_a(P)`` over all matchings.
    scene_sq : ndarray, shape (n_y,)
        ``||y_j||^2``.
    quadratic : BoxQuadratic
        The ``theta`` part of the bound (``H`` fixed).
    """

    family: LinearFamily
    model: np.ndarray
    scene: np.ndarray
    matches: int
    root_lo: np.ndarray
    root_hi: np.ndarray
    jacobians: np.ndarray
    features: np.ndarray
    H: np.ndarray
    d: np.ndarray
    terms: np.ndarray
    w_range: np.ndarray
    v_range: np.ndarray
    scene_sq: np.ndarray
    quadratic: BoxQuadratic

    def energies(self, rows: np.ndarray, cols: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """``E(P, theta) = sum_t ||y_cols[t] - T(x_rows[t])||^2`` for a batch (``(N, n_p)``, ``(N, m)``)."""
        mapped = np.einsum("ntai,ni->nta", self.jacobians[rows], theta)
        diff = self.scene[cols] - mapped
        return np.einsum("nta,nta->n", diff, diff)

    def fit(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Least-squares ``theta`` for a batch of matchings (rows ``(N, n_p)``), inside the root box.

        ``theta`` eliminated as in the paper's Eq. (15): ``H_P theta = a(P)``
        with ``H_P = sum J_i^T J_i`` and ``a(P) = sum J_i^T y_j`` over the
        matched pairs.  A solution outside the root box (or of a singular
        ``H_P``) is replaced by a feasible point that improves on its clipped
        value (projected coordinate descent): the upper bound needs a feasible
        ``theta``, not the constrained optimum.
        """
        J = self.jacobians[rows]                                            # (N, n_p, 2, m)
        HP = np.einsum("ntai,ntaj->nij", J, J)
        aP = np.einsum("ntai,nta->ni", J, self.scene[cols])
        try:
            theta = np.linalg.solve(HP, aP[..., None])[..., 0]
        except np.linalg.LinAlgError:
            theta = np.zeros_like(aP)
        outside = ~np.all(np.isfinite(theta) & (theta >= self.root_lo) & (theta <= self.root_hi), axis=1)
        if outside.any():
            start = np.where(np.isfinite(theta[outside]), theta[outside], 0.0)
            theta[outside] = _projected_descent(HP[outside], aP[outside], start, self.root_lo, self.root_hi)
        return theta

    def match(self, theta: np.ndarray) -> PartialMatching:
        """The best ``n_p``-matching for a fixed ``theta``: costs ``||y_j - T(x_i)||^2``."""
        mapped = self.family.apply(theta, self.model)
        cost = self.scene_sq + np.sum(mapped * mapped, axis=1)[:, None] - 2.0 * (mapped @ self.scene.T)
        return best_partial_matching(cost, self.matches)

    def settle(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(rows, cols, theta')``: the best matching for ``theta``, then its least squares.

        Neither step increases ``E``, so ``E(rows, cols, theta')`` is at most
        the energy of any matching whose least-squares ``theta`` was ``theta``.
        """
        match = self.match(theta)
        refit = self.fit(match.rows[None], match.cols[None])
        if self.energies(match.rows[None], match.cols[None], refit)[0] > \
                self.energies(match.rows[None], match.cols[None], np.asarray(theta)[None])[0]:
            refit = np.asarray(theta, dtype=np.float64)[None]
        return match.rows, match.cols, refit[0]

    def refine(self, theta: np.ndarray, iterations: int) -> tuple[float, np.ndarray, int]:
        """Alternate :meth:`settle` steps from ``theta`` (at most ``iterations``) until ``E`` stops falling.

        A local descent (ICP with ``n_p`` one-to-one matches): ``E`` never
        increases.  Returns ``(energy, theta, assignments solved)``.
        """
        theta = np.asarray(theta, dtype=np.float64)
        energy = np.inf
        for step in range(iterations):
            rows, cols, refit = self.settle(theta)
            value = float(self.energies(rows[None], cols[None], refit[None])[0])
            if not value < energy:
                return energy, theta, step + 1
            energy, theta = value, refit
        return energy, theta, iterations

    def lower_bound_function(self, lo: np.ndarray, hi: np.ndarray):
        """The separable bound ``E_l = theta^T H theta + m_0^T theta + m_1^T p + m_2`` of each box.

        Returns ``(m0 (N, m), cost (N, n_x, n_y), m2 (N,))``: ``cost`` is
        ``m_1`` as a matrix over (model, scene) pairs.  ``O(N n_x n_y)``.
        """
        lo = np.atleast_2d(lo)
        hi = np.atleast_2d(hi)
        N, m = lo.shape
        m0 = np.zeros((N, m))
        m2 = np.zeros(N)
        gamma = np.zeros((N, len(self.d)))
        T = len(self.terms)
        if T:
            k, a, b = (self.terms[:, c].astype(np.int64) for c in range(3))
            w_lo = np.broadcast_to(self.w_range[k, 0], (N, T))
            w_hi = np.broadcast_to(self.w_range[k, 1], (N, T))
            tlo = np.stack([lo[:, a], lo[:, b], w_lo], axis=2).reshape(-1, 3)
            thi = np.stack([hi[:, a], hi[:, b], w_hi], axis=2).reshape(-1, 3)
            minorants = monomial_minorants(tlo, thi, np.tile(self.terms[:, 3], N))
            coef = minorants.coefficients.reshape(N, T, 3)
            np.add.at(m0.T, a, coef[:, :, 0].T)
            np.add.at(m0.T, b, coef[:, :, 1].T)
            np.add.at(gamma.T, k, coef[:, :, 2].T)
            m2 += minorants.constants.reshape(N, T).sum(axis=1)
        # theta_a v_a with v_a in v_range: slope mid(v_a) in theta_a, slope mid(theta_a) in v_a (Eq. A.1)
        blo = np.stack([lo, np.broadcast_to(self.v_range[:, 0], (N, m))], axis=2).reshape(-1, 2)
        bhi = np.stack([hi, np.broadcast_to(self.v_range[:, 1], (N, m))], axis=2).reshape(-1, 2)
        bilinear = monomial_minorants(blo, bhi)
        slopes = bilinear.coefficients.reshape(N, m, 2)
        m0 += slopes[:, :, 0]
        beta = slopes[:, :, 1]
        m2 += bilinear.constants.reshape(N, m).sum(axis=1) - gamma @ self.d
        # m_1: ||y_j||^2 + sum_k gamma_k phi_k(x_i) - 2 y_j . (J_i beta)
        mapped = np.einsum("iap,np->nia", self.jacobians, beta)             # (N, n_x, 2)
        cost = self.scene_sq + (gamma @ self.features.T)[:, :, None] - 2.0 * (mapped @ self.scene.T)
        return m0, cost, m2

    def bound_boxes(self, lo: np.ndarray, hi: np.ndarray) -> BoxBounds:
        """Lower bounds (one ``n_p``-assignment and one QP each) and upper bounds of boxes ``[lo, hi]``.

        ``O(N (n_x n_y + assignment))``.
        """
        lo = np.atleast_2d(np.asarray(lo, dtype=np.float64))
        hi = np.atleast_2d(np.asarray(hi, dtype=np.float64))
        m0, cost, m2 = self.lower_bound_function(lo, hi)
        qp = self.quadratic.solve(m0, lo, hi)
        N = len(lo)
        rows = np.empty((N, self.matches), dtype=np.int64)
        cols = np.empty((N, self.matches), dtype=np.int64)
        assignment = np.empty(N)
        for t in range(N):
            match = best_partial_matching(cost[t], self.matches)
            rows[t], cols[t], assignment[t] = match.rows, match.cols, match.lower
        theta = self.fit(rows, cols)
        upper = self.energies(rows, cols, theta)
        # a relative margin for the rounding of the sums keeps the bound on the safe side
        lower = assignment + qp.lower + m2
        lower = lower - 1e-12 * (np.abs(assignment) + np.abs(qp.lower) + np.abs(m2))
        return BoxBounds(lower=lower, upper=upper, rows=rows, cols=cols, theta=theta, theta_lower=qp.theta)


def _projected_descent(H: np.ndarray, a: np.ndarray, start: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                       sweeps: int = 30) -> np.ndarray:
    """Feasible points of ``min theta^T H theta - 2 a^T theta`` over ``[lo, hi]`` by cyclic coordinate descent.

    Starts from ``start`` clipped into the box; every coordinate step is an
    exact 1-D minimisation, so the objective never increases.  Batches:
    ``H`` ``(N, m, m)``, ``a`` and ``start`` ``(N, m)``.
    """
    theta = np.clip(start, lo, hi)
    m = theta.shape[1]
    diagonal = np.einsum("nii->ni", H)
    for _ in range(sweeps):
        for c in range(m):
            grad = 2.0 * (np.einsum("nj,nj->n", H[:, c], theta) - a[:, c])
            # a flat coordinate (zero curvature) goes to the bound its gradient points away from
            flat = diagonal[:, c] <= 0
            step = grad / (2.0 * np.where(flat, 1.0, diagonal[:, c]))
            target = np.where(flat, np.where(grad > 0, lo[c], np.where(grad < 0, hi[c], theta[:, c])),
                              theta[:, c] - step)
            theta[:, c] = np.clip(target, lo[c], hi[c])
    return theta


def _extreme_matchings(values: np.ndarray, matches: int) -> tuple[float, float]:
    """Bounds ``(low, high)`` on ``sum_ij p_ij values_ij`` over ``n_p``-matchings (two certified assignments)."""
    low = best_partial_matching(values, matches).lower
    high = -best_partial_matching(-values, matches).lower
    return low, high


def rpm_htb_problem(model: np.ndarray, scene: np.ndarray, family: LinearFamily, matches: int,
                    root_lo: np.ndarray, root_hi: np.ndarray) -> RpmHtbProblem:
    """The constants of an RPM-HTB instance: ``H``, ``D``, the ranges of ``w`` and ``v``, the Jacobians.

    ``model`` and ``scene`` are used as given (normalise them first).
    Costs ``2 m`` partial assignments for the ranges of ``v``.
    """
    X = np.ascontiguousarray(model, dtype=np.float64)
    Y = np.ascontiguousarray(scene, dtype=np.float64)
    n_x = len(X)
    J = family.jacobians(X)
    Phi = family.features(X)
    # p_0 = n_p / (n_x n_y): every row sum r_i = n_p / n_x
    d = (matches / n_x) * Phi.sum(axis=0)
    H = matches * family.constant + np.einsum("k,kij->ij", d, family.patterns)
    # s_k = sum_i r_i phi_k(x_i) with r in [0, 1]^n_x summing to n_p: extremes sum the n_p smallest / largest
    s_sorted = np.sort(Phi, axis=0)
    w_range = np.column_stack([s_sorted[:matches].sum(axis=0), s_sorted[n_x - matches:].sum(axis=0)]) - d[:, None]
    # exactly 0 inside every range (Proposition 1), whatever the rounding of the sums
    w_range = np.column_stack([np.minimum(w_range[:, 0], 0.0), np.maximum(w_range[:, 1], 0.0)])
    constant = np.all(s_sorted == s_sorted[0], axis=0) | (matches == n_x)
    terms = trilinear_terms(family)
    terms = terms[~constant[terms[:, 0].astype(np.int64)]]
    v_range = np.empty((family.size, 2))
    for a in range(family.size):
        JY = J[:, :, a] @ Y.T                                               # (J_i^T y_j)_a
        low, high = _extreme_matchings(JY, matches)
        v_range[a] = (-2.0 * high, -2.0 * low)
    return RpmHtbProblem(family=family, model=X, scene=Y, matches=matches,
                         root_lo=np.asarray(root_lo, dtype=np.float64), root_hi=np.asarray(root_hi, dtype=np.float64),
                         jacobians=J, features=Phi, H=H, d=d, terms=terms, w_range=w_range, v_range=v_range,
                         scene_sq=np.sum(Y * Y, axis=1), quadratic=BoxQuadratic(H))


# --------------------------------------------------------------------------------------------------
# The search (the shared branch-and-bound engine) and the entry point
# --------------------------------------------------------------------------------------------------

#: Default number of best distinct upper bounds refined after the search (``refine``).
REFINED_STARTS = 20
#: Most alternations of one local refinement (``refine``); they stop earlier once ``E`` stops falling.
REFINE_STEPS = 50
#: Half-width of the default root box in every parameter (normalised coordinates), as in the paper.
ROOT_HALF_WIDTH = 3.0


@dataclass
class RpmHtbAlignment:
    """Result of :func:`rpm_htb_linear`: a map of the model into the scene's frame and ``n_p`` matches.

    Attributes
    ----------
    matrix : ndarray, shape (3, 3)
        Homogeneous matrix ``[[A, t], [0, 1]]`` of ``x -> A x + t`` taking the
        model ``X`` into the scene ``Y``'s frame (input units).
    correspondence : ndarray of int64, shape (n_x,)
        Index of the scene point matched to each model point, ``-1`` when
        unmatched (exactly ``matches`` entries are ``>= 0``).
    energy : float
        ``sum ||y_j - A x_i - t||^2`` over the matched pairs (squared scene units).
    lower_bound : float
        Lower bound on the minimum of that energy over all ``n_p``-matchings
        and all maps of the root box (squared scene units).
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
        Assignments solved: one per bounded box, ``2 m`` for the ranges of
        ``v``, those of the final refinement and the final matching.
    seconds : float
    stop_reason : str
        One of :data:`morphoalign.registration.result.STOP_REASONS` (``"max depth"`` when the depth
        limit ended the search, ``"certified"`` when the gap closed).
    history : list of (int, float, float)
        ``(iteration, upper, lower)`` after each round (squared scene units).
    box_proven : bool
        The searched box holds a proven global optimum (:func:`optimum_box`).
        When False, ``lower_bound`` bounds the maps of the box only and the
        result is ``certified`` only by ``E >= 0`` (an energy within the tolerance of 0).
    """

    matrix: np.ndarray
    correspondence: np.ndarray
    energy: float
    lower_bound: float
    gap: float
    certified: bool
    transform: str
    matches: int
    parameters: np.ndarray
    iterations: int
    evaluations: int
    seconds: float
    stop_reason: str
    history: list[tuple[int, float, float]] = field(default_factory=list)
    box_proven: bool = True

    @property
    def linear(self) -> np.ndarray:
        """``A`` (2 x 2)."""
        return self.matrix[:2, :2].copy()

    @property
    def translation(self) -> np.ndarray:
        """``t`` (2,)."""
        return self.matrix[:2, 2].copy()

    def transform_points(self, X: np.ndarray) -> np.ndarray:
        """``A x + t`` for each row of ``X`` (``(n, 2)``)."""
        return np.asarray(X, dtype=np.float64) @ self.matrix[:2, :2].T + self.matrix[:2, 2]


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
    # E >= 0 for every map: a bound below zero says nothing more
    lower = min(max(float(result.lower[0]) * energy_scale, 0.0), energy)
    gap = max(energy - lower, 0.0)
    # a certificate for the box alone is none for the problem unless the box holds an optimum
    # (E >= 0 for every map certifies a fit within the tolerance of 0 whatever the box)
    certified = (box_proven and (bool(result.certified[0]) or gap <= max(atol, rtol * energy))) or \
        energy <= max(atol, rtol * energy)
    history = [(k + 1, float(u[0]) * energy_scale, float(low[0]) * energy_scale)
               for k, (_, u, low) in enumerate(result.history)]
    return RpmHtbAlignment(matrix=homogeneous_matrix(linear, translation), correspondence=correspondence,
                           energy=energy, lower_bound=lower, gap=gap, certified=certified, transform=family.name,
                           matches=matches, parameters=theta, iterations=int(result.rounds),
                           evaluations=int(result.evaluations) + 2 * family.size + refined + 1,
                           seconds=time.perf_counter() - start,
                           stop_reason="certified" if certified else str(result.stop_reason[0]), history=history,
                           box_proven=box_proven)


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
