"""Go-ICP's bunny protocols (the rows of ``closest_point.txt``): inner searches from the root or from the parent's leaves.

The same problems as ``bench_closest_point.py`` (Dym & Kovalsky 2019,
Figure 3, on Go-ICP's bunny): 100 points of the partial view with Gaussian
noise sigma 0.05 and 0.1 at the MSE tolerance 1e-3; 50 points at sigma 0.05
with the MSE tolerance 1e-3, with exact closest points (as that protocol) and
with the distance grid (the default; the certificate is on exact distances
either way); and the paper's row,
500 points at sigma 0.1.  Rotations only (as Go-ICP), ``rtol = 0`` and
``atol = MSE x n``, no look-up budget, each fit limited to ``LIMIT``
seconds, the model's index prebuilt (not counted), two threads.  Side by
side in one run: ``INHERIT_LEAVES`` off and on.  Go-ICP itself is run by
``bench_closest_point.py`` (a benchmark-only dependency).  Writes
``benchmarks/results/fragment_bunny.txt``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_closest_point import DATA, RESULTS, _noisy, read_points  # noqa: E402
from bench_fragment_real import CONFIGURATIONS, WORKERS  # noqa: E402
from machine import describe, write_results  # noqa: E402

import morphoalign.registration.fragment.fit as fitting  # noqa: E402
from morphoalign.registration.fragment.closest import build_model_index  # noqa: E402

LIMIT = 60.0


def main() -> None:
    bunny = DATA / "goicp_bunny"
    model = read_points(bunny / "model_bunny.txt")
    view = read_points(bunny / "data_bunny.txt")
    view = view[np.random.default_rng(0).permutation(len(view))]
    grid, exact = build_model_index(model), build_model_index(model, grid_size=None)
    problems = []
    for sigma in (0.05, 0.1):
        rng = np.random.default_rng(100)
        problems.append((f"noise sigma={sigma} n=100", _noisy(view[rng.permutation(len(view))[:100]], sigma, rng),
                         1e-3, grid))
    rng = np.random.default_rng(200)
    tolerance = _noisy(view[rng.permutation(len(view))[:50]], 0.05, rng)
    problems += [("tolerance 0.001 n=50 (exact)", tolerance, 1e-3, exact),
                 ("tolerance 0.001 n=50 (grid)", tolerance, 1e-3, grid)]
    rng = np.random.default_rng(100)
    problems.append(("paper: sigma=0.1 n=500", _noisy(view[rng.permutation(len(view))[:500]], 0.1, rng), 1e-3, grid))
    fitting.fit_fragment(view[:20], model, atol=0.02, index=grid, time_limit=5, reflection=False)  # compile first
    lines = ["fit_fragment on Go-ICP's bunny protocols: inner searches from the root against from the parent's leaves, "
             "side by side", "", describe(), "",
             f"rotations only, rtol 0, atol = MSE x n, no look-up budget, each fit limited to {LIMIT:.0f} s, {WORKERS} "
             "threads; model index prebuilt (grid 128^3, or exact closest points where marked).", "",
             f"{'problem':<30}{'search':<15}{'seconds':>8}{'certified':>10}{'boxes':>11}{'energy':>11}{'lower':>11}"]
    for name, data, mse, index in problems:
        for label, inherit in CONFIGURATIONS:
            fitting.INHERIT_LEAVES = inherit
            began = time.perf_counter()
            fit = fitting.fit_fragment(data, model, rtol=0.0, atol=mse * len(data), index=index, time_limit=LIMIT,
                                       reflection=False, max_lookups=None, workers=WORKERS)
            seconds = time.perf_counter() - began
            lines.append(f"{name:<30}{label:<15}{seconds:>8.2f}{'yes' if fit.certified else 'no':>10}"
                         f"{fit.evaluations:>11d}{fit.energy:>11.4g}{fit.lower_bound:>11.4g}")
            print(lines[-1], flush=True)
    fitting.INHERIT_LEAVES = True
    lines += ["", "boxes: translation boxes evaluated (n closest points each); a fit not certified stopped at the "
              "time limit."]
    write_results(RESULTS / "fragment_bunny.txt", lines)


if __name__ == "__main__":
    main()
