"""Report speed and memory: the whole report of a 10-specimen collection.

Run: .venv/bin/python benchmarks/bench_report.py
Writes benchmarks/results/report.txt.

The collection uses real molar meshes (../shared/data/teeth15, ~5,100
vertices each) when present, else synthetic crowns; the pairwise results are
made up (identity matchings, geometric convergence histories), which does
not change the work the report does. Times are wall clock and process CPU
(the CPU figure excludes the rendering probe's child process); peak memory
is the process's maximum resident set size after each build, and the
resident size after it: repeated builds must not raise it (one plotter per
gallery, closed afterwards; figures without pyplot state).
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from machine import describe  # noqa: E402

from morphoalign.collection.result import CollectionResult, SyncResult  # noqa: E402
from morphoalign.collection.sync import alignment_graph, minimum_spanning_tree  # noqa: E402
from morphoalign.io.meshes import load_mesh  # noqa: E402
from morphoalign.registration.result import PairAlignment  # noqa: E402
from morphoalign.report import build_report  # noqa: E402
from morphoalign.report.backend import RenderBackend, probe_offscreen  # noqa: E402
from morphoalign.sampling import sample_specimen  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "report.txt"
TEETH = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "teeth15" / "meshes"


def _orthogonal(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def mesh_files(n: int, scratch: Path) -> tuple[list[Path], str]:
    if TEETH.is_dir():
        files = sorted(TEETH.glob("*.off"))
        return [files[i % len(files)] for i in range(n)], f"teeth15 meshes ({files[0].name}, ...)"
    from morphoalign.synthetic.crowns import make_collection

    make_collection(scratch / "crowns", n_per_species=(n,))
    return sorted((scratch / "crowns").glob("*.ply"))[:n], "synthetic crowns (teeth15 absent)"


def collection(files: list[Path], k: int = 200) -> CollectionResult:
    rng = np.random.default_rng(0)
    ids = [f"s{i:03d}" for i in range(len(files))]
    clouds, centroids, scales, paths = {}, {}, {}, {}
    for sid, path in zip(ids, files):
        cloud = sample_specimen(load_mesh(path), k)
        clouds[sid], centroids[sid], scales[sid], paths[sid] = cloud.points, cloud.centroid, cloud.scale, str(path)
    n = len(ids)
    energies = np.zeros((n, n))
    pairs = {}
    for a in range(n):
        for b in range(a + 1, n):
            energy = float(rng.uniform(0.02, 0.2))
            per_depth = [2, 16, 128, 800, 2000, 1500, 500, 400, 300, 200, 100]
            evals = np.cumsum(per_depth)
            history = [(int(e), energy * (1 + 0.3 * 0.5**d), energy * (1 - 0.5**d)) for d, e in enumerate(evals)]
            pairs[(ids[a], ids[b])] = PairAlignment(
                rotation=np.eye(3), translation=np.zeros(3), permutation=np.arange(k), energy=energy,
                lower_bound=history[-1][2], gap=energy - history[-1][2], certified=True, is_reflection=False,
                evaluations=int(evals[-1]), evaluations_per_depth=per_depth, seconds=0.3, method="qbnb",
                bound="tight", history=history,
            )
            energies[a, b] = energies[b, a] = energy
    distances = np.sqrt(energies)
    transforms = {sid: _orthogonal(rng) for sid in ids}
    return CollectionResult(
        specimens=ids, parameters={"points": k, "method": "qbnb", "rtol": 1e-3}, clouds=clouds,
        centroids=centroids, scales=scales, mesh_paths=paths, pairs=pairs, energies=energies,
        distances=distances,
        sync=SyncResult(method="spectral", reference=ids[0], transforms=transforms,
                        mirrored={s: False for s in ids}, residuals={s: 0.01 for s in ids}),
        landmarks=clouds,
        mst_edges=sorted(tuple(sorted(e)) for e in minimum_spanning_tree(alignment_graph(ids, pairs)).edges),
    )


def timed(result: CollectionResult, out: Path, **kwargs) -> tuple[float, float, float, float, int]:
    wall, cpu = time.perf_counter(), time.process_time()
    summary = build_report(result, out, **kwargs)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return wall, cpu, peak, current_rss(), len(summary.figures)


def current_rss() -> float:
    """Resident set size now, MiB (from /proc/self/statm)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


def main() -> None:
    lines = [describe(), f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", ""]
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        files, source = mesh_files(40, scratch)
        lines.append(f"meshes: {source}; 200 points per cloud; dpi 150, size 8x6 in")
        probe = time.perf_counter()
        backend = probe_offscreen()
        lines.append(f"rendering probe (child process): {time.perf_counter() - probe:.2f} s, {backend.reason}")
        lines.append("")
        lines.append("case | figures | wall s | cpu s | peak RSS MiB | RSS after MiB")
        ten = collection(files[:10])
        for label, result, kwargs in [
            ("10 specimens, full report", ten, {}),
            ("10 specimens, full report (again)", ten, {}),
            ("10 specimens, no rendering", ten, {"probe": lambda: RenderBackend(False, "", "benchmark")}),
            ("40 specimens, full report", collection(files[:40]), {}),
            ("10 specimens, full report (after 40)", ten, {}),
            ("10 specimens, full report (again)", ten, {}),
        ]:
            wall, cpu, peak, now, count = timed(result, scratch / "out", **kwargs)
            lines.append(f"{label} | {count} | {wall:.2f} | {cpu:.2f} | {peak:.0f} | {now:.0f}")
    lines.append(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
