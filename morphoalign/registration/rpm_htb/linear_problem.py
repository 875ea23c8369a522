"""RPM-HTB case one as the shared engine sees it: its root box, and the evaluation of a batch of
parameter boxes (the envelope bound and the feasible matchings) (:mod:`morphoalign.registration.rpm_htb.linear`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --------------------------------------------------------------------------------------------------
# Transformation families
# --------------------------------------------------------------------------------------------------
from morphoalign.assignment.matching import PartialMatching, best_partial_matching
from morphoalign.registration.rpm_htb.envelopes import monomial_minorants
from morphoalign.registration.rpm_htb.families import LinearFamily, trilinear_terms
from morphoalign.registration.rpm_htb.quadratic import BoxBounds, BoxQuadratic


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
