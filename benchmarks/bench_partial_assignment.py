"""Benchmark of the k-cardinality assignment kernel against scipy on the equivalent padded problem.

For ``n`` = 50, 100, 200 and ``k / n`` = 0.5, 0.75, 1: median time per solve of
:func:`morphoalign.assignment.partial.partial_assignment` and of
``scipy.optimize.linear_sum_assignment`` on the ``(2n - k)``-square matrix of
:func:`~morphoalign.assignment.partial.padded_cost_matrix` (padding time not
counted), on the costs the registration solves meet: ``C_ij = ||R x_i + t -
y_j||^2`` between a molar and a damaged copy of it (25% replaced by separate
outliers), at the true motion ("aligned") and at a random one ("random"),
and on uniform random matrices; plus the certified dual bound from the
prices of a nearby solve, and early-stopped solves (``decide_above`` below
the optimum).

Run ``.venv/bin/python benchmarks/bench_partial_assignment.py``; writes
``benchmarks/results/partial_assignment.txt``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from bench_assignment import median_time
from bench_partial import molar_clouds
from machine import describe
from scipy.optimize import linear_sum_assignment

from morphoalign.assignment.partial import padded_cost_matrix, partial_assignment, partial_dual_bound
from morphoalign.synthetic.crowns import random_rotation
from morphoalign.synthetic.damage import damaged_copy

ROOT = Path(__file__).resolve().parents[1]
SIZES = (50, 100, 200)
FRACTIONS = (0.5, 0.75, 1.0)
INSTANCES = 4
REPEAT = {50: 40, 100: 20, 200: 8}


def costs(X, Y, R, t):
    return np.ascontiguousarray((((X @ R.T + t)[:, None, :] - Y[None, :, :]) ** 2).sum(-1))


def main() -> None:
    rng = np.random.default_rng(2024)
    warm = rng.random((60, 60))
    partial_assignment(warm, 30)
    partial_dual_bound(warm, 30, np.zeros(60))
    lines = [describe(), ""]
    for n in SIZES:
        clouds = molar_clouds(n, INSTANCES)
        rows: dict[str, list[float]] = {}

        def add(name, value):
            rows.setdefault(name, []).append(value)

        for X in clouds:
            pair = damaged_copy(X, rng, removed=0.25, outliers="separate", noise=0.01)
            cases = {"aligned": costs(pair.model, pair.scene, pair.rotation, pair.translation),
                     "random": costs(pair.model, pair.scene, random_rotation(rng), pair.translation),
                     "uniform": np.ascontiguousarray(rng.random((n, n)))}
            for name, C in cases.items():
                for fraction in FRACTIONS:
                    k = int(round(fraction * n))
                    padded = padded_cost_matrix(C, k)
                    ours = median_time(lambda: partial_assignment(C, k), REPEAT[n])
                    scipy = median_time(lambda: linear_sum_assignment(padded), REPEAT[n])
                    add(f"{name:8s} k={fraction:4.2f}n  ours", ours)
                    add(f"{name:8s} k={fraction:4.2f}n  scipy padded", scipy)
                    add(f"{name:8s} k={fraction:4.2f}n  speed-up", scipy / ours)
                    if name == "aligned" and fraction == 0.75:
                        best = partial_assignment(C, k)
                        moved = costs(pair.model, pair.scene, pair.rotation, pair.translation + 0.001)
                        add("aligned  k=0.75n  dual bound, parent 0.001 away", median_time(
                            lambda: partial_dual_bound(moved, k, best.prices), REPEAT[n]))
                        exact = partial_assignment(moved, k).cost
                        add("aligned  k=0.75n  dual bound gap / optimum",
                            (exact - partial_dual_bound(moved, k, best.prices)) / exact)
                        add("aligned  k=0.75n  early stop at 0.9 x optimum", median_time(
                            lambda: partial_assignment(C, k, decide_above=0.9 * best.cost), REPEAT[n]))
            # rectangular: every scene point against half the model
            half = np.ascontiguousarray(cases["random"][: n // 2])
            k = n // 4
            add("random   (n/2 x n), k=n/4  ours", median_time(lambda: partial_assignment(half, k), REPEAT[n]))
            padded = padded_cost_matrix(half, k)
            add("random   (n/2 x n), k=n/4  scipy padded", median_time(lambda: linear_sum_assignment(padded), REPEAT[n]))
        lines.append(f"n = {n}  (teeth15 molars, surface FPS, {INSTANCES} instances, median of medians)")
        for name, values in rows.items():
            v = float(np.median(values))
            if "speed-up" in name:
                lines.append(f"  {name:<52s} x{v:7.2f}")
            elif "gap" in name:
                lines.append(f"  {name:<52s} {v:10.2e}")
            else:
                lines.append(f"  {name:<52s} {v * 1e6:10.1f} us")
        lines.append("")
        print("\n".join(lines[-len(rows) - 2:]), flush=True)
    text = ("k-cardinality assignment benchmark (benchmarks/bench_partial_assignment.py)\n"
            "ours: partial_assignment (successive shortest paths, certified dual bound included);\n"
            "scipy padded: linear_sum_assignment on the (n_x + n_y - k)-square equivalent (padding not timed).\n"
            "Times include the Python wrapper's input checks.\n\n") + "\n".join(lines)
    out = ROOT / "benchmarks" / "results" / "partial_assignment.txt"
    out.write_text(text + "\n")
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
