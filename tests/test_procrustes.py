import numpy as np
import pytest
from registration_oracles import random_rotation
from scipy.linalg import orthogonal_procrustes

from morphoalign.registration.procrustes import (
    alignment_energy,
    best_orthogonal_fit,
    procrustes_fit,
    procrustes_rotation,
)


@pytest.mark.parametrize("seed", range(5))
def test_recovers_exact_rotation_and_reflection(seed):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(12, 3))
    R = random_rotation(rng)
    np.testing.assert_allclose(procrustes_rotation(P, P @ R.T, 1), R, atol=1e-10)
    M = -R
    np.testing.assert_allclose(procrustes_rotation(P, P @ M.T, -1), M, atol=1e-10)
    fit = best_orthogonal_fit(P, P @ M.T)
    assert fit.determinant == -1 and fit.energy < 1e-20


@pytest.mark.parametrize("determinant", [1, -1])
def test_optimal_within_component_against_sampling(determinant):
    rng = np.random.default_rng(11)
    P = rng.normal(size=(9, 3))
    Q = rng.normal(size=(9, 3))
    fit = procrustes_fit(P, Q, determinant)
    R = fit.rotation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.sign(np.linalg.det(R)) == determinant
    assert fit.energy == pytest.approx(alignment_energy(P, Q, R))
    for _ in range(2000):
        S = determinant * random_rotation(rng)
        assert alignment_energy(P, Q, S) >= fit.energy - 1e-12


def test_best_fit_matches_scipy_orthogonal_procrustes():
    rng = np.random.default_rng(2)
    for _ in range(20):
        P = rng.normal(size=(7, 3))
        Q = rng.normal(size=(7, 3))
        # scipy: argmin ||P Omega - Q|| over all orthogonal Omega, i.e. R = Omega^T.
        omega, _ = orthogonal_procrustes(P, Q)
        expected = alignment_energy(P, Q, omega.T)
        assert best_orthogonal_fit(P, Q).energy == pytest.approx(expected, abs=1e-12)


def test_energy_uses_permutation():
    rng = np.random.default_rng(4)
    P = rng.normal(size=(5, 3))
    perm = np.array([3, 0, 4, 1, 2])
    Q = np.empty_like(P)
    Q[perm] = P
    assert alignment_energy(P, Q, np.eye(3), perm) == pytest.approx(0.0, abs=1e-24)
    assert alignment_energy(P, Q, np.eye(3)) > 0.1


def test_bad_determinant():
    with pytest.raises(ValueError, match="determinant"):
        procrustes_rotation(np.eye(3), np.eye(3), 0)
