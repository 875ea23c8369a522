"""The paper's Figure 1 on a real pair: evaluations per depth for qBnB and Lipschitz BnB.

Aligns teeth 001 and 002 (teeth15, 50 surface FPS points) with the three
bounds: ``tight`` and ``paper`` (quasi-lower bounds, certified to ``rtol``)
and ``lipschitz`` (a true lower bound, plain BnB in the style of Li &
Hartley) under an evaluation budget, since it does not reach the tolerance
in reasonable time. qBnB's evaluations per depth level off (linear
convergence); Lipschitz BnB's grow geometrically with depth.

Run: .venv/bin/python benchmarks/bench_figure1.py [--budget 1000000]
Writes benchmarks/results/figure1.txt and benchmarks/results/figure1.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from machine import describe  # noqa: E402

from morphoalign.io.meshes import load_mesh  # noqa: E402
from morphoalign.registration.pair import align_pair  # noqa: E402
from morphoalign.sampling import sample_specimen  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "teeth15" / "meshes"
RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=50)
    parser.add_argument("--rtol", type=float, default=1e-4)
    parser.add_argument("--budget", type=int, default=1_000_000, help="evaluation budget of the Lipschitz run")
    args = parser.parse_args()
    P = sample_specimen(load_mesh(DATA / "001.off"), args.points).points
    Q = sample_specimen(load_mesh(DATA / "002.off"), args.points).points
    runs = {}
    for bound in ("tight", "paper", "lipschitz"):
        budget = args.budget if bound == "lipschitz" else None
        runs[bound] = align_pair(P, Q, bound=bound, rtol=args.rtol, max_evaluations=budget, workers=1)
    lines = [
        "# Figure 1 of Dym & Kovalsky (2019) on teeth 001 vs 002",
        describe(),
        f"points: {args.points}; rtol: {args.rtol}; Lipschitz budget: {args.budget} evaluations",
        "bound, certified, energy, lower bound, relative gap, evaluations, seconds, evaluations per depth",
    ]
    for bound, r in runs.items():
        rel = r.gap / r.energy if r.energy > 0 else 0.0
        lines.append(f"{bound}, {r.certified}, {r.energy:.6g}, {r.lower_bound:.6g}, {rel:.3g}, "
                     f"{r.evaluations}, {r.seconds:.2f}, {r.evaluations_per_depth}")
    text = "\n".join(lines) + "\n"
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "figure1.txt").write_text(text)
    print(text)

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    styles = {"tight": ("#0072B2", "o"), "paper": ("#009E73", "s"), "lipschitz": ("#D55E00", "^")}
    for bound, r in runs.items():
        colour, marker = styles[bound]
        label = f"{bound} ({'certified' if r.certified else 'budget reached'}, {r.evaluations} evaluations)"
        ax.semilogy(range(len(r.evaluations_per_depth)), r.evaluations_per_depth, marker=marker,
                    color=colour, label=label)
    ax.set_xlabel("depth of the breadth-first search")
    ax.set_ylabel("evaluations at depth")
    ax.set_title(f"Teeth 001 vs 002, {args.points} points, rtol {args.rtol:g}")
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    fig.savefig(RESULTS / "figure1.png")


if __name__ == "__main__":
    main()
