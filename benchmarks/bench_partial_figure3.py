"""RPM-HTB's convergence (Lian & Zuo, Figure 3) on a molar, beside qBnB's on the same instance.

The paper's setting: the separate outliers and inliers test at outlier-to-data
ratio 0.3, ``n_p`` the true inlier count, initial ranges ``[r_gt - D, r_gt + D]``
and ``[t_gt - D, t_gt + D]`` (unit-sized coordinates) for ``D`` = 0.5, 1, 1.5;
the upper and lower bounds after each iteration (one bisection).  Here on
teeth15 molar 001 (``n`` = 50 surface FPS points), with noise of 0.01 RMS
radii on the scene so that the optimum is not an exact match.  qBnB on the same clouds
(its own full search space) is run to rtol 1e-4 to show the gap that RPM-HTB's
depth stop leaves and that qBnB closes.

Run ``.venv/bin/python benchmarks/bench_partial_figure3.py``; writes
``benchmarks/results/partial_figure3.txt`` and ``partial_figure3.png``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from bench_partial import molar_clouds
from machine import describe
from scipy.spatial.transform import Rotation

from morphoalign.registration.partial.align import RESOLUTION
from morphoalign.registration.partial.search import partial_search
from morphoalign.registration.rpm_htb.rigid import rpm_htb_search, unit_scale
from morphoalign.synthetic.damage import protocol_pair

ROOT = Path(__file__).resolve().parents[1]
N = 50
MARGINS = (0.5, 1.0, 1.5)
#: Gaussian noise added to the scene (RMS radii).
NOISE = 0.01


def main() -> None:
    cloud = molar_clouds(N, 1)[0]
    rng = np.random.default_rng(3)
    pair = protocol_pair(cloud, rng, "separate", 0.3)
    # a little noise, so that the optimum is not an exact match (E* > 0)
    pair.scene += NOISE * float(np.sqrt(np.mean(np.sum(cloud**2, axis=1)))) * rng.normal(size=pair.scene.shape)
    k = pair.inliers
    cx, cy = pair.model.mean(axis=0), pair.scene.mean(axis=0)
    X, Y = pair.model - cx, pair.scene - cy
    scale = unit_scale(X, Y)
    r_gt = Rotation.from_matrix(pair.rotation).as_rotvec()
    t_gt = (pair.rotation @ cx + pair.translation - cy) / scale  # the truth in unit-sized coordinates
    lines = ["RPM-HTB convergence (Figure 3 of Lian & Zuo) on teeth15 molar 001 (benchmarks/bench_partial_figure3.py)",
             f"separate outliers, ratio 0.3, noise {NOISE} RMS radii, n = {N}, n_p = {k} (the true overlap), "
             "grid 150, max depth 10;",
             "energies in the units of the unit-centroid-size molar; gap = upper - lower.", "", describe(), ""]
    runs = {}
    for margin in MARGINS:
        t0 = time.perf_counter()
        result = rpm_htb_search(X, Y, k, rotation_box=(r_gt - margin, r_gt + margin),
                                translation_box=(t_gt - margin, t_gt + margin))
        seconds = time.perf_counter() - t0
        runs[f"RPM-HTB D={margin:g}"] = result
        error = pair.registration_error(result.rotation, cy - result.rotation @ cx + result.translation)
        lines.append(f"RPM-HTB D={margin:g}: upper {result.energy:.6g} lower {result.lower_bound:.6g} "
                     f"gap {result.energy - result.lower_bound:.3g} ({result.stop_reason}, "
                     f"{len(result.history)} iterations, {result.evaluations} boxes, {seconds:.1f} s), "
                     f"registration error {error:.3g}")
    t0 = time.perf_counter()
    atol = RESOLUTION * float(np.sum(X * X) + np.sum(Y * Y))
    q = partial_search(X, Y, k, reflection=False, atol=atol, deadline=time.perf_counter() + 300)
    seconds = time.perf_counter() - t0
    runs["qBnB (whole space)"] = q
    error = pair.registration_error(q.rotation, cy - q.rotation @ cx + q.translation)
    lines.append(f"qBnB (whole space, rtol 1e-4): upper {q.energy:.6g} lower {q.lower_bound:.6g} "
                 f"gap {q.energy - q.lower_bound:.3g} ({q.stop_reason}, {len(q.history)} rounds, "
                 f"{q.evaluations} solves + {q.screened} screened, {seconds:.1f} s), registration error {error:.3g}")
    text = "\n".join(lines)
    (ROOT / "benchmarks" / "results" / "partial_figure3.txt").write_text(text + "\n")
    print(text)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(runs), figsize=(3.3 * len(runs), 5.4), squeeze=False)
    for c, (name, result) in enumerate(runs.items()):
        it = np.arange(1, len(result.history) + 1)
        axes[0, c].plot(it, [h[1] for h in result.history])
        axes[1, c].plot(it, [h[2] for h in result.history])
        axes[0, c].set_title(name, fontsize=9)
        axes[1, c].set_xlabel("iteration" if name.startswith("RPM") else "round")
    axes[0, 0].set_ylabel("upper bound")
    axes[1, 0].set_ylabel("lower bound")
    fig.tight_layout()
    fig.savefig(ROOT / "benchmarks" / "results" / "partial_figure3.png", dpi=110)


if __name__ == "__main__":
    sys.exit(main())
