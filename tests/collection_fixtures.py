"""Synthetic specimens for the collection tests: asymmetric blobs and known O(3) transforms."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from morphoalign.io.meshes import write_ply


def random_orthogonal(rng: np.random.Generator, mirrored: bool = False) -> np.ndarray:
    """A uniformly random rotation, composed with a reflection when ``mirrored``."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    if mirrored:
        q = q @ np.diag([1.0, 1.0, -1.0])
    return q


def blob(rng: np.random.Generator, *, wobble: float = 0.15, subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """An asymmetric closed surface: a 3:2:1 ellipsoid with three unequal bumps, randomly deformed.

    The bumps sit at directions related by no rotation or reflection and have
    different heights, so the optimal alignment of two copies is unique and
    far from any other local optimum. ``wobble`` scales a random low-order
    deformation that makes specimens of a family differ.
    """
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    u = np.asarray(sphere.vertices, dtype=float)
    radius = np.ones(len(u))
    for direction, height in (((1.0, 1.0, 1.0), 0.7), ((-1.0, 0.4, -0.2), 0.45), ((0.3, -1.0, 0.8), 0.25)):
        c = np.asarray(direction) / np.linalg.norm(direction)
        radius += height * np.exp(-6.0 * ((u - c) ** 2).sum(axis=1))
    x, y, z = u.T
    coeffs = rng.normal(size=4) * wobble
    radius += coeffs[0] * x * y + coeffs[1] * y * z + coeffs[2] * x**3 + coeffs[3] * z**2 * x
    v = u * radius[:, None] * np.array([3.0, 2.0, 1.0])
    return v, np.asarray(sphere.faces, dtype=np.int64)


def write_family(folder: Path, n: int, *, seed: int = 0, wobble: float = 0.15) -> list[str]:
    """``n`` different blobs (one random deformation each) under random poses, as PLY files."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    ids = []
    for k in range(n):
        v, f = blob(rng, wobble=wobble)
        pose = random_orthogonal(rng)
        write_ply(folder / f"s{k:02d}.ply", v @ pose.T * (1 + 0.1 * k) + rng.normal(size=3), f)
        ids.append(f"s{k:02d}")
    return ids


def write_copies(
    folder: Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    *,
    mirrored: set[int] = frozenset(),
    noise: float | dict[int, float] = 0.002,
    seed: int = 0,
    prefix: str = "c",
) -> dict[str, np.ndarray]:
    """``n`` copies of one mesh under known O(3) transforms plus light vertex noise.

    Returns the true transform ``G_i`` of each copy: copy ``i`` has vertices
    ``G_i (v - c) + t_i + noise`` with ``c`` the mesh's vertex mean; ``noise``
    is relative to the mesh's RMS radius, one value for all copies or one per
    copy index (copies not named get none). Copy 0 has ``G_0 = I``.
    """
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    centred = vertices - vertices.mean(axis=0)
    radius = float(np.sqrt((centred**2).sum(axis=1).mean()))
    truth = {}
    for k in range(n):
        g = np.eye(3) if k == 0 else random_orthogonal(rng, mirrored=k in mirrored)
        moved = centred @ g.T + rng.normal(size=3) * radius
        level = noise.get(k, 0.0) if isinstance(noise, dict) else noise
        moved = moved + rng.normal(scale=level * radius, size=moved.shape)
        name = f"{prefix}{k:02d}"
        write_ply(folder / f"{name}.ply", moved, faces)
        truth[name] = g
    return truth
