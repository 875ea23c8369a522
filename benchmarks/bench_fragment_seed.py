"""The first incumbent of ``fit_fragment``: ICP placed at the model's centroid only, or also on the model's surface.

Side by side in one run, the same code with two settings of
``SEED_PLACEMENTS`` (:mod:`morphoalign.registration.fragment.seed`):

* ``centroid only`` (1): every ICP start puts the fragment's centroid on
  the model's centroid (the seed before placements);
* ``placements`` (the default): also at farthest-point samples of the model.

Problems: rows of ``bench_closest_point.py`` (Go-ICP's bunny demo at n = 500,
its noise protocol at sigma 0 and 0.05, the two teeth15 fragments, MSE
tolerance as there) and plane-cut fragments of real molars (teeth15 and
pnas40: 20 and 30% of the crown, 100 points, noise 0.2% of the size, a
random motion, MSE tolerance 1e-4 of the unit-scaled tooth as in
``closest_point.txt``), one thread, each fit limited to ``LIMIT`` seconds.
Reports the seed's energy and its rotation's distance from the truth (where
known), the fit's time, certificate and translation boxes.  Writes
``benchmarks/results/fragment_seed.txt``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_closest_point import DATA, RESULTS, _noisy, read_points  # noqa: E402
from machine import describe, write_results  # noqa: E402

import morphoalign.registration.fragment.seed as seeding  # noqa: E402
from morphoalign.io.meshes import load_mesh  # noqa: E402
from morphoalign.registration.fragment.closest import build_model_index  # noqa: E402
from morphoalign.registration.fragment.fit import fit_fragment  # noqa: E402
from morphoalign.registration.geometry import angle_between  # noqa: E402
from morphoalign.sampling import farthest_point_sampling  # noqa: E402

CONFIGURATIONS = (("centroid only", 1), ("placements", seeding.SEED_PLACEMENTS))
LIMIT = 60.0


def tooth_fragment(path: Path, fraction: float, rng: np.random.Generator, n: int = 100):
    """A unit-scaled molar, a plane cut keeping ``fraction`` of its vertices, moved: ``(model, data, R_true)``."""
    V = np.asarray(load_mesh(path).vertices, dtype=float)
    centre, scale = 0.5 * (V.min(0) + V.max(0)), 0.5 * float(np.max(np.ptp(V, axis=0)))
    V = (V - centre) / scale / 1.5
    u = rng.normal(size=3)
    side = (V - V.mean(0)) @ u
    part = V[side <= np.quantile(side, fraction)]
    fragment = _noisy(part[farthest_point_sampling(part, n)], 0.002, rng)
    R = Rotation.random(random_state=rng).as_matrix()
    return V, (fragment - fragment.mean(0)) @ R.T + rng.uniform(-0.1, 0.1, 3), R


def main() -> None:
    bunny = DATA / "goicp_bunny"
    model = read_points(bunny / "model_bunny.txt")
    view = read_points(bunny / "data_bunny.txt")
    view = view[np.random.default_rng(0).permutation(len(view))]
    bunny_index = build_model_index(model)
    problems = [("bunny demo n=500", model, bunny_index, view[:500], 1e-3, None)]
    for sigma in (0.0, 0.05):
        rng = np.random.default_rng(100)
        problems.append((f"bunny noise {sigma}", model, bunny_index,
                         _noisy(view[rng.permutation(len(view))[:100]], sigma, rng), 1e-3, None))
    teeth = [("teeth15", "001", 0.3), ("teeth15", "003", 0.7)]
    teeth += [(folder, tooth, fraction) for folder, tooth in (("teeth15", "005"), ("teeth15", "010"),
                                                              ("pnas40", None)) for fraction in (0.2, 0.3)]
    for folder, tooth, fraction in teeth:
        meshes = sorted((DATA / folder / "meshes").glob("*.off"))
        path = meshes[0] if tooth is None else DATA / folder / "meshes" / f"{tooth}.off"
        rng = np.random.default_rng(int(tooth) if tooth and tooth.isdigit() else 7)
        V, data, R = tooth_fragment(path, fraction, rng)
        problems.append((f"{folder} {path.stem} {int(fraction * 100)}%", V, build_model_index(V), data, 1e-4, R))
    fit_fragment(view[:20], model, atol=0.02, index=bunny_index, time_limit=5, reflection=False)  # compile first
    lines = ["fit_fragment: the first incumbent (seed), centroid placement only against placements on the model, "
             "side by side", "", describe(), "",
             f"rotations only (as Go-ICP), atol = MSE tolerance x n, rtol 0; each fit limited to {LIMIT:.0f} s, one "
             "thread; model grids 128^3 prebuilt (not counted).", "",
             f"{'problem':<22}{'seed':<15}{'seed s':>8}{'seed E':>11}{'seed deg':>10}{'fit s':>8}{'energy':>11}"
             f"{'certified':>10}{'boxes':>11}"]
    for name, Q, index, data, mse, R_true in problems:
        for label, placements in CONFIGURATIONS:
            seeding.SEED_PLACEMENTS = placements
            P = data - data.mean(axis=0)
            began = time.perf_counter()
            R_seed, _, seed_energy = seeding.seed(P, Q, index, len(P), reflection=False)
            seed_seconds = time.perf_counter() - began
            degrees = "" if R_true is None else f"{angle_between(R_seed, R_true.T):.1f}"
            began = time.perf_counter()
            fit = fit_fragment(data, Q, rtol=0.0, atol=mse * len(data), index=index, time_limit=LIMIT,
                               reflection=False, max_lookups=None)
            seconds = time.perf_counter() - began
            lines.append(f"{name:<22}{label:<15}{seed_seconds:>8.2f}{seed_energy:>11.4g}{degrees:>10}"
                         f"{seconds:>8.2f}{fit.energy:>11.4g}{'yes' if fit.certified else 'no':>10}"
                         f"{fit.evaluations:>11d}")
            print(lines[-1], flush=True)
    seeding.SEED_PLACEMENTS = CONFIGURATIONS[-1][1]
    lines += ["", "seed s: the seed alone; seed deg: its rotation's angle from the true one (degrees, where known);",
              "fit s: the whole fit (seed and search); boxes: translation boxes evaluated (n closest points each).",
              "A fit not certified stopped at the time limit."]
    write_results(RESULTS / "fragment_seed.txt", lines)


if __name__ == "__main__":
    main()
