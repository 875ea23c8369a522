"""Fragments of real molars at the command line's defaults: the outer bound isotropic, or each cube's own.

The protocol of the fragment targets: real molars (teeth15 and pnas40) cut
by a random plane keeping 20, 30, 50 and 70% of the surface (the meshes are
evenly meshed, so a quantile of the vertices is a share of the area), the
mesh of the kept part sampled to 200 points (``sample_surface``, as
``morphoalign fit``), noise of 0.5% of the model's size (its largest extent)
added, moved by a random rotation and translation; one 50% fragment
mirrored (reflections allowed, as by default).  The model is what ``fit``
builds from the mesh (``model_cloud``: the vertices plus a dense surface
sample).  Each fit uses ``fit``'s defaults (rtol 1e-4, the look-up budget
``MAX_LOOKUPS``, reflections allowed, two threads).

Side by side in one run, the same code with ``ANISOTROPIC`` off (every
rotation cube of half-edge ``h`` bounded by ``Delta_R(h)``) and on (each cube
by the smaller of that and its own anisotropic bound); inner searches from
the parent's leaves in both (``INHERIT_LEAVES``, measured against searches from
the root in an earlier run: 2.4x).  Reported per fit: seconds (the model's index
prebuilt, not counted), whether certified, translation boxes, the angle of
the fitted rotation from the true one, and the energy of the best distinct
other pose over the fit's (a ratio near 1 marks a fragment that is nearly
symmetric under closest points).  Writes
``benchmarks/results/fragment_real.txt``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine import describe, write_results  # noqa: E402

import morphoalign.registration.fragment.fit as fitting  # noqa: E402
from morphoalign.collection.fragments import model_cloud, read_shape  # noqa: E402
from morphoalign.registration.fragment.closest import build_model_index  # noqa: E402
from morphoalign.registration.geometry import angle_between  # noqa: E402
from morphoalign.sampling import sample_surface  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results"
CONFIGURATIONS = (("isotropic", False), ("anisotropic", True))
TEETH = (("teeth15", "001"), ("teeth15", "005"), ("pnas40", "D09_sas"))
FRACTIONS = (0.2, 0.3, 0.5, 0.7)
POINTS = 200
NOISE = 0.005
WORKERS = 2


def fragment(shape, fraction: float, rng: np.random.Generator, *, mirrored: bool = False):
    """``(points, R_true)``: a plane cut of ``shape`` keeping ``fraction`` of it, sampled, noisy, moved."""
    V, faces = np.asarray(shape.points, dtype=float), np.asarray(shape.faces)
    u = rng.normal(size=3)
    side = (V - V.mean(0)) @ u
    kept = faces[np.all(side[faces] <= np.quantile(side, fraction), axis=1)]
    part = trimesh.Trimesh(V, kept, process=False)
    part.remove_unreferenced_vertices()
    points = sample_surface(np.asarray(part.vertices), np.asarray(part.faces), POINTS, seed=0)
    size = float(np.max(np.ptp(V, axis=0)))
    points = points + rng.normal(size=points.shape) * NOISE * size
    R = Rotation.random(random_state=rng).as_matrix()
    if mirrored:
        R = R @ np.diag([-1.0, 1.0, 1.0])
    return points @ R.T + rng.normal(size=3) * size, R


def main() -> None:
    problems = []
    for folder, tooth in TEETH:
        shape = read_shape(DATA / folder / "meshes" / f"{tooth}.off")
        Q = model_cloud(shape)
        index = build_model_index(Q)
        for fraction in FRACTIONS:
            rng = np.random.default_rng(int(100 * fraction) + len(problems))
            points, R = fragment(shape, fraction, rng)
            problems.append((f"{folder} {tooth} {int(fraction * 100)}%", Q, index, points, R))
        if folder == "teeth15" and tooth == "001":
            points, R = fragment(shape, 0.5, np.random.default_rng(99), mirrored=True)
            problems.append((f"{folder} {tooth} 50% mirrored", Q, index, points, R))
    first = problems[0]
    fitting.fit_fragment(first[3][:20], first[1], index=first[2], time_limit=2)  # compile first
    lines = ["fit_fragment on plane-cut real molars at fit's defaults: the outer bound isotropic against each cube's "
             "own (anisotropic), side by side", "", describe(), "",
             f"{POINTS} points sampled from the kept mesh, noise {NOISE:.1%} of the model's size, rtol 1e-4, "
             f"max_lookups {fitting.MAX_LOOKUPS:.0e}, reflections allowed, {WORKERS} threads; model index prebuilt.", "",
             f"{'fragment':<28}{'search':<15}{'seconds':>8}{'certified':>10}{'boxes':>11}{'degrees':>9}"
             f"{'alt/E':>7}  verdict"]
    seconds: dict[str, list[float]] = {label: [] for label, _ in CONFIGURATIONS}
    certified: dict[str, list[bool]] = {label: [] for label, _ in CONFIGURATIONS}
    for name, Q, index, points, R_true in problems:
        for label, anisotropic in CONFIGURATIONS:
            fitting.ANISOTROPIC = anisotropic
            began = time.perf_counter()
            fit = fitting.fit_fragment(points, Q, index=index, workers=WORKERS)
            elapsed = time.perf_counter() - began
            seconds[label].append(elapsed)
            certified[label].append(fit.certified)
            degrees = angle_between(fit.rotation, R_true.T) if fit.is_reflection == (np.linalg.det(R_true) < 0) \
                else float("nan")
            ratio = min((a.energy for a in fit.alternatives), default=float("inf")) / fit.energy
            lines.append(f"{name:<28}{label:<15}{elapsed:>8.2f}{'yes' if fit.certified else 'no':>10}"
                         f"{fit.evaluations:>11d}{degrees:>9.2f}{ratio:>7.2f}  {fit.verdict[:60]}")
            print(lines[-1], flush=True)
    fitting.ANISOTROPIC = True
    lines.append("")
    for label, _ in CONFIGURATIONS:
        values = seconds[label]
        lines.append(f"{label:<15} {sum(certified[label])} of {len(values)} certified; median {statistics.median(values):.2f}"
                     f" s, worst {max(values):.2f} s")
    (first, _), (second, _) = CONFIGURATIONS
    both = [k for k in range(len(problems)) if certified[first][k] and certified[second][k]]
    if both:
        ratios = [seconds[first][k] / seconds[second][k] for k in both]
        lines.append(f"where both certified ({len(both)}): time {first} / {second} median "
                     f"{statistics.median(ratios):.2f}x, range {min(ratios):.2f}-{max(ratios):.2f}x")
    lines += ["",
              "degrees: fitted rotation against the true one (nan: wrong handedness); alt/E: energy of the best other "
              "distinct pose over the fit's (near 1: nearly symmetric); a fit not certified stopped at the budget."]
    write_results(RESULTS / "fragment_real.txt", lines)


if __name__ == "__main__":
    main()
