"""A whole study: the 55-molar collection at n = 200, single pairs at n = 500 and 1,000, dense landmarks.

The quantities of the speed targets, in one results file:

1. the 55-molar collection (``../shared/data/teeth15`` + ``pnas40``, 1,485
   pairs) through ``align_collection`` at ``--points`` (200) with
   ``--workers`` (2) processes: total wall time, pairs per second, per-pair
   seconds (median, p99, worst) and the certified count;
2. the dense-landmark mode on that run's folder (``--landmarks`` 1,024;
   :func:`bench_dense_landmarks.dense_run`): the extra time over the plain run;
3. single pairs at ``--single`` sizes (500 and 1,000), ``--threads`` (2)
   threads inside the pair, as when a pair runs alone
   (:func:`bench_profile.single_pairs`): median and worst seconds, solves.

Targets (2-core machine, rtol 1e-4): collection <= 150 s, a pair at
n = 1,000 <= 10 s median, dense landmarks <= 20% extra.  The load average
at the start and the end is recorded: on a shared machine the times are
upper bounds of what the code needs.

Run ``python benchmarks/bench_study.py [--title TEXT]``; appends to
``benchmarks/results/study.txt``.  Exits 0 with a message when the data are absent.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from bench_dense_landmarks import dense_run
from bench_profile import DATA, FOLDERS, collection_paths, load_collection, single_pairs
from machine import append_results, describe, load_average

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "study.txt"
TARGET_COLLECTION_S = 150.0
TARGET_PAIR_1000_S = 10.0
TARGET_DENSE_EXTRA = 0.20


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--landmarks", type=int, default=1024)
    parser.add_argument("--single", type=int, nargs="*", default=[500, 1000])
    parser.add_argument("--pairs", type=int, default=4, help="single pairs per size (at most 2 at n = 1,000)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--title", default="")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    paths = collection_paths()
    if paths is None:
        print(f"skipped: {DATA}/{{{','.join(FOLDERS)}}}/meshes not found")
        return 0
    lines = ([f"=== {args.title} ==="] if args.title else []) + [
        "Study benchmark (benchmarks/bench_study.py); the machine is shared with other work, so every time",
        "is an upper bound of what the code needs on it alone.", "", describe(),
        f"load average at the start: {load_average()}", ""]
    if args.single:
        lines += single_pairs(load_collection(paths, max(args.single)), args.single, args.pairs, args.threads, {})
        lines.append(f"load average after the single pairs: {load_average()}")
        lines.append("")
    run = dense_run([DATA / folder / "meshes" for folder in FOLDERS], args.points, args.landmarks, args.workers)
    seconds = run.pair_seconds
    lines += [
        f"Collection: align_collection, {run.specimens} specimens, {run.pairs} pairs, --points {run.points}, "
        f"{run.workers} worker processes",
        f"  wall {run.plain_seconds:.1f} s ({run.plain_seconds / 60:.2f} min; target {TARGET_COLLECTION_S:.0f} s), "
        f"{run.pairs / run.plain_seconds:.2f} pairs/s; per pair: median {np.median(seconds):.3f} s, "
        f"p99 {np.quantile(seconds, 0.99):.3f} s, worst {seconds.max():.3f} s; certified {run.certified}/{run.pairs}",
        f"Dense landmarks (target <= {100 * TARGET_DENSE_EXTRA:.0f}% extra):"]
    lines += [f"  {line}" for line in run.lines()]
    append_results(args.out, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
