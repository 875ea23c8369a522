r"""Quasi-lower bounds of the rigid closest-point energy (Dym & Kovalsky 2019, Theorem 4, re-derived).

Setting.  A fragment ``P`` (rows ``p_i``, ``n x 3``) centred at its centroid
(``sum_i p_i = 0``), a model cloud ``Q``, ``d(y) = min_j ||y - q_j||`` and,
for ``k`` inliers (``k = n`` without trimming),

.. math:: F(R, t) = \min_{|S| = k} \sum_{i \in S} d(R p_i + t)^2 ,

minimised over ``R`` in one component of ``O(3)`` and ``t`` in ``R^3``.  Let
``(R*, t*)`` be a global minimiser, ``S*`` its inliers and ``pi*`` their
closest points, ``e_i = R* p_i + t* - q_pi*(i)`` and ``F* = sum_S* ||e_i||^2``.
For every ``(R, t)``, ``F(R, t) <= E(R, t) = sum_S* ||R p_i + t - q_pi*(i)||^2``
(keep the inliers and the matches of the optimum), with equality at
``(R*, t*)``; so ``(R*, t*)`` also minimises ``E``, and both its partial
derivatives vanish there: ``sum_S* e_i = 0`` and, for every unit axis ``w``,
``sum_S* <R* [w] p_i, e_i> = 0``.

Expansion.  Write ``R = R* S`` with ``S = exp(theta [w])`` and ``t = t* + u``.
Then ``R p_i + t - q_pi*(i) = e_i + R*(S - I) p_i + u`` and, using the two
vanishing derivatives and Rodrigues' ``S - I = sin(theta)[w] + (1 - cos theta)[w]^2``
(``-[w]^2 = Pi_w = I - w w^T``, the projection onto ``w``'s normal plane),

.. math::

    E(R^* S, t^* + u) - F^* = \underbrace{2 (1 - \cos\theta) B_w}_{\text{rotation}}
        + \underbrace{k \|u\|^2}_{\text{translation}}
        + \underbrace{2 \langle R^* (S - I) \textstyle\sum_{S^*} p_i, \; u \rangle}_{\text{cross}},
    \qquad B_w = \sum_{S^*} \|\Pi_w p_i\|^2 - \sum_{S^*} \langle R^* \Pi_w p_i, e_i \rangle .

(The rotation part is ``sum ||R*(S - I) p||^2 + 2 sum <e, R*(S - I) p>``; its
``sin`` term is the vanishing derivative and ``||(S - I) p||^2 = 2 (1 - cos theta)
||Pi_w p||^2``.)  Each part is bounded without knowing the optimum:

* ``B_w <= A + sqrt(A F*) <= A + sqrt(A f)`` for any upper bound ``f >= F*``
  (the incumbent), with ``A = lambda_1 + lambda_2`` the two largest
  eigenvalues of the scatter ``sum_i p_i p_i^T`` of the whole fragment:
  ``sum_S* ||Pi_w p_i||^2 <= sum_i ||Pi_w p_i||^2 = tr(Pi_w C) <= lambda_1 +
  lambda_2`` and Cauchy-Schwarz bounds the second sum by ``sqrt(A F*)``.
* ``||S - I||_op = 2 sin(theta / 2)`` and ``sum_S* p_i = -sum_{i not in S*} p_i``
  (the fragment is centred), so ``|cross| <= 4 sin(theta / 2) C ||u||`` with
  ``C`` the sum of the ``n - k`` largest ``||p_i||``: **the cross term
  vanishes without trimming** (``C = 0``) and not with it.

Cubes.  A rotation cube of half-edge ``h`` in exponential coordinates has every
point within angle ``theta(h) = min(sqrt(3) h, pi)`` of its centre
(:func:`morphoalign.registration.bijective.bounds.cube_angle`), a translation box of
half-widths ``h_t`` within ``rho = ||h_t||`` (``sqrt(3) h_t`` for a cube).  The two bounds of the nested search
are the theorem at ``delta_2 = 0`` and ``delta_1 = 0``:

* outer (rotations, :func:`rotation_delta`): with ``u = 0``,
  ``min_t F(R_c, t) <= F(R_c, t*) <= F* + Delta_R(h)``,
  ``Delta_R(h) = 2 (1 - cos theta(h)) (A + sqrt(A f))``; each cube takes the
  smaller of it and its own :func:`anisotropic_rotation_delta` (the axis and
  the angle of ``R*^T R_c`` bounded together over the cube);
* inner (translations under the fixed centre rotation ``R_c`` of an outer cube
  of half-edge ``h``, :func:`translation_delta`): for the inner cube whose
  centre ``x`` is within ``sqrt(3) h_t`` of ``t*``,
  ``F(R_c, x) <= F* + Delta_R(h) + 3 k h_t^2 + 4 sin(theta(h) / 2) C sqrt(3) h_t``.

So ``F(R_c, x) - 3 k h_t^2 - cross`` bounds ``F* + Delta_R(h)`` from below for
the inner cube holding ``t*``, the inner search's lower bound does too, and
subtracting ``Delta_R(h)`` gives the outer quasi-lower bound ``<= F*`` for the
outer cube holding ``r*``: the certificate of the nested search.  (The
inner bound is stated against ``t*``, not against the inner minimiser of
``F(R_c, .)``; this is what makes a bounded translation box valid even when
that minimiser lies outside it.)  ``1 - cos theta <= theta^2 / 2 <= psi_2(theta)``
and ``A <= ||P||_F^2``, so ``Delta_R`` is at most the paper's ``2 psi_2(delta_1)
(sigma_P^2 + sigma_P sqrt(n f_*))`` (un-normalised), and the inner bound with
``C = 0`` is the paper's ``n delta_2^2``.

A true lower bound on a translation cube is also available from the same
closest-point evaluation and is combined with the quasi-lower bound (the
larger is used): ``d`` is 1-Lipschitz, so ``F(R_c, x') >= sum over the k
smallest of max(d_i(x) - rho, 0)^2`` for every ``x'`` in the cube.  With the
rotation as well (Go-ICP's bound): ``||(R - R_c) p_i|| <= 2 sin(theta(h) / 2)
||p_i||`` for every ``R`` of the rotation cube, so ``F(R, x') >= sum over the
k smallest of max(d_i(x) - rho - 2 sin(theta(h) / 2) ||p_i||, 0)^2``, which
bounds ``F*`` itself when the boxes hold the minimiser (so it is compared with
the inner bounds after adding ``Delta_R(h)``).

Translation box.  ``t* = qbar - R* pbar`` with ``qbar`` the mean of the matched
model points (inside the model's bounding box) and ``pbar`` the inliers'
centroid, ``||pbar|| <= C / k``; so ``t*`` lies in the model's bounding box
widened by ``C / k`` on every side (:func:`translation_box`), and a search
over that box certifies the minimum over all of ``R^3``.

All deltas are in the squared length units of ``F``.
"""

from __future__ import annotations

import numpy as np

from morphoalign.registration.bijective.bounds import AnisotropicBound, cube_angle


def rotation_constant(P: np.ndarray) -> float:
    """``A = lambda_1 + lambda_2`` of the scatter of the centred fragment ``P`` (``n x 3``)."""
    Pc = np.asarray(P, dtype=np.float64)
    eigenvalues = np.linalg.eigvalsh(Pc.T @ Pc)
    return float(max(eigenvalues[1] + eigenvalues[2], 0.0))


def outlier_norm_sum(P: np.ndarray, inliers: int) -> float:
    """``C``: the sum of the ``n - k`` largest ``||p_i||`` of the centred fragment (0 when ``k = n``)."""
    norms = np.sort(np.linalg.norm(np.asarray(P, dtype=np.float64), axis=1))[::-1]
    return float(np.sum(norms[: len(norms) - int(inliers)]))


def rotation_delta(half_edge, constant: float, upper):
    """``Delta_R(h) = 2 (1 - cos theta(h)) (A + sqrt(A f))`` for rotation cubes of half-edge ``h``.

    ``upper`` is any upper bound ``f`` on the minimum (scalar or array).
    ``2 (1 - cos t)`` is written ``4 sin^2(t / 2)`` (no cancellation).
    """
    theta = cube_angle(half_edge)
    f = np.maximum(np.asarray(upper, dtype=np.float64), 0.0)
    return 4.0 * np.sin(0.5 * theta) ** 2 * (constant + np.sqrt(constant * f))


def anisotropic_rotation_delta(turning: AnisotropicBound, centres: np.ndarray, rotations: np.ndarray, half_edge,
                               upper) -> np.ndarray:
    """``Delta_R(c, h) = 4 psi + 4 sin(theta(h) / 2) sqrt(psi f)``: the outer bound per cube (``O(1)`` each).

    ``psi`` bounds ``sup nu^T A_P nu`` over the cube (``turning``,
    :func:`~morphoalign.registration.bijective.bounds.make_turning_bound`,
    ``nu = sin(theta/2) w``).  ``sum_S* ||Pi_w p_i||^2 <= w^T A_P w`` (the
    inliers are some of the fragment's points), so with ``|nu| <= sin(theta(h)/2)``,
    ``2 (1 - cos theta) B_w <= 4 nu^T A_P nu + 4 |nu| sqrt(nu^T A_P nu) sqrt(f)``:
    the isotropic bound's two terms, each at its own worst over the cube rather
    than at the worst axis and the worst angle separately.
    """
    psi = 0.25 * turning.deltas(centres, rotations, half_edge)
    reach = np.sin(0.5 * cube_angle(half_edge))
    f = np.maximum(np.asarray(upper, dtype=np.float64), 0.0)
    return 4.0 * psi + 4.0 * reach * np.sqrt(psi * f)


def translation_delta(reach, inliers: int, rotation_half_edge=0.0, outlier_sum: float = 0.0):
    """``k rho^2 + 4 sin(theta(h) / 2) C rho``: the inner bound of a translation box of reach ``rho``.

    ``reach`` ``rho`` is the largest distance from a box's centre to its
    points (``sqrt(3) h_t`` for a cube, the norm of the half-widths for a
    box); ``rotation_half_edge`` ``h`` is the half-edge of the outer rotation
    cube whose centre fixes the rotation.  With ``outlier_sum`` ``C = 0`` (no
    trimming) the cross term vanishes.
    """
    rho = np.asarray(reach, dtype=np.float64)
    cross = 4.0 * np.sin(0.5 * cube_angle(rotation_half_edge)) * outlier_sum * rho
    return inliers * rho * rho + cross


def translation_box(model: np.ndarray, P: np.ndarray, inliers: int) -> tuple[np.ndarray, np.ndarray]:
    """``(centre, half_widths)`` of a box of translations containing ``t*`` (see the module docstring).

    The model's bounding box widened by ``C / k`` on every side.
    """
    lo = np.min(model, axis=0)
    hi = np.max(model, axis=0)
    widen = outlier_norm_sum(P, inliers) / max(int(inliers), 1)
    return 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo) + widen, 1e-12)
