"""The certified search's seed: auto3dgm's full local alignment against the subsample seed, side by side.

``align_pair(method="qbnb")`` seeds its search with a local alignment.  The
*full* seed is :func:`morphoalign.registration.bijective.local.align_local` (every
principal-axis start refined on all ``n`` points: what ``method="local"``
returns); the *subsample* seed is
:func:`morphoalign.registration.bijective.local.seed_alignment` (the starts refined on
farthest-point subsamples of ``SEED_SUBSAMPLE`` points, the best one again at
full size).  Both run in this one process on the same pairs, interleaved (the
order alternating from run to run), so the machine's load affects both alike.

Per run: seconds in the seed, wall and CPU seconds of the whole
``align_pair`` (tight bound, rtol 1e-4, ``--workers`` threads), assignment
solves (seed included), the certified energy and lower bound.  Both results
must be certified, and each one's energy must lie inside the other's
certified interval (both intervals hold the global minimum).

Pairs: :func:`bench_profile.spread_pairs` of the 55-molar collection
(``../shared/data/teeth15`` and ``pnas40``), surface FPS seed 0.

Run ``python benchmarks/bench_seed.py [--pairs 200:6 500:3 1000:2] [--repeats 2] [--workers 2]``;
appends to ``benchmarks/results/seed.txt``.  Exits 0 with a message when the data are absent.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import numpy as np
from bench_profile import centred, collection_paths, load_collection, spread_pairs
from machine import append_results, describe

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "seed.txt"


def timed_seed(function, clock: list):
    """``function`` wrapped to add its wall seconds to ``clock[0]``."""
    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            clock[0] += time.perf_counter() - t0
    return wrapper


def run_pair(P, Q, seed, workers: int) -> dict:
    """One ``align_pair`` with ``seed`` as its seeding function."""
    from morphoalign.registration import pair

    clock = [0.0]
    original = pair.seed_alignment
    pair.seed_alignment = timed_seed(seed, clock)
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        result = pair.align_pair(P, Q, rtol=1e-4, workers=workers)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        pair.seed_alignment = original
    return dict(seed=clock[0], wall=wall, cpu=cpu, solves=int(result.evaluations), energy=float(result.energy),
                lower=float(result.lower_bound), certified=bool(result.certified))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", nargs="*", default=["200:6", "500:3", "1000:2"], help="n:pairs per size")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    paths = collection_paths()
    if paths is None:
        print("bench_seed: ../shared/data/teeth15 or pnas40 missing; nothing to do")
        return 0
    from morphoalign.registration.bijective import local
    from morphoalign.registration.pair import align_pair

    seeds = {"full": functools.partial(local.seed_alignment, subsample=None), "subsample": local.seed_alignment}
    sizes = [tuple(int(x) for x in item.split(":")) for item in args.pairs]
    ids = [p.stem for p in paths]
    chosen = {n: spread_pairs(ids, count) for n, count in sizes}
    needed = {x for pairs in chosen.values() for pair in pairs for x in pair}
    clouds = load_collection([p for p in paths if p.stem in needed], n=max(n for n, _ in sizes))
    warm = np.random.default_rng(0).normal(size=(40, 3))
    align_pair(warm, warm[::-1] @ np.diag([1.0, -1.0, 1.0]))  # compile outside the timings

    lines = ["Seed of the certified search (benchmarks/bench_seed.py): align_pair, tight bound, rtol 1e-4, "
             f"{args.workers} threads;",
             f"full = align_local (auto3dgm, every start at full n); subsample = seed_alignment "
             f"(starts on {local.SEED_SUBSAMPLE}-point FPS subsamples, best {local.SEED_FULL_STARTS} at full n).",
             "Interleaved in one process, order alternating; times are medians over "
             f"{args.repeats} repeats; ratio = full / subsample (> 1: subsample faster).", "", describe(), ""]
    failures = 0
    turn = 0
    for n, _ in sizes:
        lines.append(f"n = {n}")
        lines.append(f"  {'pair':<20} {'seed s full/sub':>16} {'ratio':>6} {'pair wall s full/sub':>21} {'ratio':>6} "
                     f"{'cpu ratio':>9} {'solves full/sub':>16} {'energy full':>14} {'energy sub':>14} {'rel diff':>9}")
        pair_ratios, seed_ratios = [], []
        for a, b in chosen[n]:
            P, Q = centred(clouds[a][:n]), centred(clouds[b][:n])
            runs = {name: [] for name in seeds}
            for _ in range(args.repeats):
                order = list(seeds) if turn % 2 == 0 else list(seeds)[::-1]
                turn += 1
                for name in order:
                    runs[name].append(run_pair(P, Q, seeds[name], args.workers))
            med = {name: {key: float(np.median([r[key] for r in rs])) for key in ("seed", "wall", "cpu")}
                   for name, rs in runs.items()}
            full, sub = runs["full"][0], runs["subsample"][0]
            ok = all(r["certified"] for rs in runs.values() for r in rs) and \
                sub["energy"] >= full["lower"] * (1 - 1e-12) and full["energy"] >= sub["lower"] * (1 - 1e-12)
            failures += not ok
            seed_ratio = med["full"]["seed"] / med["subsample"]["seed"]
            pair_ratio = med["full"]["wall"] / med["subsample"]["wall"]
            seed_ratios.append(seed_ratio)
            pair_ratios.append(pair_ratio)
            lines.append(
                f"  {a + '-' + b:<20} {med['full']['seed']:7.3f}/{med['subsample']['seed']:<7.3f} {seed_ratio:6.2f} "
                f"{med['full']['wall']:10.3f}/{med['subsample']['wall']:<10.3f} {pair_ratio:6.3f} "
                f"{med['full']['cpu'] / med['subsample']['cpu']:9.3f} {full['solves']:>7d}/{sub['solves']:<8d} "
                f"{full['energy']:14.8g} {sub['energy']:14.8g} {(sub['energy'] - full['energy']) / full['energy']:9.1e}"
                + ("" if ok else "  NOT CERTIFIED OR INCONSISTENT"))
            print(lines[-1], flush=True)
        geo = float(np.exp(np.mean(np.log(pair_ratios))))
        lines.append(f"  geometric mean: seed ratio {float(np.exp(np.mean(np.log(seed_ratios)))):.2f}, "
                     f"pair wall ratio {geo:.3f} (range {min(pair_ratios):.3f}-{max(pair_ratios):.3f})")
        lines.append("")
    lines.append(f"certified and consistent: {'all' if not failures else f'{failures} pairs FAILED'}")
    append_results(RESULTS, lines)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
