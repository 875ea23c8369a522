"""Farthest-point sampling speed: 200 points from a 50,000-vertex mesh.

Run: .venv/bin/python benchmarks/bench_sampling.py
Writes benchmarks/results/sampling.txt.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import trimesh
from machine import describe

from morphoalign.sampling import (
    DENSE_SURFACE_POINTS,
    dense_surface_sample,
    farthest_point_sampling,
    sample_surface,
    sample_vertices,
)

RESULTS = Path(__file__).parent / "results" / "sampling.txt"


def _median_seconds(fn, repeats=7):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    # a bumpy sphere with ~50,000 vertices, unevenly meshed on purpose is not needed for speed
    mesh = trimesh.creation.icosphere(subdivisions=6)  # 40,962 vertices
    extra = trimesh.creation.icosphere(subdivisions=5)  # 10,242 vertices
    extra.vertices = extra.vertices * 0.3 + [1.5, 0, 0]
    mesh = trimesh.util.concatenate([mesh, extra])
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    farthest_point_sampling(v, 10)  # compile outside the timing
    rows = []
    for k in (50, 200, 1000):
        surf = _median_seconds(lambda: sample_surface(v, f, k))
        vert = _median_seconds(lambda: sample_vertices(v, k))
        rows.append((k, surf, vert))
    dense = _median_seconds(lambda: dense_surface_sample(v, f))
    lines = [
        "# Farthest-point sampling",
        describe(),
        f"mesh: {len(v)} vertices, {len(f)} triangles; dense surface sample {DENSE_SURFACE_POINTS} points",
        f"dense area-weighted sample alone: {dense * 1e3:.1f} ms",
        "k, surface FPS (ms), vertex FPS (ms), median of 7",
    ]
    lines += [f"{k}, {s * 1e3:.1f}, {t * 1e3:.1f}" for k, s, t in rows]
    text = "\n".join(lines) + "\n"
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
