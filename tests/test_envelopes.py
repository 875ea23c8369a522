"""Affine minorants of bilinear / trilinear monomials, checked by sampling the boxes."""

from __future__ import annotations

import numpy as np
import pytest

from morphoalign.registration.rpm_htb.envelopes import bilinear_average, monomial_facets, monomial_minorants


def random_boxes(rng, m, d):
    """Boxes of every sign pattern: below, above and across zero, some nearly flat."""
    centre = rng.normal(size=(m, d)) * rng.choice([0.2, 1.0, 5.0], size=(m, d))
    width = rng.random((m, d)) * rng.choice([1e-3, 0.5, 3.0], size=(m, d))
    return centre - width, centre + width


def sample(rng, lo, hi, count):
    u = rng.random((count,) + lo.shape)
    return lo + u * (hi - lo)


@pytest.mark.parametrize("d", [2, 3])
def test_minorant_never_above_the_monomial(d):
    rng = np.random.default_rng(d)
    lo, hi = random_boxes(rng, 400, d)
    scale = rng.normal(size=400)
    g = monomial_minorants(lo, hi, scale)
    x = sample(rng, lo, hi, 200)  # (200, m, d)
    f = scale * np.prod(x, axis=-1)
    assert np.all(g(x) <= f)
    # the vertices, where the envelope touches
    for corner in range(2**d):
        bits = [(corner >> a) & 1 for a in range(d)]
        v = np.where(np.array(bits, bool), hi, lo)
        assert np.all(g(v) <= scale * np.prod(v, axis=-1))


def test_bilinear_is_the_averaged_mccormick_form():
    rng = np.random.default_rng(1)
    lo, hi = random_boxes(rng, 50, 2)
    g = monomial_minorants(lo, hi)
    a, b, c = bilinear_average(lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1])
    assert np.allclose(g.coefficients[:, 0], a, atol=1e-12)
    assert np.allclose(g.coefficients[:, 1], b, atol=1e-12)
    assert np.allclose(g.constants, c, atol=1e-9)
    # the two facets are McCormick's
    facets = monomial_facets(lo[0], hi[0])
    expected = np.array([[lo[0, 1], lo[0, 0], -lo[0, 0] * lo[0, 1]],
                         [hi[0, 1], hi[0, 0], -hi[0, 0] * hi[0, 1]]])
    assert len(facets) == 2
    for row in expected:
        assert np.min(np.abs(facets - row).max(axis=1)) < 1e-12


def test_bilinear_gap_is_at_most_the_product_of_widths():
    """Appendix A: 0 <= xy - (xy)_l <= (xhi - xlo)(yhi - ylo): one shrinking range suffices."""
    rng = np.random.default_rng(2)
    lo, hi = random_boxes(rng, 200, 2)
    g = monomial_minorants(lo, hi)
    x = sample(rng, lo, hi, 100)
    gap = np.prod(x, axis=-1) - g(x)
    assert np.all(gap >= 0)
    assert np.all(gap <= np.prod(hi - lo, axis=-1) + 1e-9)


def test_trilinear_facets_form_the_convex_envelope():
    rng = np.random.default_rng(3)
    lo, hi = random_boxes(rng, 40, 3)
    for k in range(40):
        facets = monomial_facets(lo[k], hi[k])
        assert 4 <= len(facets) <= 6
        x = sample(rng, lo[k], hi[k], 500)
        envelope = np.max(x @ facets[:, :3].T + facets[:, 3], axis=1)
        assert np.all(envelope <= np.prod(x, axis=1) + 1e-9)
        # tight at every vertex (the envelope of a multilinear function interpolates there)
        for corner in range(8):
            v = np.where(np.array([(corner >> a) & 1 for a in range(3)], bool), hi[k], lo[k])
            assert np.max(facets[:, :3] @ v + facets[:, 3]) == pytest.approx(np.prod(v), abs=1e-9)


def test_trilinear_converges_when_two_ranges_shrink():
    """Proposition 4: the averaged minorant converges once any two ranges are small."""
    rng = np.random.default_rng(4)
    centre = np.array([0.3, -0.8, 0.1])
    for fixed in range(3):
        gaps = []
        for width in (1.0, 0.1, 0.01):
            half = np.full(3, width)
            half[fixed] = 1.5  # the third range stays wide
            lo, hi = centre - half, centre + half
            g = monomial_minorants(lo, hi)
            x = sample(rng, lo, hi, 2000)
            gaps.append(float(np.max(np.prod(x, axis=1) - g(x))))
        assert gaps[0] > gaps[1] > gaps[2]
        assert gaps[2] < 0.05 * gaps[0]


def test_flat_ranges_reduce_the_degree():
    """A variable of zero range is a constant factor; the minorant is still below the monomial."""
    lo = np.array([[2.0, -1.0, 0.5], [-1.0, 3.0, 3.0], [1.0, 1.0, 1.0]])
    hi = np.array([[2.0, 1.0, 1.5], [2.0, 3.0, 3.0], [1.0, 1.0, 1.0]])
    g = monomial_minorants(lo, hi)
    assert g.coefficients[0, 0] == 0.0 and g.coefficients[1, 1] == 0.0 and g.coefficients[1, 2] == 0.0
    # a bilinear in the two free variables, scaled by 2: averaged McCormick of 2 y z
    a, b, c = bilinear_average(-1.0, 1.0, 0.5, 1.5)
    assert g.coefficients[0, 1] == pytest.approx(2 * a) and g.coefficients[0, 2] == pytest.approx(2 * b)
    # one free variable: the monomial is linear, reproduced exactly
    assert g.coefficients[1, 0] == pytest.approx(9.0) and g.constants[1] == pytest.approx(0.0, abs=1e-12)
    # a point box: the constant
    assert g.constants[2] == pytest.approx(1.0)


def test_bad_boxes():
    with pytest.raises(ValueError, match="lower must not exceed upper"):
        monomial_minorants([1.0, 0.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="same shape"):
        monomial_minorants([[0.0, 0.0]], [[1.0, 1.0, 1.0]])
    with pytest.raises(ValueError, match="finite"):
        monomial_minorants([0.0, np.nan], [1.0, 1.0])
