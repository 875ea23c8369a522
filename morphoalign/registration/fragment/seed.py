r"""First incumbents of a fragment fit: trimmed ICP from a grid of rotations times a set of placements.

A fragment is a small part of its model, so its centroid lies far from the
model's: ICP started with the two centroids together converges to a pose
that wraps the fragment round the model's middle (on real molars cut to
30% of the crown, 0 of 8 such seeds came within 5 degrees of the truth,
every one of them from the model's centroid).  The seed therefore starts
ICP from every rotation of :func:`seed_rotations` at each of
:data:`SEED_PLACEMENTS` placements: the model's centroid and farthest-point
samples of the model (the fragment's centroid placed on the model's
surface), on a farthest-point subsample of :data:`SEED_POINTS` fragment
points.  The best :data:`SEED_REFINED` *distinct* poses of each handedness
(rotations more than :data:`~morphoalign.registration.fragment.fit.DISTINCT_ANGLE`
degrees apart) are refined with every point; every refined pose is kept
as a candidate, so that a fit of a nearly symmetric fragment shows the
other poses it met.

The subsample ICP runs in one compiled kernel over all starts (exact
closest points by the k-d tree, each query seeded by the distance grid's
candidate when the index has one).  Cost: ``O(S I s log m)`` for ``S``
starts, ``I`` = :data:`SEED_ITERATIONS` and ``s`` subsample points (about
0.1-0.3 s for 459 starts of 64 points on a 2020s core).
"""

from __future__ import annotations

import time

import numpy as np

from morphoalign.registration.bijective.local import principal_axis_starts
from morphoalign.registration.bijective.qbnb import grid_rotations
from morphoalign.registration.fragment.closest import ModelIndex
from morphoalign.registration.fragment.icp import coarse_icp, icp
from morphoalign.registration.geometry import angle_between
from morphoalign.sampling import farthest_point_sampling

#: Points per axis of the rotation grids whose cube centres start the seed's ICP.
SEED_GRIDS = (3, 4)
#: Placements of the fragment's centroid: the model's centroid and this many less one farthest-point samples
#: of the model.
SEED_PLACEMENTS = 9
#: Fragment points (a farthest-point subsample) the starts' ICP uses.
SEED_POINTS = 64
#: Distinct subsample poses of each handedness refined with every fragment point.
SEED_REFINED = 3
#: Rotations closer than this (degrees) count as one pose when choosing the poses to refine.
REFINE_APART = 15.0


def seed_rotations(reflection: bool) -> np.ndarray:
    """Rotation starts of the seed: :func:`~morphoalign.registration.bijective.qbnb.grid_rotations` of :data:`SEED_GRIDS`."""
    return grid_rotations(SEED_GRIDS, reflection=reflection)


def seed_placements(Q: np.ndarray, count: int | None = None) -> np.ndarray:
    """Where the fragment's centroid starts: the model's centroid, then ``count - 1`` farthest-point samples of ``Q``.

    ``count`` defaults to :data:`SEED_PLACEMENTS`.
    """
    count = SEED_PLACEMENTS if count is None else int(count)
    centre = Q.mean(axis=0)[None]
    if count <= 1:
        return centre
    return np.concatenate([centre, Q[farthest_point_sampling(Q, min(count - 1, len(Q)))]])


def distinct_best(energies: np.ndarray, rotations: np.ndarray, count: int, apart: float = REFINE_APART) -> list[int]:
    """Rows of the ``count`` lowest ``energies`` whose rotations are pairwise more than ``apart`` degrees apart."""
    kept: list[int] = []
    for s in np.argsort(energies, kind="stable"):
        if len(kept) >= count:
            break
        if all(angle_between(rotations[k], rotations[s]) > apart for k in kept):
            kept.append(int(s))
    return kept


def seed(P: np.ndarray, Q: np.ndarray, index: ModelIndex, inliers: int, *, reflection: bool,
         deadline: float | None = None, poses: list | None = None):
    """The search's first incumbent ``(R, t, energy)``: the best of ICP from many starts.

    ``P`` is the centred fragment (``n x 3``), ``Q`` the model.  Trimmed
    ICP (:func:`~morphoalign.registration.fragment.icp.coarse_icp`) from
    every rotation of :func:`seed_rotations` at every placement of
    :func:`seed_placements`, on a farthest-point subsample of
    :data:`SEED_POINTS` points; then exact ICP with every point
    (:func:`~morphoalign.registration.fragment.icp.icp`) from the
    principal-axis starts and from the best :data:`SEED_REFINED` distinct
    subsample poses of each handedness (a mirrored fragment's reflected
    poses must not crowd out the rotations, nor the reverse).  After
    ``deadline`` (a ``time.perf_counter()`` value) no refinement is begun
    but the first.  Every refined pose is appended
    to ``poses`` as ``(energy, R, t)``.
    """
    def late() -> bool:
        return deadline is not None and time.perf_counter() > deadline

    n = len(P)
    centre = Q.mean(axis=0)
    starts = [(R0, centre) for R0 in principal_axis_starts(P, Q - centre, reflection=reflection)]
    if not late():
        sub = P[np.sort(farthest_point_sampling(P, min(n, SEED_POINTS)))]
        k_sub = max(1, int(round(inliers * len(sub) / n)))
        rotations = seed_rotations(reflection)
        placements = seed_placements(Q)
        R0 = np.repeat(rotations, len(placements), axis=0)
        t0 = np.tile(placements, (len(rotations), 1))
        # The grid's candidates (not exact closest points) are good enough to rank starts, at a tenth of the cost.
        R, t, energy = coarse_icp(sub, index, k_sub, R0, t0, exact=False)
        signs = np.sign(np.linalg.det(R))
        for sign in (1.0, -1.0) if reflection else (1.0,):
            rows = np.flatnonzero(signs == sign)
            starts += [(R[rows[s]], t[rows[s]]) for s in distinct_best(energy[rows], R[rows], SEED_REFINED)]
    best = None
    for R0, t0 in starts:
        if best is not None and late():
            break
        R, t, energy, _ = icp(P, index, R0, t0, inliers, deadline=deadline)
        if poses is not None:
            poses.append((energy, R, t))
        if best is None or energy < best[2]:
            best = (R, t, energy)
    return best
