"""Partial-overlap registration on the 3D synthetic protocol of Lian & Zuo (RPM-HTB, Sec. 6.2.1).

Built on real molars (``../shared/data/teeth15``, surface farthest-point
samples at unit centroid size): for each test of
:data:`morphoalign.synthetic.damage.PROTOCOL_TESTS` (deformation, noise, mixed outliers,
separate outliers, occlusion + outliers) and level, instances on different
molars under random rigid motions; ``n_p`` from 1/2 to 1/1 of the true
inlier count.  Methods: qBnB (``align_partial``, certified to
rtol 1e-4 unless its time limit stops it) and RPM-HTB (``align_rpm_htb``,
the paper's settings: depth 10, grid 150, ``r in [-pi, pi]^3``, ``t in
[-3, 3]^3``), both over rotations only (the protocol's motions).  Go-ICP with
trimming, what a user would pick instead, runs on these instances in
``bench_partial_goicp.py`` (it needs ``py-goicp``, a benchmark-only
dependency, in another Python).

Columns: registration error (RMS distance of the transformed model inliers to
their true partners, in RMS radii of the molar), relative gap, evaluations,
seconds.  Writes ``benchmarks/results/partial.txt``, ``partial.jsonl`` (one
row per run) and ``partial.png`` (the paper's Figure 11 layout: error and
time against the level of each test, one line per method and ``n_p``).

Run ``.venv/bin/python benchmarks/bench_partial.py [--quick]``.
"""

from __future__ import annotations

import json
import sys
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT / ".." / "shared" / "data" / "teeth15" / "meshes"

#: (n, tests with levels, instances per level, n_p fractions, qBnB seconds per run)
PLAN = (
    (50, {"deformation": (0.05, 0.1), "noise": (0.02, 0.05), "mixed": (0.2, 0.5), "separate": (0.2, 0.5),
          "occlusion": (0.1, 0.2)}, 2, (0.5, 0.75, 1.0), 10.0),
    (100, {"separate": (0.3,), "occlusion": (0.2,)}, 2, (1.0,), 30.0),
    (200, {"separate": (0.3,)}, 1, (1.0,), 60.0),
)
QUICK_PLAN = ((30, {"separate": (0.3,), "noise": (0.02,)}, 2, (0.5, 1.0), 5.0),)


@lru_cache(maxsize=None)
def _molar(index: int, n: int) -> np.ndarray:
    from morphoalign.io.meshes import load_mesh
    from morphoalign.sampling import normalise, sample_surface

    files = sorted(MESHES.glob("*.off"))
    mesh = load_mesh(files[index % len(files)])
    return normalise(sample_surface(mesh.vertices, mesh.faces, n)).points


def molar_clouds(n: int, count: int) -> list[np.ndarray]:
    """``count`` teeth15 molars as ``n``-point surface FPS samples at unit centroid size."""
    if not MESHES.is_dir():
        raise SystemExit(f"{MESHES}: the teeth15 meshes are needed for this benchmark")
    return [_molar(i, n) for i in range(count)]


def run(plan, rows_out: Path) -> list[dict]:
    from morphoalign.registration.partial.search import align_partial
    from morphoalign.registration.rpm_htb.rigid import align_rpm_htb
    from morphoalign.synthetic.damage import protocol_pair

    rows = []
    with open(rows_out, "w") as fh:
        for n, tests, instances, fractions, limit in plan:
            clouds = molar_clouds(n, instances)
            for test, levels in tests.items():
                for level in levels:
                    for instance in range(instances):
                        rng = np.random.default_rng(1000 * n + 100 * instance + int(1000 * level))
                        pair = protocol_pair(clouds[instance], rng, test, level)
                        radius = float(np.sqrt(np.mean(np.sum(clouds[instance] ** 2, axis=1))))
                        for fraction in fractions:
                            k = max(3, int(round(fraction * pair.inliers)))
                            for method in ("qbnb", "rpm-htb"):
                                options = dict(time_limit=limit) if method == "qbnb" else {}
                                t0 = time.perf_counter()
                                solve = align_partial if method == "qbnb" else align_rpm_htb
                                result = solve(pair.model, pair.scene, matches=k, reflection=False, **options)
                                seconds = time.perf_counter() - t0
                                row = dict(n=n, test=test, level=level, instance=instance, fraction=fraction,
                                           matches=k, inliers=pair.inliers, method=method,
                                           energy=result.energy, lower=result.lower_bound,
                                           relative_gap=result.relative_gap, certified=result.certified,
                                           stop=result.stop_reason, evaluations=result.evaluations,
                                           seconds=seconds,
                                           error=pair.registration_error(result.rotation, result.translation) / radius)
                                rows.append(row)
                                fh.write(json.dumps(row) + "\n")
                                fh.flush()
                                print(f"n={n} {test} {level} #{instance} np={fraction} {method}: "
                                      f"E={row['energy']:.3g} gap={row['relative_gap']:.2g} err={row['error']:.3g} "
                                      f"{seconds:.1f}s {row['stop']}", flush=True)
    return rows


def summarise(rows: list[dict]) -> list[str]:
    lines = []
    header = (f"{'n':>4} {'test':<12}{'level':>6} {'n_p':>5} {'method':<8} {'runs':>4} {'err med':>8} "
              f"{'err max':>8} {'gap med':>9} {'certif':>7} {'ev med':>8} {'s med':>7} {'s max':>7}")
    lines.append(header)
    keys = sorted({(r["n"], r["test"], r["level"], r["fraction"], r["method"]) for r in rows})
    for key in keys:
        sel = [r for r in rows if (r["n"], r["test"], r["level"], r["fraction"], r["method"]) == key]
        err = np.array([r["error"] for r in sel])
        gap = np.array([r["relative_gap"] for r in sel])
        sec = np.array([r["seconds"] for r in sel])
        ev = np.array([r["evaluations"] for r in sel])
        cert = sum(r["certified"] for r in sel)
        lines.append(f"{key[0]:>4} {key[1]:<12}{key[2]:>6g} {key[3]:>5g} {key[4]:<8} {len(sel):>4} "
                     f"{np.median(err):8.3g} {err.max():8.3g} {np.median(gap):9.2g} {cert:>3}/{len(sel):<3} "
                     f"{np.median(ev):8.0f} {np.median(sec):7.2f} {sec.max():7.2f}")
    lines.append("")
    # qBnB never above RPM-HTB at the same instance and n_p?
    pairs = {}
    for r in rows:
        pairs.setdefault((r["n"], r["test"], r["level"], r["instance"], r["fraction"]), {})[r["method"]] = r
    # (beyond qBnB's tolerance: rtol 1e-4, and an absolute 1e-12 for exact matches with E ~ 0)
    worse = [k for k, v in pairs.items() if len(v) == 2
             and v["qbnb"]["energy"] > v["rpm-htb"]["energy"] + 1e-4 * v["rpm-htb"]["energy"] + 1e-12]
    lines.append(f"qBnB energy above RPM-HTB's at the same n_p (beyond rtol): {len(worse)} of {len(pairs)} instances")
    for n in sorted({r["n"] for r in rows}):
        for method in ("qbnb", "rpm-htb"):
            sel = [r for r in rows if r["n"] == n and r["method"] == method]
            lines.append(f"n={n} {method}: certified {sum(r['certified'] for r in sel)}/{len(sel)}, "
                         f"median {np.median([r['seconds'] for r in sel]):.2f} s, "
                         f"median relative gap {np.median([r['relative_gap'] for r in sel]):.3g}")
    return lines


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n0 = min(r["n"] for r in rows)
    tests = [t for t in ("deformation", "noise", "mixed", "separate", "occlusion") if any(r["test"] == t and
                                                                                       r["n"] == n0 for r in rows)]
    fig, axes = plt.subplots(2, len(tests), figsize=(3.2 * len(tests), 5.6), squeeze=False)
    styles = {"qbnb": "-", "rpm-htb": "--"}
    for c, test in enumerate(tests):
        sel = [r for r in rows if r["test"] == test and r["n"] == n0]
        for method in ("qbnb", "rpm-htb"):
            for fraction in sorted({r["fraction"] for r in sel}):
                levels = sorted({r["level"] for r in sel})
                err = [np.mean([r["error"] for r in sel if r["method"] == method and r["fraction"] == fraction
                                and r["level"] == lv]) for lv in levels]
                sec = [np.mean([r["seconds"] for r in sel if r["method"] == method and r["fraction"] == fraction
                                and r["level"] == lv]) for lv in levels]
                label = f"{method} n_p={fraction:g}"
                axes[0, c].plot(levels, err, styles[method], marker="o", label=label)
                axes[1, c].plot(levels, sec, styles[method], marker="o", label=label)
        axes[0, c].set_title(test)
        axes[0, c].set_yscale("log")
        axes[1, c].set_yscale("log")
        axes[1, c].set_xlabel("level")
    axes[0, 0].set_ylabel("registration error (RMS radii)")
    axes[1, 0].set_ylabel("seconds")
    axes[0, -1].legend(fontsize=6)
    fig.suptitle(f"3D synthetic protocol on teeth15 molars, n = {n0}")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine import describe

    quick = "--quick" in sys.argv
    results = ROOT / "benchmarks" / "results"
    stem = "partial_quick" if quick else "partial"
    rows = run(QUICK_PLAN if quick else PLAN, results / f"{stem}.jsonl")
    text = ["Partial-overlap registration, 3D synthetic protocol on teeth15 molars (benchmarks/bench_partial.py)",
            "error: RMS distance of transformed model inliers to their true partners / RMS radius of the molar;",
            "gap: (energy - lower bound) / energy; qBnB certified to rtol 1e-4 within its time limit per run;",
            "RPM-HTB: depth 10, grid 150, r in [-pi, pi]^3, t in [-3, 3]^3; both over SO(3). One core.",
            "Plan (n, tests and levels, instances, n_p fractions, qBnB seconds): "
            + "; ".join(f"{p[0]}: {p[1]}, {p[2]}, {p[3]}, {p[4]:g} s" for p in (QUICK_PLAN if quick else PLAN)),
            "", describe(), ""]
    text += summarise(rows)
    (results / f"{stem}.txt").write_text("\n".join(text) + "\n")
    plot(rows, results / f"{stem}.png")
    print("\n".join(text))


if __name__ == "__main__":
    main()
