"""Real damaged molars in a study: ``align --overlap`` against the intact study's frames.

Seven to ten molars of ``../shared/data/pnas40``; a third of them lose 20-30% of
their surface to a plane cut (the way a fossil crown breaks).  Every file is
moved by a known rigid motion and written as PLY.  The study is aligned from
the command line at ``--overlap`` F and at ``--overlap 1``; the frame of each
specimen (its transform applied to its intact mesh) is compared with the frame
the intact study gives it (``--points 200``, bijective), after the one common
orthogonal transform between two studies' frames is taken out.  The ``--overlap``
study's stored pairs are synchronised a second time in the same run with
distance weights alone and every pair's best pose (the synchronisation before
pair reliabilities and near-equal other poses), side by side.

Usage: ``python benchmarks/bench_overlap_real.py [COUNT [POINTS [LIMIT]]] [--seeds S ...] [--keep DIR]``: one
study per seed (its cuts and motions), with a tally of the frames over all seeds at the end; with ``--keep`` the
studies are written under DIR and kept, and a second run on the same DIR resumes them (every pair stored: only the
synchronisation and the exports run again). Writes ``results/overlap_real.txt``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from machine import describe, write_results
from scipy.spatial.transform import Rotation

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pnas40" / "meshes"
CUT = {1: 0.75, 3: 0.70, 5: 0.80}  # specimen index -> fraction of the faces kept


def cut(mesh: trimesh.Trimesh, keep: float, rng: np.random.Generator) -> trimesh.Trimesh:
    """The faces on one side of a random plane, ``keep`` of them (a broken crown)."""
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    u = rng.normal(size=3)
    side = (V[F].mean(1) - V.mean(0)) @ u
    part = trimesh.Trimesh(V, F[side <= np.quantile(side, keep)], process=False)
    part.remove_unreferenced_vertices()
    return part


def align(folder: Path, out: Path, *options: str) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "morphoalign", "align", str(folder), "--out", str(out), "--workers", "2",
                    "--no-report", *options], check=True, capture_output=True)
    return time.perf_counter() - start


def rotations(out: Path) -> dict[str, np.ndarray]:
    doc = json.loads((out / "transforms.json").read_text())
    return {name: np.asarray(s["rotation"]) for name, s in doc["specimens"].items()}


def frame_errors(study: dict[str, np.ndarray], truth: dict[str, np.ndarray], motion: dict[str, np.ndarray]):
    """Per specimen, degrees between its frame and the truth's after the best common orthogonal map."""
    names = sorted(truth)
    D = {k: study[k] @ motion[k] @ truth[k].T for k in names}
    U, _, Vt = np.linalg.svd(sum(D.values()))
    G = U @ Vt
    out = {}
    for k in names:
        E = D[k] @ G.T
        if np.linalg.det(E) < 0:
            out[k] = float("nan")  # handedness wrong
        else:
            out[k] = float(np.degrees(Rotation.from_matrix(E).magnitude()))
    return out


def distance_weights_only(out: Path) -> dict[str, np.ndarray]:
    """The frames of a finished study re-synchronised with distance weights alone and every pair's best pose."""
    import warnings

    import morphoalign.collection.sync as sync
    from morphoalign.collection.run import read_results

    reliability, near = sync.edge_reliability, sync.NEAR_EQUAL_POSE
    sync.edge_reliability, sync.NEAR_EQUAL_POSE = (lambda data: 1.0), -1.0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = read_results(out)
    finally:
        sync.edge_reliability, sync.NEAR_EQUAL_POSE = reliability, near
    return {k: np.asarray(result.sync.transforms[k]) for k in result.specimens}


def pairs_summary(out: Path) -> str:
    import csv
    rows = list(csv.DictReader(open(out / "pairs.csv")))
    cert = sum(r.get("certified", "").upper() == "TRUE" for r in rows)
    secs = sorted(float(r["seconds"]) for r in rows if r.get("seconds"))
    med = secs[len(secs) // 2] if secs else float("nan")
    return f"{cert}/{len(rows)} certified, per pair median {med:.2f} s, max {max(secs) if secs else float('nan'):.2f} s"


def summary_counts(errors: list[float]) -> str:
    """How many frames are within 10 degrees, 10-30, further, and of the wrong handedness."""
    values = np.array(errors, dtype=float)
    wrong = int(np.isnan(values).sum())
    ok = values[~np.isnan(values)]
    return (f"{int((ok <= 10).sum())} within 10 degrees, {int(((ok > 10) & (ok <= 30)).sum())} at 10-30, "
            f"{int((ok > 30).sum())} beyond 30, {wrong} of the wrong handedness (of {len(values)})")


def study(seed: int, count: int, points: str, limit: str, tmp: Path, lines: list[str], tally: dict) -> None:
    """One damaged study (cuts and motions from ``seed``) at ``--overlap 1`` and 0.7, against the intact one."""
    rng = np.random.default_rng(seed)
    files = sorted(DATA.glob("*.off"))[:count]
    intact, damaged = tmp / "intact", tmp / "damaged"
    intact.mkdir(parents=True, exist_ok=True), damaged.mkdir(exist_ok=True)
    motion = {}
    for i, f in enumerate(files):
        mesh = trimesh.load(f, process=False)
        mesh.export(intact / (f.stem + ".ply"))
        part = cut(mesh, CUT[i], rng) if i in CUT else mesh.copy()
        R = Rotation.random(random_state=rng).as_matrix()
        part.apply_transform(np.block([[R, rng.normal(size=(3, 1)) * 5], [np.zeros((1, 3)), np.ones((1, 1))]]))
        part.export(damaged / (f.stem + ".ply"))
        motion[f.stem] = R
    identity = {k: np.eye(3) for k in motion}
    lines.append(f"seed {seed}:")
    t = align(intact, tmp / "truth", "--points", "200")
    truth = rotations(tmp / "truth")
    lines.append(f"intact study, 200 points: {t:.1f} s; {pairs_summary(tmp / 'truth')}")
    t = align(intact, tmp / "intact30", "--points", points)
    err = frame_errors(rotations(tmp / "intact30"), truth, identity)
    lines.append(f"intact study, {points} points: {t:.1f} s; {pairs_summary(tmp / 'intact30')}")
    lines.append("   " + "  ".join(f"{k[:3]} {v:.2f}" for k, v in err.items()))
    for F in ("1", "0.7"):
        out = tmp / f"damaged{F}"
        t = align(damaged, out, "--points", points, "--overlap", F, "--time-limit", limit)
        err = frame_errors(rotations(out), truth, motion)
        tally.setdefault(f"--overlap {F}", []).extend(err.values())
        ref = json.loads((out / "transforms.json").read_text())["reference"]
        lines.append(f"damaged study, --overlap {F}, {points} points, --time-limit {limit}: {t:.1f} s; "
                     f"{pairs_summary(out)}; reference {ref}")
        lines.append("   " + "  ".join(f"{k[:3]}{'*' if i in CUT else ''} {v:.2f}" for i, (k, v) in enumerate(err.items())))
        if F != "1":
            doc = json.loads((out / "transforms.json").read_text())
            lines.append(f"   pairs placed at a near-equal other pose: {len(doc['other_poses'])}; "
                         f"warnings: {'; '.join(doc['warnings']) or 'none'}")
            err = frame_errors(distance_weights_only(out), truth, motion)
            tally.setdefault(f"--overlap {F}, distance weights and best poses only", []).extend(err.values())
            lines.append("   the same pairs, distance weights and best poses only:")
            lines.append("   " + "  ".join(f"{k[:3]}{'*' if i in CUT else ''} {v:.2f}"
                                          for i, (k, v) in enumerate(err.items())))


def main() -> None:
    if not DATA.is_dir():
        print("needs ../shared/data/pnas40")
        return
    parser = argparse.ArgumentParser()
    parser.add_argument("count", nargs="?", type=int, default=7)
    parser.add_argument("points", nargs="?", default="30")
    parser.add_argument("limit", nargs="?", default="10")
    parser.add_argument("--seeds", type=int, nargs="+", default=[7], help="one study per seed (cuts and motions)")
    parser.add_argument("--keep", type=Path, default=None, help="write the studies here and keep them (resumable)")
    args = parser.parse_args()
    lines: list[str] = []
    tally: dict[str, list[float]] = {}
    for seed in args.seeds:
        first = len(lines)
        with tempfile.TemporaryDirectory() as scratch:
            tmp = Path(scratch) if args.keep is None else args.keep / f"seed{seed}"
            study(seed, args.count, args.points, args.limit, tmp, lines, tally)
        print("\n".join(lines[first:]), flush=True)
    lines += ["", "frames of the damaged studies, all seeds, against the intact study's (200 points):"]
    lines += [f"   {name}: {summary_counts(values)}" for name, values in tally.items()]
    title = "Real damaged molars in a study (benchmarks/bench_overlap_real.py)"
    write_results(Path(__file__).parent / "results" / "overlap_real.txt", [title, "", describe(), ""] + lines)


if __name__ == "__main__":
    main()
