"""``--overlap`` in the product: what the default path costs, and damaged collections aligned with and without it.

Run:  .venv/bin/python benchmarks/bench_overlap.py [--quick]
Writes benchmarks/results/overlap.txt (machine description included).

1. The default path: ``align_pair(P, Q)`` and ``align_pair(P, Q, overlap=1)``
   (what every collection pair now calls) on molar-like crowns at
   n = 50 and 100, interleaved, best of 5 each: the same bijective search,
   so the same energy and evaluations, and the ratio of seconds is noise.
2. Damaged collections: one intact crown and damaged copies (a patch of
   ``removed`` of its points replaced by debris, size kept:
   :func:`morphoalign.synthetic.damage.size_preserving_damaged_copy`, under random
   rigid motions), aligned by ``align_collection`` at ``overlap = 1`` and at
   ``1 - 2 removed`` (what two damaged copies share at least): wall seconds,
   pairs certified, and the largest disagreement of the synchronised frames
   with the truth, in degrees and as the RMS distance (unit centroid size)
   between two specimens' images of the points both kept.  Each pair has a
   time limit (:data:`TIME_LIMIT`): a partial pair whose local seeds miss the
   optimum can take the search millions of boxes.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import describe  # noqa: E402

from morphoalign.collection.run import align_collection, read_results  # noqa: E402
from morphoalign.collection.sync import errors_against_truth  # noqa: E402
from morphoalign.io.meshes import write_ply  # noqa: E402
from morphoalign.registration.pair import align_pair  # noqa: E402
from morphoalign.sampling import sample_vertices  # noqa: E402
from morphoalign.synthetic.crowns import random_rotation, species_template  # noqa: E402
from morphoalign.synthetic.damage import size_preserving_damaged_copy  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "overlap.txt"
#: (points, specimens, removed fraction)
COLLECTIONS = ((20, 4, 0.2), (30, 4, 0.2), (30, 6, 0.2))
#: Seconds per pair: a partial pair whose local seeds miss the optimum can need millions of boxes to find it.
TIME_LIMIT = 10.0
QUICK_COLLECTIONS = ((20, 4, 0.2),)


def default_path(n: int, repeats: int = 5) -> str:
    P = sample_vertices(np.asarray(species_template("alpha").vertices), n)
    Q = sample_vertices(np.asarray(species_template("beta").vertices), n) @ random_rotation(np.random.default_rng(0)).T
    align_pair(P, Q)  # compile
    times = {"plain": [], "overlap=1": []}
    results = {}
    for _ in range(repeats):
        for name, kwargs in (("plain", {}), ("overlap=1", {"overlap": 1.0})):
            start = time.perf_counter()
            results[name] = align_pair(P, Q, **kwargs)
            times[name].append(time.perf_counter() - start)
    same = results["plain"].energy == results["overlap=1"].energy and \
        results["plain"].evaluations == results["overlap=1"].evaluations
    best = {k: min(v) for k, v in times.items()}
    return (f"n = {n}: plain {best['plain']:.3f} s, overlap=1 {best['overlap=1']:.3f} s (ratio "
            f"{best['overlap=1'] / best['plain']:.2f}); {results['plain'].evaluations} evaluations; identical "
            f"result: {same}")


def write_collection(folder: Path, n: int, count: int, removed: float) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    template = sample_vertices(np.asarray(species_template("alpha").vertices), n)
    faces = np.arange(3 * (n // 3)).reshape(-1, 3)
    rng = np.random.default_rng(3)
    write_ply(folder / "s0.ply", template, faces)
    truth = {"s0": (np.eye(3), {j: template[j] for j in range(n)})}
    for k in range(1, count):
        pair = size_preserving_damaged_copy(template, rng, removed=removed)
        write_ply(folder / f"s{k}.ply", pair.scene, faces)
        truth[f"s{k}"] = (pair.rotation, {j: pair.scene[c] for j, c in enumerate(pair.correspondence) if c >= 0})
    return truth


def collection_rows(plan) -> list[str]:
    from morphoalign.registration.partial import search as partial

    rows = ["points specimens removed overlap  seconds certified  max_angle_deg  max_rms_position  partial search"]
    with tempfile.TemporaryDirectory() as tmp:
        for n, count, removed in plan:
            folder = Path(tmp) / f"in_{n}_{count}"
            truth = write_collection(folder, n, count, removed)
            # Below 1, the default (nested) partial search and the six-dimensional one, side by side.
            for overlap, nested in ((1.0, None), (round(1.0 - 2 * removed, 6), None), (round(1.0 - 2 * removed, 6),
                                                                                        False)):
                partial.NESTED = nested
                out = Path(tmp) / f"out_{n}_{count}_{overlap:g}_{nested}"
                start = time.perf_counter()
                align_collection(folder, out, points=n, sampling="vertices", overlap=overlap, workers=1, quiet=True,
                                 time_limit=TIME_LIMIT)
                seconds = time.perf_counter() - start
                result = read_results(out)
                certified = sum(p.certified for p in result.pairs.values())
                angle, position = errors_against_truth(result, truth)
                kind = "-" if overlap == 1.0 else ("six-dimensional" if nested is False else "nested")
                rows.append(f"{n:6d} {count:9d} {removed:7.2f} {overlap:7.2f} {seconds:8.2f} {certified:4d}/"
                            f"{len(result.pairs):<4d} {angle:14.3g} {position:17.3g}  {kind}")
                print(rows[-1], flush=True)
    partial.NESTED = None
    return rows


def main() -> None:
    quick = "--quick" in sys.argv
    text = ["--overlap in the product (benchmarks/bench_overlap.py)", "", describe(), "",
            "1. The default path: align_pair(P, Q) against align_pair(P, Q, overlap=1), best of 5, interleaved"]
    for n in (50,) if quick else (50, 100):
        text.append("   " + default_path(n))
        print(text[-1], flush=True)
    text += ["", "2. Damaged collections (one intact crown, damaged copies of it; one worker; time limit "
             f"{TIME_LIMIT:g} s per pair): frames against the truth"]
    text += ["   " + row for row in collection_rows(QUICK_COLLECTIONS if quick else COLLECTIONS)]
    if not quick:
        RESULTS.write_text("\n".join(text) + "\n")
    print("\n".join(text))


if __name__ == "__main__":
    main()
