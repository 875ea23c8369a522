"""The RPM-HTB paper's 2D protocol (Lian & Zuo, Sec. 6.1, Fig. 6) on the rpm2d_prgls benchmark sets.

For the fish and the Chinese character, every category (deformation, noise,
outlier, occlusion, rotation) and every level, instances ``1..--instances``:
RPM-HTB with the similarity and the affine family at ``n_p`` = each fraction
of the true number of matches (the model size; the scene size for
occlusion).  Per run: the registration error and the seconds.

Time: wall-clock and the CPU time of the benchmark process (``time.process_time``),
which on a shared machine is the fairer of the two (the wall-clock grows
with the other jobs' load).

Error (as the data's README defines it): the RMS distance of the transformed
model inliers to their ground-truth scene partners (row ``i`` of the model
matches row ``i`` of ``y2``); for occlusion, where the remaining rows are not
recorded, the RMS distance of each scene point to the nearest transformed
model point.  An instance counts as recovered when its error is below
``RECOVERED`` times the model's RMS radius.

Target (issue 12): RPM-HTB similarity under 1 s median per instance on the
outlier tests at ``n_p`` = the true count.

Runs are appended to ``benchmarks/results/rpm2d.jsonl`` as they finish and a
rerun skips the runs already there (``--fresh`` starts over), so an
interrupted benchmark resumes.  The summary (``rpm2d.txt``) and the figure
(``rpm2d.png``, the paper's Fig. 6 layout: error per level for each shape,
then CPU seconds per level) are written from all stored runs.

Run: .venv/bin/python benchmarks/bench_rpm2d.py [--instances 10] [--fractions 0.5,0.75,1]
     [--transforms similarity,affine] [--categories def,noise,outlier,occlusion,rot] [--refine N]
     [--plot-only] [--fresh]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import scipy.io  # noqa: E402
from machine import describe  # noqa: E402

from morphoalign.registration.pair import align_pair  # noqa: E402
from morphoalign.registration.procrustes import procrustes_fit  # noqa: E402
from morphoalign.registration.rpm_htb.linear import REFINED_STARTS, rpm_htb_linear  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "rpm2d_prgls"
RESULTS = Path(__file__).parent / "results"
SHAPES = ("fish", "chinese")
#: Categories and their number of levels (the data's README).
CATEGORIES = {"def": 5, "noise": 6, "outlier": 5, "occlusion": 6, "rot": 6}
#: Recovered: error below this fraction of the model's RMS radius.
RECOVERED = 0.5



def run_rpm_htb(model, scene, matches: int, refine: int, transform: str) -> dict:
    result = rpm_htb_linear(model, scene, matches=matches, refine=refine, transform=transform)
    return {"linear": result.linear, "translation": result.translation, "energy": result.energy,
            "lower_bound": result.lower_bound, "evaluations": result.evaluations, "stop": result.stop_reason}


def run_qbnb(model, scene, matches: int, refine: int) -> dict | None:
    """The certified bijective 2-D search (rotations only: the data holds no mirror images), on clouds at unit
    centroid size as the pipeline aligns them; the map into the scene carries the ratio of the sizes.  Only for
    sets of equal size with every point matched."""
    if not len(model) == len(scene) == matches:
        return None
    cm, cs = model.mean(axis=0), scene.mean(axis=0)
    sm, ss = np.linalg.norm(model - cm), np.linalg.norm(scene - cs)
    P, Q = (model - cm) / sm, (scene - cs) / ss
    result = align_pair(P, Q, reflection=False)
    # The energy of the ground-truth correspondence (row i to row i) with its best rotation: a certified
    # optimum is never above it.
    truth = procrustes_fit(P, Q, 1).energy
    linear = (ss / sm) * result.rotation
    return {"linear": linear, "translation": cs - linear @ cm, "energy": result.energy,
            "lower_bound": result.lower_bound, "evaluations": result.evaluations, "stop": result.stop_reason,
            "certified": result.certified, "tolerance": result.tolerance, "truth_energy": truth}


#: name -> (runner, keyword arguments); a runner returns None where the method does not apply.
METHODS = {
    "RPM-HTB similarity": (run_rpm_htb, {"transform": "similarity"}),
    "RPM-HTB affine": (run_rpm_htb, {"transform": "affine"}),
    "qBnB rigid bijective": (run_qbnb, {}),
}


def load_instance(shape: str, category: str, level: int, instance: int):
    """``(model x1, scene y2a, inliers y2)`` of one benchmark file."""
    mat = scipy.io.loadmat(DATA / f"save_{shape}_{category}_{level}_{instance}.mat")
    return (np.asarray(mat["x1"], dtype=np.float64), np.asarray(mat["y2a"], dtype=np.float64),
            np.asarray(mat["y2"], dtype=np.float64))


def registration_error(category: str, model, scene, inliers, linear, translation) -> float:
    """The README's error of the map ``x -> linear x + translation`` (scene units)."""
    mapped = model @ linear.T + translation
    if category == "occlusion":
        nearest = np.min(np.sum((scene[:, None, :] - mapped[None]) ** 2, axis=2), axis=1)
        return float(np.sqrt(np.mean(nearest)))
    return float(np.sqrt(np.mean(np.sum((mapped - inliers[: len(model)]) ** 2, axis=1))))


def true_matches(category: str, model, scene) -> int:
    return len(scene) if category == "occlusion" else len(model)


def run_one(method: str, shape: str, category: str, level: int, instance: int, fraction: float,
            refine: int) -> dict:
    model, scene, inliers = load_instance(shape, category, level, instance)
    n_true = true_matches(category, model, scene)
    matches = max(1, int(round(fraction * n_true)))
    runner, kwargs = METHODS[method]
    start, cpu_start = time.perf_counter(), time.process_time()
    result = runner(model, scene, matches, refine, **kwargs)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    if result is None:
        return None
    error = registration_error(category, model, scene, inliers, result.pop("linear"), result.pop("translation"))
    radius = float(np.sqrt(np.mean(np.sum((model - model.mean(axis=0)) ** 2, axis=1))))
    return {"method": method, "shape": shape, "category": category, "level": level, "instance": instance,
            "fraction": fraction, "refine": refine, "matches": matches, "model": len(model), "scene": len(scene),
            "error": error, "relative_error": error / radius, "seconds": seconds, "cpu_seconds": cpu_seconds,
            **result}


def key(row: dict) -> tuple:
    return (row["method"], row["shape"], row["category"], row["level"], row["instance"], row["fraction"],
            row["refine"])


def load_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _median(values) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def summarise(rows: list[dict], refine: int) -> str:
    lines = ["# RPM-HTB case one on rpm2d_prgls (Lian & Zuo Sec. 6.1 protocol)", describe(),
             f"runs stored: {len(rows)}; recovered = error < {RECOVERED} x model RMS radius; "
             f"max_depth 10, root box [-3, 3]^m (normalised), default refine = {REFINED_STARTS}",
             "", "## Target: RPM-HTB similarity, outlier tests, n_p = true count"]
    target = [r for r in rows if r["method"] == "RPM-HTB similarity" and r["category"] == "outlier"
              and r["fraction"] == 1.0 and r["refine"] == refine]
    if target:
        seconds = [r["seconds"] for r in target]
        cpu = [r["cpu_seconds"] for r in target]
        lines.append(f"instances: {len(target)}; median per instance: {_median(seconds):.2f} s wall-clock, "
                     f"{_median(cpu):.2f} s CPU of this process (target < 1 s: "
                     f"{'met' if _median(cpu) < 1.0 else 'not met'}); mean {np.mean(seconds):.2f} s wall, "
                     f"{np.mean(cpu):.2f} s CPU; recovered {sum(r['relative_error'] < RECOVERED for r in target)}"
                     f"/{len(target)}")
    bijective = [r for r in rows if r["method"] == "qBnB rigid bijective"]
    if bijective:
        lines += ["", "## Certified bijective qBnB (rotations, unit centroid size): category, instances, certified, "
                      "consistent with the ground truth (lower bound <= its energy, energy <= its energy + tolerance), recovered "
                      "(the optimum is the ground truth's pose), median CPU seconds"]
        for category in CATEGORIES:
            picked = [r for r in bijective if r["category"] == category]
            consistent = [r["lower_bound"] <= r["truth_energy"] and r["energy"] - r["tolerance"] <= r["truth_energy"]
                          for r in picked]
            if picked:
                lines.append(f"{category}, {len(picked)}, {sum(r['certified'] for r in picked)}, {sum(consistent)}, "
                             f"{sum(r['relative_error'] < RECOVERED for r in picked)}, "
                             f"{_median([r['cpu_seconds'] for r in picked]):.3f}")
    lines += ["", f"## Overview (refine {refine}): method, n_p / true, category, instances, recovered, "
                  "median error, median CPU seconds"]
    overview: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["refine"] == refine:
            overview.setdefault((r["method"], r["fraction"], list(CATEGORIES).index(r["category"])), []).append(r)
    for (method, fraction, c), group in sorted(overview.items()):
        lines.append(f"{method}, {fraction:g}, {list(CATEGORIES)[c]}, {len(group)}, "
                     f"{sum(r['relative_error'] < RECOVERED for r in group)}, {_median([r['error'] for r in group]):.4f}, "
                     f"{_median([r['cpu_seconds'] for r in group]):.2f}")
    compared = [r for r in rows if r["method"] == "RPM-HTB similarity" and r["category"] == "outlier"
                and r["fraction"] == 1.0]
    refines = sorted({r["refine"] for r in compared})
    if len(refines) > 1:
        common = set.intersection(*({(r["shape"], r["level"], r["instance"]) for r in compared if r["refine"] == v}
                                    for v in refines))
        lines += ["", "## The final refinement (refine = 0: the paper's upper bound alone), "
                      f"same {len(common)} outlier instances, similarity, n_p = true count"]
        for v in refines:
            picked = [r for r in compared if r["refine"] == v and (r["shape"], r["level"], r["instance"]) in common]
            lines.append(f"refine {v}: recovered {sum(r['relative_error'] < RECOVERED for r in picked)}/{len(picked)}, "
                         f"median error {_median([r['error'] for r in picked]):.4f}, median energy "
                         f"{_median([r['energy'] for r in picked]):.4g}, median CPU "
                         f"{_median([r['cpu_seconds'] for r in picked]):.2f} s")
    lines += ["", "## Per level: method, refine, shape, category, level, n_p / true, instances, "
                  "recovered, median error, mean error, median wall seconds, median CPU seconds, median evaluations"]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["refine"], r["shape"], r["category"], r["level"], r["fraction"]), []).append(r)
    for (method, ref, shape, category, level, fraction), group in sorted(groups.items()):
        errors = [r["error"] for r in group]
        lines.append(f"{method}, {ref}, {shape}, {category}, {level}, {fraction:g}, {len(group)}, "
                     f"{sum(r['relative_error'] < RECOVERED for r in group)}, {_median(errors):.4f}, "
                     f"{np.mean(errors):.4f}, {_median([r['seconds'] for r in group]):.2f}, "
                     f"{_median([r['cpu_seconds'] for r in group]):.2f}, "
                     f"{int(_median([r['evaluations'] for r in group]))}")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], refine: int, path: Path) -> None:
    """Fig. 6 layout: mean error per level for each shape (rows 1-2), mean seconds per level (row 3)."""
    rows = [r for r in rows if r["refine"] == refine]
    categories = [c for c in CATEGORIES if any(r["category"] == c for r in rows)]
    if not categories:
        return
    series = sorted({(r["method"], r["fraction"]) for r in rows})
    fig, axes = plt.subplots(3, len(categories), figsize=(3.2 * len(categories), 8.4), squeeze=False)
    styles = {"RPM-HTB similarity": "-", "RPM-HTB affine": "--", "qBnB rigid bijective": ":"}
    colours = plt.cm.viridis(np.linspace(0.0, 0.85, max(1, len({f for _, f in series}))))
    fractions = sorted({f for _, f in series})
    for c, category in enumerate(categories):
        for method, fraction in series:
            label = f"{method.replace('RPM-HTB ', '')}, n_p={fraction:g}"
            style = dict(ls=styles.get(method, ":"), color=colours[fractions.index(fraction)], marker="o", ms=3)
            for s, shape in enumerate(SHAPES):
                picked = [r for r in rows if r["method"] == method and r["fraction"] == fraction
                          and r["category"] == category and r["shape"] == shape]
                levels = sorted({r["level"] for r in picked})
                if levels:
                    axes[s, c].plot(levels, [np.mean([r["error"] for r in picked if r["level"] == v]) for v in levels],
                                    label=label, **style)
            picked = [r for r in rows if r["method"] == method and r["fraction"] == fraction
                      and r["category"] == category]
            levels = sorted({r["level"] for r in picked})
            if levels:
                axes[2, c].plot(levels, [np.mean([r["cpu_seconds"] for r in picked if r["level"] == v]) for v in levels],
                                label=label, **style)
        axes[0, c].set_title(category)
        axes[2, c].set_xlabel("level")
    for s, shape in enumerate(SHAPES):
        axes[s, 0].set_ylabel(f"{shape}: error")
    axes[2, 0].set_ylabel("CPU seconds (both shapes)")
    handles: dict[str, object] = {}
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    fig.legend(list(handles.values()), list(handles.keys()), loc="lower center", ncol=min(6, len(handles)), fontsize=8)
    fig.suptitle("RPM-HTB on rpm2d_prgls: mean registration error and CPU seconds per level (Lian & Zuo Fig. 6 layout)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=10, help="instances 1..N of every level")
    parser.add_argument("--fractions", default="0.5,0.75,1", help="n_p as fractions of the true count")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated names from METHODS")
    parser.add_argument("--categories", default=",".join(CATEGORIES))
    parser.add_argument("--shapes", default=",".join(SHAPES))
    parser.add_argument("--refine", type=int, default=REFINED_STARTS, help="rpm_htb_linear's refine")
    parser.add_argument("--plot-only", action="store_true", help="summarise and plot the stored runs only")
    parser.add_argument("--fresh", action="store_true", help="discard the stored runs first")
    args = parser.parse_args()
    RESULTS.mkdir(exist_ok=True)
    store = RESULTS / "rpm2d.jsonl"
    if args.fresh and store.exists():
        store.unlink()
    rows = load_rows(store)
    if not args.plot_only:
        if not DATA.is_dir():
            raise SystemExit(f"{DATA}: the rpm2d_prgls data is not available")
        done = {key(r) for r in rows}
        fractions = [float(f) for f in args.fractions.split(",")]
        plan = [(method, shape, category, level, instance, fraction)
                for category in args.categories.split(",") for shape in args.shapes.split(",")
                for level in range(1, CATEGORIES[category] + 1) for instance in range(1, args.instances + 1)
                for method in args.methods.split(",") for fraction in fractions]
        with store.open("a") as fh:
            for k, (method, shape, category, level, instance, fraction) in enumerate(plan):
                if (method, shape, category, level, instance, fraction, args.refine) in done:
                    continue
                row = run_one(method, shape, category, level, instance, fraction, args.refine)
                if row is None:
                    continue
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                rows.append(row)
                print(f"[{k + 1}/{len(plan)}] {method}, {shape} {category} {level}.{instance}, n_p={row['matches']}: "
                      f"error {row['error']:.4f}, {row['seconds']:.2f} s", flush=True)
    text = summarise(rows, args.refine)
    (RESULTS / "rpm2d.txt").write_text(text)
    plot(rows, args.refine, RESULTS / "rpm2d.png")
    print(text)


if __name__ == "__main__":
    main()
