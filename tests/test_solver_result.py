"""One certificate and one result contract: every solver's evaluations add up, and the report plots them."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from morphoalign.registration.fragment.fit import FragmentFit, fit_fragment
from morphoalign.registration.pair import align_pair
from morphoalign.registration.partial.search import partial_search
from morphoalign.registration.result import PairAlignment, SolverResult, certify, tolerance_of
from morphoalign.registration.rpm_htb.linear import rpm_htb_linear
from morphoalign.registration.search import Budget


def _rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _pair(n=12, d=3, seed=0, noise=0.02):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, d))
    R = _rotation(rng)[:d, :d] if d == 3 else np.array([[0.6, -0.8], [0.8, 0.6]])
    Q = (P @ R.T + noise * rng.normal(size=(n, d)))[rng.permutation(n)]
    return P, Q


def _adds_up(result) -> None:
    rounds = result.evaluations_per_round if not isinstance(result, PairAlignment) else result.evaluations_per_depth
    assert result.seed_evaluations + sum(rounds) + result.final_evaluations == result.evaluations


def _solved():
    """``name -> PairAlignment`` for every solver of :func:`align_pair`."""
    P, Q = _pair()
    P2, Q2 = _pair(d=2, seed=1)
    return {
        "qbnb": align_pair(P, Q, method="qbnb"),
        "local": align_pair(P, Q, method="local"),
        "given": align_pair(P, P @ _rotation(np.random.default_rng(2)).T, correspondence="given"),
        "partial": align_pair(P[:6], Q[:7], matches=4, max_evaluations=3000),
        "rpm-htb rigid": align_pair(P[:6], Q[:7], method="rpm-htb", matches=4, max_depth=6),
        "rpm-htb linear": align_pair(P2[:6], Q2[:7], method="rpm-htb", transform="similarity", matches=4,
                                     max_depth=6),
    }


@pytest.fixture(scope="module")
def solved():
    return _solved()


@pytest.mark.parametrize("name", ["qbnb", "local", "given", "partial", "rpm-htb rigid", "rpm-htb linear"])
def test_evaluations_per_round_and_the_seed_add_up_for_every_pair_solver(solved, name):
    alignment = solved[name]
    _adds_up(alignment)
    _adds_up(alignment.solver)  # the SolverResult view asserts the same
    assert isinstance(alignment.solver, SolverResult)
    assert alignment.solver.tolerance == alignment.tolerance
    again = PairAlignment.from_dict(alignment.to_dict())
    assert again == alignment and list(alignment.to_dict())[-2:] == ["seed_evaluations", "final_evaluations"]


def test_the_bijective_search_shows_its_seed(solved):
    qbnb = solved["qbnb"]
    assert qbnb.seed_evaluations > 0  # the local seed and the incumbent's assignment
    assert [e for e, _, _ in qbnb.history] == list(qbnb.seed_evaluations + np.cumsum(qbnb.evaluations_per_depth))


@pytest.mark.parametrize("name", ["qbnb", "local", "given", "partial", "rpm-htb rigid", "rpm-htb linear"])
def test_history_counts_evaluations_for_every_method(solved, name):
    """What the convergence figure plots on its x axis: cumulative evaluations, never iterations."""
    alignment = solved[name]
    counts = [e for e, _, _ in alignment.history]
    assert counts == sorted(counts) and counts[-1] <= alignment.evaluations
    if name not in ("local", "given"):
        assert counts == list(alignment.seed_evaluations + np.cumsum(alignment.evaluations_per_depth))


def test_the_inner_solvers_return_a_solver_result():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(6, 3))
    Y = X @ _rotation(rng).T
    found = partial_search(X - X.mean(0), Y - Y.mean(0), 5, max_evaluations=2000)
    assert isinstance(found, SolverResult)
    _adds_up(found)
    assert found.seed_evaluations > 0
    with pytest.warns(DeprecationWarning):
        assert found.row_to_col is found.permutation
    P2, Q2 = _pair(d=2, seed=3)
    linear = rpm_htb_linear(P2[:6], Q2[:7], matches=4, max_depth=5)
    assert isinstance(linear, SolverResult)
    _adds_up(linear)
    assert linear.seed_evaluations == 2 * 4 and len(linear.evaluations_per_round) == linear.iterations
    assert linear.is_reflection == (np.linalg.det(linear.linear) < 0)
    with pytest.warns(DeprecationWarning):
        assert linear.correspondence is linear.permutation
    with pytest.warns(DeprecationWarning):
        assert np.array_equal(linear.transform_points(P2), linear.apply(P2))


def test_fragment_fit_adds_up_and_speaks_the_pair_vocabulary():
    rng = np.random.default_rng(3)
    u, v = rng.uniform(-1, 1, (2, 100))
    Q = np.c_[u, v, 0.4 * np.sin(2.5 * u) * np.cos(1.5 * v) + 0.2 * u * v]
    P = Q[:6] @ _rotation(rng).T + 0.5
    fit = fit_fragment(P, Q, rtol=1e-2, max_evaluations=20000)
    _adds_up(fit)
    _adds_up(fit.solver)
    assert fit.evaluations == sum(fit.evaluations_per_round) > 0
    assert fit.matrix.shape == (4, 4) and np.allclose(fit.apply(P), P @ fit.rotation.T + fit.translation)
    with pytest.warns(DeprecationWarning):
        assert fit.reflection == fit.is_reflection
    with pytest.warns(DeprecationWarning):
        assert fit.inner_evaluations == fit.evaluations
    d = fit.to_dict()
    keys = list(d)
    # the first format's keys, in its order, then the new ones
    assert keys[:13] == ["rotation", "translation", "energy", "rmse", "inliers", "lower_bound", "gap", "certified",
                         "reflection", "outer_evaluations", "inner_evaluations", "exact_evaluations",
                         "evaluations_per_depth"]
    assert keys[-4:] == ["seed_evaluations", "final_evaluations", "evaluations_per_round", "warning"]
    again = FragmentFit.from_dict(d)
    assert again.evaluations == fit.evaluations and again.is_reflection == fit.is_reflection
    assert again.warning == fit.warning
    old = {k: v for k, v in d.items() if k not in keys[-4:]}
    assert FragmentFit.from_dict(old).evaluations == fit.evaluations and FragmentFit.from_dict(old).warning == ""


def test_certify_is_the_one_certificate():
    class Engine:
        lower = np.array([-1.0])
        certified = np.array([False])
        stop_reason = ["time limit"]
        evaluations_per_round = [3, 4]

    found = certify(Engine(), 2.0, rtol=1e-3, atol=0.0, seed_evaluations=5, final_evaluations=1)
    assert found.lower_bound == 0.0 and found.gap == 2.0 and not found.certified
    assert found.stop_reason == "time limit" and found.evaluations == 13
    assert certify(Engine(), 0.0, rtol=1e-3, atol=1e-9).stop_reason == "certified"
    assert certify(None, 1.0, lower=1.0, rtol=0.0, atol=0.0, stop_reason="local", per_round=[1]).stop_reason == \
        "local"
    assert not certify(None, np.inf, lower=np.inf, rtol=1e-3, atol=0.0, stop_reason="time limit",
                       per_round=[]).certified
    assert tolerance_of(np.inf, 1e-3, 1e-9) == np.inf and tolerance_of(2.0, 1e-3, 1e-9) == 2e-3
    with pytest.raises(ValueError, match="must be the seed"):
        SolverResult(energy=1.0, lower_bound=0.0, gap=1.0, tolerance=0.0, certified=False, stop_reason="resolution",
                     evaluations=3, evaluations_per_round=[1])


def test_budget_is_sticky_and_checks_evaluations_first():
    budget = Budget.start(time_limit=0.0, max_evaluations=2, now=0.0)
    assert budget.deadline == 0.0
    budget.spend(2)
    assert budget.exhausted() and budget.reason == "evaluation budget"
    budget.spent = 0
    assert budget.exhausted() and budget.reason == "evaluation budget"
    assert Budget.start(time_limit=5.0, deadline=1.0, now=0.0).deadline == 1.0


def test_convergence_figure_plots_evaluations_for_every_method(solved, tmp_path, monkeypatch):
    """The bounds are drawn against cumulative evaluations and the bars (seed, then rounds) add up to them."""
    from morphoalign.report import figures
    from morphoalign.report.style import FigureStyle

    drawn = {}
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: drawn.__setitem__("fig", fig))
    for name, alignment in solved.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            figures.convergence_pair_figure(alignment, ("a", "b"), 1e-4, FigureStyle(dpi=40), tmp_path / "c.png")
        fig = drawn.pop("fig")
        bounds, _, bars = fig.axes[:3]
        assert "evaluations" in bounds.get_xlabel() and "round" in bars.get_xlabel()
        if len(alignment.history) and name not in ("local", "given"):
            xs = np.concatenate([line.get_xdata() for line in bounds.get_lines()])
            assert set(np.asarray(xs, dtype=float)) <= {float(e) for e, _, _ in alignment.history} | {1.0}
        heights = [p.get_height() for p in bars.patches]
        expected = ([alignment.seed_evaluations] if alignment.seed_evaluations else []) + \
            [max(x, 1) for x in alignment.evaluations_per_depth]
        assert sorted(heights) == sorted(float(h) for h in expected)
        if alignment.seed_evaluations:
            assert f"seed {alignment.seed_evaluations}" in bars.get_title()
