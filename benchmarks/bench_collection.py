"""Aligning a whole collection: all 105 pairs of teeth15, locally and on a Dask LocalCluster.

Run:  .venv/bin/python benchmarks/bench_collection.py [--points 200] [--method qbnb] [--workers 1,2] [--append]
Writes benchmarks/results/collection.txt (machine description included);
on a small or shared machine use a lighter setting (--points 100, or
--method local).

Each configuration aligns the same collection into a fresh output folder, so
every pair is solved; wall time covers the whole ``align_collection`` call
(loading, sampling, pairs, synchronisation, exports) and, for worker
processes, their start-up. The solve time per pair is the mean of the
per-pair ``seconds`` stored by each run. The distance matrices of all runs
are compared byte for byte.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from machine import describe

from morphoalign.collection.run import align_collection, read_results

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "teeth15" / "meshes"
RESULTS = Path(__file__).parent / "results" / "collection.txt"


def _run(data: Path, out: Path, args, **backend) -> dict:
    t0 = time.perf_counter()
    summary = align_collection(data, out, points=args.points, method=args.method, quiet=True, **backend)
    wall = time.perf_counter() - t0
    result = read_results(out)
    solve = [p.seconds for p in result.pairs.values()]
    return {
        "wall": wall,
        "pairs": summary.pairs_total,
        "solve_mean": sum(solve) / len(solve),
        "solve_max": max(solve),
        "certified": sum(p.certified for p in result.pairs.values()),
        "distances": (out / "distances.csv").read_bytes(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DATA, help="folder of meshes (default: teeth15)")
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--method", choices=["qbnb", "local"], default="qbnb")
    parser.add_argument("--workers", default="1,2", help="comma-separated local worker counts")
    parser.add_argument("--dask-workers", type=int, default=2, help="LocalCluster workers (0: skip)")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--append", action="store_true", help="add to the results file instead of replacing it")
    args = parser.parse_args()
    if not args.data.is_dir():
        sys.exit(f"{args.data}: not found (the benchmark needs the teeth15 meshes)")

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for w in [int(x) for x in args.workers.split(",")]:
            rows.append((f"local, {w} worker(s)", _run(args.data, Path(tmp) / f"w{w}", args, workers=w)))
            print(rows[-1][0], f"{rows[-1][1]['wall']:.1f} s", flush=True)
        if args.dask_workers:
            from dask.distributed import LocalCluster

            t0 = time.perf_counter()
            with LocalCluster(n_workers=args.dask_workers, threads_per_worker=1, processes=True,
                              host="127.0.0.1", dashboard_address=None) as cluster:
                started = time.perf_counter() - t0
                label = f"dask LocalCluster, {args.dask_workers} worker process(es)"
                rows.append((label, _run(args.data, Path(tmp) / "dask", args, scheduler=cluster.scheduler_address)))
                print(rows[-1][0], f"{rows[-1][1]['wall']:.1f} s", flush=True)

    base = rows[0][1]
    same = all(r["distances"] == base["distances"] for _, r in rows)
    lines = [
        "# bench_collection: all pairs of a collection through align_collection",
        describe(),
        f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())} (a shared machine inflates times)",
        f"data: {args.data.resolve()}",
        f"settings: points={args.points} method={args.method} rtol=1e-4 reflection=True sampling=surface",
        f"pairs: {base['pairs']}",
        "",
        f"{'configuration':<42} {'wall s':>8} {'s/pair':>8} {'speed-up':>8} {'solve s/pair (mean, max)':>26} certified",
    ]
    for label, r in rows:
        lines.append(
            f"{label:<42} {r['wall']:8.1f} {r['wall'] / r['pairs']:8.3f} {base['wall'] / r['wall']:8.2f} "
            f"{r['solve_mean']:12.3f} {r['solve_max']:12.3f} {r['certified']:>5}/{r['pairs']}"
        )
    if args.dask_workers:
        lines.append(f"(LocalCluster start-up, not in its wall time: {started:.1f} s)")
    lines.append(f"distances.csv identical across configurations: {same}")
    text = "\n".join(lines) + "\n"
    args.results.parent.mkdir(parents=True, exist_ok=True)
    if args.append and args.results.exists():
        text = args.results.read_text() + "\n" + text
    args.results.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
