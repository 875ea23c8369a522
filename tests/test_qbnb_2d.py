"""Two-dimensional rigid-bijective qBnB over O(2) against brute force and known transforms."""

import numpy as np
import pytest
from registration_oracles import brute_force_minimum, energy_rounding_bound, normalised, random_rotation

from morphoalign.registration.bijective.qbnb import qbnb_search
from morphoalign.registration.pair import align_pair

#: Certified precision of the assignment kernel (energy units, unit-size clouds).
SLACK = 1e-7


def _cases():
    rng = np.random.default_rng(40)
    cases = []
    for n in (3, 5, 6, 7):
        cases.append((f"random{n}", normalised(rng.normal(size=(n, 2))), normalised(rng.normal(size=(n, 2)))))
    for n, mirror in ((5, False), (6, True), (7, True)):
        P = normalised(rng.normal(size=(n, 2)))
        Q = P @ random_rotation(rng, 2).T
        if mirror:
            Q = Q * [1.0, -1.0]
        cases.append((f"{'mirrored' if mirror else 'rotated'}{n}", P,
                      normalised(Q[rng.permutation(n)] + 0.03 * rng.normal(size=(n, 2)))))
    square = normalised(np.array([[1.0, 1], [1, -1], [-1, -1], [-1, 1], [0, 0.5], [0.3, 0]]))
    cases.append(("symmetric6", square, normalised(square @ random_rotation(rng, 2).T + 0.01 * rng.normal(size=(6, 2)))))
    return cases


CASES = _cases()


@pytest.mark.parametrize("reflection", [True, False])
@pytest.mark.parametrize("bound", ["tight", "paper", "lipschitz"])
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_against_brute_force(case, bound, reflection):
    _, P, Q = case
    exact = brute_force_minimum(P, Q, reflection=reflection)
    rtol, atol = (1e-6, None) if bound != "lipschitz" else (0.0, 1e-4)
    result = align_pair(P, Q, bound=bound, rtol=rtol, atol=atol, reflection=reflection)
    assert result.certified and result.dimension == 2
    assert result.lower_bound <= exact + 1e-12
    assert exact - 1e-12 <= result.energy <= exact + result.tolerance + SLACK
    assert result.rotation.shape == (2, 2) and result.translation.shape == (2,)
    assert np.allclose(result.rotation.T @ result.rotation, np.eye(2))
    assert result.is_reflection == (np.linalg.det(result.rotation) < 0)
    if not reflection:
        assert not result.is_reflection
    direct = float(np.sum((result.apply(P) - Q[result.permutation]) ** 2))
    assert abs(result.energy - direct) <= energy_rounding_bound(direct, P, Q[result.permutation])
    # The search alone (no local seed) reaches the same optimum.
    search = qbnb_search(P - P.mean(0), Q - Q.mean(0), bound=bound, rtol=rtol, atol=atol, reflection=reflection)
    assert search.certified and search.lower_bound <= exact + 1e-12 <= search.energy + 1e-12 + SLACK


def test_known_transform_is_recovered_with_mirror_flag():
    rng = np.random.default_rng(41)
    P = rng.normal(size=(40, 2)) * [2.0, 1.0] + [5.0, -3.0]
    for mirror in (False, True):
        R = random_rotation(rng, 2) @ (np.diag([1.0, -1.0]) if mirror else np.eye(2))
        t = np.array([0.7, 2.0])
        perm = rng.permutation(40)
        Q = (P @ R.T + t)[perm]
        result = align_pair(P, Q)
        assert result.certified and result.energy < 1e-12
        assert result.is_reflection == mirror
        np.testing.assert_allclose(result.rotation, R, atol=1e-9)
        np.testing.assert_allclose(result.translation, t, atol=1e-8)
        np.testing.assert_array_equal(perm[result.permutation], np.arange(40))
        np.testing.assert_allclose(result.matrix[:2, :2], R, atol=1e-9)
