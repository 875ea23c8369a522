"""Dense pseudo-landmarks: the extra time of ``--landmarks 1024`` over a plain ``--points 200`` run.

Run:  .venv/bin/python benchmarks/bench_dense_landmarks.py [--data DIR ...] [--points 200] [--landmarks 1024]
Writes benchmarks/results/dense_landmarks.txt (machine description included).

The collection (default: teeth15; pass ``--data`` twice for teeth15 and
pnas40, the 55-molar study, linked into one folder) is aligned into a fresh
folder at ``--points``; the same command with ``--landmarks`` then runs on
that folder, where every pair is already stored, so its time is what dense
landmarks add: the nested dense samples, the ``N - 1`` dense
correspondences along the minimum spanning tree, and the exports of the
larger landmark sets.  A third run of the plain command on a copy measures
the fixed cost of a resumed run (loading, synchronisation, exports) that
both share, and the extra is also given net of it.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from machine import describe

from morphoalign.collection.run import align_collection, read_results

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "teeth15" / "meshes"
RESULTS = Path(__file__).parent / "results" / "dense_landmarks.txt"


@dataclass
class DenseRun:
    """Timings of one plain run, its resumed twin and the dense run on the plain run's folder."""

    folders: list
    points: int
    landmarks: int
    workers: int
    specimens: int
    pairs: int
    certified: int
    plain_seconds: float
    resumed_seconds: float
    dense_seconds: float
    pair_seconds: np.ndarray  # per-pair solve seconds of the plain run

    def lines(self) -> list[str]:
        net = self.dense_seconds - self.resumed_seconds
        return [
            f"data: {', '.join(str(f) for f in self.folders)}",
            f"specimens: {self.specimens}; pairs: {self.pairs} ({self.certified} certified); "
            f"points: {self.points}; landmarks: {self.landmarks}; workers: {self.workers}",
            f"plain align (every pair solved): {self.plain_seconds:.1f} s",
            f"plain align resumed (nothing to solve): {self.resumed_seconds:.1f} s",
            f"dense align on the plain run's folder (dense samples, {self.specimens - 1} dense correspondences, "
            f"exports): {self.dense_seconds:.1f} s",
            f"extra over the plain run: {self.dense_seconds:.1f} s = {100 * self.dense_seconds / self.plain_seconds:.1f}% "
            f"(net of the shared resumed-run cost: {net:.1f} s = {100 * net / self.plain_seconds:.1f}%)",
        ]


def dense_run(folders: list[Path], points: int, landmarks: int, workers: int) -> DenseRun:
    """Plain run, resumed plain run and dense run of the meshes of ``folders`` (linked into one folder)."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = tmp / "meshes"
        data.mkdir()
        for folder in folders:
            for mesh in sorted(folder.iterdir()):
                if mesh.is_file():
                    (data / mesh.name).symlink_to(mesh.resolve())
        common = dict(points=points, workers=workers, quiet=True)
        t0 = time.perf_counter()
        plain = align_collection(data, tmp / "plain", **common)
        plain_seconds = time.perf_counter() - t0
        pair_seconds = np.array([p.seconds for p in read_results(tmp / "plain").pairs.values()])
        shutil.copytree(tmp / "plain", tmp / "dense")
        t0 = time.perf_counter()
        align_collection(data, tmp / "plain", **common)
        resumed_seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        align_collection(data, tmp / "dense", landmarks=landmarks, **common)
        dense_seconds = time.perf_counter() - t0
        result = read_results(tmp / "dense")
        certified = sum(p.certified for p in result.pairs.values())
    return DenseRun(list(folders), points, landmarks, workers, len(plain.specimens), plain.pairs_total, certified,
                    plain_seconds, resumed_seconds, dense_seconds, pair_seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, action="append", help="folder(s) of meshes (default: teeth15)")
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--landmarks", type=int, default=1024)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    run = dense_run(args.data or [DATA], args.points, args.landmarks, args.workers)
    lines = ["# Dense pseudo-landmarks: extra time over a plain run", describe()] + run.lines()
    text = "\n".join(lines) + "\n"
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
