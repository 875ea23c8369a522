"""Rigid closest-point fits: morphoalign's nested qBnB side by side with Go-ICP, in one run.

Protocols (issue 10; the paper is Dym & Kovalsky 2019, Section 4):

* ``demo``: Go-ICP's own bunny demo (``../shared/data/goicp_bunny``): the
  first n points of the shuffled partial view against the 35,947-point
  model, MSE threshold 1e-3 (``atol = 1e-3 n``), no trimming, Go-ICP's
  300^3 distance transform.
* ``noise`` (Figure 3(b) on this data): 100 view points with Gaussian noise of
  standard deviation sigma (the data's normalised units), MSE threshold 1e-3.
* ``paper``: the paper's bunny row, 500 view points at sigma = 0.1, MSE threshold 1e-3.
* ``tolerance`` (Figure 3(a)): 50 view points, sigma = 0.05, MSE tolerance
  1e-1 to 1e-3, qBnB with exact closest points (no grid).
* ``teeth``: fragments (30 and 70 % of the surface) of teeth15 molars, 100
  farthest points each, light noise, moved by a random rigid motion, to their
  full meshes; both clouds scaled jointly into [-1, 1]^3 for Go-ICP.

Both methods get the same points, the same tolerance and the same translation
cube (the cube enclosing qBnB's translation box, which comes from the model's
extent).  Every final energy is recomputed with exact closest points (scipy's
cKDTree); a certificate "holds" when the method's claim ``energy - min <=
tolerance`` is proven with exact distances by qBnB's certified lower bound,
"fails" when qBnB found an energy lower by more than the tolerance, and is
"undecided" otherwise.  qBnB's own claim uses only exact-distance bounds.

Go-ICP (``py-goicp``, GPL) is a benchmark-only dependency, never a requirement
of the package: it is run with the Python of ``--goicp-python`` (default
``../fragment-venv/bin/python`` beside the repository) in a subprocess capped
at ``--goicp-cap`` seconds, and skipped when absent.  Its evaluation count
(translation boxes evaluated, as qBnB's inner evaluations) comes from one
counter added to its source for this benchmark.

Usage: ``python benchmarks/bench_closest_point.py [--quick]``; writes
``benchmarks/results/closest_point.txt`` and ``closest_point.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine import describe  # noqa: E402

from morphoalign import fit_fragment  # noqa: E402
from morphoalign.io.meshes import load_mesh  # noqa: E402
from morphoalign.registration.fragment.closest import build_model_index  # noqa: E402
from morphoalign.registration.fragment.fit import translation_box  # noqa: E402
from morphoalign.sampling import farthest_point_sampling  # noqa: E402

DATA = ROOT / ".." / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results"

_GOICP_DRIVER = r"""
import json, sys, time
import numpy as np
from py_goicp import GoICP, POINT3D, ROTNODE, TRANSNODE
job = json.load(open(sys.argv[1]))
model = np.load(job["model"]); data = np.load(job["data"])
g = GoICP()
g.loadModelAndData(len(model), [POINT3D(*map(float, p)) for p in model],
                   len(data), [POINT3D(*map(float, p)) for p in data])
g.setDTSizeAndFactor(job["dt_size"], job["dt_factor"])
r = ROTNODE(); r.a = -3.1416; r.b = -3.1416; r.c = -3.1416; r.w = 6.2832
t = TRANSNODE(); t.x, t.y, t.z = job["trans_min"]; t.w = job["trans_width"]
g.setInitNodeRot(r); g.setInitNodeTrans(t)
g.MSEThresh = job["mse"]; g.trimFraction = job["trim"]; g.doTrim = job["trim"] > 0
t0 = time.perf_counter(); g.BuildDT(); t1 = time.perf_counter(); g.Register(); t2 = time.perf_counter()
print("GOICP_RESULT " + json.dumps({"rotation": g.optimalRotation(), "translation": g.optimalTranslation(),
                                    "dt_seconds": t1 - t0, "seconds": t2 - t1}), flush=True)
"""


def read_points(path: Path) -> np.ndarray:
    """Go-ICP's text format: the number of points, then one ``x y z`` line per point."""
    with open(path) as fh:
        count = int(fh.readline())
        return np.loadtxt(fh, max_rows=count).reshape(-1, 3)


def exact_energy(model_tree, points, R, t, k):
    d, _ = model_tree.query(points @ np.asarray(R).T + np.asarray(t))
    return float(np.sum(np.sort(d * d)[:k]))


def run_goicp(python: str | None, model, data, *, mse, trim, box, cap, dt_size=300, dt_factor=2.0):
    """Go-ICP in a capped subprocess; ``None`` when it is not installed."""
    if python is None:
        return None
    centre, half = box
    width = 2.0 * float(np.max(half))
    with tempfile.TemporaryDirectory() as tmp:
        np.save(f"{tmp}/model.npy", model)
        np.save(f"{tmp}/data.npy", data)
        job = {"model": f"{tmp}/model.npy", "data": f"{tmp}/data.npy", "dt_size": dt_size, "dt_factor": dt_factor,
               "trans_min": [float(c - width / 2) for c in centre], "trans_width": width, "mse": mse, "trim": trim}
        Path(f"{tmp}/job.json").write_text(json.dumps(job))
        Path(f"{tmp}/driver.py").write_text(_GOICP_DRIVER)
        start = time.perf_counter()
        try:
            proc = subprocess.run([python, f"{tmp}/driver.py", f"{tmp}/job.json"], capture_output=True, text=True,
                                  timeout=cap)
        except subprocess.TimeoutExpired:
            return {"capped": True, "seconds": time.perf_counter() - start}
    out = {"capped": False}
    for line in proc.stdout.splitlines():
        if line.startswith("GOICP_RESULT "):
            out.update(json.loads(line[len("GOICP_RESULT "):]))
        elif line.startswith("GOICP_EVALUATIONS "):
            out["evaluations"] = int(line.split()[1])
    if "rotation" not in out:
        return {"capped": False, "error": proc.stderr.strip().splitlines()[-1:] or ["no output"]}
    return out


def verdict(energy, tol, lower, best):
    if energy - lower <= tol * (1 + 1e-12):
        return "holds"
    if energy - best > tol:
        return "FAILS"
    return "undecided"


def compare(name, model, data, *, mse, trim=0.0, goicp_python, cap, grid_size=128, index=None, index_seconds=0.0,
            rows, rtol=0.0, limit=600.0):
    """One problem, both methods; appends a row and returns it.

    ``index_seconds`` (the build time of a prebuilt ``index``) is charged to
    qBnB's total, as Go-ICP builds its transform on every run.
    """
    n = len(data)
    k = n - int(np.floor(trim * n + 1e-12))
    atol = mse * k
    tree = cKDTree(model)
    fit = fit_fragment(data, model, rtol=rtol, atol=atol, trim=trim, index=index, reflection=False,
                       max_lookups=None, grid_size=grid_size, time_limit=limit)  # rotations only, as Go-ICP
    ours = exact_energy(tree, data, fit.rotation, fit.translation, k)
    assert abs(ours - fit.energy) <= 1e-9 * max(ours, 1e-12)
    centred = data - data.mean(axis=0)
    box = translation_box(model, centred, k)
    # Go-ICP translates the raw data: shift the box by the data centroid's image is not
    # possible before R is known, so it gets the cube around the box widened by |centroid|.
    shift = float(np.linalg.norm(data.mean(axis=0)))
    go = run_goicp(goicp_python, model, data, mse=mse, trim=trim, box=(box[0], box[1] + shift), cap=cap)
    tol = max(atol, rtol * ours)
    row = {"problem": name, "n": n, "m": len(model), "mse_tol": mse, "trim": trim,
           "qbnb_seconds": fit.seconds + index_seconds, "qbnb_index_seconds": fit.index_seconds + index_seconds,
           "qbnb_search_seconds": fit.seconds - fit.index_seconds,
           "qbnb_evaluations": fit.evaluations, "qbnb_outer": fit.outer_evaluations,
           "qbnb_exact_evaluations": fit.exact_evaluations, "qbnb_energy": ours, "qbnb_lower": fit.lower_bound,
           "qbnb_certified": fit.certified, "qbnb_stop": fit.stop_reason,
           "qbnb_verdict": verdict(ours, tol, fit.lower_bound, ours)}
    if go is None:
        row["goicp"] = "absent"
    elif go.get("capped"):
        row.update({"goicp": "capped", "goicp_seconds": go["seconds"]})
    elif "error" in go:
        row.update({"goicp": "error: " + " ".join(go["error"])})
    else:
        e = exact_energy(tree, data, go["rotation"], go["translation"], k)
        row.update({"goicp": "ok", "goicp_dt_seconds": go["dt_seconds"], "goicp_search_seconds": go["seconds"],
                    "goicp_seconds": go["dt_seconds"] + go["seconds"], "goicp_evaluations": go.get("evaluations"),
                    "goicp_energy": e, "goicp_verdict": verdict(e, tol, fit.lower_bound, min(ours, e))})
    rows.append(row)
    print(json.dumps(row), flush=True)
    return row


def _noisy(points, sigma, rng):
    return points + rng.normal(size=points.shape) * sigma


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes, levels and instances")
    parser.add_argument("--goicp-python", default=str(ROOT.parent / "fragment-venv" / "bin" / "python"))
    parser.add_argument("--goicp-cap", type=float, default=90.0, help="seconds per Go-ICP run")
    parser.add_argument("--qbnb-limit", type=float, default=90.0, help="time limit of each qBnB fit (s)")
    parser.add_argument("--instances", type=int, default=1, help="instances per noise level")
    args = parser.parse_args()
    goicp_python = args.goicp_python if Path(args.goicp_python).exists() else None
    if goicp_python is not None:
        check = subprocess.run([goicp_python, "-c", "import py_goicp"], capture_output=True)
        goicp_python = goicp_python if check.returncode == 0 else None
    bunny = DATA / "goicp_bunny"
    if not bunny.is_dir():
        raise SystemExit(f"{bunny}: not found (the benchmark needs ../shared/data)")
    model = read_points(bunny / "model_bunny.txt")
    view = read_points(bunny / "data_bunny.txt")
    view = view[np.random.default_rng(0).permutation(len(view))]
    rows: list[dict] = []
    t_index = time.perf_counter()
    index = build_model_index(model)
    index_seconds = time.perf_counter() - t_index
    t_exact = time.perf_counter()
    exact_index = build_model_index(model, grid_size=None)
    exact_seconds = time.perf_counter() - t_exact
    cap = args.goicp_cap

    limit = args.qbnb_limit
    common = {"goicp_python": goicp_python, "cap": cap, "rows": rows, "limit": limit}
    for n in ((100, 500) if args.quick else (100, 500, 1000)):
        compare(f"demo n={n}", model, view[:n], mse=1e-3, index=index, index_seconds=index_seconds, **common)
    levels = (0.0, 0.05) if args.quick else (0.0, 0.05, 0.1)
    for sigma in levels:
        for i in range(args.instances):
            rng = np.random.default_rng(100 + i)
            data = _noisy(view[rng.permutation(len(view))[:100]], sigma, rng)
            compare(f"noise sigma={sigma} #{i}", model, data, mse=1e-3, index=index, index_seconds=index_seconds,
                    **common)
    if not args.quick:
        # The paper's bunny row: 500 view points at noise 0.1 (qBnB under 7 minutes there, Go-ICP over 6 hours).
        rng = np.random.default_rng(300)
        data = _noisy(view[rng.permutation(len(view))[:500]], 0.1, rng)
        compare("paper n=500 sigma=0.1", model, data, mse=1e-3, index=index, index_seconds=index_seconds, **common)
    rng = np.random.default_rng(200)
    data = _noisy(view[rng.permutation(len(view))[:50]], 0.05, rng)
    for tol in ((1e-1, 1e-3) if args.quick else (1e-1, 1e-2, 1e-3)):
        compare(f"tolerance {tol:g}", model, data, mse=tol, index=exact_index, index_seconds=exact_seconds, **common)
    teeth = DATA / "teeth15" / "meshes"
    for tooth, fraction in ((("001", 0.3),) if args.quick else (("001", 0.3), ("003", 0.7))):
        V = load_mesh(teeth / f"{tooth}.off").vertices
        centre, scale = 0.5 * (V.min(0) + V.max(0)), 0.5 * float(np.max(np.ptp(V, axis=0)))
        V = (V - centre) / scale / 1.5  # the fragment's motions stay inside [-1, 1]^3
        rng = np.random.default_rng(int(tooth))
        u = rng.normal(size=3)
        side = (V - V.mean(0)) @ u
        part = V[side <= np.quantile(side, fraction)]
        fragment = _noisy(part[farthest_point_sampling(part, 100)], 0.002, rng)
        from scipy.spatial.transform import Rotation
        R = Rotation.random(random_state=rng).as_matrix()
        moved = (fragment - fragment.mean(0)) @ R.T + rng.uniform(-0.1, 0.1, 3)
        compare(f"tooth {tooth} {int(fraction * 100)}%", V, moved, mse=1e-4, **common)
    write_results(rows, index_seconds, index, goicp_python is not None, cap, limit)


def write_results(rows, index_seconds, index, have_goicp, cap, limit) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    lines = ["Rigid closest-point fits: morphoalign qBnB (nested, certified on exact distances) vs Go-ICP", ""]
    lines += [describe(), ""]
    grid = index.grid
    lines.append(f"qBnB distance grid for the bunny model: {grid.size}^3 nodes, spacing {grid.spacing:.4f}, "
                 f"{grid.nbytes / 2**20:.1f} MiB, built with the k-d tree in {index_seconds:.2f} s "
                 f"(grid alone {grid.build_seconds:.2f} s)")
    lines.append("Go-ICP: " + (f"py-goicp 0.0.4 (with one evaluation counter added), 300^3 transform, each run capped "
                               f"at {cap:.0f} s in a subprocess" if have_goicp else "absent (skipped)"))
    lines.append(f"qBnB: default options (grid {grid.size}^3; exact closest points for the tolerance protocol), "
                 f"each fit limited to {limit:.0f} s (a fit stopped by it is uncertified: verdict 'undecided').")
    lines.append("Times in seconds (qBnB: index build + search; Go-ICP: transform build + search); "
                 "evaluations: translation boxes evaluated (n closest points each).")
    lines.append("verdict: whether the method's claim 'energy - optimum <= tolerance' is proven with exact distances.")
    lines.append("")
    header = (f"{'problem':<24}{'n':>6}{'qBnB s':>9}{'(index)':>9}{'evals':>11}{'energy':>11}{'lower':>11}"
              f"{'verdict':>10}{'Go-ICP s':>10}{'(DT)':>8}{'evals':>12}{'energy':>11}{'verdict':>10}{'ratio':>8}")
    lines.append(header)
    for r in rows:
        go = r.get("goicp")
        if go == "ok":
            tail = (f"{r['goicp_seconds']:>10.2f}{r['goicp_dt_seconds']:>8.2f}{r['goicp_evaluations'] or 0:>12d}"
                    f"{r['goicp_energy']:>11.4g}{r['goicp_verdict']:>10}{r['goicp_seconds'] / r['qbnb_seconds']:>8.1f}")
        elif go == "capped":
            tail = f"{'>' + format(r['goicp_seconds'], '.0f'):>10}{'':>8}{'':>12}{'capped':>11}{'':>10}" \
                   f"{'>' + format(r['goicp_seconds'] / r['qbnb_seconds'], '.1f'):>8}"
        else:
            tail = f"{go:>10}"
        lines.append(f"{r['problem']:<24}{r['n']:>6}{r['qbnb_seconds']:>9.2f}{r['qbnb_index_seconds']:>9.2f}"
                     f"{r['qbnb_evaluations']:>11d}{r['qbnb_energy']:>11.4g}{r['qbnb_lower']:>11.4g}"
                     f"{r['qbnb_verdict']:>10}" + tail)
    lines.append("")
    lines.append("ratio = Go-ICP total seconds / qBnB total seconds (both including their model structures).")
    lines.append("A certificate with lower = 0 holds because the energy itself is below the tolerance (Go-ICP's easy "
                 "regime, E* < tolerance); qBnB fits stopped by their time limit are plotted at their count when stopped.")
    (RESULTS / "closest_point.txt").write_text("\n".join(lines) + "\n")
    (RESULTS / "closest_point.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    plot(rows)
    print("\n".join(lines))


def plot(rows) -> None:
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    noise = [r for r in rows if r["problem"].startswith("noise")]
    tols = [r for r in rows if r["problem"].startswith("tolerance")]
    for ax, subset, key, label in ((axes[0], tols, "mse_tol", "tolerance (MSE)"),
                                   (axes[1], noise, "sigma", "noise sigma")):
        if key == "sigma":
            xs = [float(r["problem"].split("=")[1].split()[0]) for r in subset]
        else:
            xs = [r["mse_tol"] for r in subset]
        ax.plot(xs, [r["qbnb_evaluations"] for r in subset], "o", label="qBnB")
        go = [(x, r.get("goicp_evaluations")) for x, r in zip(xs, subset) if r.get("goicp") == "ok"]
        if go:
            ax.plot([x for x, _ in go], [e for _, e in go], "s", label="Go-ICP")
        capped = [x for x, r in zip(xs, subset) if r.get("goicp") == "capped"]
        if capped:
            top = max([r["qbnb_evaluations"] for r in subset] + [e for _, e in go] + [1])
            ax.plot(capped, [top * 2] * len(capped), "v", label="Go-ICP capped")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("evaluations (translation boxes)")
        ax.legend()
    axes[0].set_xscale("log")
    axes[0].set_title("(a) n = 50, sigma = 0.05, exact closest points")
    axes[1].set_title("(b) n = 100, tolerance 1e-3")
    fig.tight_layout()
    fig.savefig(RESULTS / "closest_point.png", dpi=110)


if __name__ == "__main__":
    main()
