"""A small synthetic collection of plane outlines with known placements (rotations and reflections)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from morphoalign.io.pointfiles import write_tps


def outline(n: int, variation: np.ndarray) -> np.ndarray:
    """``n`` points on an asymmetric closed outline ``r(t) = 1 + 0.3 cos 2t + 0.15 sin 3t + 0.1 cos(5t + 0.3)``,
    its coefficients moved by ``variation`` (3,): no rotation or reflection maps it onto itself."""
    t = 2 * np.pi * np.arange(n) / n
    a, b, c = np.array([0.3, 0.15, 0.1]) + variation
    r = 1 + a * np.cos(2 * t) + b * np.sin(3 * t) + c * np.cos(5 * t + 0.3)
    return np.column_stack([r * np.cos(t), r * np.sin(t)])


def orthogonal(angle: float, reflected: bool) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s], [s, c]])
    return rotation @ np.diag([1.0, -1.0]) if reflected else rotation


@dataclass
class PlaneSpecimen:
    """``points = scale * template @ orthogonal.T + translation`` (the template centred at the origin)."""

    id: str
    points: np.ndarray
    orthogonal: np.ndarray


def plane_collection(count: int = 5, n: int = 24, *, seed: int = 0, shift: bool = True) -> list[PlaneSpecimen]:
    """``count`` specimens of ``n`` points, each a slightly varied outline, randomly rotated, reflected (every
    other one), scaled and translated; the point order starts at a random place on the outline when ``shift``."""
    rng = np.random.default_rng(seed)
    specimens = []
    for k in range(count):
        template = outline(n, rng.normal(0, 0.01, 3))
        if shift:
            template = np.roll(template, int(rng.integers(n)), axis=0)
        q = orthogonal(rng.uniform(0, 2 * np.pi), k % 2 == 1)
        points = rng.uniform(1, 3) * template @ q.T + rng.uniform(-5, 5, 2)
        specimens.append(PlaneSpecimen(f"leaf{k}", points, q))
    return specimens


def write_plane_study(folder: Path, specimens: list[PlaneSpecimen], *, csv_last: bool = True) -> Path:
    """All but the last specimen in one TPS file, the last in a CSV file (with a header) when ``csv_last``."""
    folder.mkdir(parents=True, exist_ok=True)
    in_tps = specimens[:-1] if csv_last else specimens
    write_tps(folder / "leaves.tps", [s.id for s in in_tps], [s.points for s in in_tps])
    if csv_last:
        last = specimens[-1]
        rows = "\n".join(f"{float(x)!r},{float(y)!r}" for x, y in last.points)
        (folder / f"{last.id}.csv").write_text("x,y\n" + rows + "\n")
    return folder
