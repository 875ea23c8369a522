"""The certified 2-D bijective search on the fish / Chinese character benchmark (skipped without ../shared/data)."""

import numpy as np
import pytest
from scipy.io import loadmat

from morphoalign.registration.pair import align_pair
from morphoalign.registration.procrustes import procrustes_fit

LEVELS = 6  # rotations of 0, 30, 60, 90, 120, 180 degrees


def _unit(X):
    X = np.asarray(X, dtype=float) - np.mean(X, axis=0)
    return X / np.linalg.norm(X)


@pytest.mark.parametrize("shape", ["fish", "chinese"])
def test_rotation_instances_are_certified_and_never_beaten_by_the_ground_truth(shared_data, shape):
    for level in range(1, LEVELS + 1):
        for instance in range(1, 11):
            data = loadmat(shared_data / "rpm2d_prgls" / f"save_{shape}_rot_{level}_{instance}.mat")
            P, Q = _unit(data["x1"]), _unit(data["y2a"])
            result = align_pair(P, Q, reflection=False)
            # Row i of the scene is the ground-truth partner of row i of the model:
            # a feasible solution, so a certified optimum is never worse than it.
            truth = procrustes_fit(P, Q, 1).energy
            assert result.certified, (level, instance)
            assert result.lower_bound <= truth, (level, instance)
            assert result.energy <= truth + result.tolerance, (level, instance)


@pytest.mark.parametrize("degrees", [0, 30, 60, 90, 120, 180])
def test_a_rigidly_rotated_outline_is_put_back_exactly(shared_data, degrees):
    data = loadmat(shared_data / "rpm2d_prgls" / "save_fish_rot_1_1.mat")
    model = np.asarray(data["x1"], dtype=float)
    a = np.radians(degrees)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    perm = np.random.default_rng(degrees).permutation(len(model))
    scene = (model @ R.T + [0.3, -0.2])[perm]
    result = align_pair(model, scene, reflection=False)
    assert result.certified and result.energy < 1e-12
    np.testing.assert_allclose(result.rotation, R, atol=1e-9)
    np.testing.assert_array_equal(perm[result.permutation], np.arange(len(model)))
