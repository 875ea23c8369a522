"""Certified pairs of the 55-molar collection on two source trees side by side: time ratios per pair.

The machine is shared and its load changes by the minute, so absolute times
of two runs made at different moments cannot be compared; this benchmark
runs the same pairs on a *baseline* tree (e.g. an export of ``main``) and on
this tree, one pair after the other (the order alternating from pair to
pair), each tree in its own long-lived Python process, and reports the
ratio baseline / variant per pair, their geometric mean and range.  Several
*variants* of this tree can run beside it, each a set of keyword arguments
of :func:`morphoalign.registration.bijective.evaluate.evaluate_cubes` that the search
then passes (``precision='int64'``, ``subsample=True``),
``single_screen=False`` (no float32 screening), or ``evaluate.NAME=value`` (a
module constant of :mod:`morphoalign.registration.bijective.evaluate`, e.g. ``SUBSAMPLE_MAX_FRACTION``), or
``options.NAME=value`` (a field of :class:`~morphoalign.registration.bijective.qbnb.SearchOptions`, e.g.
``options.anisotropic=False``).

Pairs: :func:`bench_profile.spread_pairs` of the 55 specimens, the clouds
sampled once here (surface FPS, seed 0, as ``morphoalign align`` samples
them) and handed to every process, so all trees solve the same clouds.
Time: CPU seconds of the process for ``align_pair`` (tight bound, rtol 1e-4,
one thread), which load on other cores disturbs less than wall time; both
are recorded.  Every result's energy is checked against the baseline's.

Run ``python benchmarks/bench_versus.py --baseline /tmp/main-tree --pairs 200:8 500:3 1000:2
--variant all: --variant int64:precision='int64'``; appends to ``benchmarks/results/versus.txt``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np
from bench_profile import centred, collection_paths, load_collection, spread_pairs
from machine import append_results, describe

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "versus.txt"

#: The solver process: reads ``P.npy Q.npy`` per line, answers one JSON line.
SERVER = textwrap.dedent("""
    import functools, json, sys, time
    import numpy as np
    try:
        from morphoalign.registration.bijective import evaluate, qbnb
    except ImportError:  # a tree from before registration was grouped by family
        from morphoalign.registration import evaluate, qbnb
    from morphoalign.registration.pair import align_pair
    options = json.loads(sys.argv[1])
    if options.pop("single_screen", True) is False:
        evaluate.screen_in_single = lambda *args: False
    for key in [k for k in options if k.startswith("evaluate.")]:
        setattr(evaluate, key.split(".", 1)[1], options.pop(key))
    search_options = {k.split(".", 1)[1]: options.pop(k) for k in [k for k in options if k.startswith("options.")]}
    if search_options:
        qbnb.SearchOptions = functools.partial(qbnb.SearchOptions, **search_options)
    if options:
        qbnb.evaluate_cubes = functools.partial(evaluate.evaluate_cubes, **options)
    warm = np.random.default_rng(0).normal(size=(40, 3))
    align_pair(warm, warm[::-1] @ np.diag([1.0, -1.0, 1.0]))  # compile outside the timings
    print("ready", flush=True)
    for line in sys.stdin:
        P, Q = (np.load(path) for path in line.split())
        t0, c0 = time.perf_counter(), time.process_time()
        result = align_pair(P, Q, rtol=1e-4)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        print(json.dumps(dict(wall=wall, cpu=cpu, solves=int(result.evaluations), energy=float(result.energy),
                              certified=bool(result.certified))), flush=True)
""")


class Solver:
    """One long-lived process solving pairs with the package of ``tree``."""

    def __init__(self, label: str, tree: Path, options: dict):
        self.label = label
        env = dict(os.environ, PYTHONPATH=str(tree), NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
        self.process = subprocess.Popen([sys.executable, "-c", SERVER, json.dumps(options)], cwd=tree, env=env,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.process.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"{label}: solver process failed to start")

    def solve(self, p_path: Path, q_path: Path) -> dict:
        self.process.stdin.write(f"{p_path} {q_path}\n")
        self.process.stdin.flush()
        return json.loads(self.process.stdout.readline())

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def parse_variant(text: str) -> tuple[str, dict]:
    """``"label:key=value,key=value"`` -> ``(label, options)`` (Python literals)."""
    import ast

    label, _, rest = text.partition(":")
    options = {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, value = item.split("=", 1)
        options[key.strip()] = ast.literal_eval(value.strip())
    return label, options


def summary(label: str, ratios: list[float]) -> str:
    r = np.array(ratios)
    return (f"{label:>22}: geometric mean {np.exp(np.mean(np.log(r))):.3f}, median {np.median(r):.3f}, "
            f"range {r.min():.3f}-{r.max():.3f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True, help="root of the baseline source tree")
    parser.add_argument("--baseline-label", default="baseline")
    parser.add_argument("--pairs", nargs="*", default=["200:8", "500:3", "1000:2"], help="n:pairs per size")
    parser.add_argument("--variant", action="append", default=None,
                        help="label:options of this tree (repeatable; default 'this:')")
    parser.add_argument("--tree", action="append", default=[],
                        help="label=PATH of another tree run beside them with its defaults (repeatable)")
    parser.add_argument("--large-only", action="append", default=[],
                        help="labels of variants run only from n = 500")
    parser.add_argument("--title", default="")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    paths = collection_paths()
    if paths is None:
        print("skipped: the 55-molar collection is not under ../shared/data")
        return 0
    sizes = [tuple(int(x) for x in item.split(":")) for item in args.pairs]
    ids = sorted(p.stem for p in paths)
    chosen = {n: spread_pairs(ids, count) for n, count in sizes}
    needed = {x for pairs in chosen.values() for pair in pairs for x in pair}
    full = load_collection([p for p in paths if p.stem in needed], max(n for n, _ in sizes))
    variants = [parse_variant(v) for v in (args.variant or ["this:"])]
    trees = [tuple(item.split("=", 1)) for item in args.tree]
    solvers = ([Solver(args.baseline_label, args.baseline, {})] + [Solver(label, Path(path), {}) for label, path in trees]
               + [Solver(label, ROOT, options) for label, options in variants])
    lines = ([f"=== {args.title} ==="] if args.title else []) + [
        "Side by side (benchmarks/bench_versus.py): align_pair, tight bound, rtol 1e-4, one thread per process;",
        f"baseline {args.baseline_label} = {args.baseline}; "
        + "".join(f"tree {label} = {path}; " for label, path in trees) + "variants of this tree: "
        + "; ".join(f"{label} {options or '(defaults)'}" for label, options in variants),
        "ratio = baseline CPU s / variant CPU s per pair (> 1: the variant is faster); the trees alternate per pair.",
        "", describe(), ""]
    with tempfile.TemporaryDirectory() as tmp:
        for n, _ in sizes:
            active = [s for s in solvers if n >= 500 or s.label not in args.large_only]
            ratios = {s.label: [] for s in active[1:]}
            wall_ratios = {s.label: [] for s in active[1:]}
            lines.append(f"n = {n}: CPU s per pair (solves), {', '.join(s.label for s in active)}")
            for k, (a, b) in enumerate(chosen[n]):
                p_path, q_path = Path(tmp) / f"{n}-{a}.npy", Path(tmp) / f"{n}-{b}.npy"
                np.save(p_path, centred(full[a][:n]))
                np.save(q_path, centred(full[b][:n]))
                order = active[k % len(active):] + active[:k % len(active)]
                results = {s.label: s.solve(p_path, q_path) for s in order}
                base = results[active[0].label]
                for s in active[1:]:
                    r = results[s.label]
                    if abs(r["energy"] - base["energy"]) > 2e-4 * base["energy"] + 1e-9 or not r["certified"]:
                        raise RuntimeError(f"{s.label} disagrees with the baseline on {a}-{b}: {r} vs {base}")
                    ratios[s.label].append(base["cpu"] / r["cpu"])
                    wall_ratios[s.label].append(base["wall"] / r["wall"])
                row = "  ".join(f"{results[s.label]['cpu']:7.2f} ({results[s.label]['solves']})" for s in active)
                lines.append(f"  {a}-{b}: {row}")
                print(lines[-1], flush=True)
            for label in ratios:
                lines.append(summary(f"{label} (cpu)", ratios[label]))
                lines.append(summary(f"{label} (wall)", wall_ratios[label]))
            lines.append("")
    for s in solvers:
        s.close()
    append_results(args.out, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
