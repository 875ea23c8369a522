r"""Does a fitted fragment belong to its model?  The residual of a fit against what a piece of the model would leave.

A certified fit proves that no pose fits better; it does not prove that the
fragment is part of the model.  A fragment of another specimen (a molar of
another individual, the wrong tooth of a jaw) still has a best pose, found
and certified like any other, and its only mark is a residual larger than a
scan of the model itself would leave.

A piece of the model leaves its scan noise and, independently, the gap
between the model's surface and its points: a point of the surface lies
within about half the model's ``spacing`` (the median distance of a model
point to its nearest neighbour; a point of a triangle of edge ``a`` is within
``a / sqrt(3)`` of a corner, ``0.33 a`` in RMS) of the nearest model point.
Independent errors add in squares, so a fit whose RMS distance ``rmse``
exceeds

.. math:: \sqrt{(\text{FOREIGN\_SHARE} \cdot \text{size})^2 + (\text{spacing} / 2)^2}

(``size``: the model's largest extent) is reported as possibly foreign.
Measured on plane cuts of real molars (``benchmarks/bench_fragment_foreign.py``,
``results/fragment_foreign.txt``): a fragment fitted to its own molar with
noise of 0.5% of the size leaves 0.64-0.70% of the size; fitted to another
molar of the same collections scaled to the same size, 1.68-3.89%.  The share allows scan noise up to
about 1% of the size (a fragment's own samples are too few to measure its
noise apart from its shape).  Nothing here is proven, and the words say so.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: The scan noise a piece of the model may leave, as a share of the model's largest extent (module notes).
FOREIGN_SHARE = 0.015


def model_spacing(model) -> float:
    """Median distance of a model point to its nearest other point (its units; 0 for fewer than 2).  ``O(m log m)``."""
    Q = np.asarray(model, dtype=np.float64)
    if len(Q) < 2:
        return 0.0
    return float(np.median(cKDTree(Q).query(Q, 2)[0][:, 1]))


def foreign_threshold(model) -> float:
    """The RMS distance above which a fit to ``model`` (m x 3) is possibly foreign (module notes), model units."""
    Q = np.asarray(model, dtype=np.float64)
    return float(np.hypot(FOREIGN_SHARE * float(np.max(np.ptp(Q, axis=0))), model_spacing(Q) / 2.0))


def foreign_warning(rmse: float, model, *, proven: float | None = None) -> str:
    """The words for a fit whose residual ``rmse`` (model units) a piece of ``model`` would not leave, or ``""``.

    ``proven`` is the RMS distance the fit's certified lower bound proves
    for every pose (``sqrt(lower_bound / k)``): when it too exceeds the
    threshold, no pose brings the fragment that close, and the words say so;
    when it does not, they say that a closer pose is not ruled out (a fit
    stopped by its budget may not have found the pose).
    """
    size = float(np.max(np.ptp(np.asarray(model, dtype=np.float64), axis=0)))
    threshold = foreign_threshold(model)
    if size <= 0 or not rmse > threshold:
        return ""
    if proven is not None and proven > threshold:
        known = f"and no pose brings it closer than {100 * proven / size:.2g}% (proven)"
    elif proven is not None:
        known = "at the best pose found; a closer pose is not ruled out"
    else:
        known = "at this pose"
    return (f"the fragment lies {100 * rmse / size:.2g}% of the model's size from it (RMS), more than a piece of "
            f"this model would ({100 * threshold / size:.2g}%), {known}: it may be part of another specimen, worn "
            "or deformed beyond the model, or scanned with noise above about 1% of its size")
