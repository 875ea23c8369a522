"""Partial matching in the product: ``align_pair(matches=, overlap=)`` dispatch, ``--overlap`` on ``pair`` and
``align``, translations through synchronisation and every export, the store's record of the overlap."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from registration_oracles import map_rounding_bound

import morphoalign
from morphoalign.cli import cli
from morphoalign.collection.export import landmark_coordinates, read_landmarks_csv, read_transforms_json
from morphoalign.collection.run import align_collection, read_results
from morphoalign.collection.store import SCHEMA_VERSION, ResultsStore, store_path
from morphoalign.collection.sync import errors_against_truth
from morphoalign.errors import ParameterError, StoredResultsMismatch
from morphoalign.io.meshes import load_mesh, write_ply
from morphoalign.registration.pair import METHODS, TRANSFORMS
from morphoalign.registration.partial.search import align_partial
from morphoalign.sampling import sample_vertices
from morphoalign.synthetic.crowns import random_rotation, species_template
from morphoalign.synthetic.damage import size_preserving_damaged_copy

POINTS = 20
REMOVED = 0.2  # 4 of 20 points per damaged specimen
OVERLAP = 0.6  # 12 matches: no more than two damaged specimens share
FACES = np.arange(3 * (POINTS // 3)).reshape(-1, 3)


def _template() -> np.ndarray:
    return sample_vertices(np.asarray(species_template("alpha").vertices), POINTS)


def _damaged(template: np.ndarray, rng: np.random.Generator):
    """A damaged copy that normalises to the template's own inliers under a rigid motion with a translation."""
    pair = size_preserving_damaged_copy(template, rng, removed=REMOVED)
    return pair, pair.scene


def test_size_preserving_damaged_copy():
    template = _template()
    pair = size_preserving_damaged_copy(template, np.random.default_rng(1), removed=0.25, shift=0.1)
    centred = template - template.mean(0)
    radius = np.sqrt(np.mean(np.sum(centred**2, axis=1)))
    assert np.sum((pair.scene - pair.scene.mean(0)) ** 2) == pytest.approx(np.sum(centred**2), rel=1e-12)
    moved = pair.scene.mean(0) - (template.mean(0) @ pair.rotation.T + pair.translation)
    assert np.linalg.norm(moved) == pytest.approx(0.1 * radius, rel=1e-9)
    assert pair.inliers == POINTS - 5


def _write_collection(folder: Path) -> dict:
    """``s0`` intact, ``s1``-``s3`` damaged; returns, per specimen, the true rotation and the on-disk position
    of every template point it kept."""
    folder.mkdir(parents=True, exist_ok=True)
    template = _template()
    rng = np.random.default_rng(3)
    write_ply(folder / "s0.ply", template, FACES)
    truth = {"s0": (np.eye(3), {j: template[j] for j in range(POINTS)})}
    for k in range(1, 4):
        pair, scene = _damaged(template, rng)
        write_ply(folder / f"s{k}.ply", scene, FACES)
        kept = {j: scene[c] for j, c in enumerate(pair.correspondence) if c >= 0}
        truth[f"s{k}"] = (pair.rotation, kept)
    return truth


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("damaged")
    truth = _write_collection(root / "in")
    runs = {}
    for overlap in (1.0, OVERLAP):
        out = root / f"out{overlap:g}"
        align_collection(root / "in", out, points=POINTS, sampling="vertices", overlap=overlap, workers=1, quiet=True)
        runs[overlap] = out
    return root, truth, runs


# -- the library --------------------------------------------------------------------------------------------


def test_choice_lists_live_in_one_place_and_the_cli_offers_them():
    from morphoalign import cli as cli_module

    assert "rpm-htb" in METHODS and TRANSFORMS == ("rigid", "similarity", "affine")
    assert cli_module.METHODS is METHODS
    choices = next(p for p in cli.commands["pair"].params if p.name == "method").type.choices
    assert tuple(choices) == METHODS


def test_overlap_dispatches_to_the_certified_partial_search():
    template = _template()
    pair, scene = _damaged(template, np.random.default_rng(5))
    result = morphoalign.align_pair(template, scene, overlap=0.8)
    assert result.method == "qbnb" and result.bound == "partial" and result.certified
    assert result.matches == 16 and np.count_nonzero(result.permutation < 0) == 4
    assert result.matrix.shape == (4, 4) and np.allclose(result.matrix[:3, 3], result.translation)
    # the zero-energy partial match is the truth: every matched point is a true pair
    matched = np.flatnonzero(result.permutation >= 0)
    assert np.array_equal(result.permutation[matched], pair.correspondence[matched])
    assert np.allclose(result.apply(template[matched]), scene[result.permutation[matched]], atol=1e-9)
    # distance: the RMS of the matched pairs scaled to n points
    assert result.distance == pytest.approx(np.sqrt(result.energy * POINTS / 16))
    same = morphoalign.align_pair(template, scene, matches=16)
    assert same.energy == result.energy and np.array_equal(same.permutation, result.permutation)


def test_rpm_htb_dispatch_3d_rigid_and_2d_linear():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(8, 3))
    R, t = random_rotation(rng), np.array([0.3, -0.2, 0.1])
    rigid = morphoalign.align_pair(P, P @ R.T + t, method="rpm-htb", matches=6, max_depth=3)
    assert rigid.method == "rpm-htb" and rigid.bound == "envelopes" and rigid.matches == 6
    assert rigid.transform == "rigid" and rigid.matrix.shape == (4, 4) and rigid.lower_bound <= rigid.energy

    X = rng.normal(size=(10, 2))
    A = np.array([[1.2, -0.5], [0.5, 1.2]])
    for transform in ("similarity", "affine"):
        linear = morphoalign.align_pair(X, X @ A.T + [1.0, -2.0], method="rpm-htb", transform=transform, matches=8,
                                        max_depth=6)
        assert linear.transform == transform and linear.matrix.shape == (3, 3)
        assert np.allclose(linear.rotation @ linear.rotation.T, np.eye(2))
        assert 0.0 <= linear.lower_bound <= linear.energy
        rows = np.flatnonzero(linear.permutation >= 0)
        moved = np.c_[X[rows], np.ones(len(rows))] @ linear.matrix.T
        target = X @ A.T + [1.0, -2.0]
        assert linear.energy == pytest.approx(np.sum((moved[:, :2] - target[linear.permutation[rows]]) ** 2))
        if transform == "similarity":  # four parameters: the depth-6 search lands on the truth
            assert np.allclose(linear.linear, A, atol=1e-6) and np.allclose(linear.translation, [1.0, -2.0])


def test_full_overlap_is_todays_bijective_problem():
    rng = np.random.default_rng(7)
    P = rng.normal(size=(8, 3))
    Q = P @ random_rotation(rng).T + 0.05 * rng.normal(size=(8, 3))
    bijective = morphoalign.align_pair(P, Q)
    for kwargs in ({"overlap": 1.0}, {"matches": 8}):
        same = morphoalign.align_pair(P, Q, **kwargs)
        assert same.energy == bijective.energy and np.array_equal(same.permutation, bijective.permutation)
        assert same.distance == bijective.distance
    # the partial solver, independent of the bijective one, finds the same optimum at k = n
    partial = align_partial(P, Q, matches=8)
    assert partial.certified and partial.energy == pytest.approx(bijective.energy, rel=2e-4, abs=1e-12)


@pytest.mark.parametrize("kwargs, parameter", [
    ({"overlap": 0.5, "matches": 4}, "overlap"),
    ({"overlap": 0.0}, "overlap"),
    ({"overlap": 1.5}, "overlap"),
    ({"matches": 0}, "matches"),
    ({"matches": 2.5}, "matches"),
    ({"method": "local", "overlap": 0.5}, "method"),
    ({"transform": "similarity"}, "transform"),
    ({"transform": "affine", "method": "rpm-htb"}, "transform"),
    ({"transform": "shear"}, "transform"),
    ({"overlap": 0.5, "bound": "paper"}, "bound"),
    ({"overlap": 0.5, "initial_rotation": np.eye(3)}, "initial_rotation"),
    ({"overlap": 0.5, "max_depth": 3}, "max_depth"),
    ({"max_depth": 3}, "max_depth"),
])
def test_bad_combinations_name_the_parameter(kwargs, parameter):
    P = np.random.default_rng(0).normal(size=(8, 3))
    with pytest.raises(ParameterError) as caught:
        morphoalign.align_pair(P, P, **kwargs)
    assert caught.value.parameter == parameter and "--" not in str(caught.value)


def test_2d_partial_problems_say_what_solves_them():
    X = np.random.default_rng(0).normal(size=(8, 2))
    with pytest.raises(ParameterError, match="rpm-htb") as caught:
        morphoalign.align_pair(X, X, overlap=0.5)
    assert caught.value.parameter == "overlap"
    with pytest.raises(ParameterError, match="similarity") as caught:
        morphoalign.align_pair(X, X, method="rpm-htb")
    assert caught.value.parameter == "transform"


# -- the collection -----------------------------------------------------------------------------------------


def test_damaged_collection_is_recovered_with_overlap_and_not_without(study):
    _, truth, runs = study
    partial, bijective = read_results(runs[OVERLAP]), read_results(runs[1.0])
    assert all(p.certified and p.matches == 12 for p in partial.pairs.values())
    angle, position = errors_against_truth(partial, truth)
    angle_full, position_full = errors_against_truth(bijective, truth)
    # the partial run puts every kept template point where every other specimen puts it
    assert angle < 1e-6 and position < 1e-9
    # the bijective run is pulled towards the debris: degrees off, and points a good fraction of the
    # RMS radius (1/sqrt(20) = 0.22) apart
    assert angle_full > 1.0 and position_full > 0.02
    # the translations carry part of it: without them the partial frames are off as well
    partial.sync.translations = {i: np.zeros(3) for i in partial.specimens}
    assert errors_against_truth(partial, truth)[1] > 1e-3


def test_tree_synchronisation_composes_the_translations_too(study):
    _, truth, runs = study
    tree = read_results(runs[OVERLAP], sync="mst")
    angle, position = errors_against_truth(tree, truth)
    assert tree.sync.method == "mst" and angle < 1e-6 and position < 1e-9


def test_distances_are_scaled_by_the_matched_fraction(study):
    _, _, runs = study
    partial, bijective = read_results(runs[OVERLAP]), read_results(runs[1.0])
    ids = bijective.specimens
    for (a, b), p in bijective.pairs.items():
        i, j = ids.index(a), ids.index(b)
        assert bijective.distances[i, j] == np.sqrt(p.energy)  # bit for bit, as before
        q = partial.pairs[(a, b)]
        assert partial.distances[i, j] == pytest.approx(np.sqrt(q.energy * POINTS / 12), rel=1e-15)
        assert partial.energies[i, j] == q.energy
    assert bijective.sync.translations is None and partial.sync.translations is not None


def test_exports_carry_the_translations(study):
    root, truth, runs = study
    out = runs[OVERLAP]
    result = read_results(out)
    doc = read_transforms_json(out / "transforms.json")
    assert "translation" in doc["convention"]
    for sid in result.specimens:
        entry = doc["specimens"][sid]
        assert np.array_equal(entry["translation"], result.sync.translation(sid))
        # partial studies keep the specimens' sizes
        assert entry["scale"] == 1.0
        assert np.array_equal(entry["matrix"][:3, :3], entry["rotation"])
        # transforms.json maps the mesh file's own points into the common frame, as in a 2D study
        mesh = load_mesh(root / "in" / f"{sid}.ply")
        common = np.c_[mesh.vertices, np.ones(len(mesh.vertices))] @ entry["matrix"].T
        by_parts = (mesh.vertices - entry["centroid"]) @ entry["rotation"].T / entry["scale"] + entry["translation"]
        assert np.allclose(common[:, :3], by_parts, atol=1e-12)
        rounding = map_rounding_bound(mesh.vertices, entry["centroid"], entry["translation"], entry["scale"])
        assert np.max(np.abs(common[:, :3] - result.common_frame(sid, mesh.vertices))) <= rounding
        aligned = load_mesh(out / "aligned" / f"{sid}.ply")
        assert np.allclose(aligned.vertices, common[:, :3] * entry["scale"], atol=1e-12)
    # landmarks: the common frame includes the translation, the original frame gives back the input points
    ids, common = read_landmarks_csv(out / "landmarks.csv")
    for k, sid in enumerate(ids):
        present = ~result.filled_landmarks[sid]  # the missing ones are NA
        assert np.isnan(common[k][~present]).all()
        assert np.allclose(common[k][present], result.landmarks[sid][present] * result.scales[sid])
    original = landmark_coordinates(result, "original")
    for sid in ids:
        mesh = load_mesh(root / "in" / f"{sid}.ply")
        distance = np.min(np.linalg.norm(original[sid][:, None] - mesh.vertices[None], axis=2), axis=1)
        assert distance.max() < 1e-12
    # next to the reference in the tree, every template point both kept is one landmark on both, matched or
    # (beyond the 12 matches) completed along the pair's motion; only the rest can land elsewhere
    reference = result.sync.reference
    neighbours = [b if a == reference else a for a, b in result.mst_edges if reference in (a, b)]
    assert neighbours
    for sid in neighbours:
        same = np.linalg.norm(result.landmarks[sid] - result.landmarks[reference], axis=1) < 1e-9
        assert int(same.sum()) == len(set(truth[sid][1]) & set(truth[reference][1]))


def test_bijective_run_writes_no_translations(study):
    _, _, runs = study
    doc = json.loads((runs[1.0] / "transforms.json").read_text())
    assert all("translation" not in e and "matrix" not in e for e in doc["specimens"].values())
    assert "translation" not in doc["convention"]


def test_store_records_the_overlap_and_refuses_another(study, tmp_path):
    root, _, runs = study
    with ResultsStore(store_path(runs[OVERLAP]), read_only=True) as store:
        assert store.parameters()["overlap"] == OVERLAP
    with pytest.raises(StoredResultsMismatch) as caught:
        align_collection(root / "in", runs[OVERLAP], points=POINTS, sampling="vertices", overlap=0.7, workers=1,
                         quiet=True)
    assert caught.value.parameter == "overlap"
    result = CliRunner().invoke(cli, ["align", str(root / "in"), "--out", str(runs[1.0]), "-k", str(POINTS),
                                      "--sampling", "vertices", "--overlap", "0.7", "--no-report", "-q"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    message = result.output.strip()
    assert len(message.splitlines()) == 1 and "--overlap 1.0, not --overlap 0.7" in message


def test_older_store_is_migrated_to_a_full_overlap(study, tmp_path):
    _, _, runs = study
    copy = tmp_path / "results.sqlite"
    with sqlite3.connect(store_path(runs[1.0])) as source, sqlite3.connect(copy) as target:
        source.backup(target)
    db = sqlite3.connect(copy)
    parameters = json.loads(db.execute("SELECT value FROM meta WHERE key = 'parameters'").fetchone()[0])
    del parameters["overlap"]
    db.execute("UPDATE meta SET value = ? WHERE key = 'parameters'", (json.dumps(parameters),))
    db.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
    db.commit()
    db.close()
    with ResultsStore(copy, read_only=True) as store:  # read as it is
        assert store.schema_version == 3 and store.parameters()["overlap"] == 1.0
    with ResultsStore(copy) as store:  # migrated when opened for writing
        assert store.schema_version == SCHEMA_VERSION == 5
    db = sqlite3.connect(copy)
    stored = json.loads(db.execute("SELECT value FROM meta WHERE key = 'parameters'").fetchone()[0])
    db.close()
    # (and every version 3 and 4 study searched its correspondences)
    assert stored["overlap"] == 1.0 and stored["correspondence"] == "search"


def test_collection_refuses_what_a_partial_run_cannot_do(tmp_path):
    for kwargs, parameter in (({"overlap": 0.0}, "overlap"), ({"overlap": 0.5, "method": "local"}, "method"),
                              ({"overlap": 0.5, "bound": "paper"}, "bound"),
                              ({"overlap": 0.5, "landmarks": 400}, "landmarks")):
        with pytest.raises(ParameterError) as caught:
            align_collection(tmp_path, tmp_path / "out", **kwargs)
        assert caught.value.parameter == parameter


def test_plane_study_refuses_partial_matching(tmp_path):
    from plane_fixtures import plane_collection, write_plane_study

    folder = write_plane_study(tmp_path / "plane", plane_collection(3, 12))
    for kwargs, parameter in (({"overlap": 0.5}, "overlap"), ({"method": "rpm-htb"}, "method")):
        with pytest.raises(ParameterError, match="3-D") as caught:
            align_collection(folder, tmp_path / "out", points=12, quiet=True, workers=1, **kwargs)
        assert caught.value.parameter == parameter


# -- the command line and the report ------------------------------------------------------------------------


def test_pair_command_with_overlap(tmp_path):
    template = _template()
    _, scene = _damaged(template, np.random.default_rng(5))
    write_ply(tmp_path / "a.ply", template, FACES)
    write_ply(tmp_path / "b.ply", scene, FACES)
    result = CliRunner().invoke(cli, ["pair", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "-k", str(POINTS),
                                      "--sampling", "vertices", "--overlap", "0.8", "--json", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output
    assert "matched     16 of 20 points (overlap 0.8)" in result.output
    document = json.loads((tmp_path / "r.json").read_text())
    assert document["matches"] == 16 and len(document["translation"]) == 3
    assert document["certified"] and document["energy"] < 1e-20
    bad = CliRunner().invoke(cli, ["pair", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "-k", str(POINTS),
                                   "--sampling", "vertices", "--overlap", "0.8", "--method", "local"])
    assert bad.exit_code == 2 and "--method: 'local'" in bad.output and "Traceback" not in bad.output


def test_report_shows_the_unmatched_points_only_below_full_overlap(study):
    from morphoalign.report.build import FIGURES, report_data

    _, _, runs = study
    result = CliRunner().invoke(cli, ["report", str(runs[OVERLAP]), "--dpi", "40", "--size", "4x3"])
    assert result.exit_code == 0, result.output
    data = report_data(read_results(runs[OVERLAP]), runs[OVERLAP])
    name = f"unmatched_{data.pair.a}_{data.pair.b}.png"
    assert (runs[OVERLAP] / "report" / name).is_file()
    assert name in (runs[OVERLAP] / "report" / "index.html").read_text()
    spec = next(s for s in FIGURES if s.name == "unmatched")
    assert not spec.applies(report_data(read_results(runs[1.0]), runs[1.0]))


def test_pair_overlap_keeps_the_sizes_of_a_damaged_copy(tmp_path):
    # Debris changes a copy's centroid size (here by far): scaled to unit centroid size the part the two
    # share would no longer fit rigidly. Kept at their sizes, the shared part fits exactly.
    from morphoalign.synthetic.damage import damaged_copy

    template = _template()
    pair = damaged_copy(template, np.random.default_rng(2), removed=REMOVED)
    sizes = [np.linalg.norm(x - x.mean(0)) for x in (template, pair.scene)]
    assert abs(sizes[1] / sizes[0] - 1.0) > 0.1
    for name, points in (("a.csv", template), ("b.csv", pair.scene)):
        (tmp_path / name).write_text("x,y,z\n" + "\n".join(",".join(f"{v:.17g}" for v in p) for p in points) + "\n")
    out = tmp_path / "pair.json"
    result = CliRunner().invoke(cli, ["pair", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--points",
                                      str(POINTS), "--overlap", str(1.0 - REMOVED), "--json", str(out)])
    assert result.exit_code == 0, result.output
    document = json.loads(out.read_text())
    assert document["certified"] and document["matches"] == pair.inliers
    assert document["energy"] < 1e-12 * sizes[0] ** 2
    rotation = np.array(document["alignment"]["rotation"])
    np.testing.assert_allclose(rotation, pair.rotation, atol=1e-6)
    # the documented map: b - centroid_b = R (a - centroid_a) + translation, in the files' units
    moved = (template - document["centroid_a"]) @ rotation.T + document["translation"] + document["centroid_b"]
    kept = pair.correspondence >= 0
    np.testing.assert_allclose(moved[kept], pair.scene[pair.correspondence[kept]], atol=1e-9)


def test_filled_in_landmarks_are_flagged(study):
    from morphoalign.collection.export import OUTPUT_FILES

    _, _, runs = study
    name = OUTPUT_FILES["landmarks"][-1]
    assert not (runs[1.0] / name).exists()
    result = read_results(runs[OVERLAP])
    rows = (runs[OVERLAP] / name).read_text().splitlines()
    assert rows[0] == "id," + ",".join(f"l{n}" for n in range(1, POINTS + 1))
    table = {r.split(",")[0]: np.array([v == "TRUE" for v in r.split(",")[1:]]) for r in rows[1:]}
    assert sorted(table) == result.specimens
    reference = result.sync.reference
    assert not table[reference].any() and any(t.any() for t in table.values())
    for sid, filled in table.items():
        np.testing.assert_array_equal(filled, result.filled_landmarks[sid])
        # a landmark matched all along the tree is a true correspondence: it sits on the reference's landmark
        kept = ~filled
        assert np.allclose(result.landmarks[sid][kept], result.landmarks[reference][kept], atol=1e-9)
    # landmarks.csv writes the missing ones as NA, every coordinate of them
    from morphoalign.collection.export import read_landmarks_csv

    ids, values = read_landmarks_csv(runs[OVERLAP] / "landmarks.csv")
    for sid, coordinates in zip(ids, values):
        np.testing.assert_array_equal(np.isnan(coordinates).all(axis=1), table[sid])
        np.testing.assert_array_equal(np.isnan(coordinates).any(axis=1), table[sid])
