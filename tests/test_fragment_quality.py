"""Whether a fitted fragment belongs to its model: the foreign-fragment warning, on spheres and on real molars."""

import numpy as np
import pytest

from morphoalign import fit_fragment
from morphoalign.io.meshes import load_mesh
from morphoalign.registration.fragment.quality import FOREIGN_SHARE, foreign_threshold, foreign_warning, model_spacing
from morphoalign.sampling import farthest_point_sampling


def _sphere(rng, n=600):
    X = rng.normal(size=(n, 3))
    return X / np.linalg.norm(X, axis=1)[:, None]


def test_spacing_of_a_grid_and_of_too_few_points():
    grid = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0), [0.0]), axis=-1).reshape(-1, 3) * 0.25
    assert model_spacing(grid) == pytest.approx(0.25, rel=1e-12)
    assert model_spacing(np.zeros((1, 3))) == 0.0


def test_the_warning_needs_a_residual_above_every_allowance():
    rng = np.random.default_rng(1)
    dense = _sphere(rng, 4000)  # size 2, spacing about 0.03: the share decides
    size = float(np.max(np.ptp(dense, axis=0)))
    share = FOREIGN_SHARE * size
    assert foreign_threshold(dense) == pytest.approx(np.hypot(share, model_spacing(dense) / 2), rel=1e-12)
    assert share < foreign_threshold(dense) < 1.1 * share
    assert foreign_warning(0.9 * share, dense) == ""
    words = foreign_warning(3.0 * share, dense)
    assert "may be part of another specimen" in words and f"{100 * 3.0 * share / size:.2g}%" in words
    # what the certificate proves is said: no closer pose, or a closer pose not ruled out
    assert "(proven)" in foreign_warning(3.0 * share, dense, proven=2.0 * share)
    assert "not ruled out" in foreign_warning(3.0 * share, dense, proven=0.5 * share)
    # a sparse model leaves half its spacing
    sparse = dense[:40]
    assert model_spacing(sparse) / 2 > 3.0 * share
    assert model_spacing(sparse) / 2 < foreign_threshold(sparse) < model_spacing(sparse) / 2 + share
    assert foreign_warning(3.0 * share, sparse) == ""


@pytest.fixture
def molars(shared_data):
    meshes = shared_data / "teeth15" / "meshes"
    return load_mesh(meshes / "003.off").vertices, load_mesh(meshes / "001.off").vertices


def test_a_fragment_of_another_molar_is_flagged_and_its_own_is_not(molars):
    """A half of molar 003 at 0.5% noise fitted to 003 and to 001 (scaled to 003's size): both fits have a best
    pose; only the one on the other molar leaves a residual a piece of the model would not."""
    own, other = molars
    rng = np.random.default_rng(5)
    size = float(np.max(np.ptp(own, axis=0)))
    other = (other - other.mean(0)) * size / float(np.max(np.ptp(other, axis=0))) + own.mean(0)
    u = rng.normal(size=3)
    side = (own - own.mean(0)) @ u
    part = own[side <= np.median(side)]
    fragment = part[farthest_point_sampling(part, 30)] + rng.normal(size=(30, 3)) * 0.005 * size
    fits = {name: fit_fragment(fragment, model, rtol=0.05, time_limit=2) for name, model in (("own", own),
                                                                                          ("other", other))}
    assert fits["own"].warning == "", fits["own"].rmse / size
    assert "another specimen" in fits["other"].warning, fits["other"].rmse / size
