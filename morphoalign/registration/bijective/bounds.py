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

Anisotropic refinement of ``"tight"`` (3-D cubes, :class:`AnisotropicBound`).
    The constant ``B`` takes the worst axis and the angle ``theta(h)`` the
    worst corner, in every cube alike.  Per cube both can be taken together.
    With ``Pi_w`` idempotent and ``u = R* w``,

    .. math::

        B_w = \\sum_i \\langle \\Pi_w p_i, \\Pi_w R^{*T} q_i \\rangle
            \\le \\sum_i \\|\\Pi_w p_i\\| \\, \\|\\Pi_u q_i\\|
            \\le \\tfrac12 \\left( \\tau\\, w^T A_P w + \\tau^{-1} u^T A_Q u \\right)

    for every ``tau > 0`` and every permutation, where ``A_X = tr(X^T X) I -
    X^T X`` (so ``w^T A_X w = sum_i ||Pi_w x_i||^2``) and ``tau = ||Q|| /
    ||P||``.  ``S w = w`` gives ``u = R* w = R_c w``, known at the centre.
    With the unit quaternion ``(cos(theta/2), nu)`` of ``S``, ``nu = sin(theta/2)
    w``, and ``4 sin^2(theta/2) B_w <= 4 psi`` with

    .. math::

        \\psi = \\nu^T H \\nu, \\qquad
        H = \\tfrac12 \\left( \\tau A_P + \\tau^{-1} R_c^T A_Q R_c \\right) .

    (For the reflected copy ``R = exp([r]) (-I)`` the same holds: ``A_{-P} =
    A_P`` and ``Pi_{-v} = Pi_v``.)  ``nu`` is the vector part of ``q(r*)^-1
    q(c)``, where ``q(x) = (cos(|x|/2), sin(|x|/2) x/|x|)`` is the quaternion
    of ``exp([x])``: linear in ``q(r*)`` through an isometry followed by a
    projection.  So ``psi`` is a smooth function of ``x = r*`` on the cube, and
    its supremum there is bounded from values at a grid:

    * ``D^2 psi[u, u] = 2 |H^{1/2} D nu[u]|^2 + 2 nu^T H D^2 nu[u, u] >= -2
      Lambda |nu| |D^2 q[u, u]|`` with ``Lambda >= lambda_max(H)`` (here
      ``(tau lambda_max(A_P) + lambda_max(A_Q) / tau) / 2``);
    * ``q(x) = e(x / 2)`` with ``e(y) = (cos|y|, sin|y| y/|y|)``.  For unit
      ``u = a y/|y| + b v`` (``v`` perpendicular to ``y``), ``|D^2 e[u, u]|^2 =
      a^4 + 2 a^2 b^2 (phi^2 + 2 phi'^2) + b^4 (phi^2 + phi'^2) <= 1`` with
      ``phi(rho) = sin(rho)/rho = int_0^1 cos(rho t) dt``: by Cauchy-Schwarz
      ``phi^2 <= int cos^2`` and ``phi'^2 = (int t sin(rho t) dt)^2 <= (1/3)
      int sin^2``, so ``phi^2 + 2 phi'^2 <= 1``.  Hence ``|D^2 q[u, u]| <=
      1/4``;
    * ``|nu| <= sin(theta(h) / 2)`` inside the cube (the angle lemma).

    So ``psi + (mu / 2) |x - x_0|^2`` with ``mu = Lambda sin(theta(h)/2) / 2``
    is convex on every sub-cube, and its maximum lies at a vertex: dividing
    the cube into ``s^3`` sub-cubes of half-edge ``h / s`` (vertices at ``|x -
    x_0| = sqrt(3) h / s`` from their centres ``x_0``),

    .. math::

        \\sup_{\\text{cube}} \\psi \\le \\max_{\\text{grid}} \\psi
            + \\tfrac32 \\mu (h / s)^2 .

    ``Delta(c, h) = 4 (max_grid psi + 1.5 mu (h/s)^2)``, taken with the
    isotropic ``Delta(h)`` as the smaller of the two, is again a quasi-lower
    bound.  On the molars of ``../shared/data`` its exact supremum is a median
    0.69 of ``Delta(h)`` (``A_P`` has eigenvalues in a ratio near 2: a molar
    turns least about its long axis); ``O(s^3)`` per cube.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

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


#: Sub-cubes per edge of the grid on which the anisotropic bound is evaluated ((s + 1)^3 points).
ANISOTROPIC_SUBDIVISIONS = 2


def turning_matrix(X: np.ndarray) -> np.ndarray:
    """``A_X = tr(X^T X) I - X^T X`` (3 x 3): ``w^T A_X w = sum_i ||Pi_w x_i||^2`` for unit ``w``."""
    X = np.asarray(X, dtype=np.float64)
    C = X.T @ X
    return np.trace(C) * np.eye(3) - C


@dataclass(frozen=True)
class AnisotropicBound:
    """Per-cube ``Delta(c, h)`` of the anisotropic refinement (module docstring), for 3-D cubes.

    Attributes
    ----------
    source : ndarray, shape (3, 3)
        ``tau A_P / 2``.
    target : ndarray, shape (3, 3)
        ``A_Q / (2 tau)``.
    largest : float
        ``Lambda``, an upper bound on ``lambda_max(H)`` for every centre.
    subdivisions : int
        ``s``: the grid has ``(s + 1)^3`` points per cube.
    """

    source: np.ndarray
    target: np.ndarray
    largest: float
    subdivisions: int = ANISOTROPIC_SUBDIVISIONS

    def deltas(self, centres: np.ndarray, rotations: np.ndarray, half_edge) -> np.ndarray:
        """``Delta(c, h)`` for cubes with exponential-coordinate ``centres`` (m, 3), centre ``rotations``
        (m, 3, 3; a reflected copy's sign does not matter) and half-edges ``half_edge`` (scalar or (m,));
        shape (m,)."""
        centres = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
        rotations = np.ascontiguousarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        half_edges = np.ascontiguousarray(np.broadcast_to(np.asarray(half_edge, dtype=np.float64), (len(centres),)))
        out = np.empty(len(centres))
        _anisotropic_deltas_nb(centres, rotations, half_edges, self.source, self.target, float(self.largest),
                               int(self.subdivisions), out)
        return out


def make_anisotropic_bound(P: np.ndarray, Q: np.ndarray, subdivisions: int = ANISOTROPIC_SUBDIVISIONS
                           ) -> AnisotropicBound:
    """The :class:`AnisotropicBound` of centred 3-D clouds ``P``, ``Q`` (``O(n)``)."""
    norm_p, norm_q = float(np.linalg.norm(P)), float(np.linalg.norm(Q))
    tau = norm_q / norm_p if norm_p > 0.0 and norm_q > 0.0 else 1.0
    A_P, A_Q = turning_matrix(P), turning_matrix(Q)
    largest = 0.5 * (tau * np.linalg.eigvalsh(A_P)[-1] + np.linalg.eigvalsh(A_Q)[-1] / tau)
    return AnisotropicBound(source=0.5 * tau * A_P, target=0.5 * A_Q / tau, largest=float(largest),
                            subdivisions=subdivisions)


def make_turning_bound(P: np.ndarray, subdivisions: int = ANISOTROPIC_SUBDIVISIONS) -> AnisotropicBound:
    """The :class:`AnisotropicBound` of one cloud: ``H = A_P`` at every centre.

    ``deltas`` then bounds ``4 sup nu^T A_P nu`` over each cube, ``nu =
    sin(theta/2) w`` for the rotation ``R*^T R_c``: ``4 sin^2(theta/2) sum_i
    ||Pi_w p_i||^2`` at its worst in the cube, what a bound that only knows
    the rotated cloud needs (the fragment fit's outer bound).
    """
    A_P = turning_matrix(P)
    return AnisotropicBound(source=A_P, target=np.zeros((3, 3)), largest=float(np.linalg.eigvalsh(A_P)[-1]),
                            subdivisions=subdivisions)


@njit(cache=True)
def _quaternion_nb(x0, x1, x2):
    """The unit quaternion ``(w, v)`` of ``exp([x])``."""
    rho = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    half = 0.5 * rho
    # sin(rho/2) / rho, continuous at 0
    k = np.sin(half) / rho if rho > 1e-8 else 0.5 - rho * rho / 48.0
    return np.cos(half), k * x0, k * x1, k * x2


@njit(cache=True)
def _anisotropic_deltas_nb(centres, rotations, half_edges, source, target, largest, s, out):
    H = np.empty((3, 3))
    nu = np.empty(3)
    for i in range(centres.shape[0]):
        h = half_edges[i]
        theta = min(np.sqrt(3.0) * h, np.pi)
        reach = np.sin(0.5 * theta)
        remainder = 1.5 * (0.5 * largest * reach) * (h / s) ** 2
        R = rotations[i]
        for a in range(3):
            for b in range(3):
                acc = source[a, b]
                for k in range(3):
                    for j in range(3):
                        acc += R[k, a] * target[k, j] * R[j, b]
                H[a, b] = acc
        cw, c0, c1, c2 = _quaternion_nb(centres[i, 0], centres[i, 1], centres[i, 2])
        best = 0.0
        for ia in range(s + 1):
            x0 = centres[i, 0] + h * (2.0 * ia / s - 1.0)
            for ib in range(s + 1):
                x1 = centres[i, 1] + h * (2.0 * ib / s - 1.0)
                for ic in range(s + 1):
                    x2 = centres[i, 2] + h * (2.0 * ic / s - 1.0)
                    qw, q0, q1, q2 = _quaternion_nb(x0, x1, x2)
                    # vector part of conj(q) q_c = qw b_c - cw b - b x b_c
                    nu[0] = qw * c0 - cw * q0 - (q1 * c2 - q2 * c1)
                    nu[1] = qw * c1 - cw * q1 - (q2 * c0 - q0 * c2)
                    nu[2] = qw * c2 - cw * q2 - (q0 * c1 - q1 * c0)
                    psi = 0.0
                    for a in range(3):
                        for b in range(3):
                            psi += nu[a] * H[a, b] * nu[b]
                    if psi > best:
                        best = psi
        # relative allowance for the rounding of psi
        out[i] = 4.0 * (best + remainder) * (1.0 + 1e-12)
