"""Fragments fitted to their own molar and to other molars: the residual, and whether the fit warns.

The protocol of ``bench_fragment_real.py`` (plane cuts of real molars keeping
30 and 50% of the surface, 200 points, noise of 0.5% of the model's size,
moved by a random rigid motion), each fragment fitted to its own molar and to
the other molars of the list, every model scaled to the fragment's molar's
size (its largest extent) and centred on it, as molars of one species in one
unit would be.  Fits use ``fit``'s defaults with a time limit (the residual,
not the certificate, is measured here).  Reported per fit: the RMS distance
as a share of the model's size, the warning threshold
(:func:`~morphoalign.registration.fragment.quality.foreign_threshold`), and
whether the fit warns.  Writes ``benchmarks/results/fragment_foreign.txt``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_fragment_real import DATA, RESULTS, fragment  # noqa: E402
from machine import describe, write_results  # noqa: E402

from morphoalign.collection.fragments import Shape, model_cloud, read_shape  # noqa: E402
from morphoalign.registration.fragment.closest import build_model_index  # noqa: E402
from morphoalign.registration.fragment.fit import fit_fragment  # noqa: E402
from morphoalign.registration.fragment.quality import foreign_threshold  # noqa: E402

TEETH = (("teeth15", "001"), ("teeth15", "005"), ("pnas40", "D09_sas"), ("pnas40", "J13_sas"))
FRAGMENTED = ("001", "D09_sas")
FRACTIONS = (0.3, 0.5)
TIME_LIMIT = 15.0
WORKERS = 2


def _size(points) -> float:
    return float(np.max(np.ptp(np.asarray(points, dtype=float), axis=0)))


def _rescaled(shape: Shape, like: Shape) -> Shape:
    """``shape`` scaled to ``like``'s largest extent and centred on its centroid."""
    V = np.asarray(shape.points, dtype=float)
    W = np.asarray(like.points, dtype=float)
    moved = (V - V.mean(0)) * (_size(W) / _size(V)) + W.mean(0)
    return Shape(id=shape.id, path=shape.path, points=moved, faces=shape.faces, sha256=shape.sha256)


def main() -> None:
    if not DATA.is_dir():
        print("needs ../shared/data")
        return
    shapes = {tooth: read_shape(DATA / folder / "meshes" / f"{tooth}.off") for folder, tooth in TEETH}
    rng = np.random.default_rng(11)
    lines = [f"{'fragment':<14}{'kept':>6}  {'model':<10}{'rmse % size':>12}{'threshold %':>12}  warns   seconds"]
    own, foreign = [], []
    for tooth in FRAGMENTED:
        for fraction in FRACTIONS:
            points, _ = fragment(shapes[tooth], fraction, rng)
            for other in shapes:
                model = model_cloud(shapes[tooth] if other == tooth else _rescaled(shapes[other], shapes[tooth]))
                index = build_model_index(model)
                start = time.perf_counter()
                fit = fit_fragment(points, model, index=index, time_limit=TIME_LIMIT, workers=WORKERS)
                seconds = time.perf_counter() - start
                share = 100 * fit.rmse / _size(model)
                (own if other == tooth else foreign).append((share, bool(fit.warning)))
                lines.append(f"{tooth:<14}{fraction:>6.0%}  {other:<10}{share:>12.2f}"
                             f"{100 * foreign_threshold(model) / _size(model):>12.2f}  {'yes' if fit.warning else 'no':<6}"
                             f"{seconds:>9.1f}")
                print(lines[-1], flush=True)
    lines += ["",
              f"own molar: rmse {min(s for s, _ in own):.2f}-{max(s for s, _ in own):.2f}% of the size, "
              f"{sum(w for _, w in own)} of {len(own)} warn",
              f"other molars: rmse {min(s for s, _ in foreign):.2f}-{max(s for s, _ in foreign):.2f}% of the size, "
              f"{sum(w for _, w in foreign)} of {len(foreign)} warn"]
    title = "Fragments fitted to their own molar and to others: the residual and the warning (bench_fragment_foreign.py)"
    write_results(RESULTS / "fragment_foreign.txt",
                  [title, "", describe(), "",
                   f"200 points, noise 0.5% of the size, fit's defaults with a {TIME_LIMIT:g} s limit, {WORKERS} threads; "
                   "other molars scaled to the fragment's molar's size", ""] + lines)


if __name__ == "__main__":
    main()
