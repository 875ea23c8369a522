"""Every export is parsed back and compared with the results it was written from."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from collection_fixtures import blob, random_orthogonal, write_family
from scipy.spatial import cKDTree

from morphoalign.collection.export import (
    MARKUPS_SCHEMA,
    PAIR_COLUMNS,
    landmark_coordinates,
    read_landmarks_csv,
    read_markups,
    read_matrix_csv,
    read_morphologika,
    read_pairs_csv,
    read_tps,
    read_transforms_json,
    write_exports,
)
from morphoalign.collection.result import to_common_frame
from morphoalign.collection.run import align_collection, read_results
from morphoalign.errors import ParameterError
from morphoalign.io.meshes import load_mesh, write_ply


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    write_family(root / "in", 5, seed=11)
    align_collection(root / "in", root / "out", points=30, method="local", workers=1, quiet=True)
    return root / "out", read_results(root / "out")


def test_distance_matrices(finished):
    out, result = finished
    with open(out / "distances.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert header[0] == "" and header[1:] == result.specimens
    ids, distances = read_matrix_csv(out / "distances.csv")
    assert ids == result.specimens
    assert np.array_equal(distances, result.distances)  # repr floats read back exactly
    assert np.array_equal(distances, distances.T) and np.all(np.diag(distances) == 0)
    ids, energies = read_matrix_csv(out / "energies.csv")
    assert np.array_equal(energies, result.energies)
    assert np.array_equal(np.sqrt(energies), distances)
    for (a, b), p in result.pairs.items():
        i, j = ids.index(a), ids.index(b)
        assert energies[i, j] == p.energy
    assert np.array_equal(np.load(out / "distances.npy"), distances)
    assert (out / "specimens.txt").read_text().splitlines() == result.specimens


def test_pairs_csv(finished):
    out, result = finished
    rows = read_pairs_csv(out / "pairs.csv")
    lines = (out / "pairs.csv").read_text().splitlines()
    assert lines[0] == ",".join(PAIR_COLUMNS)
    # booleans as R and pandas read logicals
    certified, reflection = PAIR_COLUMNS.index("certified"), PAIR_COLUMNS.index("reflection")
    for line in lines[1:]:
        cells = line.split(",")
        assert cells[certified] in ("TRUE", "FALSE") and cells[reflection] in ("TRUE", "FALSE")
    assert len(rows) == len(result.specimens) * (len(result.specimens) - 1) // 2
    for row in rows:
        p = result.pairs[(row.a, row.b)]
        assert row.a < row.b
        assert (row.energy, row.lower_bound, row.gap, row.seconds) == (p.energy, p.lower_bound, p.gap, p.seconds)
        assert row.distance == p.distance and row.relative_gap == p.relative_gap and row.tolerance == p.tolerance
        assert (row.certified, row.reflection, row.evaluations) == (p.certified, p.is_reflection, p.evaluations)
        assert (row.stop_reason, row.depths, row.method) == (p.stop_reason, len(p.evaluations_per_depth), p.method)


def test_transforms_map_original_coordinates_into_the_common_frame(finished):
    out, result = finished
    doc = read_transforms_json(out / "transforms.json")
    assert doc["reference"] == result.sync.reference and doc["sync"] == "spectral"
    assert "x_common = R @ (x - centroid) / scale" in doc["convention"]
    # bijective pairs list no other poses, so no pair lends the frames another one
    assert doc["other_poses"] == [] and result.sync.other_poses == {}
    assert np.allclose(doc["specimens"][result.sync.reference]["rotation"], np.eye(3))
    for i in result.specimens:
        entry = doc["specimens"][i]
        r = entry["rotation"]
        assert np.array_equal(r, result.sync.transforms[i])
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert entry["determinant"] == pytest.approx(-1.0 if entry["mirrored"] else 1.0)
        assert entry["mirrored"] == result.sync.mirrored[i]
        raw = result.clouds[i] * result.scales[i] + result.centroids[i]  # original coordinates of the sample
        common = to_common_frame(raw, r, entry["centroid"], entry["scale"])
        assert np.allclose(common, result.clouds[i] @ result.sync.transforms[i].T, atol=1e-12)


def test_aligned_meshes(finished):
    out, result = finished
    for i in result.specimens:
        original = load_mesh(result.mesh_paths[i])
        aligned = load_mesh(out / "aligned" / f"{i}.ply")
        expected = (original.vertices - result.centroids[i]) @ result.sync.transforms[i].T
        assert np.allclose(aligned.vertices, expected, atol=1e-12)
        assert np.array_equal(aligned.faces, result.common_frame_faces(i, original.faces))


def _normals(vertices, faces):
    """Unit face normals from the winding: (v1 - v0) x (v2 - v0)."""
    v = np.asarray(vertices)[np.asarray(faces)]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_mirrored_aligned_meshes_are_not_inside_out(tmp_path):
    """After a reflection the winding is reversed: every face normal is the moved outward normal R n."""
    vertices, faces = blob(np.random.default_rng(3), wobble=0.1)
    rng = np.random.default_rng(4)
    for k, mirrored in enumerate((False, True, False)):
        pose = np.eye(3) if k == 0 else random_orthogonal(rng, mirrored=mirrored)
        # an input mesh is a real surface: its triangles wound outwards, also for a mirror image
        write_ply(tmp_path / "in" / f"c{k:02d}.ply", vertices @ pose.T + k, faces[:, ::-1] if mirrored else faces)
    align_collection(tmp_path / "in", tmp_path / "out", points=30, method="local", workers=1, quiet=True,
                     reference="c00")
    result = read_results(tmp_path / "out")
    assert result.sync.mirrored == {"c00": False, "c01": True, "c02": False}
    for i in result.specimens:
        original = load_mesh(result.mesh_paths[i])
        aligned = load_mesh(tmp_path / "out" / "aligned" / f"{i}.ply")
        outward = _normals(original.vertices, original.faces)  # the blob's faces are wound outwards
        centres = original.vertices[original.faces].mean(axis=1) - original.vertices.mean(axis=0)
        assert np.einsum("ij,ij->i", outward, centres).mean() > 0
        moved = outward @ result.sync.transforms[i].T
        assert np.einsum("ij,ij->i", _normals(aligned.vertices, aligned.faces), moved).min() > 1 - 1e-9, i


def test_landmark_files_agree(finished):
    out, result = finished
    coords = landmark_coordinates(result)
    stacked = np.stack([coords[i] for i in result.specimens])
    k = len(result.clouds[result.specimens[0]])
    assert stacked.shape == (5, k, 3)
    names, morpho = read_morphologika(out / "landmarks.morphologika.txt")
    assert names == result.specimens and np.array_equal(morpho, stacked)
    ids, tps = read_tps(out / "landmarks.tps")
    assert ids == result.specimens and np.array_equal(tps, stacked)
    ids, wide = read_landmarks_csv(out / "landmarks.csv")
    assert ids == result.specimens and np.array_equal(wide, stacked)
    header = (out / "landmarks.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["id", "x1", "y1", "z1"] and header[-1] == f"z{k}"
    for i in result.specimens:
        doc = json.loads((out / "landmarks" / f"{i}.mrk.json").read_text())
        assert doc["@schema"] == MARKUPS_SCHEMA
        system, labels, positions = read_markups(out / "landmarks" / f"{i}.mrk.json")
        assert system == "LPS" and labels[0] == f"{i}-1" and len(labels) == k
        assert np.array_equal(positions, coords[i])
        markup = doc["markups"][0]
        assert markup["coordinateUnits"] == "mm" and "common frame" in markup["description"]
        assert not markup["locked"] and not any(cp["locked"] for cp in markup["controlPoints"])
    text = (out / "landmarks.tps").read_text()
    assert text.count("SCALE=1\n") == len(result.specimens)
    comments = [ln for ln in text.splitlines() if ln.startswith("COMMENT=")]
    assert len(comments) == len(result.specimens) and "common frame" in comments[0]
    # geomorph's readers take any TPS line holding these words for a field, and any '=' for a command
    for word in ("LM", "SCALE", "ID", "IMAGE", "CURVES", "POINTS", "scale", "="):
        assert word not in comments[0].partition("=")[2], word


def test_landmarks_in_the_original_frame_lie_on_the_input_meshes(finished, tmp_path):
    out, result = finished
    written = write_exports(tmp_path, result, ["landmarks", "transforms"], landmark_frame="original")
    assert tmp_path / "landmarks.tps" in written
    ids, tps = read_tps(tmp_path / "landmarks.tps")
    common = landmark_coordinates(result, "common")
    for n, i in enumerate(ids):
        # the original coordinates are the sampled points themselves ...
        raw = result.clouds[i] * result.scales[i] + result.centroids[i]
        order = result.correspondences[i]
        assert np.allclose(tps[n], raw[order], atol=1e-9)
        # ... the common frame's landmarks moved back by the specimen's transform
        assert np.allclose(tps[n], common[i] @ result.sync.transforms[i] + result.centroids[i], atol=1e-9)
        # and they sit on the input mesh (the samples are on its triangles), not near the origin
        mesh = load_mesh(result.mesh_paths[i])
        edges = np.linalg.norm(mesh.vertices[mesh.faces] - mesh.vertices[np.roll(mesh.faces, 1, axis=1)], axis=2)
        distance, _ = cKDTree(mesh.vertices).query(tps[n])
        assert distance.max() <= edges.max()
    doc = json.loads((tmp_path / "landmarks" / f"{ids[0]}.mrk.json").read_text())
    assert "original coordinates" in doc["markups"][0]["description"]
    assert "original coordinates" in read_transforms_json(tmp_path / "transforms.json")["landmark_frame"]
    assert "original coordinates" in (tmp_path / "landmarks.tps").read_text()
    with pytest.raises(ValueError, match="landmark_frame") as raised:
        write_exports(tmp_path, result, ["landmarks"], landmark_frame="mesh")
    # a ValueError for library callers, and a one-line ParameterError for the command line
    assert isinstance(raised.value, ParameterError) and raised.value.parameter == "landmark_frame"


def test_landmarks_lie_on_the_aligned_samples_in_one_order(finished):
    out, result = finished
    reference = result.sync.reference
    assert np.array_equal(result.correspondences[reference], np.arange(len(result.clouds[reference])))
    for i in result.specimens:
        order = result.correspondences[i]
        assert sorted(order.tolist()) == list(range(len(order)))  # a bijection onto the cloud
        raw = result.clouds[i][order] * result.scales[i]
        assert np.allclose(landmark_coordinates(result)[i], raw @ result.sync.transforms[i].T, atol=1e-12)


def test_exports_are_deterministic(finished, tmp_path):
    out, result = finished
    write_exports(tmp_path, read_results(out))
    for name in ("distances.csv", "energies.csv", "distances.npy", "pairs.csv", "transforms.json",
                 "landmarks.morphologika.txt", "landmarks.tps", "landmarks.csv"):
        assert (tmp_path / name).read_bytes() == (out / name).read_bytes(), name
    for i in result.specimens:
        assert (tmp_path / "aligned" / f"{i}.ply").read_bytes() == (out / "aligned" / f"{i}.ply").read_bytes()


def test_morphologika_reader_reads_auto3dgm_output(shared_data):
    names, points = read_morphologika(shared_data / "teeth15" / "reference_auto3dgm_R_output" / "morphologika_2.txt")
    assert names == ["a01", "a02", "a03", "a04", "a05"]
    assert points.shape == (5, 128, 3)
    assert points[0, 0, 0] == pytest.approx(-5.7106990e-02)


def test_pairs_csv_states_the_best_other_pose_and_reads_back(tmp_path):
    from morphoalign.collection.export import PairRecord, read_records_csv, write_records_csv
    from morphoalign.registration.partial.search import align_partial
    from morphoalign.registration.result import PairAlignment

    # two-fold symmetric about z: the half-turned pose fits about as well, and the row says so
    rng = np.random.default_rng(8)
    half = rng.normal(size=(7, 3)) * [1.5, 1.0, 0.5]
    X = np.r_[half, half * [-1.0, -1.0, 1.0]]
    Y = (X @ random_orthogonal(rng).T + 0.01 * rng.normal(size=X.shape))[:12]
    listed = align_partial(X, Y, matches=11, reflection=False, time_limit=60)
    plain = PairAlignment.from_dict({**listed.to_dict(), "alternatives": []})
    rows = [PairRecord.of("a", "b", listed), PairRecord.of("a", "c", plain)]
    assert rows[0].other_pose_ratio == listed.alternatives[0].energy / listed.energy >= 1 - 1e-4
    assert rows[0].other_pose_degrees == listed.alternatives[0].angle > 15.0
    assert rows[1].other_pose_ratio is None and rows[1].other_pose_degrees is None
    write_records_csv(tmp_path / "pairs.csv", rows)
    text = (tmp_path / "pairs.csv").read_text().splitlines()
    assert text[2].endswith(",,")  # NA for R, NaN for pandas
    assert read_records_csv(tmp_path / "pairs.csv", PairRecord) == rows
