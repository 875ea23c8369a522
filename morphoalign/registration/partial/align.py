"""The public face of the rigid partial solvers: clouds in, a :class:`~morphoalign.registration.result.PairAlignment`
out.

Both rigid partial searches (the certified qBnB of :mod:`morphoalign.registration.partial.search` and RPM-HTB,
:mod:`morphoalign.registration.rpm_htb.rigid`) take centred clouds of unit size and return a
:class:`~morphoalign.registration.partial.search.PartialSearch`; :func:`solve_partial` does what is common to
both: check the clouds and the number of matches, centre and normalise them, run the solver, and recompute the
energy of the returned ``(R, t, M)`` in the input's units.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from morphoalign.errors import ParameterError
from morphoalign.registration.geometry import normalising_scale
from morphoalign.registration.partial.fit import _cloud, partial_energy
from morphoalign.registration.result import OtherPose, PairAlignment, certify
from morphoalign.registration.search import Budget, check_search_options

#: Smallest certifiable gap relative to ``||X - xbar||^2 + ||Y - ybar||^2`` (the default ``atol``).
RESOLUTION = 1e-8


def matches_for(overlap: float, size: int) -> int:
    """``round(overlap * size)`` matches for an overlap fraction ``overlap`` in ``(0, 1]``."""
    if not 0.0 < overlap <= 1.0:
        raise ValueError(f"overlap must be in (0, 1], got {overlap}")
    return max(1, int(round(overlap * size)))


#: ``solver(Pn, Qn, k, atol_n, deadline) -> PartialSearch`` on the centred clouds of unit size.
PartialSolver = Callable[[np.ndarray, np.ndarray, int, float, "float | None"], object]


def check_spread(name: str, X: np.ndarray, centred: np.ndarray) -> None:
    """Refuse a cloud whose points all coincide (to the rounding of its centroid).

    Such a cloud leaves the rotation of a partial match undetermined and
    gives the search no scale to measure translations in (the constant
    ``B`` and the mean bound ``m`` of :class:`PartialBound` are both 0).
    The centroid of ``n`` points rounds by at most ``n eps max|x|`` per
    coordinate, so a spread within ``4 n eps max|x|`` is no spread.

    Raises
    ------
    ParameterError
        Naming ``name``.
    """
    size = float(np.max(np.abs(X))) if len(X) else 0.0
    if float(np.max(np.abs(centred), initial=0.0)) <= 4.0 * len(X) * np.finfo(np.float64).eps * size:
        raise ParameterError(name, "every point coincides; a partial match needs points that are not all the same")


def solve_partial(P, Q, solver: PartialSolver, *, matches: int | None, overlap: float | None, rtol: float,
                  atol: float | None, reflection: bool, time_limit: float | None, method: str, bound: str,
                  **budgets) -> PairAlignment:
    """Run a rigid partial ``solver`` on ``P``, ``Q`` and state its result in the input's units.

    The clouds are centred on their own means and divided by the power of
    two :func:`~morphoalign.registration.geometry.normalising_scale` (exact),
    the solver works there, and the returned motion maps ``P`` onto ``Q``:
    ``translation = qbar - R pbar + s t_n``.  The energy is recomputed from
    the returned ``(R, t, M)`` (:func:`~morphoalign.registration.partial.fit.partial_energy`)
    and the lower bound clamped to ``[0, energy]``; certified when
    ``energy - lower_bound <= max(atol, rtol * energy)``.

    Parameters
    ----------
    P, Q : array_like, shape (n, 3), (m, 3)
    solver : callable
        ``solver(Pn, Qn, k, atol_n, deadline)`` returning a
        :class:`~morphoalign.registration.partial.search.PartialSearch`.
    matches, overlap
        Exactly one: ``k``, or ``k = round(overlap min(n, m))``.
    rtol, atol, reflection, time_limit
        As :func:`morphoalign.registration.pair.align_pair`.
    method, bound : str
        Named on the result.
    **budgets
        Further options checked by :func:`~morphoalign.registration.search.check_search_options`.
    """
    start = time.perf_counter()
    deadline = Budget.start(time_limit=time_limit, now=start).deadline
    P = _cloud(P, "P")
    Q = _cloud(Q, "Q")
    if len(P) < 1 or len(Q) < 1:
        raise ValueError("P and Q must each hold at least one point")
    if (matches is None) == (overlap is None):
        raise ValueError("give exactly one of matches and overlap")
    k = matches_for(overlap, min(len(P), len(Q))) if matches is None else int(matches)
    if matches is not None and (k != matches or not 1 <= k <= min(len(P), len(Q))):
        raise ValueError(f"matches must be an integer in [1, {min(len(P), len(Q))}], got {matches!r}")
    check_search_options(rtol=rtol, atol=atol, time_limit=time_limit, **budgets)

    centroid_p, centroid_q = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - centroid_p, Q - centroid_q
    check_spread("P", P, Pc)
    check_spread("Q", Q, Qc)
    scale = normalising_scale(Pc, Qc) or 1.0
    Pn, Qn = Pc / scale, Qc / scale
    unit = scale * scale
    floor = RESOLUTION * float(np.sum(Pn * Pn) + np.sum(Qn * Qn))
    atol_n = floor if atol is None else atol / unit
    found = solver(Pn, Qn, k, atol_n, deadline)
    rotation, t_n, permutation = found.rotation, found.translation, found.permutation
    energy_n = partial_energy(Pn, Qn, rotation, t_n, permutation)
    # The certificate of the recomputed energy, in the normalised units (unit is a power of two: exact).
    cert = certify(None, energy_n, lower=found.lower_bound, rtol=rtol, atol=atol_n, stop_reason=found.stop_reason,
                   per_round=found.evaluations_per_round, seed_evaluations=found.seed_evaluations,
                   final_evaluations=found.final_evaluations)
    history = [(int(e), u * unit, lo * unit) for e, u, lo in found.history]
    return PairAlignment(
        rotation=rotation, translation=centroid_q - rotation @ centroid_p + scale * t_n,
        permutation=permutation, energy=cert.energy * unit, lower_bound=cert.lower_bound * unit, gap=cert.gap * unit,
        certified=cert.certified, is_reflection=bool(np.linalg.det(rotation) < 0), evaluations=cert.evaluations,
        evaluations_per_depth=list(cert.evaluations_per_round),
        seconds=time.perf_counter() - start, method=method, bound=bound, history=history,
        stop_reason=cert.stop_reason, tolerance=cert.tolerance * unit, reflection_allowed=bool(reflection),
        target_size=len(Q), seed_evaluations=cert.seed_evaluations, final_evaluations=cert.final_evaluations,
        alternatives=[OtherPose(rotation=R, translation=centroid_q - R @ centroid_p + scale * t, energy=e * unit,
                                angle=float(degrees))
                      for e, R, t, degrees in found.alternatives])
