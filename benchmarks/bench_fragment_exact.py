"""The fit's exact closest points: by the k-d tree alone, or by the grid's cells for small balls, side by side.

Where a translation box's grid bracket is too wide, the fit refines it with
exact closest points.  Each query has the grid's candidate, so the model
points that can be nearer lie in a ball of known radius; for radii up to
``CELL_REACH`` grid spacings the fit scans the grid's cells holding them,
otherwise it descends the k-d tree.  ``CELL_REACH = 0`` is the tree alone.
Problems: fragments of ``bench_fragment_real.py`` (200 points, noise 0.5%,
fit's defaults) of three real molars, one thread so that the kernel's time
is not shared.  The results are the same (the same boxes, energies and
bounds); only the time differs.  Writes
``benchmarks/results/fragment_exact.txt``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_fragment_real import DATA, RESULTS, fragment  # noqa: E402
from machine import describe, write_results  # noqa: E402

import morphoalign.registration.fragment.fit as fitting  # noqa: E402
from morphoalign.collection.fragments import model_cloud, read_shape  # noqa: E402
from morphoalign.registration.fragment.closest import build_model_index  # noqa: E402

CASES = (("teeth15", "001", 0.3, 31), ("teeth15", "005", 0.5, 55), ("pnas40", "D09_sas", 0.2, 29),
         ("teeth15", "001", 0.7, 73))
CONFIGURATIONS = (("k-d tree", 0.0), ("cells", fitting.CELL_REACH))


def main() -> None:
    lines = ["fit_fragment's exact closest points: the k-d tree alone against the grid's cells for small balls, "
             "side by side", "", describe(), "",
             "200 points, noise 0.5% of the size, rtol 1e-4, reflections, no look-up budget, one thread; model index "
             "prebuilt.", "",
             f"{'fragment':<24}{'exact queries by':<18}{'seconds':>8}{'certified':>10}{'boxes':>11}{'energy':>12}"]
    ratios = []
    for folder, tooth, fraction, seed in CASES:
        shape = read_shape(DATA / folder / "meshes" / f"{tooth}.off")
        Q = model_cloud(shape)
        index = build_model_index(Q)
        points, _ = fragment(shape, fraction, np.random.default_rng(seed))
        fitting.fit_fragment(points[:20], Q, index=index, time_limit=2)  # compile first
        seconds = []
        for label, reach in CONFIGURATIONS:
            fitting.CELL_REACH = reach
            began = time.perf_counter()
            fit = fitting.fit_fragment(points, Q, index=index, workers=1, max_lookups=None)
            seconds.append(time.perf_counter() - began)
            lines.append(f"{folder + ' ' + tooth + ' ' + str(int(fraction * 100)) + '%':<24}{label:<18}"
                         f"{seconds[-1]:>8.2f}{'yes' if fit.certified else 'no':>10}{fit.evaluations:>11d}"
                         f"{fit.energy:>12.6g}")
            print(lines[-1], flush=True)
        ratios.append(seconds[0] / seconds[1])
    fitting.CELL_REACH = CONFIGURATIONS[-1][1]
    lines += ["", f"k-d tree / cells: {', '.join(f'{r:.2f}x' for r in ratios)}"]
    write_results(RESULTS / "fragment_exact.txt", lines)


if __name__ == "__main__":
    main()
