"""Tests of the synthetic specimen generator (morphoalign.synthetic.crowns) and `make-samples`.

The checks here are independent of the generator's internals: meshes are read
back with trimesh, the truth is read back from truth.json, and distances are
computed with plain numpy/scipy (SVD Procrustes, k-d trees, the Hungarian
method).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from morphoalign.cli import cli
from morphoalign.errors import MorphoalignError
from morphoalign.synthetic import crowns as synthetic
from morphoalign.synthetic.crowns import (
    MIRROR,
    SPECIES,
    TRUTH_FILE,
    GridResolution,
    expected_alignment,
    load_truth,
    make_collection,
    species_template,
)

REPO = Path(__file__).resolve().parents[1]
NOISE = 0.01  # the default vertex noise sd (mm), stated in make_collection's docstring


# ----------------------------------------------------------------- helpers


def _read_ply(path) -> trimesh.Trimesh:
    return trimesh.load(path, file_type="ply", process=False, force="mesh")


def _normalise(points: np.ndarray) -> np.ndarray:
    centred = points - points.mean(axis=0)
    return centred / np.linalg.norm(centred)


def _best_orthogonal(P: np.ndarray, Q: np.ndarray, det: float | None = None) -> np.ndarray:
    """argmin over orthogonal R (optionally of a given determinant) of sum ||R p_i - q_i||^2 (Kabsch)."""
    U, _, Vt = np.linalg.svd(Q.T @ P)
    if det is not None and np.sign(np.linalg.det(U @ Vt)) != det:
        U[:, -1] *= -1
    return U @ Vt


def _procrustes_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """Procrustes distance over O(3) with the correspondence p_i <-> q_i, on normalised copies."""
    P, Q = _normalise(P), _normalise(Q)
    R = _best_orthogonal(P, Q)
    return float(np.linalg.norm(P @ R.T - Q))


def _assignment_distance(P: np.ndarray, Q: np.ndarray, R: np.ndarray, iterations: int = 30):
    """Local minimum of sqrt(min_{R, pi} sum ||R p_i - q_pi(i)||^2) from R (alternating Hungarian/Kabsch)."""
    for _ in range(iterations):
        _, cols = linear_sum_assignment(-(P @ R.T) @ Q.T)
        R_next = _best_orthogonal(P, Q[cols])
        if np.allclose(R_next, R, atol=1e-12):
            break
        R = R_next
    _, cols = linear_sum_assignment(-(P @ R.T) @ Q.T)
    return float(np.linalg.norm(P @ R.T - Q[cols])), R


def _principal_starts(P: np.ndarray, Q: np.ndarray):
    """The 48 orthogonal maps taking P's principal axes onto Q's (all axis orders and signs)."""
    _, VP = np.linalg.eigh(P.T @ P)
    _, VQ = np.linalg.eigh(Q.T @ Q)
    for order in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            yield VQ @ (np.eye(3)[list(order)] * np.array(signs)[:, None]) @ VP.T


def _surface_moments(mesh: trimesh.Trimesh):
    """Exact area-weighted centroid and covariance (3, 3) of a triangle surface.

    Over a triangle (a, b, c) of area A, int x dA = A s / 3 and
    int x x^T dA = A (sum_i v_i v_i^T + s s^T) / 12 with s = a + b + c.
    They depend on the surface only, not on how it is meshed, so they are
    preserved by any symmetry of the surface.
    """
    tri = mesh.vertices[mesh.faces]
    area = mesh.area_faces
    s = tri.sum(axis=1)
    total = area.sum()
    centroid = (area[:, None] * s).sum(axis=0) / (3 * total)
    second = np.einsum("f,fij->ij", area, np.einsum("fvi,fvj->fij", tri, tri) + np.einsum("fi,fj->fij", s, s)) / 12
    return centroid, second / total - np.outer(centroid, centroid)


def _cyclic(face) -> tuple[int, int, int]:
    """A triangle as a tuple starting at its smallest index, keeping its winding."""
    i = int(np.argmin(face))
    return tuple(int(face[(i + j) % 3]) for j in range(3))


def _grid_order(specimen) -> np.ndarray:
    """Indices that put a specimen's file vertices into grid order."""
    return np.argsort(specimen.grid_index)


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic") / "meshes"
    return out, make_collection(out, seed=0)


# ------------------------------------------------------------ the crowns


@pytest.mark.parametrize("species", list(SPECIES))
def test_template_is_a_closed_outward_surface_of_a_few_thousand_triangles(species):
    mesh = species_template(species)
    res = GridResolution()
    assert mesh.vertices.shape == (res.n_vertices, 3)
    assert mesh.faces.shape == (res.n_faces, 3)
    assert 2000 <= len(mesh.faces) <= 6000
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight
    assert tm.is_winding_consistent
    assert tm.euler_number == 2  # a sphere: one closed component, no handles
    assert tm.volume > 0  # faces point outwards
    # no degenerate triangles and every vertex used
    assert tm.area_faces.min() > 1e-6
    assert np.array_equal(np.unique(mesh.faces), np.arange(len(mesh.vertices)))


def test_crowns_satisfy_the_embedding_condition(collection):
    # crown_mesh documents that the surface cannot cross itself when, at each
    # angle, the occlusal surface stays above 0.4 of the rim height there.
    res = GridResolution()
    meshes = [species_template(s).vertices for s in SPECIES]
    meshes += [sp.shape_vertices[_grid_order(sp)] for sp in collection[1]]
    for vertices in meshes:
        top = vertices[0, 2]
        occlusal = vertices[1 : 1 + res.n_theta * res.n_occlusal, 2].reshape(res.n_occlusal, res.n_theta)
        rim = occlusal[-1]
        assert np.all(occlusal.min(axis=0) > 0.4 * rim)
        assert top > 0.4 * rim.max()
        assert rim.min() > 0  # the occlusal surface stays above the cervix, and so above the root


@pytest.mark.parametrize("species", list(SPECIES))
def test_template_has_no_mirror_or_rotational_symmetry(species):
    """No isometry other than the identity maps the crown near itself.

    Any symmetry of a surface preserves its area-weighted covariance; when the
    three principal variances are distinct it maps each principal axis to
    plus or minus itself, i.e. it is one of the seven sign flips
    diag(+-1, +-1, +-1) != I in the principal frame (three mirrors, three
    180-degree rotations, the point inversion). Each is refined locally by
    ICP (keeping its determinant), so near-symmetries count too, and must
    leave a clearly non-zero surface distance.
    """
    tm = trimesh.Trimesh(*(lambda m: (m.vertices, m.faces))(species_template(species)), process=False)
    centroid, cov = _surface_moments(tm)
    variances, axes = np.linalg.eigh(cov)
    assert np.min(np.diff(variances)) / variances[-1] > 0.05  # principal axes well defined

    points, _ = trimesh.sample.sample_surface_even(tm, 4000, seed=1)
    points = points - centroid
    tree = cKDTree(points)
    rms_radius = float(np.sqrt(np.mean(np.sum(points**2, axis=1))))
    # the same surface sampled twice: the distance floor of this measure
    dense, _ = trimesh.sample.sample_surface(tm, 20000, seed=2)
    floor = float(np.sqrt(np.mean(cKDTree(dense - centroid).query(points)[0] ** 2))) / rms_radius

    for signs in itertools.product((1.0, -1.0), repeat=3):
        if signs == (1.0, 1.0, 1.0):
            continue
        G = axes @ np.diag(signs) @ axes.T
        det = float(np.prod(signs))
        for _ in range(40):  # ICP from G, determinant fixed
            moved = points @ G.T
            _, nearest = tree.query(moved)
            G = _best_orthogonal(points, points[nearest], det=det)
        residual, _ = tree.query(points @ G.T)
        distance = float(np.sqrt(np.mean(residual**2))) / rms_radius
        assert distance > 0.05, (species, signs, distance)
        assert distance > 5 * floor, (species, signs, distance, floor)


def test_random_rotations_are_proper_and_uniform():
    rng = np.random.default_rng(0)
    rotations = np.array([synthetic.random_rotation(rng) for _ in range(4000)])
    assert np.allclose(np.einsum("nji,njk->nik", rotations, rotations), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rotations), 1.0)
    # Haar measure on SO(3): E[R] = 0 and E[R_ij^2] = 1/3 (standard errors ~0.01)
    assert np.abs(rotations.mean(axis=0)).max() < 0.05
    assert np.abs((rotations**2).mean(axis=0) - 1 / 3).max() < 0.05
    # and the rotation angle has density (1 - cos a) / pi on [0, pi]: E[cos a] = -1/2
    cos_angle = (np.trace(rotations, axis1=1, axis2=2) - 1) / 2
    assert cos_angle.mean() == pytest.approx(-0.5, abs=0.03)


# ----------------------------------------------------------- determinism


def test_same_seed_gives_byte_identical_files_and_another_seed_does_not(tmp_path):
    first, second, other = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    make_collection(first, seed=7, n_per_species=(2, 2, 1))
    make_collection(second, seed=7, n_per_species=(2, 2, 1))
    make_collection(other, seed=8, n_per_species=(2, 2, 1))
    names = sorted(p.name for p in first.iterdir())
    assert names == sorted(p.name for p in second.iterdir())
    assert TRUTH_FILE in names and len(names) == 6
    for name in names:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    for name in names:
        if name.endswith(".ply"):
            assert (first / name).read_bytes() != (other / name).read_bytes(), name


def test_adding_specimens_leaves_the_others_unchanged(tmp_path):
    make_collection(tmp_path / "small", n_per_species=(2,))
    make_collection(tmp_path / "large", n_per_species=(4, 1))
    for name in ("alpha_01.ply", "alpha_02.ply"):
        assert (tmp_path / "small" / name).read_bytes() == (tmp_path / "large" / name).read_bytes()


# ------------------------------------------------------------ the truth


def test_truth_file_describes_every_mesh_and_reflections_match_determinants(collection):
    out, specimens = collection
    document = json.loads((out / TRUTH_FILE).read_text())
    records = document["specimens"]
    assert sorted(p.name for p in out.glob("*.ply")) == sorted(r["file"] for r in records)
    assert [r["id"] for r in records] == [Path(r["file"]).stem for r in records]
    assert "scale * (orthogonal @ vertex_template) + translation" in document["convention"]
    for rec in records:
        M = np.array(rec["orthogonal"])
        assert np.allclose(M.T @ M, np.eye(3), atol=1e-12)
        det = np.linalg.det(M)
        assert abs(abs(det) - 1) < 1e-12
        assert rec["reflected"] == bool(det < 0)
        assert rec["det"] == pytest.approx(det)
        assert rec["scale"] > 0
    # one of each block of three members of a species is reflected (about a
    # third), so each species of three or more mixes both handednesses
    for species in SPECIES:
        flags = [r["reflected"] for r in records if r["species"] == species]
        assert len(flags) >= 3
        for start in range(0, len(flags) - 2, 3):
            assert sum(flags[start : start + 3]) == 1, (species, flags)
        assert sum(flags[len(flags) - len(flags) % 3 :]) <= 1
    # load_truth reads back what make_collection returned
    for truth, sp in zip(load_truth(out), specimens):
        assert truth.id == sp.id and truth.species == sp.species and truth.reflected == sp.truth.reflected
        assert np.array_equal(truth.orthogonal, sp.truth.orthogonal)
        assert np.array_equal(truth.translation, sp.truth.translation)
        assert truth.scale == sp.truth.scale


def test_inverse_truth_maps_each_mesh_onto_its_species_template(collection):
    """Undo vertex_on_disk = scale * (M @ v) + t with numpy from truth.json and the PLY alone."""
    out, specimens = collection
    records = json.loads((out / TRUTH_FILE).read_text())["specimens"]
    templates = {s: trimesh.Trimesh(*(lambda m: (m.vertices, m.faces))(species_template(s)), process=False)
                 for s in SPECIES}
    trees = {s: cKDTree(trimesh.sample.sample_surface_even(t, 20000, seed=0)[0]) for s, t in templates.items()}
    for rec, sp in zip(records, specimens):
        mesh = _read_ply(out / rec["file"])
        M, t, s = np.array(rec["orthogonal"]), np.array(rec["translation"]), rec["scale"]
        back = (mesh.vertices - t) @ M / s  # row-vector form of M^T (x - t) / s
        assert np.allclose(back, sp.template_vertices, atol=1e-9)
        rms = {name: float(np.sqrt(np.mean(tree.query(back)[0] ** 2))) for name, tree in trees.items()}
        # close to its own species: individual variation (tenths of a mm) plus noise
        assert rms[rec["species"]] < 0.4, (rec["id"], rms)
        for name, value in rms.items():
            if name != rec["species"]:
                assert value > 2 * rms[rec["species"]], (rec["id"], rms)
        # forgetting the reflection of a reflected specimen is caught by this check
        if rec["reflected"]:
            unreflected = (mesh.vertices - t) @ (M @ MIRROR) / s
            wrong = float(np.sqrt(np.mean(trees[rec["species"]].query(unreflected)[0] ** 2)))
            assert wrong > 2 * rms[rec["species"]], (rec["id"], wrong, rms)


def test_vertex_noise_has_the_stated_size(collection):
    _, specimens = collection
    residual = np.concatenate([sp.template_vertices - sp.shape_vertices for sp in specimens]).ravel()
    assert abs(residual.mean()) < 0.1 * NOISE
    assert residual.std() == pytest.approx(NOISE, rel=0.05)
    # the noise is small against the mesh spacing: it never folds a triangle over
    for sp in specimens:
        clean = trimesh.Trimesh(sp.shape_vertices, sp.faces, process=False).face_normals
        noisy = trimesh.Trimesh(sp.template_vertices, sp.faces, process=False).face_normals
        cosines = np.einsum("ij,ij->i", clean, noisy)
        assert cosines.min() > 0.5, sp.id


def test_files_shuffle_vertex_order_but_keep_grid_correspondence(collection):
    out, specimens = collection
    orders = [sp.grid_index for sp in specimens]
    assert not np.array_equal(orders[0], orders[1])
    assert not np.array_equal(orders[0], np.arange(len(orders[0])))
    for sp in specimens:
        mesh = _read_ply(sp.path)
        assert np.array_equal(mesh.faces, sp.faces)
        assert np.array_equal(mesh.vertices, sp.vertices)
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        assert tm.is_watertight and tm.is_winding_consistent
        assert tm.volume > 0  # outward faces, reflected specimens included
        # same grid, same triangles: the shuffled faces are the template's,
        # with the winding reversed exactly when the placement is a reflection
        grid_faces = sp.grid_index[sp.faces]
        if sp.truth.reflected:
            grid_faces = grid_faces[:, [0, 2, 1]]
        template_faces = species_template(sp.species).faces
        assert {_cyclic(f) for f in grid_faces} == {_cyclic(f) for f in template_faces}


def test_expected_alignment_is_the_true_map_between_normalised_specimens(collection):
    _, specimens = collection
    for p, q in itertools.combinations(specimens, 2):
        if p.species != q.species:
            continue
        P = _normalise(p.vertices[_grid_order(p)])
        Q = _normalise(q.vertices[_grid_order(q)])
        R = _best_orthogonal(P, Q)  # known correspondence: the grid
        expected = expected_alignment(p.truth, q.truth)
        assert np.linalg.norm(R - expected) < 0.1, (p.id, q.id)
        assert np.sign(np.linalg.det(expected)) == np.sign(np.linalg.det(R))


# ------------------------------------------------- species are separated


def test_within_species_variation_is_a_few_percent_of_centroid_size(collection):
    """Noise-free individual crowns of one species, matched by the grid, are close.

    The grid correspondence gives an upper bound on the optimal Procrustes
    distance, so this bounds the individual variation from above; the
    separation from other species is tested on sampled clouds below.
    """
    _, specimens = collection
    shapes = {sp.id: sp.shape_vertices[_grid_order(sp)] for sp in specimens}
    within = [
        _procrustes_distance(shapes[p.id], shapes[q.id])
        for p, q in itertools.combinations(specimens, 2)
        if p.species == q.species
    ]
    assert len(within) == 6 + 3 + 3
    assert 0 < max(within) < 0.08


def test_sampled_procrustes_distances_separate_the_species(collection):
    """As the pipeline sees them: FPS clouds of 200 points, bijective matching over O(3).

    Within a species the alignment starts at the truth (so the distance is an
    upper bound of the optimum); between species the best of 48 principal-axis
    starts is kept for the first specimen of each species.
    """
    from morphoalign.io.meshes import load_mesh
    from morphoalign.sampling import sample_specimen

    _, specimens = collection
    clouds = {sp.id: sample_specimen(load_mesh(sp.path), 200).points for sp in specimens}
    within = []
    for p, q in itertools.combinations(specimens, 2):
        if p.species == q.species:
            d, _ = _assignment_distance(clouds[p.id], clouds[q.id], expected_alignment(p.truth, q.truth))
            within.append(d)
    firsts = [next(sp for sp in specimens if sp.species == s) for s in SPECIES]
    between = []
    for p, q in itertools.combinations(firsts, 2):
        P, Q = clouds[p.id], clouds[q.id]
        between.append(min(_assignment_distance(P, Q, R, iterations=15)[0] for R in _principal_starts(P, Q)))
    assert max(within) * 1.4 < min(between), (max(within), min(between))


# ------------------------------------------------------ options and errors


def test_refuses_a_folder_holding_other_meshes(tmp_path):
    (tmp_path / "mine.ply").write_bytes(b"ply\n")
    with pytest.raises(MorphoalignError, match="already holds other meshes"):
        make_collection(tmp_path)


def test_regenerating_into_the_same_folder_replaces_the_files(tmp_path):
    make_collection(tmp_path, seed=1, n_per_species=(1, 1))
    make_collection(tmp_path, seed=2, n_per_species=(1, 1))
    make_collection(tmp_path / "fresh", seed=2, n_per_species=(1, 1))
    for name in ("alpha_01.ply", "beta_01.ply", TRUTH_FILE):
        assert (tmp_path / name).read_bytes() == (tmp_path / "fresh" / name).read_bytes()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"n_per_species": (1, 1, 1, 1)}, "1 to 3 counts"),
        ({"n_per_species": (0, 0)}, "positive total"),
        ({"n_per_species": ("x",)}, "integers"),
        ({"noise": -0.1}, "noise"),
        ({"scale_range": (2.0, 1.0)}, "scale range"),
        ({"translation_range": -1.0}, "translation range"),
    ],
)
def test_bad_options_raise_one_line_errors(tmp_path, kwargs, message):
    with pytest.raises(MorphoalignError, match=message) as info:
        make_collection(tmp_path, **kwargs)
    assert "\n" not in str(info.value)


def test_coarser_grid_gives_the_stated_counts_and_bad_grids_are_refused():
    res = GridResolution(n_theta=24, n_occlusal=4, n_side=4, n_base=2)
    mesh = species_template("beta", res)
    assert mesh.vertices.shape == (res.n_vertices, 3) and mesh.faces.shape == (res.n_faces, 3)
    assert trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).is_watertight
    with pytest.raises(MorphoalignError, match="n_occlusal"):
        GridResolution(n_occlusal=1)
    with pytest.raises(MorphoalignError, match="n_theta"):
        GridResolution(n_theta=4)


def test_out_path_that_is_a_file_is_refused(tmp_path):
    target = tmp_path / "file.txt"
    target.write_text("x")
    with pytest.raises(MorphoalignError, match="not a folder"):
        make_collection(target)


def test_unknown_species_and_missing_truth_are_user_errors(tmp_path):
    with pytest.raises(MorphoalignError, match="unknown species"):
        species_template("delta")
    with pytest.raises(MorphoalignError, match="no such file"):
        load_truth(tmp_path)
    (tmp_path / TRUTH_FILE).write_text("{}")
    with pytest.raises(MorphoalignError, match="malformed"):
        load_truth(tmp_path)


# ------------------------------------------------------------------- CLI


def test_cli_make_samples_writes_the_collection(tmp_path):
    out = tmp_path / "samples"
    result = CliRunner().invoke(cli, ["make-samples", str(out), "--seed", "3"])
    assert result.exit_code == 0, result.output
    assert len(list(out.glob("*.ply"))) == 10
    assert "10 specimens" in result.output
    reference = tmp_path / "reference"
    make_collection(reference, seed=3)
    for path in sorted(reference.iterdir()):
        assert (out / path.name).read_bytes() == path.read_bytes()


def test_cli_make_samples_per_species_option(tmp_path):
    result = CliRunner().invoke(cli, ["make-samples", str(tmp_path), "--per-species", "2,1"])
    assert result.exit_code == 0, result.output
    assert sorted(p.stem for p in tmp_path.glob("*.ply")) == ["alpha_01", "alpha_02", "beta_01"]


def test_cli_make_samples_errors(tmp_path):
    runner = CliRunner()
    result = runner.invoke(cli, ["make-samples", str(tmp_path), "--seed", "-1"])
    assert result.exit_code == 2  # rejected by option validation
    result = runner.invoke(cli, ["make-samples", str(tmp_path), "--per-species", "2,x"])
    assert result.exit_code == 2
    (tmp_path / "other.off").write_text("OFF\n")
    result = runner.invoke(cli, ["make-samples", str(tmp_path)])
    assert result.exit_code == 1
    assert "already holds other meshes" in result.output
    assert len(result.output.strip().splitlines()) == 1


# ------------------------------------------------- committed sample_meshes


def test_committed_sample_meshes_are_the_seed_0_collection(tmp_path):
    committed = REPO / "sample_meshes"
    if not (committed / TRUTH_FILE).is_file():
        pytest.skip("no sample_meshes/truth.json in this checkout")
    fresh = make_collection(tmp_path, seed=0)
    assert sorted(p.name for p in committed.iterdir()) == sorted(p.name for p in tmp_path.iterdir())
    # compare numerically, not bytewise: libm may differ in the last bit across machines
    for sp in fresh:
        mesh = _read_ply(committed / sp.path.name)
        assert np.array_equal(mesh.faces, sp.faces)
        assert np.allclose(mesh.vertices, sp.vertices, rtol=0, atol=1e-9)
    for old, new in zip(load_truth(committed), load_truth(tmp_path)):
        assert (old.id, old.species, old.reflected) == (new.id, new.species, new.reflected)
        assert np.allclose(old.orthogonal, new.orthogonal, atol=1e-12)
        assert np.allclose(old.translation, new.translation, atol=1e-9)
    total = sum(p.stat().st_size for p in committed.iterdir())
    assert total < 2_000_000


# ------------------------------------------------ known-answer alignment


@pytest.mark.slow
def test_certified_alignment_recovers_the_true_transform_within_each_species(collection):
    """qBnB on 64-point clouds of two specimens of a species finds their true placement.

    The certified optimum must be at least as good as the true transform
    (with its best matching), the reflection flag must be the truth's, and
    the rotation must be near M_q M_p^T (sampling and individual variation
    move the optimum by a few degrees).
    """
    from morphoalign import align_pair
    from morphoalign.io.meshes import load_mesh
    from morphoalign.sampling import sample_specimen

    _, specimens = collection
    by_id = {sp.id: sp for sp in specimens}
    pairs = [("alpha_01", "alpha_02"), ("alpha_03", "alpha_04"), ("beta_01", "beta_02"), ("gamma_02", "gamma_03")]
    assert any(by_id[a].truth.reflected != by_id[b].truth.reflected for a, b in pairs)
    assert any(by_id[a].truth.reflected == by_id[b].truth.reflected for a, b in pairs)
    for a, b in pairs:
        p, q = by_id[a], by_id[b]
        P = sample_specimen(load_mesh(p.path), 64).points
        Q = sample_specimen(load_mesh(q.path), 64).points
        result = align_pair(P, Q)
        expected = expected_alignment(p.truth, q.truth)
        assert result.certified
        assert result.is_reflection == (np.linalg.det(expected) < 0)
        _, cols = linear_sum_assignment(-(P @ expected.T) @ Q.T)
        energy_at_truth = float(np.sum((P @ expected.T - Q[cols]) ** 2))
        assert result.energy <= energy_at_truth + 1e-12
        relative = expected.T @ result.rotation
        angle = np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1)))
        assert angle < 20, (a, b, angle)
