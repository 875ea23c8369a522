"""The first paper's 2-D claim: 50-point 2-D pairs, qBnB against Lipschitz BnB.

Dym & Kovalsky (2019) report 0.5 s for qBnB against 11 s for Lipschitz BnB
on a 50-point 2-D pair at accuracy 1e-6.  Here: the fish and the Chinese
character of ``../shared/data/rpm2d_prgls`` (model ``x1`` against the
deformed, rotated scenes ``y2a`` of the deformation and rotation tests),
each farthest-point sampled to 50 points, centred and scaled to unit
centroid size, aligned over O(2) with the ``tight`` and ``paper``
quasi-lower bounds and with the Lipschitz bound (a true lower bound: plain
BnB), every run to the same tolerance under the same evaluation budget.

Run: .venv/bin/python benchmarks/bench_bijective_2d.py [--points 50] [--rtol 1e-6]
Writes benchmarks/results/bijective_2d.txt (with the machine description).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from machine import describe
from scipy.io import loadmat

from morphoalign.registration.pair import align_pair
from morphoalign.sampling import farthest_point_sampling, normalise

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "rpm2d_prgls"
RESULTS = Path(__file__).parent / "results"
BOUNDS = ("tight", "paper", "lipschitz")
#: (shape, test, level, instance) of the pairs measured.
PAIRS = [(shape, test, level, 1) for shape in ("fish", "chinese") for test, level in (("def", 3), ("rot", 4), ("rot", 6))]


def sample_2d(points: np.ndarray, k: int) -> np.ndarray:
    """``k``-point farthest-point sample of a 2-D set, centred and at unit centroid size."""
    padded = np.column_stack([points, np.zeros(len(points))])
    chosen = farthest_point_sampling(padded, k)
    return normalise(padded[chosen]).points[:, :2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=50)
    parser.add_argument("--rtol", type=float, default=1e-6)
    parser.add_argument("--budget", type=int, default=2_000_000, help="evaluation budget of every run")
    args = parser.parse_args()
    if not DATA.is_dir():
        raise SystemExit(f"{DATA} is not available")
    lines = [
        "# 2-D rigid-bijective alignment: qBnB (tight, paper bounds) against Lipschitz BnB",
        describe(),
        f"points: {args.points}; rtol: {args.rtol}; budget: {args.budget} evaluations per run",
        "pair, bound, certified, energy, relative gap, evaluations, seconds, reflection",
    ]
    totals = {b: [0.0, 0] for b in BOUNDS}
    for shape, test, level, instance in PAIRS:
        data = loadmat(DATA / f"save_{shape}_{test}_{level}_{instance}.mat")
        P = sample_2d(np.asarray(data["x1"], dtype=float), args.points)
        Q = sample_2d(np.asarray(data["y2a"], dtype=float), args.points)
        align_pair(P, Q, max_evaluations=10)  # compile the kernels outside the timings
        for bound in BOUNDS:
            r = align_pair(P, Q, bound=bound, rtol=args.rtol, max_evaluations=args.budget)
            totals[bound][0] += r.seconds
            totals[bound][1] += r.evaluations
            lines.append(f"{shape}_{test}_{level}_{instance}, {bound}, {r.certified}, {r.energy:.8g}, "
                         f"{r.relative_gap:.2e}, {r.evaluations}, {r.seconds:.3f}, {r.is_reflection}")
    lines.append("")
    lines.append("bound, total seconds, total evaluations, seconds relative to tight")
    for bound in BOUNDS:
        lines.append(f"{bound}, {totals[bound][0]:.2f}, {totals[bound][1]}, "
                     f"{totals[bound][0] / max(totals['tight'][0], 1e-9):.1f}x")
    text = "\n".join(lines) + "\n"
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bijective_2d.txt").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
