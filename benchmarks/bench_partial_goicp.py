"""What a user would pick instead for partial overlap: Go-ICP with trimming on the 3D synthetic protocol.

The instances of ``benchmarks/bench_partial.py`` (teeth15 molars, n = 50,
instance 0 of every test and level, ``n_p`` = 1/2, 3/4 and 1/1 of the true
inliers) are given to Go-ICP (``py-goicp``, a benchmark-only dependency run in
a capped subprocess, as in ``bench_closest_point.py``) with trimming
``1 - n_p / n``: it fits the ``n_p`` model points closest to the scene,
a closest-point problem, not a one-to-one matching.  Its motion is scored as
the other methods are: the registration error (RMS distance of the moved
model inliers to their true partners, in RMS radii) and the partial energy
``F(R, t)`` of that motion (the best ``n_p``-matching, one k-cardinality
assignment), next to qBnB's and RPM-HTB's rows for the same instance from
``benchmarks/results/partial.jsonl`` (the qBnB and RPM-HTB code is what
wrote that file; their motions are deterministic, and qBnB's seconds there
are from that run).  Both clouds are centred and scaled jointly into
``[-1, 1]^3`` for Go-ICP; MSE threshold ``1e-3`` in those units (Go-ICP's demo setting).

Usage: ``python benchmarks/bench_partial_goicp.py [--goicp-python PY] [--cap S] [--quick]``;
writes ``benchmarks/results/partial_goicp.txt``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_closest_point import run_goicp  # noqa: E402
from bench_partial import PLAN, molar_clouds  # noqa: E402
from machine import describe  # noqa: E402

from morphoalign.assignment.partial import partial_assignment_nb  # noqa: E402
from morphoalign.registration.partial.evaluate import _cost_matrix_nb  # noqa: E402
from morphoalign.synthetic.damage import protocol_pair  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
QUICK = " (--quick: the first level of each, n_p = 1/1 only)"


def partial_energy_at(P, Q, R, t, k):
    C = np.empty((len(P), len(Q)))
    _cost_matrix_nb(np.ascontiguousarray(P), np.ascontiguousarray(Q), np.ascontiguousarray(R), np.asarray(t), C)
    return float(partial_assignment_nb(C, k, np.inf).lower)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--goicp-python", default=str(ROOT.parent / "fragment-venv" / "bin" / "python"))
    parser.add_argument("--cap", type=float, default=60.0, help="seconds per Go-ICP run")
    parser.add_argument("--quick", action="store_true", help="the first level of every test at n_p = 1/1 only")
    args = parser.parse_args()
    python = args.goicp_python
    if not Path(python).exists() or subprocess.run([python, "-c", "import py_goicp"], capture_output=True).returncode:
        raise SystemExit(f"{python}: no Python with py_goicp; give --goicp-python")
    n, tests, _, fractions, _ = PLAN[0]
    if args.quick:
        tests, fractions = {test: levels[:1] for test, levels in tests.items()}, (1.0,)
    cloud = molar_clouds(n, 1)[0]
    previous = {}
    for line in open(RESULTS / "partial.jsonl"):
        r = json.loads(line)
        previous[(r["n"], r["test"], r["level"], r["instance"], r["fraction"], r["method"])] = r
    radius = float(np.sqrt(np.mean(np.sum(cloud**2, axis=1))))
    rows = []
    for test, levels in tests.items():
        for level in levels:
            rng = np.random.default_rng(1000 * n + int(1000 * level))
            pair = protocol_pair(cloud, rng, test, level)
            p_bar, q_bar = pair.model.mean(axis=0), pair.scene.mean(axis=0)
            P0, Q0 = pair.model - p_bar, pair.scene - q_bar
            s = 0.9 / max(np.abs(P0).max(), np.abs(Q0).max())
            for fraction in fractions:
                k = max(3, int(round(fraction * pair.inliers)))
                trim = 1.0 - k / n
                go = run_goicp(python, s * Q0, s * P0, mse=1e-3, trim=trim, box=(np.zeros(3), np.full(3, 1.0)),
                               cap=args.cap)
                row = {"test": test, "level": level, "fraction": fraction, "k": k}
                if go is None or go.get("capped") or "error" in go:
                    row.update(goicp="capped" if go and go.get("capped") else "error", goicp_seconds=args.cap)
                else:
                    R = np.asarray(go["rotation"])
                    t = q_bar - R @ p_bar + np.asarray(go["translation"]) / s
                    row.update(goicp="ok", goicp_seconds=go["dt_seconds"] + go["seconds"],
                               goicp_error=pair.registration_error(R, t) / radius,
                               goicp_energy=partial_energy_at(pair.model, pair.scene, R, t, k))
                for method in ("qbnb", "rpm-htb"):
                    r = previous.get((n, test, level, 0, fraction, method))
                    if r is not None:
                        row[method] = r
                rows.append(row)
                print(row["test"], level, fraction, row["goicp"], f"{row.get('goicp_error', np.nan):.3g}",
                      f"{row['goicp_seconds']:.1f}s", flush=True)
    lines = ["Go-ICP with trimming on the partial protocol (benchmarks/bench_partial_goicp.py)",
             f"n = {n}, instance 0 of every test and level{QUICK if args.quick else ''}; trim = 1 - n_p / n; "
             "MSE threshold 1e-3 in [-1, 1]^3 "
             f"units; each Go-ICP run capped at {args.cap:g} s. qBnB and RPM-HTB: the same instances' rows of "
             "partial.jsonl. error in RMS radii; energy: F(R, t) at n_p matches (the energy both other methods "
             "minimise), at unit centroid size.", "", describe(), "",
             f"{'test':<12}{'level':>6}{'n_p':>6}{'goicp err':>11}{'energy':>10}{'s':>7}{'qbnb err':>10}{'energy':>10}"
             f"{'s':>7}{'cert':>6}{'htb err':>9}{'energy':>10}{'s':>7}"]
    for row in rows:
        q, h = row.get("qbnb", {}), row.get("rpm-htb", {})
        lines.append(f"{row['test']:<12}{row['level']:>6g}{row['fraction']:>6g}"
                     f"{row.get('goicp_error', np.nan):>11.3g}{row.get('goicp_energy', np.nan):>10.3g}"
                     f"{row['goicp_seconds']:>7.1f}{q.get('error', np.nan):>10.3g}{q.get('energy', np.nan):>10.3g}"
                     f"{q.get('seconds', np.nan):>7.1f}{'yes' if q.get('certified') else 'no':>6}"
                     f"{h.get('error', np.nan):>9.3g}{h.get('energy', np.nan):>10.3g}{h.get('seconds', np.nan):>7.1f}")
    ok = [r for r in rows if r["goicp"] == "ok" and "qbnb" in r]
    lower = sum(r["qbnb"]["energy"] <= r["goicp_energy"] * (1 + 1e-4) + 1e-12 for r in ok)
    lines += ["", f"qBnB energy at or below Go-ICP's motion's: {lower} of {len(ok)} finished Go-ICP runs; "
              f"Go-ICP capped or failed on {len(rows) - len(ok)} of {len(rows)}",
              f"median error: Go-ICP {np.median([r['goicp_error'] for r in ok]) if ok else np.nan:.3g}, "
              f"qBnB {np.median([r['qbnb']['error'] for r in ok]) if ok else np.nan:.3g} (same runs); "
              f"median seconds: Go-ICP {np.median([r['goicp_seconds'] for r in rows]):.1f}, "
              f"qBnB {np.median([r['qbnb']['seconds'] for r in rows if 'qbnb' in r]):.1f}"]
    (RESULTS / "partial_goicp.txt").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
