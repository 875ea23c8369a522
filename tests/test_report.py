"""Tests of the off-screen report: geometry, rendering, figures, index.html, the CLI."""

from __future__ import annotations

import os
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

import click  # noqa: E402
import trimesh  # noqa: E402
from matplotlib.image import imread  # noqa: E402
from scipy.spatial.distance import cdist  # noqa: E402

from morphoalign.collection.result import CollectionResult, SyncResult, to_common_frame  # noqa: E402
from morphoalign.collection.sync import alignment_graph, minimum_spanning_tree  # noqa: E402
from morphoalign.errors import ParameterError  # noqa: E402
from morphoalign.io.meshes import write_ply  # noqa: E402
from morphoalign.registration.result import PairAlignment  # noqa: E402
from morphoalign.report import build as build_module  # noqa: E402
from morphoalign.report import build_report  # noqa: E402
from morphoalign.report.backend import RenderBackend, probe_offscreen  # noqa: E402
from morphoalign.report.figures import draw_pair, gallery_layout  # noqa: E402
from morphoalign.report.geometry import (  # noqa: E402
    classical_mds,
    cluster_order,
    open_side,
    principal_frame,
    standard_views,
)
from morphoalign.report.html import MAX_PAIR_ROWS  # noqa: E402
from morphoalign.report.style import FigureStyle  # noqa: E402

SHARED_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


# ------------------------------------------------------------------ fixtures


def _orthogonal(rng: np.random.Generator, mirrored: bool) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q @ np.diag([1.0, 1.0, -1.0]) if mirrored else q


def _base_surface() -> tuple[np.ndarray, np.ndarray]:
    """An asymmetric closed surface: a 3:2:1 ellipsoid with an off-centre bump."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(sphere.vertices, dtype=float)
    x, y, z = v.T
    bump = 1.0 + 0.4 * np.exp(-6 * ((x - 0.6) ** 2 + (y - 0.5) ** 2 + (z - 0.4) ** 2))
    return v * bump[:, None] * np.array([3.0, 2.0, 1.0]), np.asarray(sphere.faces, dtype=np.int64)


def make_collection(folder: Path, n: int = 5, k: int = 60, *, mirrored=(2,), uncertified=((1, 3),),
                    seed: int = 0) -> tuple[CollectionResult, dict[str, np.ndarray]]:
    """A collection with known ground truth, written as PLY meshes in ``folder``.

    Specimen ``i`` is a slightly stretched copy ``M_i`` of one surface; its
    cloud is ``k`` fixed vertices, normalised, under a known orthogonal
    ``G_i`` (a reflection for ``mirrored``) and a random point order; the
    mesh file holds ``G_i (M_i - c_i) / s_i * scale_i + centroid_i``. The
    synchronised transforms are ``G_i^T`` (reference: specimen 0, ``G_0 =
    I``), each pair's rotation is ``G_b G_a^T`` with the true matching, and
    its history converges geometrically to the energy (except the pairs in
    ``uncertified``, which stop with a 10 % gap).
    """
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    base, faces = _base_surface()
    sample = np.sort(rng.choice(len(base), size=k, replace=False))
    ids = [f"sp{i:02d}" for i in range(n)]
    clouds, centroids, scales, paths, truth, order = {}, {}, {}, {}, {}, {}
    for i, sid in enumerate(ids):
        m = base * (1.0 + 0.06 * rng.normal(size=3))
        c = m[sample].mean(axis=0)
        s = float(np.linalg.norm(m[sample] - c))
        g = np.eye(3) if i == 0 else _orthogonal(rng, mirrored=i in mirrored)
        perm = rng.permutation(k)
        normalised = (m - c) / s @ g.T
        clouds[sid] = normalised[sample][perm]
        scales[sid] = float(rng.uniform(0.5, 3.0))
        centroids[sid] = rng.normal(size=3) * 5.0
        write_ply(folder / f"{sid}.ply", normalised * scales[sid] + centroids[sid], faces)
        paths[sid] = str(folder / f"{sid}.ply")
        truth[sid], order[sid] = g, perm
    pairs = {}
    energies = np.zeros((n, n))
    for ia in range(n):
        for ib in range(ia + 1, n):
            a, b = ids[ia], ids[ib]
            rotation = truth[b] @ truth[a].T
            inverse_b = np.argsort(order[b])
            permutation = inverse_b[order[a]]
            energy = float(np.sum((clouds[a] @ rotation.T - clouds[b][permutation]) ** 2))
            depths = 4 + (ia + ib) % 4
            per_depth = [1] + [int(8 * 1.6**d) for d in range(1, depths)]
            stop = depths - 2 if (ia, ib) in uncertified else depths
            evals = np.cumsum(per_depth[:stop])
            upper = [energy * (1 + 0.5 * 0.5**d) for d in range(stop - 1)] + [energy]
            lower = [energy * (1 - 0.8 * 0.3**d) for d in range(stop)]
            # the last depth meets the tolerance (rtol = 1e-3) unless uncertified
            lower[-1] = 0.9 * energy if (ia, ib) in uncertified else (1 - 5e-4) * energy
            lower_bound = lower[-1]
            pairs[(a, b)] = PairAlignment(
                rotation=rotation, translation=np.zeros(3), permutation=permutation, energy=energy,
                lower_bound=lower_bound, gap=energy - lower_bound, certified=(ia, ib) not in uncertified,
                is_reflection=bool(np.linalg.det(rotation) < 0), evaluations=int(evals[-1]),
                evaluations_per_depth=per_depth[:stop], seconds=0.01 * (ia + ib + 1), method="qbnb",
                bound="tight", history=[(int(e), float(u), float(lo)) for e, u, lo in zip(evals, upper, lower)],
            )
            energies[ia, ib] = energies[ib, ia] = energy
    distances = np.sqrt(energies)
    transforms = {sid: truth[sid].T for sid in ids}
    edges = sorted(tuple(sorted(e)) for e in minimum_spanning_tree(alignment_graph(ids, pairs)).edges)
    sync = SyncResult(
        method="spectral", reference=ids[0], transforms=transforms,
        mirrored={sid: bool(np.linalg.det(t) < 0) for sid, t in transforms.items()},
        residuals={sid: float(1e-3 * (i + 1)) for i, sid in enumerate(ids)}, outliers=[],
    )
    result = CollectionResult(
        specimens=ids, parameters={"points": k, "method": "qbnb", "rtol": 1e-3, "reflection": True, "seed": 0},
        clouds=clouds, centroids=centroids, scales=scales, mesh_paths=paths, pairs=pairs, energies=energies,
        distances=distances, sync=sync,
        landmarks={sid: clouds[sid][np.argsort(order[sid])] @ transforms[sid].T for sid in ids},
        mst_edges=edges,
    )
    return result, truth


@pytest.fixture
def collection(tmp_path):
    result, _ = make_collection(tmp_path / "meshes")
    return result


@pytest.fixture(scope="module")
def backend() -> RenderBackend:
    found = probe_offscreen()
    if not found.available:
        pytest.skip(f"no off-screen rendering here: {found.reason}")
    return found


def _unavailable() -> RenderBackend:
    return RenderBackend(available=False, window="", reason="no off-screen OpenGL backend: test says so")


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links: set[str] = set()

    def handle_starttag(self, tag, attrs):
        for key, value in attrs:
            if key in ("src", "href") and value:
                self.links.add(value)


def _links(index: Path) -> set[str]:
    parser = _Links()
    parser.feed(index.read_text(encoding="utf-8"))
    return parser.links


def _foreground(image: np.ndarray) -> np.ndarray:
    """Pixels that differ visibly from the white background."""
    rgb = image[..., :3].astype(float)
    if rgb.max() <= 1.0:
        rgb = rgb * 255.0
    return np.any(rgb < 235.0, axis=-1)


def _assert_centred(tile: np.ndarray, what: str) -> None:
    mask = _foreground(tile)
    h, w = mask.shape
    assert mask.mean() > 0.03, f"{what}: almost nothing drawn ({mask.mean():.3f} of the tile)"
    ys, xs = np.nonzero(mask)
    # The bounding box of the mesh straddles the tile's centre and leaves a margin.
    assert xs.min() > 0 and ys.min() > 0 and xs.max() < w - 1 and ys.max() < h - 1, f"{what}: clipped at the edge"
    cx, cy = 0.5 * (xs.min() + xs.max()), 0.5 * (ys.min() + ys.max())
    assert abs(cx - w / 2) < 0.15 * w and abs(cy - h / 2) < 0.15 * h, f"{what}: off-centre ({cx:.0f}, {cy:.0f})"


def _assert_picture(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    image = imread(path)
    if size is not None:
        assert (image.shape[1], image.shape[0]) == size, f"{path.name}: {image.shape[1]}x{image.shape[0]}"
    grey = image[..., :3].mean(axis=-1)
    assert grey.std() > 0.05, f"{path.name} is blank (pixel std {grey.std():.4f})"
    return image


# ------------------------------------------------------------------ geometry


def test_principal_frame_is_a_rotation_sorted_by_variance():
    rng = np.random.default_rng(1)
    g = _orthogonal(rng, mirrored=False)
    x = rng.normal(size=(500, 3)) * np.array([5.0, 2.0, 0.5])
    x = x - x.mean(axis=0)
    frame = principal_frame(x @ g.T)
    assert np.allclose(frame.axes @ frame.axes.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame.axes) == pytest.approx(1.0)
    assert np.all(np.diff(frame.variances) <= 0)
    # the axes are the columns of g (the stretch directions), up to sign
    assert np.allclose(np.abs(frame.axes @ g), np.eye(3), atol=0.05)


def test_principal_frame_signs_follow_the_heavy_tail():
    rng = np.random.default_rng(2)
    x = rng.exponential(size=(400, 3)) * np.array([4.0, 2.0, 1.0])
    x = x - x.mean(axis=0)
    frame = principal_frame(x)
    for k in range(2):
        assert np.sum((x @ frame.axes[k]) ** 3) > 0
    flipped = principal_frame(-x)
    assert np.allclose(flipped.axes[:2], -frame.axes[:2])


def test_standard_views_are_proper_screen_bases():
    rng = np.random.default_rng(3)
    frame = principal_frame(rng.normal(size=(200, 3)) * np.array([3.0, 2.0, 1.0]))
    views = standard_views(frame)
    assert [v.name for v in views] == ["axis 3", "axis 2", "axis 1"]
    for view in views:
        basis = np.array([view.right, view.up, view.direction])
        assert np.allclose(basis @ basis.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(basis) == pytest.approx(1.0)
    # the first view shows the two largest axes across and up
    assert np.allclose(views[0].right, frame.axes[0]) and np.allclose(views[0].up, frame.axes[1])
    pts = np.array([[1.0, 2.0, 3.0]]) @ frame.axes
    assert np.allclose(views[0].project(pts), [[1.0, 2.0]])


def test_open_side_points_out_of_an_open_surface():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    assert open_side(v, f) is None  # closed: the normals cancel
    dome = f[np.all(v[f][:, :, 2] > -0.2, axis=1)]  # the base cut away, normals still outward
    direction = open_side(v, dome)
    assert direction is not None and direction[2] > 0.9 * np.linalg.norm(direction)
    assert open_side(v, dome[:, ::-1])[2] < 0  # inward normals: the other side


def test_principal_frame_turns_its_third_axis_toward_a_hint():
    rng = np.random.default_rng(9)
    x = rng.normal(size=(300, 3)) * np.array([3.0, 2.0, 1.0])
    frame = principal_frame(x)
    for toward in (frame.axes[2], -frame.axes[2]):
        turned = principal_frame(x, toward=toward + 0.1 * frame.axes[0])
        assert turned.axes[2] @ toward > 0
        assert np.allclose(turned.axes[0], frame.axes[0])
        assert np.linalg.det(turned.axes) == pytest.approx(1.0)


def test_to_common_frame_inverts_the_raw_placement():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(30, 3))
    g = _orthogonal(rng, mirrored=True)
    raw = x @ g.T * 2.5 + np.array([1.0, -2.0, 3.0])
    assert np.allclose(to_common_frame(raw, g.T, [1.0, -2.0, 3.0], 2.5), x)


def test_classical_mds_recovers_euclidean_configurations():
    rng = np.random.default_rng(5)
    points = rng.normal(size=(9, 2)) * np.array([3.0, 1.0])
    d = cdist(points, points)
    mds = classical_mds(d, 2)
    assert np.allclose(cdist(mds.coordinates, mds.coordinates), d, atol=1e-9)
    assert mds.explained.sum() == pytest.approx(1.0)
    assert mds.explained[0] > mds.explained[1]
    # planar data have no third dimension
    assert abs(mds.eigenvalues[2]) < 1e-9


def test_classical_mds_of_3d_points_keeps_the_two_main_axes():
    rng = np.random.default_rng(6)
    points = rng.normal(size=(12, 3)) * np.array([4.0, 2.0, 0.1])
    mds = classical_mds(cdist(points, points), 2)
    centred = points - points.mean(axis=0)
    planar = centred[:, :2]
    # the embedding is the projection on the two main axes, up to an orthogonal map
    assert np.allclose(cdist(mds.coordinates, mds.coordinates), cdist(planar, planar), atol=0.1)
    assert 0.95 < mds.explained.sum() < 1.0


def test_cluster_order_keeps_groups_together():
    rng = np.random.default_rng(7)
    points = np.concatenate([rng.normal(size=(4, 2)) * 0.1, rng.normal(size=(5, 2)) * 0.1 + 10.0])
    permutation = rng.permutation(9)
    points = points[permutation]
    group = (permutation >= 4).astype(int)
    clustering = cluster_order(cdist(points, points))
    assert sorted(clustering.order) == list(range(9))
    labels = group[clustering.order]
    assert np.count_nonzero(np.diff(labels)) == 1


def test_parse_size_and_bad_options(collection, tmp_path):
    from morphoalign.cli import SizeType

    assert SizeType().convert("8x6", None, None) == (8.0, 6.0)
    assert SizeType().convert(" 7.5 X 5 ", None, None) == (7.5, 5.0)
    for bad in ("8", "8x", "x6", "-8x6", "eightxsix"):
        with pytest.raises(click.BadParameter, match="WIDTHxHEIGHT"):
            SizeType().convert(bad, None, None)
    with pytest.raises(ParameterError, match="^size: "):
        build_report(collection, tmp_path, size=(0.1, 6), probe=_unavailable)
    with pytest.raises(ParameterError, match="^dpi: "):
        build_report(collection, tmp_path, dpi=0, probe=_unavailable)
    with pytest.raises(ParameterError, match="^pair: no specimen 'nope'"):
        build_report(collection, tmp_path, pair=("sp00", "nope"), probe=_unavailable)
    with pytest.raises(ParameterError, match="^pair: needs two different"):
        build_report(collection, tmp_path, pair=("sp01", "sp01"), probe=_unavailable)


# ------------------------------------------------------------------ rendering


def test_render_tiles_centre_every_specimen(collection, backend, tmp_path):
    from morphoalign.report.render import TileMesh, render_tiles

    frame = build_module._frame(collection, tmp_path)
    tiles = []
    for sid in collection.specimens:
        vertices, faces, note = build_module._load_surface(collection, Path("/nonexistent"), sid)
        assert note == "" and faces is not None
        tiles.append(TileMesh(vertices, faces))
    sizes = [(round(120 * w / frame.half_height), 120) for w in frame.half_widths]
    rows = list(render_tiles(tiles, frame.views, parallel_scale=frame.half_height, sizes=sizes))
    assert len(rows) == len(collection.specimens)
    for sid, row in zip(collection.specimens, rows):
        assert [tile.shape for tile in row] == [(h, w, 3) for w, h in sizes]
        for k in range(3):
            _assert_centred(row[k], f"{sid} view {k}")
    # every specimen is the same shape up to a small stretch in the same frame,
    # so the same view of two specimens covers nearly the same pixels
    first, second = _foreground(rows[0][0]), _foreground(rows[1][0])
    overlap = np.logical_and(first, second).sum() / np.logical_or(first, second).sum()
    assert overlap > 0.8
    # the three views of one specimen differ (different axes of a 3:2:1 shape)
    areas = [_foreground(rows[0][k]).sum() for k in range(3)]
    assert areas[0] > areas[1] > areas[2]


def test_common_frame_undoes_the_known_poses(tmp_path):
    result, truth = make_collection(tmp_path / "m", n=3)
    for sid in result.specimens:
        vertices, _, _ = build_module._load_surface(result, tmp_path, sid)
        cloud = result.clouds[sid] @ result.sync.transforms[sid].T
        # the sampled points are mesh vertices, so they appear in the common-frame mesh
        assert np.min(cdist(cloud, vertices), axis=1).max() < 1e-9


# ------------------------------------------------------------------ the report


EXPECTED = {"gallery", "overlay", "pair", "distances", "mds", "landmarks", "residuals", "convergence_pair",
            "convergence_summary"}


def test_build_report_writes_every_figure_as_a_real_picture(collection, tmp_path, backend):
    style = FigureStyle(dpi=80, size=(8.0, 6.0))
    summary = build_report(collection, tmp_path / "out", dpi=80, size=(8.0, 6.0))
    assert summary.not_rendered == []
    assert {f.name for f in summary.figures} == EXPECTED
    assert summary.index == tmp_path / "out" / "report" / "index.html"
    for figure in summary.figures:
        assert figure.path.parent == summary.report_dir
        if figure.name == "gallery":
            frame = build_module._frame(collection, tmp_path)
            layout = gallery_layout(len(collection.specimens), frame.half_widths, frame.half_height, style)
            image = _assert_picture(figure.path, (layout.width_px, layout.height_px))
            for i, sid in enumerate(collection.specimens):
                for k in range(3):
                    x, y, w, h = layout.tile_box(i, k)
                    tile = image[y: y + h, x: x + w]
                    _assert_centred(tile, f"gallery tile {sid}/{k}")
        else:
            _assert_picture(figure.path, style.pixels)
    # the convergence figure shows the weakest certificate (the uncertified pair), the correspondences a
    # typical pair (median distance), and the captions say so
    assert (summary.report_dir / "convergence_sp01_sp03.png").exists()
    typical = build_module.median_pair(collection)
    assert (summary.report_dir / f"pair_{typical[0]}_{typical[1]}.png").exists()
    captions = {f.name: f.caption for f in summary.figures}
    assert "median Procrustes distance" in captions["pair"] and "largest optimality gap" in captions["convergence_pair"]


def test_index_references_exactly_the_files_that_exist(collection, tmp_path, backend):
    report_dir = tmp_path / "out" / "report"
    report_dir.mkdir(parents=True)
    (report_dir / "pair_old_one.png").write_bytes(b"stale")
    summary = build_report(collection, tmp_path / "out", dpi=60, pair=("sp04", "sp00"))
    links = _links(summary.index)
    assert all(not re.match(r"^[a-z]+://", link) for link in links), "no network resources"
    files = {p.name for p in report_dir.iterdir() if p.name not in ("index.html", "settings.json")}
    assert links == files
    assert "pair_old_one.png" not in files
    assert "pair_sp04_sp00.png" in files
    text = summary.index.read_text(encoding="utf-8")
    # uncertified pair and mirrored specimen are flagged in the tables
    assert '<tr class="flag"><td>sp01</td><td>sp03</td>' in text
    assert "sp02" in text.split("mirrored specimens")[1].split("</tr>")[0]
    assert "Some figures could not be rendered" not in text


def test_pair_given_in_either_order_uses_the_reversed_alignment(collection):
    forward = build_module.pair_alignment(collection, "sp00", "sp04")
    backward = build_module.pair_alignment(collection, "sp04", "sp00")
    p, q = collection.clouds["sp04"], collection.clouds["sp00"]
    residual = np.sum((p @ backward.rotation.T - q[backward.permutation]) ** 2)
    assert residual == pytest.approx(forward.energy)


def test_without_rendering_the_numeric_figures_are_still_made(collection, tmp_path):
    summary = build_report(collection, tmp_path / "out", dpi=60, probe=_unavailable)
    assert [p.name for p in summary.not_rendered] == ["gallery"]
    assert "test says so" in summary.not_rendered[0].reason
    assert {f.name for f in summary.figures} == EXPECTED - {"gallery"}
    for figure in summary.figures:
        _assert_picture(figure.path, FigureStyle(dpi=60).pixels)
    assert not (summary.report_dir / "gallery.png").exists()
    text = summary.index.read_text(encoding="utf-8")
    warning = text.split('<div class="warning">')[1].split("</div>")[0]
    assert "Alignment gallery" in warning and "no off-screen OpenGL backend: test says so" in warning
    assert "gallery.png" not in _links(summary.index)
    assert (summary.report_dir / "pairs.csv").read_text().count("\n") == 1 + len(collection.pairs)
    # the report's tables share the export's schema and spell booleans as R and pandas read them
    from morphoalign.collection.export import PAIR_COLUMNS, SPECIMEN_COLUMNS

    pairs_text = (summary.report_dir / "pairs.csv").read_text()
    specimens_text = (summary.report_dir / "specimens.csv").read_text()
    assert pairs_text.splitlines()[0] == ",".join(PAIR_COLUMNS)
    assert specimens_text.splitlines()[0] == ",".join(SPECIMEN_COLUMNS)
    assert "TRUE" in specimens_text and "FALSE" in specimens_text
    assert "True" not in pairs_text + specimens_text and "false" not in pairs_text + specimens_text


def test_a_figure_that_fails_is_named_and_the_rest_are_made(collection, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise ValueError("cannot draw this")

    monkeypatch.setattr(build_module.fig, "mds_figure", broken)
    summary = build_report(collection, tmp_path / "out", dpi=60, probe=_unavailable)
    assert {p.name for p in summary.not_rendered} == {"gallery", "mds"}
    assert "ValueError: cannot draw this" in summary.index.read_text(encoding="utf-8")
    assert not (summary.report_dir / "mds.png").exists()
    assert "distances.png" in _links(summary.index)


def test_an_interrupted_rebuild_keeps_the_previous_report(collection, tmp_path, monkeypatch):
    first = build_report(collection, tmp_path / "out", dpi=60, probe=_unavailable)
    before = {p.name: p.read_bytes() for p in first.report_dir.iterdir()}

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(build_module, "write_index", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_report(collection, tmp_path / "out", dpi=80, probe=_unavailable)
    after = {p.name: p.read_bytes() for p in first.report_dir.iterdir()}
    assert after == before
    assert set(_links(first.index)) <= set(after)


def test_missing_mesh_is_drawn_as_points_and_noted(collection, tmp_path, backend):
    Path(collection.mesh_paths["sp03"]).unlink()
    summary = build_report(collection, tmp_path / "out", dpi=60)
    assert summary.not_rendered == []
    assert any(note.startswith("sp03: mesh unreadable") for note in summary.notes)
    assert "sampled points drawn" in summary.index.read_text(encoding="utf-8")


def test_changed_mesh_falls_back_to_the_aligned_export(collection, tmp_path):
    from morphoalign.io.meshes import load_mesh

    out = tmp_path / "out"
    original = load_mesh(collection.mesh_paths["sp01"])
    collection.parameters["sha256"] = {s: load_mesh(p).sha256 for s, p in collection.mesh_paths.items()}
    collection.parameters["sha256"]["sp01"] = "0" * 64
    vertices, faces, note = build_module._load_surface(collection, out, "sp01")
    assert faces is None and note.startswith("mesh file changed since alignment")
    # the aligned export (common frame, original size) is used when present
    (out / "aligned").mkdir(parents=True)
    moved = (original.vertices - collection.centroids["sp01"]) @ collection.sync.transforms["sp01"].T
    write_ply(out / "aligned" / "sp01.ply", moved, original.faces)
    vertices, faces, note = build_module._load_surface(collection, out, "sp01")
    expected = to_common_frame(original.vertices, collection.sync.transforms["sp01"], collection.centroids["sp01"],
                               collection.scales["sp01"])
    assert np.allclose(vertices, expected, atol=1e-6) and "aligned/sp01.ply" in note
    _, _, fine = build_module._load_surface(collection, out, "sp00")
    assert fine == ""


def test_probe_survives_a_crashing_gl_stack(monkeypatch):
    from morphoalign.report import backend as backend_module

    ok, reason = backend_module._try_window("vtkNoSuchRenderWindow", 60.0)
    assert not ok and reason.startswith("vtkNoSuchRenderWindow: ")
    # a bad choice in the environment falls back to the standard classes
    monkeypatch.setenv("VTK_DEFAULT_OPENGL_WINDOW", "vtkNoSuchRenderWindow")
    monkeypatch.setattr(backend_module, "WINDOW_CLASSES", ("vtkNoSuchRenderWindow", "vtkAlsoMissingWindow"))
    found = backend_module.probe_offscreen.__wrapped__(60.0)
    assert not found.available and found.window == ""
    assert found.reason.startswith("no off-screen OpenGL backend: vtkNoSuchRenderWindow: ")
    assert "vtkAlsoMissingWindow: " in found.reason


def test_report_is_deterministic(collection, tmp_path):
    # with rendering where the machine has it: the gallery is reproducible too
    first = build_report(collection, tmp_path / "a", dpi=60)
    second = build_report(collection, tmp_path / "b", dpi=60)
    assert [f.name for f in first.figures] == [f.name for f in second.figures]
    for f, g in zip(first.figures, second.figures):
        assert f.path.read_bytes() == g.path.read_bytes(), f.name
    assert first.index.read_text() == second.index.read_text()


def test_dpi_and_size_set_the_pixel_size(collection, tmp_path):
    summary = build_report(collection, tmp_path / "out", dpi=50, size=(6.0, 4.0), probe=_unavailable)
    for figure in summary.figures:
        _assert_picture(figure.path, (300, 200))


# ------------------------------------------------------------------ command line


def test_report_command_rerenders_from_the_store(collection, tmp_path, monkeypatch):
    from click.testing import CliRunner

    import morphoalign.collection.run as run
    from morphoalign.cli import cli

    out = tmp_path / "out"
    seen = []

    def fake_read_results(path, **kwargs):
        seen.append(Path(path))
        return collection

    monkeypatch.setattr(run, "read_results", fake_read_results)
    monkeypatch.setattr(build_module, "probe_offscreen", _unavailable)
    runner = CliRunner()
    res = runner.invoke(cli, ["report", str(out), "--pair", "sp02", "sp03", "--dpi", "40", "--size", "5x4"])
    assert res.exit_code == 0, res.output
    assert seen == [out]
    assert (out / "report" / "index.html").exists()
    _assert_picture(out / "report" / "pair_sp02_sp03.png", (200, 160))
    assert "Alignment gallery not rendered" in res.output
    bad = runner.invoke(cli, ["report", str(out), "--size", "big"])
    assert bad.exit_code == 2 and "--size" in bad.output and "WIDTHxHEIGHT" in bad.output
    unknown = runner.invoke(cli, ["report", str(out), "--pair", "sp02", "zz"])
    assert unknown.exit_code == 2 and "--pair: no specimen 'zz'" in unknown.output
    assert len(unknown.output.strip().splitlines()) == 1


@pytest.mark.parametrize("method", ["qbnb", "local"])
def test_report_command_end_to_end_from_a_real_store(tmp_path, method, monkeypatch):
    from click.testing import CliRunner

    from morphoalign.cli import cli
    from morphoalign.collection.run import align_collection

    make_collection(tmp_path / "meshes", n=3, k=20)
    out = tmp_path / "out"
    align_collection(tmp_path / "meshes", out, points=24, method=method, workers=1, quiet=True)
    if method == "local":
        # the numeric figures alone, for a method without a convergence history
        monkeypatch.setattr(build_module, "probe_offscreen", _unavailable)
    res = CliRunner().invoke(cli, ["report", str(out), "--dpi", "50", "--size", "6x4"])
    assert res.exit_code == 0, res.output
    report_dir = out / "report"
    links = _links(report_dir / "index.html")
    assert links == {p.name for p in report_dir.iterdir() if p.name not in ("index.html", "settings.json")}
    pngs = sorted(report_dir.glob("*.png"))
    rendering = method == "qbnb" and probe_offscreen().available
    expected = len(EXPECTED) - (0 if rendering else 1)
    assert len(pngs) == expected
    for png in pngs:
        _assert_picture(png, None if png.name == "gallery.png" else (300, 200))
    text = (report_dir / "index.html").read_text(encoding="utf-8")
    # parameters as a user says them
    said = {"qbnb": "qbnb (certified global optimum)", "local": "local (auto3dgm&#x27;s principal-axis starts"}[method]
    assert f"<th>method</th><td><code>{said}" in text
    assert "<th>time limit</th><td><code>none</code>" in text
    assert "<th>reference</th><td><code>medoid (" in text


def test_report_command_without_a_store_fails_in_one_line(tmp_path):
    from click.testing import CliRunner

    from morphoalign.cli import cli

    res = CliRunner().invoke(cli, ["report", str(tmp_path / "nothing")])
    assert res.exit_code == 1
    assert len(res.output.strip().splitlines()) == 1 and res.output.startswith("Error:")


# ------------------------------------------------------------------ real data


def test_real_molar_is_centred_in_its_tiles(backend):
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not available")
    from morphoalign.io.meshes import load_mesh
    from morphoalign.report.render import TileMesh, render_tiles
    from morphoalign.sampling import sample_specimen

    path = sorted((SHARED_DATA / "teeth15" / "meshes").glob("*.off"))[0]
    specimen = load_mesh(path)
    cloud = sample_specimen(specimen, 128)
    views = standard_views(principal_frame(cloud.points))
    vertices = to_common_frame(specimen.vertices, np.eye(3), cloud.centroid, cloud.scale)
    half = 1.12 * float(np.abs(cloud.points @ np.array([v.right for v in views] + [v.up for v in views]).T).max())
    (row,) = render_tiles([TileMesh(vertices, specimen.faces)], views, parallel_scale=half, sizes=[(150, 150)] * 3)
    for k in range(3):
        _assert_centred(row[k], f"{path.name} view {k}")


# ------------------------------------------------------------------ readable from 5 to 500 specimens


def _label_boxes(fig, ax):
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    return [t.get_window_extent(renderer) for t in ax.texts]


def _no_overlap(boxes):
    for k, a in enumerate(boxes):
        for b in boxes[k + 1:]:
            assert not a.overlaps(b), (a, b)


@pytest.fixture(scope="module")
def study_of_120(tmp_path_factory):
    result, _ = make_collection(tmp_path_factory.mktemp("big"), n=120, k=20, mirrored=tuple(range(1, 120, 3)),
                                uncertified=())
    return result


@pytest.mark.parametrize("n", [5, 25])
def test_small_mds_names_every_specimen_without_overlaps(tmp_path, n):
    from morphoalign.report.figures import draw_mds

    result, _ = make_collection(tmp_path / "m", n=n, k=12, mirrored=(1, 2), uncertified=())
    mds = classical_mds(result.distances, 2)
    figure = draw_mds(mds, result.specimens, [], result.specimens[0], [result.sync.mirrored[s] for s in
                      result.specimens], FigureStyle(dpi=60))
    ax = figure.axes[0]
    assert sorted(t.get_text() for t in ax.texts) == sorted(result.specimens)
    _no_overlap(_label_boxes(figure, ax))


def test_large_study_figures_stay_readable(study_of_120):
    from morphoalign.report.figures import (
        MAX_TICK_LABELS,
        MDS_FEW_LABELS,
        OVERLAY_SPECIMENS,
        draw_distances,
        draw_mds,
        draw_overlay,
    )

    result, style = study_of_120, FigureStyle(dpi=60)
    ids = result.specimens
    mirrored = [result.sync.mirrored[s] for s in ids]
    # MDS: a few names that matter, none overprinting another
    figure = draw_mds(classical_mds(result.distances, 2), ids, [], ids[0], mirrored, style, outliers=[ids[7]])
    ax = figure.axes[0]
    names = [t.get_text() for t in ax.texts]
    assert 3 <= len(names) <= MDS_FEW_LABELS and ids[0] in names and ids[7] in names
    _no_overlap(_label_boxes(figure, ax))
    # heatmap: a stride of names, readable size
    figure = draw_distances(result.distances, ids, cluster_order(result.distances), style)
    heat = figure.axes[1]
    for ticks in (heat.get_xticklabels(), heat.get_yticklabels()):
        assert 20 <= len(ticks) <= MAX_TICK_LABELS
        assert min(t.get_fontsize() for t in ticks) >= 5.5
    # overlay: a density and a few coloured specimens, a short legend, panels that are not postage stamps
    frame = build_module._frame(result, Path("/nonexistent"))
    figure = draw_overlay([frame.common_clouds[s] for s in ids], ids, ids[0], frame.views, frame.half_extent, style,
                          shown=list(range(1, 8)))
    legend = figure.axes[3].get_legend()
    assert len(legend.get_texts()) <= OVERLAY_SPECIMENS
    figure.canvas.draw()
    for ax in figure.axes[:3]:
        assert ax.get_position().width > 0.25 and ax.get_xlabel().startswith("axis ")


def test_large_study_report_is_complete_and_light(study_of_120, tmp_path):
    summary = build_report(study_of_120, tmp_path / "out", dpi=50, probe=_unavailable)
    assert {f.name for f in summary.figures} == EXPECTED - {"gallery"}
    for figure in summary.figures:
        _assert_picture(figure.path, FigureStyle(dpi=50).pixels)
    index = summary.index.read_text(encoding="utf-8")
    assert index.count("<tr") < 3 * MAX_PAIR_ROWS + 200  # tables are capped; every row is in the CSVs
    assert (summary.report_dir / "mds.csv").read_text().count("\n") == 1 + 120


def test_a_large_gallery_is_split_into_pages_of_a_legible_size(collection, tmp_path, backend, monkeypatch):
    from morphoalign.report import figures as figures_module

    drawn = []
    compose = figures_module.gallery_figure

    def recording(rows, labels, *args):
        drawn.append((list(labels), args[-3], args[-1].name))
        return compose(rows, labels, *args)

    monkeypatch.setattr(figures_module, "GALLERY_PAGE", 2)
    monkeypatch.setattr(figures_module, "gallery_figure", recording)
    n = len(collection.specimens)
    assert n > 2
    summary = build_report(collection, tmp_path / "out", dpi=60, size=(8.0, 6.0))
    pages = figures_module.gallery_pages(n)
    names = [figures_module.gallery_page_file("gallery.png", k) for k in range(1, len(pages) + 1)]
    assert [name for _, _, name in drawn] == names
    assert [labels for labels, _, _ in drawn] == [collection.specimens[p.start:p.stop] for p in pages]
    first = drawn[0][1]
    assert first.rows == -(-2 // first.columns)  # laid out for a page of two, not for all n
    for (labels, layout, name) in drawn:
        # every page laid out as a one-page gallery of two specimens (the last one may have fewer rows)
        assert (layout.columns, layout.tile_widths, layout.tile_height) == (first.columns, first.tile_widths,
                                                                           first.tile_height)
        _assert_picture(summary.report_dir / name, (layout.width_px, layout.height_px))
    assert set(names) <= _links(summary.index)
    assert f"page {len(pages)} of {len(pages)}" in summary.index.read_text(encoding="utf-8")
    # a report drawn again on one page removes the pages it no longer has
    monkeypatch.setattr(figures_module, "GALLERY_PAGE", 24)
    build_report(collection, tmp_path / "out", dpi=60, size=(8.0, 6.0))
    assert [p.name for p in summary.report_dir.glob("gallery*.png")] == ["gallery.png"]


def test_gallery_pages_of_a_116_specimen_study_stay_at_page_size():
    from morphoalign.report.figures import GALLERY_PAGE, gallery_pages

    style = FigureStyle(dpi=150, size=(8.0, 6.0))
    pages = gallery_pages(116)
    assert [len(p) for p in pages] == [GALLERY_PAGE] * (116 // GALLERY_PAGE) + [116 % GALLERY_PAGE]
    assert [i for p in pages for i in p] == list(range(116))
    layout = gallery_layout(len(pages[0]), [0.6, 0.5, 0.6], 0.5, style)
    # a page a screen or a printed sheet holds (at most 12 x 14 inches), tiles at least an inch high, and far
    # smaller than the one mosaic of all 116
    assert layout.width_px <= 12 * 150 and layout.height_px <= 14 * 150
    assert layout.tile_height >= 150
    whole = gallery_layout(116, [0.6, 0.5, 0.6], 0.5, style)
    assert whole.width_px * whole.height_px > 3 * layout.width_px * layout.height_px


def test_pair_figure_title_stays_inside_the_figure_with_long_names():
    """The verdict of a pair with long specimen names (an uncertified, mirrored pair) is drawn inside the
    figure, not cut off at its edges."""
    rng = np.random.default_rng(9)
    cloud = rng.normal(size=(30, 3)) * [0.3, 0.2, 0.1]
    alignment = PairAlignment(rotation=-np.eye(3), translation=np.zeros(3), permutation=np.arange(30), energy=0.0206,
                              lower_bound=0.0, gap=0.0206, certified=False, is_reflection=True, evaluations=9,
                              evaluations_per_depth=[9], seconds=10.0, method="qbnb", bound="tight",
                              stop_reason="time limit")
    names = ("H10_sas_broken_upper_left_molar", "J07_sas_noisy_scan_of_lower_right_molar")
    views = standard_views(principal_frame(cloud))[:2]
    fig = draw_pair(cloud, cloud, names, alignment, views, 0.5, FigureStyle(dpi=100, size=(12.0, 9.0)))
    fig.canvas.draw()
    title = fig._suptitle
    box = title.get_window_extent(fig.canvas.get_renderer())
    assert "NOT certified" in title.get_text() and names[0] in title.get_text()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.x1 and box.y1 <= fig.bbox.y1
