"""Bounds on how much ``F(r) = min_pi E(R_r, pi)`` can exceed its minimum in a cube of rotations.

Setting.  ``P``, ``Q`` are centred clouds (rows ``p_i``, ``q_j``; ``n x 3``),
``E(R, pi) = sum_i ||R p_i - q_pi(i)||^2`` and rotations are parametrised by
exponential coordinates ``r`` in ``[-pi, pi]^3`` (``R_r = exp([r])``, ``[r]``
the cross-product matrix).  A cube of half-edge ``h`` centred at ``c`` is
searched by evaluating ``F(c)`` and subtracting ``Delta(h)``.

Angle lemma.  The rotation angle ``theta`` of ``R_a^T R_b`` satisfies
``theta <= ||a - b||`` (Hartley & Kahl 2007), and every rotation angle is at
most ``pi``; a point of a cube of half-edge ``h`` is within ``sqrt(3) h`` of
its centre.  Hence inside a cube ``theta <= theta(h) = min(sqrt(3) h, pi)``.

Three bounds (``B`` below is :func:`pair_norm_bound`):

``"paper"``  (Dym & Kovalsky 2019, Theorem 3, without the ``1/n`` of their
    normalised energy): ``Delta(h) = 2 sigma_P sigma_Q psi_2(sqrt(3) h)`` with
    ``psi_2(x) = e^x - 1 - x`` and ``sigma`` the Frobenius norms.  A
    quasi-lower bound: ``F(c) - Delta(h) <= F*`` for every cube that contains
    a global minimiser.

``"lipschitz"``  A true lower bound of ``F`` on the whole cube.  For any
    fixed ``pi``, ``E(R_1, pi) - E(R_2, pi) = -2 sum_i <(R_1 - R_2) p_i,
    q_pi(i)>`` and ``R_1 - R_2 = R_2 (S - I)`` with ``S`` a rotation by
    ``theta``, whose singular values are ``2 sin(theta/2)`` (twice) and ``0``.
    So ``|E(R_1, pi) - E(R_2, pi)| <= 2 * 2 sin(theta/2) * B`` and, taking
    ``pi`` optimal for ``R_1``, ``F(r) >= F(c) - Delta(h)`` with
    ``Delta(h) = 4 sin(theta(h)/2) B``.

``"tight"``  A quasi-lower bound, never larger than the other two.  Let
    ``(R*, pi*)`` be a global minimiser in the component searched and ``R_c =
    R* S`` with ``S = exp(theta [w])``, ``||w|| = 1``.  By Rodrigues,
    ``S - I = sin(theta) [w] + (1 - cos theta) [w]^2``.  Then

    .. math::

        F(c) - F^* \\le E(R_c, \\pi^*) - E(R^*, \\pi^*)
          = -2 \\sin\\theta \\sum_i \\langle R^* [w] p_i, q_{\\pi^*(i)} \\rangle
            + 2 (1 - \\cos\\theta) \\, B_w ,
        \\qquad B_w = -\\sum_i \\langle R^* [w]^2 p_i, q_{\\pi^*(i)} \\rangle .

    ``R*`` minimises ``E(., pi*)`` over its component (``F <= E(., pi*)``
    with equality at ``R*``), so its derivative along every ``R* exp(t[w])``
    vanishes: the first term is zero and the remainder is *exactly*
    ``2 (1 - cos theta) B_w`` (:func:`tight_remainder`).  Since ``-[w]^2 =
    I - w w^T`` is the orthogonal projection ``Pi_w`` onto ``w``'s normal plane,

    * ``B_w <= sum_i ||p_i|| ||q_pi*(i)|| <= sum_k |p|_(k) |q|_(k)`` (norms
      sorted the same way; rearrangement inequality) ``<= sigma_P sigma_Q``;
    * ``B_w = tr(Pi_w M)`` with ``M = sum_i p_i (R*^T q_pi*(i))^T``, so by Ky Fan
      ``B_w <= s_1(M) + s_2(M)``, and ``s(M) = s(P^T Q_pi*)`` obeys Horn's
      inequality ``s_1(M) + s_2(M) <= s_1(P) s_1(Q) + s_2(P) s_2(Q)``
      (singular values of the ``n x 3`` matrices, which no permutation changes).

    ``B`` is the smaller of the two, and ``theta <= theta(h)`` with
    ``1 - cos`` increasing on ``[0, pi]`` gives ``Delta(h) = 2 (1 - cos
    theta(h)) B``.  As ``1 - cos x <= x^2 / 2 <= psi_2(x)`` and ``B <= sigma_P
    sigma_Q``, it is at most the paper's bound; as ``2 (1 - cos x) = 4
    sin^2(x/2) <= 4 sin(x/2)``, at most the Lipschitz bound.

A quasi-lower bound stays valid when ``F(c)`` is replaced by any lower bound
of ``F(c)`` (for example a dual bound of an early-stopped assignment).
All deltas are in the squared length units of ``E``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOUND_NAMES = ("tight", "paper", "lipschitz")

SQRT3 = float(np.sqrt(3.0))


def psi2(x):
    """``psi_2(x) = e^x - 1 - x`` (accurate for small ``x`` via ``expm1``)."""
    x = np.asarray(x, dtype=np.float64)
    return np.expm1(x) - x


def cube_angle(half_edge, dimension: int = 3):
    """Largest rotation angle between a cube's centre and any of its points: ``min(sqrt(D) h, pi)``.

    ``dimension`` ``D`` is 3 for cubes of exponential coordinates, 2 for
    squares in a plane of them (the search used for collinear clouds).
    """
    return np.minimum(np.sqrt(dimension) * np.asarray(half_edge, dtype=np.float64), np.pi)


def sorted_norm_bound(P: np.ndarray, Q: np.ndarray) -> float:
    """``max_pi sum_i ||p_i|| ||q_pi(i)||``: sorted norms of ``P`` times sorted norms of ``Q``.

    ``O(n log n)``.
    """
    a = np.sort(np.linalg.norm(P, axis=1))
    b = np.sort(np.linalg.norm(Q, axis=1))
    return float(np.dot(a, b))


def singular_value_bound(P: np.ndarray, Q: np.ndarray) -> float:
    """``s_1(P) s_1(Q) + s_2(P) s_2(Q)`` (singular values of the ``n x 3`` matrices)."""
    sp = singular_values(P)
    sq = singular_values(Q)
    return float(sp[0] * sq[0] + sp[1] * sq[1])


def singular_values(X: np.ndarray) -> np.ndarray:
    """The 3 singular values of an ``n x 3`` matrix, decreasing (zeros appended when ``n < 3``)."""
    s = np.linalg.svd(np.asarray(X, dtype=np.float64), compute_uv=False)
    return np.concatenate([s, np.zeros(3 - len(s))])


def pair_norm_bound(P: np.ndarray, Q: np.ndarray) -> float:
    """The constant ``B`` of the tight and Lipschitz bounds (see the module docstring).

    ``B >= max_w tr(Pi_w P^T Q_pi R)`` and ``B >= sum_i ||p_i|| ||q_pi(i)||``
    for every permutation ``pi`` and rotation ``R``; the smaller of
    :func:`sorted_norm_bound` and :func:`singular_value_bound`.
    """
    return min(sorted_norm_bound(P, Q), singular_value_bound(P, Q))


def tight_remainder(P: np.ndarray, Q: np.ndarray, rotation: np.ndarray, axis: np.ndarray) -> float:
    """``B_w = -sum_i <R [w]^2 p_i, q_i>`` for corresponded ``P``, ``Q`` (``Q`` already permuted).

    With ``R`` optimal for the correspondence,
    ``E(R exp(theta [w]), id) - E(R, id) = 2 (1 - cos theta) B_w`` exactly.
    """
    w = np.asarray(axis, dtype=np.float64)
    w = w / np.linalg.norm(w)
    projected = P - np.outer(P @ w, w)  # -[w]^2 p = p - (w.p) w
    return float(np.sum((projected @ np.asarray(rotation).T) * Q))


@dataclass(frozen=True)
class CubeBound:
    """``Delta(h)`` for one pair of clouds and one bound type.

    Attributes
    ----------
    name : str
        ``"tight"``, ``"paper"`` or ``"lipschitz"``.
    constant : float
        ``B`` for tight and Lipschitz, ``sigma_P sigma_Q`` for paper.
    is_true_lower_bound : bool
        True for ``"lipschitz"`` (bounds ``F`` on the whole cube); the others
        are quasi-lower bounds (valid on cubes containing a global minimiser).
    dimension : int
        Dimension ``D`` of the cubes: a point is within ``sqrt(D) h`` of the centre.
    """

    name: str
    constant: float
    is_true_lower_bound: bool
    dimension: int = 3

    def delta(self, half_edge):
        """``Delta(h)`` for cubes of half-edge ``h`` (radians); scalar or array."""
        if self.name == "paper":
            reach = np.sqrt(self.dimension) * np.asarray(half_edge, dtype=np.float64)
            return 2.0 * self.constant * psi2(reach)
        theta = cube_angle(half_edge, self.dimension)
        if self.name == "tight":
            # 2 (1 - cos t) written as 4 sin^2(t/2): no cancellation for small t.
            return 4.0 * self.constant * np.sin(0.5 * theta) ** 2
        return 4.0 * self.constant * np.sin(0.5 * theta)


def make_bound(name: str, P: np.ndarray, Q: np.ndarray, dimension: int = 3) -> CubeBound:
    """The :class:`CubeBound` named ``name`` for clouds ``P`` and ``Q`` (``O(n log n)``)."""
    if name == "paper":
        sigma = float(np.linalg.norm(P) * np.linalg.norm(Q))
        return CubeBound(name="paper", constant=sigma, is_true_lower_bound=False, dimension=dimension)
    if name == "tight":
        return CubeBound(name="tight", constant=pair_norm_bound(P, Q), is_true_lower_bound=False,
                         dimension=dimension)
    if name == "lipschitz":
        return CubeBound(name="lipschitz", constant=pair_norm_bound(P, Q), is_true_lower_bound=True,
                         dimension=dimension)
    raise ValueError(f"unknown bound {name!r}; choose one of {', '.join(BOUND_NAMES)}")
