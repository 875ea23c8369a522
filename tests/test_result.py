"""The pairwise result object: comparison, display, maps, serialisation, reversal; the public API."""

import inspect

import numpy as np
import pytest
from registration_oracles import normalised, random_rotation

import morphoalign
from morphoalign.registration.result import (
    STOP_REASONS,
    PairAlignment,
    homogeneous_matrix,
    inverse_permutation,
    relative_gap,
)


@pytest.fixture(scope="module")
def result():
    rng = np.random.default_rng(90)
    P = normalised(rng.normal(size=(200, 3)) * [3, 2, 1])
    Q = (P @ random_rotation(rng).T + [1.0, 2.0, 3.0])[rng.permutation(200)]
    return P, Q, morphoalign.align_pair(P, Q)


def test_round_trip_compares_equal_and_repr_is_short(result):
    _, _, r = result
    back = PairAlignment.from_json(r.to_json())
    assert back == r and not (back != r)
    changed = PairAlignment.from_json(r.to_json())
    changed.permutation = changed.permutation[::-1].copy()
    assert changed != r
    assert r != "something else"
    text = repr(r)
    assert len(text) < 300 and "n=200" in text and "certified=True" in text


def test_apply_matrix_and_translation(result):
    P, Q, r = result
    moved = r.apply(P)
    np.testing.assert_allclose(moved, Q[r.permutation], atol=1e-9)
    homogeneous = np.column_stack([P, np.ones(len(P))]) @ r.matrix.T
    np.testing.assert_allclose(homogeneous[:, :3], moved, atol=1e-12)
    assert r.matrix.shape == (4, 4) and np.array_equal(r.matrix[3], [0, 0, 0, 1])
    assert r.stop_reason == "certified" and r.stop_reason in STOP_REASONS
    assert r.relative_gap == relative_gap(r.gap, r.energy)
    assert not r.is_reflection and r.reflection_allowed


def test_reversed_inverts_the_map(result):
    P, Q, r = result
    back = r.reversed()
    np.testing.assert_allclose(back.apply(Q), P[back.permutation], atol=1e-9)
    np.testing.assert_array_equal(back.reversed().permutation, r.permutation)


def test_partial_permutations_and_helpers():
    perm = np.array([2, -1, 0])
    inverse = inverse_permutation(perm, 4)
    np.testing.assert_array_equal(inverse, [2, -1, 0, -1])
    np.testing.assert_array_equal(inverse_permutation(inverse, 3), perm)
    assert relative_gap(0.0, 0.0) == 0.0 and relative_gap(1.0, 0.0) == np.inf and relative_gap(1.0, 4.0) == 0.25
    m = homogeneous_matrix(2 * np.eye(2), [1.0, -1.0])
    np.testing.assert_array_equal(m, [[2, 0, 1], [0, 2, -1], [0, 0, 1]])


def test_reads_the_first_store_format(result):
    _, _, r = result
    old = r.to_dict()
    for key in ("is_reflection", "reflection_allowed", "stop_reason", "tolerance", "target_size", "linear",
                "transform"):
        old.pop(key)
    old["reflection"] = False
    back = PairAlignment.from_dict(old)
    assert back.is_reflection is False and back.stop_reason == "certified"
    np.testing.assert_array_equal(back.rotation, r.rotation)


def test_public_api_shows_real_signatures():
    assert set(morphoalign.__all__) >= {"align_pair", "PairAlignment", "load_mesh", "sample_specimen",
                                       "align_collection", "read_results"}
    from morphoalign import _EXPORTS

    assert set(morphoalign.__all__) == set(_EXPORTS) | {"__version__"}
    for name in morphoalign.__all__:
        assert getattr(morphoalign, name) is not None
    parameters = inspect.signature(morphoalign.align_pair).parameters
    assert {"method", "rtol", "atol", "reflection", "time_limit"} <= set(parameters)
    assert inspect.signature(morphoalign.align_pair).return_annotation in ("PairAlignment", PairAlignment)


def test_initial_rotation_refines_a_dense_sample_from_a_sparse_certificate():
    # Nested samples: the first 30 points of the dense clouds are the sparse ones.
    rng = np.random.default_rng(91)
    P = normalised(rng.normal(size=(120, 3)) * [3, 2, 1])
    R = random_rotation(rng)
    Q = P @ R.T + 1e-4 * rng.normal(size=P.shape)
    order = np.concatenate([rng.permutation(30), 30 + rng.permutation(90)])
    Q = Q[order]
    sparse = morphoalign.align_pair(P[:30], Q[:30])
    dense = morphoalign.align_pair(P, Q, method="local", initial_rotation=sparse.rotation)
    certified = morphoalign.align_pair(P, Q, initial_rotation=dense.rotation)
    assert certified.certified and dense.energy <= certified.energy + certified.tolerance + 1e-9
    np.testing.assert_array_equal(order[dense.permutation], np.arange(120))
    with pytest.raises(ValueError, match="orthogonal"):
        morphoalign.align_pair(P, Q, initial_rotation=2 * np.eye(3))
    with pytest.raises(ValueError, match="reflection=False"):
        morphoalign.align_pair(P, Q, initial_rotation=-np.eye(3), reflection=False)


def test_verdict_says_how_much_a_result_knows():
    from morphoalign.registration.result import NO_BOUND, STOP_REASONS, STOPPED_BY, verdict

    assert set(STOPPED_BY) == set(STOP_REASONS) - {"certified", "local"}
    assert verdict(1.0, 0.9999, 1e-4).startswith("certified")
    assert verdict(2.0, 0.0, 1e-4, "time limit") == NO_BOUND + " (stopped by the time limit)"
    # a gap above the energy bounds nothing either
    assert verdict(2.0, -1.0, 1e-4, "box limit").startswith(NO_BOUND)
    words = verdict(2.0, 1.5, 1e-4, "time limit")
    assert "[1.5, 2]" in words and "gap 25% of the energy" in words
    assert "local method proves nothing" in verdict(1.0, 0.1, 1e-4, "local")
