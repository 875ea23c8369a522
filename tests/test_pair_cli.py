"""align_pair end to end (validation, real teeth) and the `morphoalign pair` command."""

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from registration_oracles import brute_force_minimum, normalised, random_rotation

import morphoalign
from morphoalign.cli import cli
from morphoalign.io.meshes import load_mesh
from morphoalign.registration.pair import align_pair, invariant_lower_bound
from morphoalign.registration.result import PairAlignment
from morphoalign.sampling import sample_specimen


def _tooth(shared_data, name, n):
    return sample_specimen(load_mesh(shared_data / "teeth15" / "meshes" / f"{name}.off"), n).points


def test_non_centred_input_is_centred_and_translation_reported():
    rng = np.random.default_rng(0)
    P = normalised(rng.normal(size=(25, 3)) * [3, 2, 1])
    R = random_rotation(rng)
    t = np.array([5.0, -2.0, 1.0])
    perm = rng.permutation(25)
    Q = np.empty_like(P)
    Q[perm] = P @ R.T
    shift = np.array([0.3, 0.2, -0.1])
    result = morphoalign.align_pair(P + shift, Q + t)
    assert result.certified and result.energy < 1e-12
    np.testing.assert_allclose(result.rotation, R, atol=1e-8)
    np.testing.assert_allclose(result.rotation @ (P + shift).T + result.translation[:, None], (Q + t)[perm].T,
                               atol=1e-8)


@pytest.mark.parametrize("kwargs, message", [
    (dict(method="global"), "unknown method"),
    (dict(bound="loose"), "unknown bound"),
    (dict(rtol=-1.0), "non-negative"),
    (dict(max_evaluations=0), "max_evaluations"),
    (dict(time_limit=0.0), "time_limit"),
    (dict(workers=0), "workers"),
])
def test_bad_options(kwargs, message):
    P = normalised(np.random.default_rng(1).normal(size=(6, 3)))
    with pytest.raises(ValueError, match=message):
        align_pair(P, P, **kwargs)


def test_bad_shapes():
    P = np.zeros((6, 3))
    with pytest.raises(ValueError, match="same number of points"):
        align_pair(P, np.zeros((7, 3)))
    with pytest.raises(ValueError, match=r"shape \(n, 2\) or \(n, 3\)"):
        align_pair(np.zeros((6, 4)), np.zeros((6, 4)))
    with pytest.raises(ValueError, match="same dimension"):
        align_pair(np.zeros((6, 2)), P)
    with pytest.raises(ValueError, match="NaN"):
        align_pair(np.full((6, 3), np.nan), P)


def test_local_method_fills_fields_and_bound_is_valid():
    rng = np.random.default_rng(2)
    for _ in range(5):
        P, Q = normalised(rng.normal(size=(6, 3))), normalised(rng.normal(size=(6, 3)))
        exact = brute_force_minimum(P, Q)
        result = align_pair(P, Q, method="local")
        assert result.method == "local" and result.bound == "none"
        assert result.lower_bound <= exact + 1e-12 <= result.energy + 2e-12
        assert result.evaluations == result.evaluations_per_depth[0] > 0
        assert invariant_lower_bound(P, Q) <= exact + 1e-12
        back = PairAlignment.from_json(result.to_json())
        assert back.energy == result.energy and back.history == result.history


@pytest.mark.parametrize("reflect", [False, True])
def test_known_transform_recovery_on_real_tooth(shared_data, reflect):
    rng = np.random.default_rng(3 + reflect)
    P = _tooth(shared_data, "003", 60)
    R = random_rotation(rng) * (-1.0 if reflect else 1.0)
    perm = rng.permutation(60)
    Q = np.empty_like(P)
    Q[perm] = P @ R.T
    Q = normalised(Q + 0.003 * rng.normal(size=Q.shape))
    result = align_pair(P, Q)
    assert result.certified
    assert result.is_reflection == reflect
    angle = np.arccos(np.clip((np.trace(result.rotation.T @ R) - 1) / 2, -1, 1))
    assert angle < 0.05
    assert np.mean(result.permutation == perm) > 0.9


def test_qbnb_never_above_local_on_real_teeth(shared_data):
    names = ["001", "002", "005", "009"]
    clouds = {k: _tooth(shared_data, k, 40) for k in names}
    for a, b in [("001", "002"), ("002", "005"), ("005", "009"), ("001", "009")]:
        local = align_pair(clouds[a], clouds[b], method="local")
        qbnb = align_pair(clouds[a], clouds[b])
        assert qbnb.certified
        assert qbnb.energy <= local.energy + 1e-12
        assert qbnb.lower_bound <= qbnb.energy


def _write_mesh(path, transform=np.eye(3), seed=0):
    """A chiral blob (no mirror symmetry), lightly noised, moved by ``transform``."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(seed)
    x, y, z = mesh.vertices.T
    vertices = np.c_[2.0 * x + 0.3 * y * z, 1.3 * y + 0.4 * x * x, 0.7 * z + 0.3 * x * y]
    vertices = vertices + 0.01 * rng.normal(size=vertices.shape)
    trimesh.Trimesh(vertices @ transform.T + [1.0, 2.0, 3.0], mesh.faces).export(path)
    return path


def test_cli_pair_summary_and_json(tmp_path):
    R = random_rotation(np.random.default_rng(5))
    a = _write_mesh(tmp_path / "a.ply")
    b = _write_mesh(tmp_path / "b.ply", transform=-R, seed=1)
    out = tmp_path / "pair.json"
    result = CliRunner().invoke(cli, ["pair", str(a), str(b), "--points", "30", "--json", str(out)])
    assert result.exit_code == 0, result.output
    for word in ("energy", "distance", "gap", "certified", "reflection", "evaluations", "seconds"):
        assert word in result.output
    doc = json.loads(out.read_text())
    assert doc["a"] == str(a) and doc["b"] == str(b)
    assert doc["certified"] is True and doc["reflection"] is True
    assert doc["distance"] == pytest.approx(np.sqrt(doc["energy"]))
    assert doc["energy"] < 0.1
    rotation = np.array(doc["alignment"]["rotation"])
    assert np.linalg.det(rotation) < 0


def test_cli_pair_no_reflection_and_local(tmp_path):
    a = _write_mesh(tmp_path / "a.ply")
    b = _write_mesh(tmp_path / "b.ply", transform=-np.eye(3), seed=1)
    out = tmp_path / "p.json"
    result = CliRunner().invoke(cli, ["pair", str(a), str(b), "-k", "20", "--no-reflection",
                                      "--method", "local", "--json", str(out)])
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    assert doc["reflection"] is False and doc["method"] == "local"


def test_cli_pair_missing_file_is_one_line_error(tmp_path):
    a = _write_mesh(tmp_path / "a.ply")
    result = CliRunner().invoke(cli, ["pair", str(a), str(tmp_path / "missing.off")])
    assert result.exit_code == 1
    assert "missing.off" in result.output
    assert "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_cli_pair_too_few_vertices(tmp_path):
    a = _write_mesh(tmp_path / "a.ply")
    result = CliRunner().invoke(cli, ["pair", str(a), str(a), "--points", "100000"])
    assert result.exit_code == 2 and "--points: surface sampling takes at most 20000 points" in result.output
    result = CliRunner().invoke(cli, ["pair", str(a), str(a), "--points", "5000", "--sampling", "vertices"])
    assert result.exit_code == 1 and "fewer than the requested sample size 5000" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_cli_pair_help_reads_like_a_manual():
    result = CliRunner().invoke(cli, ["pair", "--help"])
    assert result.exit_code == 0
    for option in ("--points", "--method", "--bound", "--rtol", "--atol", "--no-reflection", "--json",
                   "--seed", "--time-limit"):
        assert option in result.output


def test_cli_pair_similarity_of_plane_point_sets(tmp_path):
    # B is a rotated, rescaled, shifted and reordered copy of A: after both are centred and scaled to unit
    # size the similarity is the rotation itself, and the fit is exact.
    rng = np.random.default_rng(3)
    a = rng.normal(size=(12, 2))
    angle = 0.9
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    b = (2.5 * a @ rotation.T + [4.0, -1.0])[rng.permutation(12)]
    for name, points in (("a.csv", a), ("b.csv", b)):
        (tmp_path / name).write_text("x,y\n" + "\n".join(f"{x:.17g},{y:.17g}" for x, y in points) + "\n")
    out = tmp_path / "pair.json"
    args = ["pair", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--points", "12", "--method", "rpm-htb",
            "--transform", "similarity", "--json", str(out)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "matrix" in result.output and "certified   yes" in result.output
    document = json.loads(out.read_text())
    matrix = np.array(document["matrix"])
    np.testing.assert_allclose(matrix[:2, :2], rotation, atol=1e-6)
    np.testing.assert_allclose(matrix[:2, 2], 0.0, atol=1e-6)
    refused = CliRunner().invoke(cli, args[:5] + ["--transform", "affine"])
    assert refused.exit_code == 2 and "--transform" in refused.output and "rpm-htb" in refused.output


def test_pair_stopped_early_says_how_much_it_knows(tmp_path):
    for i in range(2):
        mesh = trimesh.creation.icosphere(subdivisions=2)
        mesh.vertices *= [1.0 + 0.3 * i, 1.0, 0.6]
        mesh.export(tmp_path / f"s{i}.ply")
    result = CliRunner().invoke(cli, ["pair", str(tmp_path / "s0.ply"), str(tmp_path / "s1.ply"), "--points", "30",
                                      "--time-limit", "1e-6", "--json", str(tmp_path / "p.json")])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["stop_reason"] == "time limit" and not doc["certified"]
    # the invariant bound still holds: the optimum is bracketed, and the words give the bracket
    assert f"verdict     not proven: the global minimum lies in [{doc['lower_bound']:.6g}, " in result.output
    assert doc["verdict"].endswith("(stopped by the time limit)") and doc["verdict"] in result.output


def _one_line_error(result, code, *fragments):
    assert result.exit_code == code, result.output
    assert isinstance(result.exception, SystemExit)  # Click's exit, not a traceback
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    for fragment in fragments:
        assert fragment in lines[0], result.output


def _point_files(tmp_path, a, b):
    for name, points in (("a.csv", a), ("b.csv", b)):
        (tmp_path / name).write_text("x,y,z\n" + "\n".join(",".join(f"{v:.17g}" for v in p) for p in points) + "\n")
    return str(tmp_path / "a.csv"), str(tmp_path / "b.csv")


def test_cli_pair_refuses_a_specimen_of_coincident_points(tmp_path):
    rng = np.random.default_rng(4)
    a, b = _point_files(tmp_path, np.full((6, 3), 0.25), rng.normal(size=(6, 3)))
    # (the point file is refused on loading, before the library's own refusal of such a cloud)
    result = CliRunner().invoke(cli, ["pair", a, b, "--points", "6", "--overlap", "0.5", "--time-limit", "5"])
    _one_line_error(result, 1, "a.csv", "coincide")


@pytest.mark.parametrize("option", ["--rtol", "--atol", "--time-limit"])
def test_cli_pair_refuses_nan_options(tmp_path, option):
    rng = np.random.default_rng(5)
    a, b = _point_files(tmp_path, rng.normal(size=(6, 3)), rng.normal(size=(6, 3)))
    result = CliRunner().invoke(cli, ["pair", a, b, "--points", "6", option, "nan"])
    _one_line_error(result, 2, f"{option}: must be")
