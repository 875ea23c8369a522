"""The seed and the threads of ``fit_fragment``, before and after, side by side in one run.

Problems: rows of ``bench_closest_point.py`` (the same points, the same MSE
tolerance 1e-3, the same 90 s limit, the same prebuilt 128^3 grid), qBnB only:
Go-ICP's bunny demo at n = 500 and Figure 3(b)'s noise protocol (n = 100) at
sigma = 0 and 0.05.  Three configurations of the same code:

* ``before``: the first incumbent from ICP at the principal-axis starts only
  (``SEED_GRIDS = ()``), one thread: the fits of ``closest_point.txt``;
* ``seeded``: the default seed (ICP also from the rotation grids of
  ``SEED_GRIDS`` on a 64-point subsample, the best three refined), one thread;
* ``seeded, 2 threads``: the same with ``workers=2``.

The incumbent decides the search: every rotation cube is tested against it,
and certification needs ``lower >= incumbent - tolerance``.  Writes
``benchmarks/results/fragment_seed.txt``.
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
from machine import describe  # noqa: E402

import morphoalign.registration.fragment.fit as fragment  # noqa: E402
from morphoalign.registration.fragment.closest import build_model_index  # noqa: E402

CONFIGURATIONS = (("before", (), 1), ("seeded", fragment.SEED_GRIDS, 1), ("seeded, 2 threads", fragment.SEED_GRIDS, 2))
LIMIT = 90.0


def main() -> None:
    bunny = DATA / "goicp_bunny"
    model = read_points(bunny / "model_bunny.txt")
    view = read_points(bunny / "data_bunny.txt")
    view = view[np.random.default_rng(0).permutation(len(view))]
    index = build_model_index(model)
    problems = [("demo n=500", view[:500])]
    for sigma in (0.0, 0.05):
        rng = np.random.default_rng(100)
        problems.append((f"noise sigma={sigma} #0", _noisy(view[rng.permutation(len(view))[:100]], sigma, rng)))
    fragment.fit_fragment(view[:20], model, atol=0.02, index=index, time_limit=5, workers=2,
                          reflection=False)  # compile first
    lines = ["fit_fragment: first incumbent (seed) and threads, before and after, side by side", "", describe(), "",
             f"bunny model {len(model)} points, 128^3 grid prebuilt (not counted); MSE tolerance 1e-3 (atol = 1e-3 n); "
             f"each fit limited to {LIMIT:.0f} s.", "",
             f"{'problem':<22}{'configuration':<20}{'seconds':>9}{'seed energy':>13}{'energy':>10}{'lower':>10}"
             f"{'certified':>10}{'evaluations':>13}"]
    for name, data in problems:
        for label, grids, workers in CONFIGURATIONS:
            fragment.SEED_GRIDS = grids
            P = data - data.mean(axis=0)
            seed_energy = fragment.seed(P, model, index, len(P), reflection=False)[2]
            started = time.perf_counter()
            fit = fragment.fit_fragment(data, model, rtol=0.0, atol=1e-3 * len(data), index=index, time_limit=LIMIT,
                                        workers=workers, reflection=False, max_lookups=None)  # as before
            seconds = time.perf_counter() - started
            lines.append(f"{name:<22}{label:<20}{seconds:>9.2f}{seed_energy:>13.4g}{fit.energy:>10.4g}"
                         f"{fit.lower_bound:>10.4g}{'yes' if fit.certified else 'no':>10}{fit.inner_evaluations:>13d}")
            print(lines[-1], flush=True)
    lines += ["", "seconds: the fit alone (seed and search); evaluations: translation boxes (n closest points each).",
              "A fit not certified stopped at the time limit."]
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "fragment_seed.txt").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
