"""Where a certified pair's time goes: solves, screened cubes, depths, kernel against Python, growth with n.

Clouds: the 55-molar collection (``../shared/data/teeth15`` and
``../shared/data/pnas40``), surface FPS with seed 0 exactly as
``morphoalign align`` samples them (FPS samples are nested, so one
1,000-point sample per specimen gives every smaller size).  Pairs: a fixed,
spread-out subset of the 1,485 (every k-th in sorted order), fewer at large n.

For every pair, ``align_pair`` (tight bound, rtol 1e-4, one thread) runs with
:func:`morphoalign.registration.bijective.evaluate.evaluate_cubes` and its jitted
kernel wrapped by timers, which gives per depth: cubes, solves, screened
cubes, auction phases and seconds, and the cubes' mean own bound over the
depth's isotropic ``Delta(h)`` (``own/D``: the anisotropic bound's share); and per pair: time in the kernel, in the
wrapper of ``evaluate_cubes``, in the local seeding and in the Python search
loop.  On one pair per size the depth calls are replayed with every cube
forced through the screening test (``incumbent = -inf``), which times the
dual bounds alone: the rest of the kernel time is the solves.

Looseness of the tight bound ``Delta(h) = 4 B sin^2(theta(h) / 2)`` on each
certified pair (section "bound"): the constant ``B`` against the realised
curvature of ``E(., pi*)`` at the optimum, ``max_w B_w = k_1 + k_2`` and
``min_w B_w = k_2 + d k_3`` (singular values of the optimal cross-covariance),
and, for the cube of each depth that holds the optimum, the realised angle
between its centre and the optimum (against ``sqrt(3) h``) and the realised
excess ``F(c) - F*`` (against ``Delta(h)``).

Two more modes append their own tables to the results file:

``--collection``  the whole ``align_collection`` call on all 55 specimens
    (1,485 pairs) at ``--points`` with ``--workers`` processes: wall time,
    pairs per second, per-pair seconds (median, p99, worst), certified.
``--single N ...``  single pairs at each size ``N`` with ``--threads`` threads
    inside the pair (median, worst, solves); ``--evaluate`` sets keyword
    arguments of ``evaluate_cubes`` (e.g. ``subsample=False, precision='int64'``)
    other than the search's own, by wrapping it for this run.

Run ``python benchmarks/bench_profile.py [--sizes 50 100 200 500 1000] [--pairs 12]``;
writes ``benchmarks/results/profile.txt``.  Exits 0 with a message when the
data are absent.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from machine import describe

from morphoalign.assignment import DISCARDED, SCREENED

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
FOLDERS = ("teeth15", "pnas40")
RESULTS = ROOT / "benchmarks" / "results" / "profile.txt"
LARGEST = 1000
#: Pairs per size beyond which a size is cut down (seconds per pair grow like n^2.3).
PAIRS_AT = {500: 4, 1000: 2}


def collection_paths() -> list[Path] | None:
    """Mesh files of the 55-molar collection, or None when a folder is missing."""
    paths = []
    for folder in FOLDERS:
        meshes = DATA / folder / "meshes"
        if not meshes.is_dir():
            return None
        paths += sorted(meshes.glob("*.off"))
    return paths


def load_collection(paths: list[Path], n: int = LARGEST) -> dict[str, np.ndarray]:
    """``{id: cloud}`` with ``n`` surface FPS points (seed 0), normalised as the collection does."""
    from morphoalign.io.meshes import load_mesh
    from morphoalign.sampling import sample_specimen

    return {p.stem: sample_specimen(load_mesh(p), n, mode="surface", seed=0).points for p in paths}


def spread_pairs(ids: list[str], count: int) -> list[tuple[str, str]]:
    """Every ``len(pairs) // count``-th pair of the sorted ids (deterministic, spread over the collection)."""
    pairs = list(itertools.combinations(sorted(ids), 2))
    step = max(1, len(pairs) // count)
    return pairs[step // 2::step][:count]


def centred(points: np.ndarray) -> np.ndarray:
    """Re-centre and re-scale a prefix of a cloud (its first ``n`` FPS points)."""
    from morphoalign.sampling import normalise

    return normalise(points).points


@dataclass
class DepthRecord:
    delta: float
    own_delta: float = 0.0  # sum over the cubes of their own Delta_i / Delta(h)
    cubes: int = 0
    solves: int = 0
    screened: int = 0
    discarded: int = 0
    phases: int = 0
    seconds: float = 0.0
    kernel: float = 0.0
    calls: list = field(default_factory=list)


class Probe:
    """Timers around ``evaluate_cubes``, its kernel and the local seeding (installed by monkeypatching)."""

    def __init__(self, keep_calls: bool = False):
        from morphoalign.registration import pair
        from morphoalign.registration.bijective import evaluate, qbnb

        self.modules = (evaluate, pair, qbnb)
        self.keep_calls = keep_calls
        self.depths: dict[float, DepthRecord] = {}
        self.local = 0.0
        self.kernel = 0.0
        self.original = (qbnb.evaluate_cubes, evaluate._evaluate_cubes_serial, pair.seed_alignment)
        self.problem_evaluate = qbnb.RigidBijectiveProblem._evaluate_cubes
        self.isotropic = 0.0

    def __enter__(self):
        evaluate, pair, qbnb = self.modules
        evaluate_cubes, serial, seed_alignment = self.original

        def timed_serial(*args):
            t0 = time.perf_counter()
            serial(*args)
            self.kernel += time.perf_counter() - t0

        def timed_evaluate(*args, **kwargs):
            k0 = self.kernel
            t0 = time.perf_counter()
            result = evaluate_cubes(*args, **kwargs)
            seconds = time.perf_counter() - t0
            # the depth's isotropic Delta(h) (the cubes' own bounds are at most it)
            key = self.isotropic
            record = self.depths.setdefault(key, DepthRecord(delta=key))
            record.own_delta += float(np.sum(np.asarray(kwargs["delta"]) / key))
            record.cubes += len(result.status)
            record.screened += int(np.count_nonzero(result.status == SCREENED))
            record.discarded += int(np.count_nonzero(result.status == DISCARDED))
            record.solves += int(np.count_nonzero(result.status != SCREENED))
            record.phases += int(result.phases.sum())
            record.seconds += seconds
            record.kernel += self.kernel - k0
            if self.keep_calls:
                record.calls.append((args, kwargs))
            return result

        def timed_local(*args, **kwargs):
            t0 = time.perf_counter()
            result = seed_alignment(*args, **kwargs)
            self.local += time.perf_counter() - t0
            return result

        def noted(problem, rotations, centres, parent, half_edge, *args):
            self.isotropic = float(problem.cube_bound.delta(half_edge))
            return problem_evaluate(problem, rotations, centres, parent, half_edge, *args)

        problem_evaluate = qbnb.RigidBijectiveProblem._evaluate_cubes
        qbnb.RigidBijectiveProblem._evaluate_cubes = noted
        qbnb.evaluate_cubes = timed_evaluate
        evaluate._evaluate_cubes_serial = timed_serial
        pair.seed_alignment = timed_local
        return self

    def __exit__(self, *exc):
        evaluate, pair, qbnb = self.modules
        qbnb.RigidBijectiveProblem._evaluate_cubes = self.problem_evaluate
        qbnb.evaluate_cubes, evaluate._evaluate_cubes_serial, pair.seed_alignment = self.original


def screening_seconds(record: DepthRecord) -> float:
    """Kernel time of the depth's calls replayed with every parented cube screened (dual bounds only)."""
    from morphoalign.registration.bijective.evaluate import evaluate_cubes

    total = 0.0
    for args, kwargs in record.calls:
        replay = dict(kwargs, incumbent=-np.inf)
        t0 = time.perf_counter()
        evaluate_cubes(*args, **replay)
        total += time.perf_counter() - t0
    return total


@dataclass
class PairProfile:
    n: int
    a: str
    b: str
    seconds: float
    local: float
    evaluate: float
    kernel: float
    solves: int
    screened: int
    depths: list[DepthRecord]
    energy: float
    certified: bool
    rotation: np.ndarray
    permutation: np.ndarray


def profile_pair(P, Q, n, a, b, keep_calls=False) -> PairProfile:
    from morphoalign.registration.pair import align_pair

    with Probe(keep_calls=keep_calls) as probe:
        t0 = time.perf_counter()
        result = align_pair(P, Q, rtol=1e-4, workers=1)
        seconds = time.perf_counter() - t0
    depths = sorted(probe.depths.values(), key=lambda d: -d.delta)
    return PairProfile(
        n=n, a=a, b=b, seconds=seconds, local=probe.local, evaluate=sum(d.seconds for d in depths),
        kernel=probe.kernel, solves=sum(d.solves for d in depths), screened=sum(d.screened for d in depths),
        depths=depths, energy=result.energy, certified=result.certified, rotation=result.rotation,
        permutation=result.permutation)


# ---------------------------------------------------------------------------
# looseness of the tight bound
# ---------------------------------------------------------------------------


def curvature_at_optimum(P, Q, rotation, permutation) -> tuple[float, float, float]:
    """``(B, max_w B_w, min_w B_w)`` at the optimum ``(R*, pi*)``.

    ``B_w = tr(Pi_w M)``, ``M = sym(P^T Q_pi* R*)``; with ``R*`` optimal for
    ``pi*``, ``M`` has eigenvalues ``k_1, k_2, d k_3`` and ``B_w`` ranges over
    ``[k_2 + d k_3, k_1 + k_2]``.
    """
    from morphoalign.registration.bijective.bounds import pair_norm_bound

    M = P.T @ Q[permutation] @ rotation
    M = 0.5 * (M + M.T)
    eig = np.linalg.eigvalsh(M)  # ascending
    trace = float(np.sum(eig))
    return pair_norm_bound(P, Q), trace - float(eig[0]), trace - float(eig[2])


def containing_cubes(P, Q, rotation, energy, depths: int):
    """Per depth ``g``: (half-edge, angle centre-optimum / sqrt(3) h, (F(c) - F*) / Delta(h))."""
    from scipy.spatial.transform import Rotation

    from morphoalign.registration.bijective.bounds import make_bound
    from morphoalign.registration.bijective.evaluate import max_inner_assignment, sum_sq_of
    from morphoalign.registration.bijective.qbnb import rotations_from_exponential

    sign = 1.0 if np.linalg.det(rotation) > 0 else -1.0
    Ps = sign * P
    R = sign * rotation
    r = Rotation.from_matrix(R).as_rotvec()
    bound = make_bound("tight", Ps, Q)
    sum_sq = sum_sq_of(Ps, Q)
    rows = []
    for g in range(depths):
        h = np.pi / 2 ** g
        c = -np.pi + (2 * np.floor((r + np.pi) / (2 * h)) + 1) * h
        Rc = rotations_from_exponential(c[None])[0]
        cos = np.clip((np.trace(Rc.T @ R) - 1) / 2, -1, 1)
        theta = float(np.arccos(cos))
        fc = sum_sq - 2 * max_inner_assignment(Ps @ Rc.T, Q).value
        rows.append((h, theta / min(np.sqrt(3) * h, np.pi), (fc - energy) / float(bound.delta(h))))
    return rows


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------


def median(values):
    return float(np.median(values)) if len(values) else float("nan")


def size_table(profiles: list[PairProfile]) -> list[str]:
    lines = [f"{'n':>5} {'pairs':>5} {'median s':>9} {'max s':>7} {'solves':>7} {'screened':>8} "
             f"{'us/solve':>9} {'kernel %':>8} {'wrapper %':>9} {'local %':>7} {'loop %':>6} {'cert':>5}"]
    for n in sorted({p.n for p in profiles}):
        ps = [p for p in profiles if p.n == n]
        per_solve = [1e6 * p.kernel / max(p.solves, 1) for p in ps]
        share = lambda part: 100 * median([part(p) / p.seconds for p in ps])  # noqa: E731
        lines.append(
            f"{n:>5} {len(ps):>5} {median([p.seconds for p in ps]):>9.3f} {max(p.seconds for p in ps):>7.3f} "
            f"{int(median([p.solves for p in ps])):>7d} {int(median([p.screened for p in ps])):>8d} "
            f"{median(per_solve):>9.1f} {share(lambda p: p.kernel):>8.1f} "
            f"{share(lambda p: p.evaluate - p.kernel):>9.1f} {share(lambda p: p.local):>7.1f} "
            f"{share(lambda p: p.seconds - p.evaluate - p.local):>6.1f} "
            f"{sum(p.certified for p in ps):>2d}/{len(ps)}")
    return lines


def growth_lines(profiles: list[PairProfile]) -> list[str]:
    ns = sorted({p.n for p in profiles})
    if len(ns) < 2:
        return []
    t = [median([p.seconds for p in profiles if p.n == n]) for n in ns]
    s = [median([p.kernel / max(p.solves, 1) for p in profiles if p.n == n]) for n in ns]
    lines = ["growth between consecutive sizes (exponent of n): pair time, kernel time per solve"]
    for k in range(1, len(ns)):
        f = np.log(ns[k] / ns[k - 1])
        lines.append(f"  {ns[k - 1]:>4} -> {ns[k]:>4}: time n^{np.log(t[k] / t[k - 1]) / f:.2f}, "
                     f"per solve n^{np.log(s[k] / s[k - 1]) / f:.2f}")
    return lines


def depth_table(p: PairProfile, screen_s: list[float] | None) -> list[str]:
    lines = [f"  {'depth':>5} {'Delta':>9} {'own/D':>6} {'cubes':>6} {'solves':>6} {'screened':>8} {'discarded':>9} "
             f"{'phases/solve':>12} {'ms':>8} {'kernel ms':>9}" + (f" {'screen ms':>9}" if screen_s else "")]
    for g, d in enumerate(p.depths):
        row = (f"  {g:>5} {d.delta:>9.3g} {d.own_delta / max(d.cubes, 1):>6.2f} {d.cubes:>6} {d.solves:>6} "
               f"{d.screened:>8} {d.discarded:>9} {d.phases / max(d.solves, 1):>12.2f} {1e3 * d.seconds:>8.1f} "
               f"{1e3 * d.kernel:>9.1f}")
        if screen_s:
            row += f" {1e3 * screen_s[g]:>9.1f}"
        lines.append(row)
    return lines


def evaluate_options(text: str) -> dict:
    """``"subsample=True, precision='int64'"`` -> keyword arguments (Python literals)."""
    import ast

    options = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, value = item.split("=", 1)
        options[key.strip()] = ast.literal_eval(value.strip())
    return options


def with_evaluate_options(options: dict):
    """Make the search call ``evaluate_cubes`` with ``options`` (this process only)."""
    import functools

    from morphoalign.registration.bijective import evaluate, qbnb

    qbnb.evaluate_cubes = functools.partial(evaluate.evaluate_cubes, **options) if options else evaluate.evaluate_cubes


def single_pairs(full: dict, sizes: list[int], count: int, threads: int, options: dict) -> list[str]:
    """Median / worst seconds and solves of single pairs at each size, ``threads`` threads per pair."""
    from morphoalign.registration.pair import align_pair

    with_evaluate_options(options)
    warm = np.random.default_rng(0).normal(size=(12, 3))
    align_pair(warm, warm[::-1].copy(), workers=threads)
    lines = [f"Single pairs, {threads} thread(s) per pair, evaluate_cubes options {options or 'none'}:",
             f"{'n':>5} {'pairs':>5} {'median s':>9} {'worst s':>8} {'cpu s (median)':>14} "
             f"{'median solves':>13} {'certified':>9}"]
    for n in sizes:
        walls, cpus, solves, certified = [], [], [], 0
        for a, b in spread_pairs(sorted(full), min(count, PAIRS_AT.get(n, count))):
            P, Q = centred(full[a][:n]), centred(full[b][:n])
            t0, c0 = time.perf_counter(), time.process_time()
            result = align_pair(P, Q, rtol=1e-4, workers=threads)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            solves.append(result.evaluations)
            certified += result.certified
            print(f"n={n} {a}-{b}: {walls[-1]:.2f} s wall, {cpus[-1]:.2f} s cpu, {solves[-1]} solves", flush=True)
        lines.append(f"{n:>5} {len(walls):>5} {median(walls):>9.3f} {max(walls):>8.3f} {median(cpus):>14.3f} "
                     f"{int(median(solves)):>13d} {certified:>5d}/{len(walls)}")
    return lines


def collection_run(paths: list[Path], points: int, workers: int) -> list[str]:
    """The whole ``align_collection`` on the 55 specimens (symbolic links in a temporary folder)."""
    import tempfile

    from morphoalign.collection.run import align_collection, read_results

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "meshes"
        folder.mkdir()
        for path in paths:
            (folder / path.name).symlink_to(path.resolve())
        t0 = time.perf_counter()
        summary = align_collection(folder, Path(tmp) / "out", points=points, workers=workers, quiet=True)
        wall = time.perf_counter() - t0
        seconds = np.array([p.seconds for p in read_results(Path(tmp) / "out").pairs.values()])
    pairs = summary.pairs_total
    return [f"Collection: align_collection on {len(paths)} specimens, {pairs} pairs, --points {points}, "
            f"{workers} worker processes (the search's own evaluate options)",
            f"  wall {wall:.1f} s ({wall / 60:.2f} min), {pairs / wall:.2f} pairs/s; per pair: median "
            f"{np.median(seconds):.3f} s, p99 {np.quantile(seconds, 0.99):.3f} s, worst {seconds.max():.3f} s; "
            f"certified {pairs - len(summary.uncertified)}/{pairs}"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[50, 100, 200, 500, 1000])
    parser.add_argument("--pairs", type=int, default=12, help="pairs per size up to n = 200")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--title", default="", help="line naming this run (e.g. the code state)")
    parser.add_argument("--append", action="store_true", help="add to the results file instead of replacing it")
    parser.add_argument("--collection", action="store_true", help="time align_collection on all 55 specimens")
    parser.add_argument("--points", type=int, default=200, help="cloud size of --collection")
    parser.add_argument("--workers", type=int, default=2, help="worker processes of --collection")
    parser.add_argument("--single", type=int, nargs="*", default=None, help="sizes of single-pair timings")
    parser.add_argument("--threads", type=int, default=2, help="threads per pair of --single")
    parser.add_argument("--evaluate", default="", help="evaluate_cubes options of --single, e.g. 'subsample=False'")
    args = parser.parse_args(argv)
    paths = collection_paths()
    if paths is None:
        print(f"skipped: {DATA}/{{{','.join(FOLDERS)}}}/meshes not found")
        return 0
    if args.collection or args.single is not None:
        lines = ([f"=== {args.title} ==="] if args.title else []) + [describe(), ""]
        if args.collection:
            lines += collection_run(paths, args.points, args.workers)
        if args.single:
            lines += single_pairs(load_collection(paths, max(args.single)), args.single, args.pairs, args.threads,
                                  evaluate_options(args.evaluate))
        lines.append(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        text = "\n".join(lines) + "\n"
        print(text)
        with args.out.open("a") as fh:
            fh.write("\n" + text)
        return 0
    from morphoalign.registration.pair import align_pair

    warm = np.random.default_rng(0).normal(size=(12, 3))
    align_pair(warm, warm[::-1].copy())  # compile outside the timings
    t0 = time.perf_counter()
    full = load_collection(paths, max(max(args.sizes), 50))
    print(f"loaded {len(full)} specimens in {time.perf_counter() - t0:.1f} s", flush=True)
    ids = sorted(full)
    profiles: list[PairProfile] = []
    detail: list[str] = []
    bound_rows = []
    for n in args.sizes:
        count = min(args.pairs, PAIRS_AT.get(n, args.pairs))
        pairs = spread_pairs(ids, count)
        clouds = {k: centred(full[k][:n]) for k in {x for pair in pairs for x in pair}}
        for k, (a, b) in enumerate(pairs):
            keep = k == 0
            p = profile_pair(clouds[a], clouds[b], n, a, b, keep_calls=keep)
            profiles.append(p)
            print(f"n={n} {a}-{b}: {p.seconds:.3f} s, {p.solves} solves, {p.screened} screened, "
                  f"kernel {p.kernel:.3f} s, local {p.local:.3f} s, certified {p.certified}", flush=True)
            if keep:
                screen = [screening_seconds(d) for d in p.depths]
                for d in p.depths:
                    d.calls.clear()
                detail.append(f"n = {n}, pair {a}-{b}: {p.seconds:.3f} s, {p.solves} solves, {p.screened} screened "
                              f"(screen ms: every parented cube's dual bound, timed by a replay)")
                detail += depth_table(p, screen)
                detail.append("")
            if n <= 200:
                # The incumbent is a cube centre; the minimiser of E(., pi*) lies next to it.
                from morphoalign.registration.bijective.local import refine

                star = refine(clouds[a], clouds[b], p.rotation)
                B, bmax, bmin = curvature_at_optimum(clouds[a], clouds[b], star.rotation, star.permutation)
                cubes = containing_cubes(clouds[a], clouds[b], star.rotation, star.energy, len(p.depths))
                bound_rows.append((n, a, b, B, bmax, bmin, cubes))

    lines = ["Profile of certified pairs (benchmarks/bench_profile.py): 55-molar collection (teeth15 + pnas40),",
             "surface FPS seed 0, align_pair tight bound rtol 1e-4, one thread, local seeding included.",
             "kernel = jitted _evaluate_cubes_serial; wrapper = rest of evaluate_cubes (allocation, checks);",
             "local = seed_alignment seeding (the search's seed); loop = the Python search loop of qbnb_search and align_pair.",
             "", describe(), ""]
    if args.title:
        lines[:0] = [f"=== {args.title} ==="]
    lines += size_table(profiles)
    lines.append("")
    lines += growth_lines(profiles)
    lines.append("")
    lines.append("Per depth, first pair of each size:")
    lines += detail
    if bound_rows:
        lines.append("Looseness of the tight bound at the certified optimum (sizes <= 200):")
        lines.append("  B = constant of Delta; max_w B_w = k1 + k2, min_w B_w = k2 + d k3 (realised curvature of")
        lines.append("  E(., pi*) at R*, along the worst and the best axis).")
        ratios = np.array([(bmax / B, bmin / B) for _, _, _, B, bmax, bmin, _ in bound_rows])
        lines.append(f"  pairs {len(bound_rows)}: max_w B_w / B median {np.median(ratios[:, 0]):.3f} "
                     f"(range {ratios[:, 0].min():.3f}-{ratios[:, 0].max():.3f}); "
                     f"min_w B_w / B median {np.median(ratios[:, 1]):.3f} "
                     f"(range {ratios[:, 1].min():.3f}-{ratios[:, 1].max():.3f})")
        lines.append("  Cube holding the optimum, per depth: realised angle / sqrt(3) h and (F(c) - F*) / Delta(h),")
        lines.append("  medians (max) over the pairs:")
        depth_count = max(len(r[6]) for r in bound_rows)
        for g in range(depth_count):
            rows = [r[6][g] for r in bound_rows if len(r[6]) > g]
            angle = np.array([x[1] for x in rows])
            excess = np.array([x[2] for x in rows])
            lines.append(f"    depth {g:>2} (h {rows[0][0]:.3g}): angle {np.median(angle):.3f} ({angle.max():.3f}), "
                         f"excess {np.median(excess):.3f} ({excess.max():.3f})  [{len(rows)} pairs]")
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.append and args.out.exists():
        text = args.out.read_text() + "\n" + text
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
