"""The certified partial search, nested (rotation cubes, each with an inherited translation search) against the
six-dimensional search, side by side on the same instances in one run; the nested search also with its outer
bound isotropic (``nested.ANISOTROPIC`` off: ``Delta_R = 4 sin^2(theta/2) B`` alone).

1. The 3D synthetic protocol of ``bench_partial.py`` at n = 50 (instance 0 of
   every test and level, n_p = 1/2, 3/4 and 1/1 of the inliers), rotations
   only, 10 s per run.
2. Real damaged molars: ``../shared/data/pnas40`` meshes, some with 20-30%
   of the surface cut away by a plane (as ``bench_overlap_real.py`` makes
   them), moved, 30-point surface samples at unit centroid size, overlap 0.7,
   reflections allowed, 60 s per run.  The truth is the certified bijective
   alignment of the two intact meshes at 200 points.  Each pair's row ends
   with the energy of the truth's basin on the 30-point samples (the lowest
   of local refinements from the true rotation and 21 translations): where it
   is above the energy the search found, the sample's optimum is another pose,
   and no better incumbent would bring the search to the truth.

Writes ``results/partial_nested.txt``.  Run ``.venv/bin/python benchmarks/bench_partial_nested.py
[--variants six-dimensional nested-isotropic nested]`` (the columns, in that order; all three by default).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_overlap_real import CUT, DATA, cut  # noqa: E402
from bench_partial import PLAN, molar_clouds  # noqa: E402
from machine import describe, write_results  # noqa: E402

from morphoalign.io import load_mesh  # noqa: E402
from morphoalign.registration.pair import align_pair  # noqa: E402
from morphoalign.registration.partial import nested as nesting  # noqa: E402
from morphoalign.registration.partial import search as partial  # noqa: E402
from morphoalign.registration.partial.seed import refine_partial  # noqa: E402
from morphoalign.sampling import normalise, sample_specimen, sample_surface  # noqa: E402
from morphoalign.synthetic.damage import protocol_pair  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
#: (specimen, specimen) index pairs of the real study: damaged-intact, damaged-damaged, intact-intact.
REAL_PAIRS = ((3, 6), (1, 6), (3, 5), (0, 2))
#: Columns: (nested search, anisotropic outer bound) of each variant.
VARIANTS = {"six-dimensional": (False, True), "nested-isotropic": (True, False), "nested": (True, True)}


def solve(X, Y, k, variant: str, **options):
    partial.NESTED, nesting.ANISOTROPIC = VARIANTS[variant]
    start = time.perf_counter()
    result = partial.align_partial(X, Y, matches=k, **options)
    return result, time.perf_counter() - start


def row(result, seconds, extra=""):
    return f"{seconds:6.2f} s {'cert' if result.certified else 'open'} gap {result.relative_gap:8.2g}{extra}"


def synthetic(lines, variants):
    n, tests, _, fractions, limit = PLAN[0]
    cloud = molar_clouds(n, 1)[0]
    radius = float(np.sqrt(np.mean(np.sum(cloud**2, axis=1))))
    lines.append(f"1. Synthetic protocol, n = {n}, instance 0, rotations only, {limit:g} s per run "
                 "(error in RMS radii)")
    lines.append(f"   {'test':<12}{'level':>6}{'n_p':>6}   " + "   ".join(f"{v:<40}" for v in variants))
    totals = {v: [] for v in variants}
    for test, levels in tests.items():
        for level in levels:
            rng = np.random.default_rng(1000 * n + int(1000 * level))
            pair = protocol_pair(cloud, rng, test, level)
            for fraction in fractions:
                k = max(3, int(round(fraction * pair.inliers)))
                cells = []
                for variant in variants:
                    result, seconds = solve(pair.model, pair.scene, k, variant, reflection=False, time_limit=limit)
                    error = pair.registration_error(result.rotation, result.translation) / radius
                    cells.append(row(result, seconds, f" err {error:7.2g}"))
                    totals[variant].append((result.certified, seconds))
                lines.append(f"   {test:<12}{level:>6g}{fraction:>6g}   " + "   ".join(f"{c:<40}" for c in cells))
                print(lines[-1], flush=True)
    for variant in variants:
        cert = sum(c for c, _ in totals[variant])
        med = np.median([s for _, s in totals[variant]])
        lines.append(f"   {variant}: {cert} of {len(totals[variant])} certified, median {med:.2f} s")


def real(lines, variants):
    files = sorted(DATA.glob("*.off"))[:7]
    rng = np.random.default_rng(7)
    meshes, clouds, motions = [], [], []
    for i, f in enumerate(files):
        mesh = trimesh.load(f, process=False)
        part = cut(mesh, CUT[i], rng) if i in CUT else mesh.copy()
        R = Rotation.random(random_state=rng).as_matrix()
        part.apply_transform(np.block([[R, rng.normal(size=(3, 1)) * 5], [np.zeros((1, 3)), np.ones((1, 1))]]))
        meshes.append(load_mesh(f))
        clouds.append(normalise(sample_surface(part.vertices, part.faces, 30)).points)
        motions.append(R)
    lines.append("")
    lines.append("2. Real damaged molars (pnas40, * = 20-30% cut away by a plane), 30 points, overlap 0.7 (k = 21), "
                 "reflections, 60 s per run; degrees from the intact meshes' certified 200-point alignment")
    for a, b in REAL_PAIRS:
        P = sample_specimen(meshes[a], 200).points
        Q = sample_specimen(meshes[b], 200).points
        truth = motions[b] @ align_pair(P, Q).rotation @ motions[a].T
        cells = []
        for variant in variants:
            result, seconds = solve(clouds[a], clouds[b], 21, variant, time_limit=60)
            D = result.rotation @ truth.T
            angle = (f"{np.degrees(Rotation.from_matrix(D).magnitude()):6.1f} deg" if np.linalg.det(D) > 0
                     else "mirrored")
            cells.append(row(result, seconds, f" {angle}"))
        starts = [np.zeros(3)] + [np.random.default_rng(a * 10 + b).normal(size=3) * 0.3 for _ in range(20)]
        basin = min(refine_partial(clouds[a], clouds[b], 21, truth, t).energy for t in starts)
        cells.append(f"truth's basin E {basin:.4g} against found {result.energy:.4g}")
        name = f"{files[a].stem[:3]}{'*' if a in CUT else ''} - {files[b].stem[:3]}{'*' if b in CUT else ''}"
        lines.append(f"   {name:<12} " + " ".join(f"{v} {c:<40}" for v, c in zip(list(variants) + [""], cells)))
        print(lines[-1], flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="*", choices=sorted(VARIANTS), default=list(VARIANTS))
    variants = parser.parse_args(argv).variants
    lines = ["Partial search, nested against six-dimensional (benchmarks/bench_partial_nested.py)", "", describe(), ""]
    synthetic(lines, variants)
    if DATA.is_dir():
        real(lines, variants)
    write_results(RESULTS / "partial_nested.txt", lines)


if __name__ == "__main__":
    main()
