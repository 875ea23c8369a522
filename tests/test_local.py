import functools

import numpy as np
import pytest
from registration_oracles import brute_force_minimum, normalised, random_rotation
from scipy.optimize import linear_sum_assignment

from morphoalign.registration.bijective.local import align_local, principal_axes, principal_axis_starts, refine, seed_alignment
from morphoalign.registration.procrustes import alignment_energy


def _anisotropic_cloud(rng, n):
    """A cloud with well separated principal variances (3 : 2 : 1)."""
    return normalised(rng.normal(size=(n, 3)) * np.array([3.0, 2.0, 1.0]))


def test_starts_cover_both_components():
    rng = np.random.default_rng(0)
    P, Q = _anisotropic_cloud(rng, 30), _anisotropic_cloud(rng, 30)
    starts = principal_axis_starts(P, Q)
    dets = np.round([np.linalg.det(R) for R in starts]).astype(int)
    assert len(starts) == 8 and sorted(dets) == [-1] * 4 + [1] * 4
    for R in starts:
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert all(np.linalg.det(R) > 0 for R in principal_axis_starts(P, Q, reflection=False))
    assert len(principal_axis_starts(P, Q, reflection=False)) == 4


def test_principal_axes_diagonalise_scatter():
    rng = np.random.default_rng(1)
    P = _anisotropic_cloud(rng, 50)
    U = principal_axes(P)
    D = U.T @ (P.T @ P) @ U
    np.testing.assert_allclose(D, np.diag(np.diag(D)), atol=1e-12)
    assert D[0, 0] >= D[1, 1] >= D[2, 2]


@pytest.mark.parametrize("align", [align_local, functools.partial(seed_alignment, subsample=15)],
                         ids=["align_local", "seed_alignment"])
@pytest.mark.parametrize("reflect", [False, True])
def test_recovers_known_transform_and_permutation(reflect, align):
    rng = np.random.default_rng(7)
    P = _anisotropic_cloud(rng, 40)
    R = random_rotation(rng) * (-1.0 if reflect else 1.0)
    perm = rng.permutation(40)
    Q = np.empty_like(P)
    Q[perm] = P @ R.T
    result = align(P, Q)
    assert result.energy < 1e-12
    np.testing.assert_allclose(result.rotation, R, atol=1e-8)
    np.testing.assert_array_equal(result.permutation, perm)


def test_refine_never_increases_energy_and_keeps_determinant():
    rng = np.random.default_rng(3)
    P, Q = _anisotropic_cloud(rng, 25), _anisotropic_cloud(rng, 25)
    for start in principal_axis_starts(P, Q):
        rows, cols = linear_sum_assignment(-(P @ start.T) @ Q.T)
        F0 = alignment_energy(P, Q, start, cols)  # F at the start, by an independent solver
        result = refine(P, Q, start)
        assert result.energy <= F0 + 1e-12
        assert np.sign(np.linalg.det(result.rotation)) == np.sign(np.linalg.det(start))
        assert result.energy == pytest.approx(alignment_energy(P, Q, result.rotation, result.permutation))


def test_local_is_an_upper_bound_of_the_optimum():
    rng = np.random.default_rng(5)
    for _ in range(5):
        P, Q = normalised(rng.normal(size=(6, 3))), normalised(rng.normal(size=(6, 3)))
        assert align_local(P, Q).energy >= brute_force_minimum(P, Q) - 1e-12


def test_deterministic():
    rng = np.random.default_rng(9)
    P, Q = _anisotropic_cloud(rng, 30), _anisotropic_cloud(rng, 30)
    a, b = align_local(P, Q), align_local(P.copy(), Q.copy())
    assert a.energy == b.energy
    np.testing.assert_array_equal(a.rotation, b.rotation)
    np.testing.assert_array_equal(a.permutation, b.permutation)


def test_subsample_seed_is_a_full_size_local_result():
    rng = np.random.default_rng(12)
    P, Q = _anisotropic_cloud(rng, 50), _anisotropic_cloud(rng, 50)
    for reflection in (True, False):
        result = seed_alignment(P, Q, subsample=12, full_starts=2, reflection=reflection)
        # Energy and permutation are those of the full problem, the permutation optimal for the rotation.
        assert result.energy == pytest.approx(alignment_energy(P, Q, result.rotation, result.permutation))
        rows, cols = linear_sum_assignment(-(P @ result.rotation.T) @ Q.T)
        assert result.energy <= alignment_energy(P, Q, result.rotation, cols) + 1e-9
        assert reflection or np.linalg.det(result.rotation) > 0


def test_subsample_seed_at_full_size_is_align_local():
    rng = np.random.default_rng(13)
    P, Q = _anisotropic_cloud(rng, 30), _anisotropic_cloud(rng, 30)
    a, b = seed_alignment(P, Q, subsample=30), align_local(P, Q)
    assert a.energy == b.energy and a.evaluations == b.evaluations
    np.testing.assert_array_equal(a.rotation, b.rotation)
    with pytest.raises(ValueError, match="full_starts"):
        seed_alignment(P, Q, subsample=10, full_starts=0)
