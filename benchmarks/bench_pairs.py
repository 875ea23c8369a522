"""Pairwise alignment benchmark on the teeth15 molars: seconds, evaluations, energy per pair.

For every requested cloud size ``n`` and pair of specimens, runs
``align_pair`` with the tight and paper bounds (qBnB, certified to
``--rtol``) and the local method, and records one JSON line per run in
``--raw`` (appended as it goes, so an interrupted run resumes where it
stopped).  ``--summary`` then writes the table of medians / worst cases, the
number of pairs where the local method misses the certified optimum (and by
how much) and a description of the machine.

Examples
--------
All 105 pairs at n = 50 and the fixed 10-pair subset at n = 100 and 200::

    python benchmarks/bench_pairs.py --n 50 --pairs all
    python benchmarks/bench_pairs.py --n 100 200 --pairs 10
    python benchmarks/bench_pairs.py --summary

Run in the background (partial results survive)::

    nohup python benchmarks/bench_pairs.py --n 50 --pairs all > /tmp/bench.log 2>&1 &
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from machine import machine_facts

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "teeth15" / "meshes"
RESULTS = ROOT / "benchmarks" / "results"
RAW = RESULTS / "pairs.jsonl"
SUMMARY = RESULTS / "pairs.txt"
METHODS = ("tight", "paper", "local")


def all_pairs(ids: list[str]) -> list[tuple[str, str]]:
    return list(itertools.combinations(ids, 2))


def subset_pairs(ids: list[str], count: int) -> list[tuple[str, str]]:
    """A fixed, spread-out subset: every (105 // count)-th pair in lexicographic order."""
    pairs = all_pairs(ids)
    step = max(1, len(pairs) // count)
    return pairs[::step][:count]


def load_clouds(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    from morphoalign.io.meshes import load_mesh
    from morphoalign.sampling import sample_specimen

    files = sorted(DATA.glob("*.off"))
    return {f.stem: sample_specimen(load_mesh(f), n, mode="surface", seed=seed).points for f in files}


def done_keys(raw: Path) -> set[tuple]:
    keys = set()
    if raw.exists():
        for line in raw.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                keys.add((r["n"], r["a"], r["b"], r["method"], r["rtol"]))
    return keys


def run(ns: list[int], pair_spec: str, methods: list[str], rtol: float, raw: Path, workers: int,
        time_limit: float | None) -> None:
    from morphoalign.registration.pair import align_pair

    raw.parent.mkdir(parents=True, exist_ok=True)
    finished = done_keys(raw)
    # Compile the numba kernels outside the timings.
    warm = np.random.default_rng(0).normal(size=(12, 3))
    align_pair(warm, warm[::-1].copy(), workers=workers)
    for n in ns:
        clouds = load_clouds(n)
        ids = sorted(clouds)
        pairs = all_pairs(ids) if pair_spec == "all" else subset_pairs(ids, int(pair_spec))
        for a, b in pairs:
            for method in methods:
                key = (n, a, b, method, rtol)
                if key in finished:
                    continue
                kwargs = dict(method="local") if method == "local" else dict(bound=method)
                result = align_pair(clouds[a], clouds[b], rtol=rtol, workers=workers,
                                    time_limit=time_limit, **kwargs)
                record = {
                    "n": n, "a": a, "b": b, "method": method, "rtol": rtol, "workers": workers,
                    "seconds": result.seconds, "evaluations": result.evaluations,
                    "energy": result.energy, "lower_bound": result.lower_bound,
                    "certified": result.certified, "reflection": result.is_reflection,
                    "depths": len(result.evaluations_per_depth),
                    "load_average": os.getloadavg()[0],
                }
                with raw.open("a") as fh:
                    fh.write(json.dumps(record) + "\n")
                print(f"n={n} {a}-{b} {method:6s} {result.seconds:7.3f} s  {result.evaluations:6d} ev  "
                      f"E={result.energy:.6f}  cert={result.certified}", flush=True)


ABLATIONS = {
    # name: SearchOptions keyword arguments (qbnb.SearchOptions), plus workers.
    "default": {},
    "no-screening": dict(screen=False),
    "no-warm-start": dict(warm_start=False),
    "no-early-decisions": dict(early_decisions=False),
    "exact-kept-cubes": dict(gap_fraction=0.0),
    "stop-when-kept": dict(stop_when_kept=True),
    "polish-incumbent": dict(polish_iterations=20),
    "no-parking": dict(park_settled=False),
    "plain (exact cold solves)": dict(screen=False, warm_start=False, early_decisions=False,
                                      gap_fraction=0.0),
    "default, workers=2": {"workers": 2},
}


def ablation(ns: list[int], count: int, rtol: float, out: Path) -> str:
    """Each evaluation idea switched off in turn, on the fixed subset of pairs (tight bound)."""
    from morphoalign.registration.bijective.local import align_local
    from morphoalign.registration.bijective.qbnb import SearchOptions, qbnb_search

    warm = np.random.default_rng(0).normal(size=(12, 3))
    for workers in (1, 2):
        qbnb_search(warm, warm[::-1].copy(), workers=workers)
    lines = [f"Ablation (tight bound, rtol={rtol}, fixed subset of {count} pairs; qBnB search only, seeded",
             "by the local method; CPU = process time, which on a shared machine is steadier than wall time)",
             "machine: " + json.dumps(machine_facts()),
             f"{'n':>4} {'variant':28} {'median wall s':>13} {'median cpu s':>12} {'max wall s':>10} "
             f"{'median solves':>13} {'median screened':>15}"]
    for n in ns:
        clouds = load_clouds(n)
        pairs = subset_pairs(sorted(clouds), count)
        seeds = {k: align_local(clouds[k[0]], clouds[k[1]]).rotation for k in pairs}
        for name, kwargs in ABLATIONS.items():
            kwargs = dict(kwargs)
            workers = kwargs.pop("workers", 1)
            options = SearchOptions(**kwargs)
            wall, cpu, solves, screened = [], [], [], []
            for a, b in pairs:
                t0, c0 = time.perf_counter(), time.process_time()
                search = qbnb_search(clouds[a], clouds[b], rtol=rtol, incumbent_rotation=seeds[(a, b)],
                                     workers=workers, options=options)
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                solves.append(search.evaluations)
                screened.append(search.screened)
                assert search.certified
            lines.append(f"{n:>4} {name:28} {np.median(wall):>13.3f} {np.median(cpu):>12.3f} "
                         f"{max(wall):>10.3f} {int(np.median(solves)):>13d} {int(np.median(screened)):>15d}")
            print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    with out.open("a") as fh:
        fh.write(text)
    return text


def summarise(raw: Path, out: Path, rtol: float) -> str:
    records = [json.loads(line) for line in raw.read_text().splitlines() if line.strip()]
    records = [r for r in records if r["rtol"] == rtol]
    lines = ["Pairwise alignment benchmark (benchmarks/bench_pairs.py), teeth15 molars, surface FPS seed 0,",
             f"qBnB certified to rtol={rtol}, atol=0; one core per pair unless 'workers' says otherwise.",
             "Evaluations count assignment solves (local seeding included); cubes discarded by a",
             "parent's dual bound without a solve are not counted.", ""]
    lines.append("machine: " + json.dumps(machine_facts()))
    lines.append("")
    header = f"{'n':>4} {'method':7} {'pairs':>5} {'median s':>9} {'worst s':>8} {'mean s':>7} " \
             f"{'median ev':>9} {'max ev':>7} {'certified':>9}"
    lines.append(header)
    by = {}
    for r in records:
        by.setdefault((r["n"], r["method"]), []).append(r)
    for (n, method), rs in sorted(by.items()):
        s = np.array([r["seconds"] for r in rs])
        ev = np.array([r["evaluations"] for r in rs])
        cert = sum(r["certified"] for r in rs)
        lines.append(f"{n:>4} {method:7} {len(rs):>5} {np.median(s):>9.3f} {s.max():>8.3f} {s.mean():>7.3f} "
                     f"{int(np.median(ev)):>9d} {ev.max():>7d} {cert:>5d}/{len(rs)}")
    lines.append("")
    # Local method against the certified optimum (tight bound).
    for n in sorted({r["n"] for r in records}):
        tight = {(r["a"], r["b"]): r for r in records if r["n"] == n and r["method"] == "tight"}
        local = {(r["a"], r["b"]): r for r in records if r["n"] == n and r["method"] == "local"}
        paper = {(r["a"], r["b"]): r for r in records if r["n"] == n and r["method"] == "paper"}
        common = sorted(set(tight) & set(local))
        if not common:
            continue
        wrong = []
        for k in common:
            opt = tight[k]["energy"]
            tol = max(rtol * opt, 1e-12)
            if local[k]["energy"] - opt > tol:
                wrong.append((k, local[k]["energy"] - opt, (local[k]["energy"] - opt) / opt))
        lines.append(f"n={n}: local method above the certified optimum (by more than rtol) on "
                     f"{len(wrong)} of {len(common)} pairs")
        if wrong:
            rel = np.array([w[2] for w in wrong])
            ab = np.array([w[1] for w in wrong])
            worst = max(wrong, key=lambda w: w[2])
            lines.append(f"  excess energy: median {np.median(ab):.4g} ({100 * np.median(rel):.1f}%), "
                         f"max {ab.max():.4g} ({100 * rel.max():.1f}%, pair {worst[0][0]}-{worst[0][1]})")
        disagree = [k for k in set(tight) & set(paper)
                    if abs(tight[k]["energy"] - paper[k]["energy"]) > rtol * tight[k]["energy"]
                    and tight[k]["certified"] and paper[k]["certified"]]
        lines.append(f"  tight vs paper certified energies differ by more than rtol on {len(disagree)} pairs")
        if ("001", "002") in tight:
            r = tight[("001", "002")]
            p = paper.get(("001", "002"))
            lines.append(f"  001-002: tight {r['seconds']:.3f} s / {r['evaluations']} ev"
                         + (f"; paper {p['seconds']:.3f} s / {p['evaluations']} ev" if p else ""))
    lines.append("")
    text = "\n".join(lines)
    out.write_text(text)
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, nargs="*", default=[], help="cloud sizes to run")
    parser.add_argument("--pairs", default="all", help="'all' (105 pairs) or a count for the fixed subset")
    parser.add_argument("--methods", nargs="*", default=list(METHODS), choices=METHODS)
    parser.add_argument("--rtol", type=float, default=1e-4)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--time-limit", type=float, default=None)
    parser.add_argument("--raw", type=Path, default=RAW, help="JSON-lines file of per-run records")
    parser.add_argument("--summary", action="store_true", help="write the summary file and print it")
    parser.add_argument("--ablation", type=int, default=0, metavar="PAIRS",
                        help="switch each speed-up off in turn on this many pairs at the --n sizes, "
                             "appending the table to --out")
    parser.add_argument("--out", type=Path, default=SUMMARY)
    args = parser.parse_args(argv)
    if not DATA.is_dir():
        print(f"data folder {DATA} not found", file=sys.stderr)
        return 1
    if args.ablation:
        ablation(args.n or [50, 200], args.ablation, args.rtol, args.out)
        return 0
    if args.n:
        run(args.n, args.pairs, args.methods, args.rtol, args.raw, args.workers, args.time_limit)
    if args.summary:
        print(summarise(args.raw, args.out, args.rtol))
    return 0


if __name__ == "__main__":
    sys.exit(main())
