"""The study request (collection/request.py), aligning two files through the library (collection/filepair.py),
and the library speaking of parameters, never of flags or commands."""

import ast
import json
import re
from pathlib import Path

import numpy as np
import pytest
from collection_fixtures import write_family
from plane_fixtures import plane_collection

from morphoalign.collection.execution import PairOptions
from morphoalign.collection.filepair import FilePair, align_files
from morphoalign.collection.inputs import StudyInput, load_study
from morphoalign.collection.request import StudyRequest, is_partial_study
from morphoalign.collection.run import align_collection
from morphoalign.collection.store import RESULT_PARAMETERS, ResultsStore, store_path
from morphoalign.errors import ADVICE, AdvisedError, MorphoalignError, ParameterError
from morphoalign.io.pointfiles import load_point_specimens, write_tps
from morphoalign.registration.pair import align_pair
from morphoalign.sampling import sample_specimens

PACKAGE = Path(__file__).resolve().parent.parent / "morphoalign"


# -- the request --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, parameter", [
    (dict(sampling="dense"), "sampling"),
    (dict(method="global"), "method"),
    (dict(bound="loose"), "bound"),
    (dict(sync="median"), "sync"),
    (dict(landmark_frame="mesh"), "landmark_frame"),
    (dict(points=3), "points"),
    (dict(rtol=-1.0), "rtol"),
    (dict(rtol=float("nan")), "rtol"),
    (dict(atol=-1e-9), "atol"),
    (dict(time_limit=0.0), "time_limit"),
    (dict(overlap=0.0), "overlap"),
    (dict(overlap=1.5), "overlap"),
    (dict(overlap=True), "overlap"),
    (dict(overlap="0.5"), "overlap"),
    (dict(overlap=0.5, method="local"), "method"),
    (dict(overlap=0.5, bound="paper"), "bound"),
    (dict(method="rpm-htb", bound="lipschitz"), "bound"),
    (dict(overlap=0.5, points=50, landmarks=60), "landmarks"),
])
def test_validation_names_the_parameter(kwargs, parameter):
    with pytest.raises(ParameterError) as caught:
        StudyRequest(**kwargs).validate()
    assert caught.value.parameter == parameter
    assert str(caught.value).startswith(f"{parameter}: ")


def test_a_good_request_validates_to_itself():
    request = StudyRequest(points=50, overlap=0.8, method="rpm-htb", landmarks=50)
    assert request.validate() is request
    assert StudyRequest().validate() == StudyRequest()


def test_the_request_is_frozen():
    with pytest.raises(AttributeError):
        StudyRequest().overlap = 0.5  # type: ignore[misc]


@pytest.mark.parametrize("overlap, partial", [(1.0, False), (1, False), (0.999, True), (0.5, True)])
def test_is_partial(overlap, partial):
    assert StudyRequest(overlap=overlap).is_partial is partial
    assert is_partial_study({"overlap": overlap}) is partial
    assert StudyRequest.from_parameters({"overlap": overlap}).is_partial is partial


def test_a_store_older_than_overlap_is_not_partial():
    assert is_partial_study({"points": 50, "method": "qbnb"}) is False


MESH_PARAMETERS = {"correspondence": "search", "overlap": 1.0, "points": 50, "method": "qbnb", "bound": "tight",
                   "rtol": 0.0001, "atol": None, "reflection": True, "seed": 0, "sampling": "surface",
                   "time_limit": None}
POINT_PARAMETERS = {**MESH_PARAMETERS, "correspondence": "given", "points": 12, "method": "local", "rtol": 0.001,
                    "atol": 1e-06, "reflection": False, "seed": 3, "sampling": "vertices", "time_limit": 2.5}
PARTIAL_PARAMETERS = {**MESH_PARAMETERS, "overlap": 0.8, "points": 20, "method": "rpm-htb", "time_limit": 10.0}


def _mesh_study(points: int) -> StudyInput:
    return StudyInput([], points=points)


def _point_study(tmp_path: Path, points: int, count: int = 3) -> StudyInput:
    specimens = plane_collection(count, points, seed=2)
    write_tps(tmp_path / "set.tps", [s.id for s in specimens], [s.points for s in specimens])
    return load_study(tmp_path / "set.tps", points=None, sampling="surface")


@pytest.mark.parametrize("kind", ["meshes", "points", "partial"])
def test_result_parameters_are_todays_dict_and_read_back(tmp_path, kind):
    if kind == "meshes":
        request, study, expected = StudyRequest(points=50), _mesh_study(50), MESH_PARAMETERS
    elif kind == "points":
        request = StudyRequest(method="local", rtol=1e-3, atol=1e-6, reflection=False, seed=3, sampling="vertices",
                               time_limit=2.5)
        study, expected = _point_study(tmp_path, 12), POINT_PARAMETERS
    else:
        request = StudyRequest(points=20, overlap=0.8, method="rpm-htb", time_limit=10)
        study, expected = _mesh_study(20), PARTIAL_PARAMETERS
    resolved = request.validate().for_study(study)
    parameters = resolved.result_parameters()
    # the same keys, values and order as the stores hold them
    assert list(parameters.items()) == list(expected.items())
    assert [type(v) for v in parameters.values()] == [type(v) for v in expected.values()]
    assert tuple(sorted(parameters)) == tuple(sorted(RESULT_PARAMETERS))
    again = StudyRequest.from_parameters(json.loads(json.dumps({**parameters, **resolved.choice_parameters()})))
    assert again == resolved
    assert list(again.result_parameters().items()) == list(parameters.items())


def test_for_study_gives_the_inputs_defaults(tmp_path):
    study = _point_study(tmp_path, 12)
    resolved = StudyRequest().for_study(study)
    assert (resolved.points, resolved.correspondence, resolved.landmarks) == (12, "given", 12)
    # a continued study keeps its stored correspondence; the request's own wins over it
    assert StudyRequest().for_study(study, "search").correspondence == "search"
    assert StudyRequest(correspondence="given").for_study(study, "search").correspondence == "given"
    # a partial request searches the correspondence
    assert StudyRequest(points=20, overlap=0.8).for_study(_mesh_study(20)).correspondence == "search"
    assert StudyRequest(points=20, landmarks=40).for_study(_mesh_study(20)).landmarks == 40


@pytest.mark.parametrize("kwargs, parameter", [
    (dict(correspondence="given", overlap=0.8), "correspondence"),  # meshes have no given order
    (dict(landmarks=10), "landmarks"),  # fewer than points
])
def test_for_study_refuses_what_needs_the_inputs(kwargs, parameter):
    with pytest.raises(ParameterError) as caught:
        StudyRequest(points=20, **kwargs).validate().for_study(_mesh_study(20))
    assert caught.value.parameter == parameter


def test_for_study_refuses_a_partial_plane_study_and_given_with_overlap(tmp_path):
    study = _point_study(tmp_path, 12)
    with pytest.raises(ParameterError) as caught:
        StudyRequest(overlap=0.5).for_study(study)
    assert caught.value.parameter == "overlap" and "3-D" in caught.value.problem
    with pytest.raises(ParameterError) as caught:
        StudyRequest(method="rpm-htb").for_study(study)
    assert caught.value.parameter == "method"
    with pytest.raises(ParameterError) as caught:
        StudyRequest(overlap=0.5, correspondence="given").for_study(study)
    assert caught.value.parameter == "overlap" and "given" in caught.value.problem


def test_pair_options_carry_the_request():
    request = StudyRequest(points=20, method="rpm-htb", rtol=1e-3, atol=1e-7, reflection=False, time_limit=5.0,
                           overlap=0.75).for_study(_mesh_study(20))
    assert request.pair_options() == PairOptions(method="rpm-htb", bound="tight", rtol=1e-3, atol=1e-7,
                                                 reflection=False, time_limit=5.0, overlap=0.75,
                                                 correspondence="search")


def test_result_parameters_need_a_resolved_request():
    with pytest.raises(ValueError, match="for_study"):
        StudyRequest().result_parameters()


def test_align_collection_takes_a_request_or_its_keywords(tmp_path):
    specimens = plane_collection(3, 10, seed=4)
    write_tps(tmp_path / "set.tps", [s.id for s in specimens], [s.points for s in specimens])
    request = StudyRequest(reflection=False, sync="mst")
    by_request = align_collection(tmp_path / "set.tps", tmp_path / "a", request, workers=1, quiet=True)
    by_keywords = align_collection(tmp_path / "set.tps", tmp_path / "b", reflection=False, sync="mst", workers=1,
                                   quiet=True)
    assert (by_request.points, by_request.correspondence) == (by_keywords.points, by_keywords.correspondence)
    stores = []
    for out in ("a", "b"):
        with ResultsStore(store_path(tmp_path / out), read_only=True) as store:
            stores.append(store.parameters())
    expected = request.for_study(load_study(tmp_path / "set.tps", points=None, sampling="surface"))
    for parameters in stores:
        assert {k: parameters[k] for k in RESULT_PARAMETERS} == expected.result_parameters()
        assert StudyRequest.from_parameters(parameters) == expected
    assert [k for k in stores[0] if k not in ("input", "input_from_out")] == \
        [k for k in stores[1] if k not in ("input", "input_from_out")]
    with pytest.raises(ParameterError) as caught:
        align_collection(tmp_path / "set.tps", tmp_path / "c", request, points=10)
    assert caught.value.parameter == "request"


# -- two files ----------------------------------------------------------------------------------------------


def test_align_files_is_align_pair_on_the_sampled_files(tmp_path):
    write_family(tmp_path, 2, seed=5)
    a, b = tmp_path / "s00.ply", tmp_path / "s01.ply"
    pair = align_files(a, b, points=24, seed=1)
    assert isinstance(pair, FilePair)
    assert (pair.a, pair.b, pair.points, pair.correspondence, pair.kind) == (str(a), str(b), 24, "search", "meshes")
    assert not pair.partial
    from morphoalign.io.meshes import load_mesh

    clouds = sample_specimens([load_mesh(a), load_mesh(b)], 24, seed=1)
    for got, want in zip(pair.clouds, clouds):
        np.testing.assert_array_equal(got.points, want.points)
    np.testing.assert_array_equal(pair.centroids[0], clouds[0].centroid)
    direct = align_pair(clouds[0].points, clouds[1].points, overlap=1.0)
    assert pair.alignment.energy == direct.energy and pair.alignment.certified
    np.testing.assert_array_equal(pair.alignment.permutation, direct.permutation)
    summary = pair.summary()
    assert summary["points"] == 24 and summary["energy"] == pair.alignment.energy and "matches" not in summary
    document = pair.document()
    assert document["alignment"] == pair.alignment.to_dict() and document["reflection_allowed"] is True
    pair.write_document(tmp_path / "pair.json")
    assert json.loads((tmp_path / "pair.json").read_text())["energy"] == pair.alignment.energy


def test_align_files_partial_keeps_the_specimens_sizes(tmp_path):
    write_family(tmp_path, 2, seed=6)
    pair = align_files(tmp_path / "s00.ply", tmp_path / "s01.ply", points=12, overlap=0.75, rtol=1e-2)
    assert pair.partial and pair.alignment.matches == 9
    assert all(c.scale == 1.0 for c in pair.clouds)
    summary = pair.summary()
    assert summary["matches"] == 9 and summary["overlap"] == 0.75
    assert summary["centroid_a"] == pair.clouds[0].centroid.tolist()


def test_align_files_gives_point_files_their_own_points_and_order(tmp_path):
    a, b = plane_collection(2, 14, seed=8, shift=False)
    write_tps(tmp_path / "a.tps", ["a"], [a.points])
    write_tps(tmp_path / "b.tps", ["b"], [b.points])
    pair = align_files(tmp_path / "a.tps", tmp_path / "b.tps")
    assert (pair.points, pair.correspondence, pair.kind) == (14, "given", "points")
    assert pair.alignment.method == "procrustes"
    assert align_files(tmp_path / "a.tps", tmp_path / "b.tps", points=8).correspondence == "search"


def test_align_files_errors_name_parameters(tmp_path):
    write_family(tmp_path, 2, seed=5)
    with pytest.raises(ParameterError) as caught:
        align_files(tmp_path / "s00.ply", tmp_path / "s01.ply", points=3)
    assert caught.value.parameter == "points"
    with pytest.raises(ParameterError) as caught:
        align_files(tmp_path / "s00.ply", tmp_path / "s01.ply", points=12, correspondence="given")
    assert caught.value.parameter == "correspondence"
    with pytest.raises(MorphoalignError, match="no such file"):
        align_files(tmp_path / "s00.ply", tmp_path / "none.ply", points=12)


# -- the library speaks of parameters ----------------------------------------------------------------------

#: Strings outside cli.py that may name a flag, and why.
FLAG_EXCEPTIONS = {
    # The report page tells its reader how to run a study the other way: it is the report's own text, kept as
    # the report has always written it.
    ("report/build.py", "--correspondence"),
}

FLAG = re.compile(r"--[A-Za-z][A-Za-z-]*")
COMMAND = re.compile(r"'morphoalign [a-z-]+'")


def _strings(path: Path):
    """The string literals of a module (f-string parts included), docstrings left out."""
    tree = ast.parse(path.read_text())
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            yield node.lineno, node.value


def test_no_library_string_names_a_flag_or_a_command():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = path.relative_to(PACKAGE).as_posix()
        if module == "cli.py":
            continue
        for line, text in _strings(path):
            for match in FLAG.findall(text) + COMMAND.findall(text):
                if (module, match) not in FLAG_EXCEPTIONS:
                    found.append(f"{module}:{line}: {match}")
    assert found == []


def test_advised_errors_speak_of_parameters_and_the_cli_of_commands(tmp_path):
    from morphoalign.cli import ADVICE as CLI_ADVICE
    from morphoalign.cli import cli_message

    assert set(CLI_ADVICE) == set(ADVICE)
    with pytest.raises(AdvisedError) as caught:
        ResultsStore(store_path(tmp_path))
    assert str(caught.value) == f"{tmp_path}: no results store (results.sqlite); {ADVICE['align first']}"
    assert cli_message(caught.value) == f"{tmp_path}: no results store (results.sqlite); run 'morphoalign align' first"
    (tmp_path / "notes.md").write_text("x")
    with pytest.raises(AdvisedError) as caught:
        load_point_specimens(tmp_path)
    assert str(caught.value).endswith("; recursive=True reads sub-folders)")
    assert cli_message(caught.value).endswith("; use --recursive for sub-folders)")
    with pytest.raises(MorphoalignError) as caught:
        load_point_specimens(tmp_path, recursive=True)
    assert not isinstance(caught.value, AdvisedError) and str(caught.value).endswith(".txt)")
