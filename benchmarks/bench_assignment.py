"""Benchmark of the linear-assignment kernel used by the qBnB evaluation.

Median time per solve at n = 50, 200, 500 for
``scipy.optimize.linear_sum_assignment``, the exact integer auction
(:func:`morphoalign.assignment.square.assign_inner_product` and
:func:`~morphoalign.assignment.square.linear_assignment`), warm starts from a
rotation perturbed by 0.001-0.1 rad, early-stopped solves, and
:func:`~morphoalign.assignment.square.dual_upper_bound`; all as ratios to scipy.

Clouds: farthest-point samples of the vertices of real molars from
``../shared/data/teeth15`` when present, else Gaussian random clouds; both
centred and scaled to unit Frobenius norm.  The benefit is
``B_ij = <R p_i, q_j>`` for a random rotation ``R``.

Run ``.venv/bin/python benchmarks/bench_assignment.py``; writes
``benchmarks/results/assignment.txt``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from machine import describe
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from morphoalign.assignment.square import (
    assign_inner_product,
    dual_bounds_nb,
    dual_upper_bound,
    linear_assignment,
    subsample_prices_nb,
)
from morphoalign.sampling import farthest_point_sampling

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "teeth15" / "meshes"
SIZES = (50, 200, 500)
PERTURBATIONS = (0.001, 0.01, 0.03, 0.1)
GAPS = (1e-2, 1e-3, 1e-4, 1e-6)  # in units of F (twice the benefit gap)
INSTANCES = 6


def read_off_vertices(path: Path) -> np.ndarray:
    with open(path) as fh:
        assert fh.readline().strip() == "OFF"
        line = fh.readline()
        while line.startswith("#") or not line.strip():
            line = fh.readline()
        nv = int(line.split()[0])
        return np.loadtxt(fh, max_rows=nv, dtype=np.float64)[:, :3]


def fps(points: np.ndarray, k: int) -> np.ndarray:
    """Farthest-point sample of ``k`` rows, starting from the point farthest from the mean."""
    d = np.linalg.norm(points - points.mean(0), axis=1)
    idx = [int(np.argmax(d))]
    dist = np.linalg.norm(points - points[idx[0]], axis=1)
    for _ in range(k - 1):
        j = int(np.argmax(dist))
        idx.append(j)
        dist = np.minimum(dist, np.linalg.norm(points - points[j], axis=1))
    return points[idx]


def normalise(points: np.ndarray) -> np.ndarray:
    c = points - points.mean(0)
    return c / np.linalg.norm(c)


def clouds(n: int, count: int, rng) -> tuple[list[np.ndarray], str]:
    if DATA.is_dir():
        files = sorted(DATA.glob("*.off"))[:count]
        return [normalise(fps(read_off_vertices(f), n)) for f in files], "teeth15 vertex FPS"
    return [normalise(rng.normal(size=(n, 3))) for _ in range(count)], "Gaussian random"


def median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def scipy_max(X, Y):
    B = X @ Y.T
    r, c = linear_sum_assignment(B, maximize=True)
    return float(B[r, c].sum())


def main() -> None:
    rng = np.random.default_rng(12345)
    # Load the jit caches, then run for a second so that clock frequency and
    # allocator state settle before anything is timed.
    Xw = rng.normal(size=(200, 3))
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 1.0:
        assign_inner_product(Xw, Xw[::-1].copy())
        linear_assignment(Xw @ Xw.T)
        linear_sum_assignment(Xw @ Xw.T)
    lines = [describe(), ""]
    header = None
    for n in SIZES:
        cl, source = clouds(n, INSTANCES + 1, rng)
        header = source
        repeat = {50: 60, 200: 20, 500: 5}[n]
        rows: dict[str, list[float]] = {}
        extra: dict[str, list[float]] = {}
        extra_t: dict[str, list[float]] = {}

        def add(name, seconds, store=rows):
            store.setdefault(name, []).append(seconds)

        for k in range(INSTANCES):
            P, Q = cl[k], cl[k + 1]
            R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
            X = np.ascontiguousarray(P @ R.T)
            Y = np.ascontiguousarray(Q)
            C = -(X @ Y.T)
            add("scipy linear_sum_assignment", median_time(lambda: linear_sum_assignment(X @ Y.T, maximize=True), repeat))
            add("linear_assignment(C)", median_time(lambda: linear_assignment(C), repeat))
            add("assign_inner_product exact", median_time(lambda: assign_inner_product(X, Y), repeat))
            add("exact, 32-bit kernels", median_time(lambda: assign_inner_product(X, Y, precision="int32"), repeat))
            exact = assign_inner_product(X, Y)
            add("  phases (exact)", exact.phases, extra)
            truth = scipy_max(X, Y)
            for theta in PERTURBATIONS:
                axis = rng.normal(size=3)
                axis /= np.linalg.norm(axis)
                Rp = Rotation.from_rotvec(theta * axis).as_matrix() @ R
                Xp = np.ascontiguousarray(P @ Rp.T)
                parent = assign_inner_product(Xp, Y)
                add(f"warm prices+perm, {theta:g} rad",
                    median_time(lambda: assign_inner_product(X, Y, prices=parent.prices,
                                                             permutation=parent.permutation), repeat))
                add(f"warm prices only, {theta:g} rad",
                    median_time(lambda: assign_inner_product(X, Y, prices=parent.prices), repeat))
                add(f"dual_upper_bound gap (F units), {theta:g} rad",
                    2 * (dual_upper_bound(X, Y, parent.prices) - truth), extra)
                add(f"  after one dual sweep, {theta:g} rad",
                    2 * (dual_bounds_nb(X, Y, parent.prices, -np.inf, False)[1] - truth), extra)
                add(f"  phases warm prices+perm, {theta:g} rad",
                    assign_inner_product(X, Y, prices=parent.prices,
                                         permutation=parent.permutation).phases, extra)
            for g in GAPS:
                add(f"early stop, F gap {g:g}",
                    median_time(lambda: assign_inner_product(X, Y, target_gap=g / 2), repeat))
                add(f"early stop, F gap {g:g}, 64-bit kernels",
                    median_time(lambda: assign_inner_product(X, Y, target_gap=g / 2, precision="int64"), repeat))
            # Decisions one F-unit of 1e-3 either side of the truth.
            add("decide: discard (threshold max+5e-4)",
                median_time(lambda: assign_inner_product(X, Y, decide_below=truth + 5e-4), repeat))
            add("decide: keep (threshold max-5e-4)",
                median_time(lambda: assign_inner_product(X, Y, decide_below=truth - 5e-4), repeat))
            add("dual_upper_bound", median_time(lambda: dual_upper_bound(X, Y, exact.prices), repeat))
            add("dual bound, float32", median_time(lambda: dual_bounds_nb(X, Y, exact.prices, np.inf, True), repeat))
            add("dual bound + sweep", median_time(lambda: dual_bounds_nb(X, Y, exact.prices, -np.inf, False), repeat))
            add("dual bound + sweep, float32",
                median_time(lambda: dual_bounds_nb(X, Y, exact.prices, -np.inf, True), repeat))
            for m in (32, 64):
                if m < n:
                    rows_, cols_ = farthest_point_sampling(X, m), farthest_point_sampling(Y, m)

                    def coarse():
                        v, _ = subsample_prices_nb(X, Y, rows_, cols_, 0.0)
                        return dual_bounds_nb(X, Y, v, np.inf, True)[0]

                    add(f"subsample prices (m = {m}) + float32 bound", median_time(coarse, repeat))
                    add(f"subsample prices (m = {m}) bound gap (F units)", 2 * (coarse() - truth), extra)
            U = rng.random((n, n))  # the generic case, full rank
            add("uniform random C: scipy", median_time(lambda: linear_sum_assignment(U), repeat), extra_t)
            add("uniform random C: linear_assignment", median_time(lambda: linear_assignment(U), repeat), extra_t)
        base = float(np.median(rows["scipy linear_sum_assignment"]))
        lines.append(f"n = {n}  ({header}, {INSTANCES} rotated pairs, median over pairs of median of {repeat} solves)")
        for name, vals in rows.items():
            t = float(np.median(vals))
            lines.append(f"  {name:<44s} {t * 1e6:10.1f} us   x{base / t:6.2f} vs scipy")
        ubase = float(np.median(extra_t["uniform random C: scipy"]))
        for name, vals in extra_t.items():
            t = float(np.median(vals))
            lines.append(f"  {name:<44s} {t * 1e6:10.1f} us   x{ubase / t:6.2f} vs scipy on it")
        for name, vals in extra.items():
            lines.append(f"  {name:<44s} {float(np.median(vals)):10.3g}")
        lines.append("")
        print("\n".join(lines[-(len(rows) + len(extra) + len(extra_t) + 2):]), flush=True)
    text = "\n".join(lines)
    text = ("Linear assignment kernel benchmark (benchmarks/bench_assignment.py)\n"
            "ratios are scipy time / method time (>1 = faster than scipy); all times\n"
            "include the Python wrapper (input checks) and forming the matrix (the jitted\n"
            "entry points, for dual bounds, have no wrapper).\n"
            "Exact solves use the 64-bit kernels unless said; early stops at a coarse gap\n"
            "choose the 32-bit ones (precision='auto').\n"
            "F gap: target on F = |P|^2+|Q|^2-2*benefit, i.e. target_gap = gap/2.\n"
            "decide: decide_below at the true max benefit +/- 5e-4.\n\n") + text
    out = ROOT / "benchmarks" / "results" / "assignment.txt"
    out.write_text(text + "\n")
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
