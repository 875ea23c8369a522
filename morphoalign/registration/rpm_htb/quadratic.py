"""The convex part of RPM-HTB's lower bound on a box of parameters: a box-constrained quadratic,
minimised and certified by its linearisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

# --------------------------------------------------------------------------------------------------
# Transformation families
# --------------------------------------------------------------------------------------------------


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
