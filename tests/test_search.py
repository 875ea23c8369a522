"""The branch-and-bound engine on problems with known minima (independent of any registration kernel)."""

import time

import numpy as np
import pytest

from morphoalign.errors import ParameterError
from morphoalign.registration.search import Boxes, Evaluation, search, split_boxes

#: A smooth test function on R^D with many local minima; its gradient norm is
#: at most LIPSCHITZ, so F(c) - LIPSCHITZ * |x - c| is a true lower bound on a box.
FREQUENCIES = np.array([3.0, 5.0, 7.0])
LIPSCHITZ = float(np.sqrt(np.sum(FREQUENCIES**2)) + 2.0)


def wavy(x: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """``sum_k sin(w_k (x_k - s_k)) + |x - s|^2 / 2`` on ``[-1, 1]^D`` (rows of ``x``)."""
    d = x.shape[1]
    y = x - shift[..., :d]
    return np.sum(np.sin(FREQUENCIES[:d] * y), axis=1) + 0.5 * np.sum(y * y, axis=1)


def wavy_rounding_bound(x: np.ndarray) -> float:
    """Largest difference rounding allows between two float64 evaluations of :func:`wavy` at ``x``.

    A batch and a single row may take different SIMD paths of ``sin``
    (a few ulps each) and sum in another order.  With ``|x - s| <= 2`` on
    the domain each of the ``D`` sines is within ``4 eps`` of the true one,
    each product ``w_k y_k`` (``|w_k y_k| <= 14``) moves its sine by at most
    ``14 eps``, and the quadratic term (at most ``2 D``) and the ``2 D``
    sums add relative ``(2 D + 2) eps``: ``(4 + 14) D eps + (2 D + 2) eps
    (D + 2 D)`` for one evaluation, twice that for two.
    """
    d = x.shape[1]
    eps = float(np.finfo(np.float64).eps)
    return 2.0 * (18.0 * d * eps + (2 * d + 2) * eps * 3 * d)


class WavyProblem:
    """Minimise :func:`wavy` over ``[-1, 1]^D``, one group per shift."""

    def __init__(self, shifts: np.ndarray, dimension: int):
        self.shifts = np.atleast_2d(shifts)
        self.groups = len(self.shifts)
        self.dimension = dimension
        self.calls = 0

    def roots(self) -> Boxes:
        return Boxes.roots(np.zeros((self.groups, self.dimension)), 1.0, group=np.arange(self.groups))

    def evaluate(self, boxes, parent_state, incumbent, tolerance) -> Evaluation:
        self.calls += 1
        value = wavy(boxes.centres, self.shifts[boxes.group])
        # sup of |x - c| over the box, times the Lipschitz constant on [-1, 1]^D.
        radius = np.linalg.norm(boxes.half_widths, axis=1)
        return Evaluation(lower=value - LIPSCHITZ * radius, value=value, evaluations=len(boxes),
                          state={"centre": boxes.centres.copy()})


def grid_minimum(shift, dimension, points=801):
    axes = [np.linspace(-1, 1, points if dimension == 1 else 161)] * dimension
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dimension)
    values = wavy(grid, shift)
    return float(values.min()), grid[np.argmin(values)]


SHIFTS = np.array([[0.3, -0.2, 0.1], [-0.6, 0.45, 0.0], [0.05, 0.7, -0.3]])


@pytest.mark.parametrize("dimension", [1, 2])
@pytest.mark.parametrize("selection, split", [("breadth", "all"), ("best", "longest"), ("best", "all")])
def test_certified_minimum_brackets_the_true_minimum(dimension, selection, split):
    problem = WavyProblem(SHIFTS[:1], dimension)
    atol = 1e-3 if selection == "breadth" or dimension == 1 else 1e-2
    result = search(problem, rtol=0.0, atol=atol, selection=selection, split=split, batch=8)
    truth, _ = grid_minimum(SHIFTS[0], dimension)
    assert result.certified[0] and result.stop_reason == ["certified"]
    assert result.lower[0] <= truth + 1e-12
    assert result.upper[0] - result.lower[0] <= atol
    # The best state is the centre that gave the upper bound.
    np.testing.assert_array_equal(result.best_state["centre"][0], result.best_centre[0])
    assert abs(wavy(result.best_centre[:1], SHIFTS[0])[0] - result.upper[0]) <= wavy_rounding_bound(result.best_centre[:1])
    assert result.evaluations == sum(result.evaluations_per_round)


def test_groups_are_independent_searches():
    together = search(WavyProblem(SHIFTS, 2), rtol=0.0, atol=1e-3)
    for g, shift in enumerate(SHIFTS):
        alone = search(WavyProblem(shift, 2), rtol=0.0, atol=1e-3)
        assert together.upper[g] == alone.upper[0]
        assert together.lower[g] == pytest.approx(alone.lower[0], abs=1e-12) or together.lower[g] <= alone.upper[0]
        assert together.certified[g]
        truth, _ = grid_minimum(shift, 2)
        assert together.lower[g] <= truth + 1e-12 and together.upper[g] <= truth + 1e-3


def test_budgets_stop_uncertified_with_a_valid_bound():
    truth, _ = grid_minimum(SHIFTS[1], 2)
    for kwargs, reason in [(dict(max_evaluations=40), "evaluation budget"), (dict(max_boxes=30), "box limit"),
                           (dict(time_limit=1e-9), "time limit"), (dict(max_depth=3), "max depth"),
                           (dict(min_half_width=0.2), "resolution")]:
        result = search(WavyProblem(SHIFTS[1], 2), rtol=0.0, atol=1e-9, **kwargs)
        assert result.stop_reason == [reason], kwargs
        assert not result.certified[0]
        assert result.lower[0] <= truth + 1e-12
        if "max_evaluations" in kwargs:
            assert result.evaluations <= 40


def test_stop_above_decides_a_group():
    # The minima are near -1.8: "is the minimum above -2.5?" is decided once the
    # lower bound passes -2.5, long before the gap closes; "above 5?" never is.
    result = search(WavyProblem(SHIFTS[:2], 2), rtol=0.0, atol=1e-4, stop_above=np.array([-2.5, 5.0]))
    assert result.stop_reason == ["decided", "certified"]
    assert result.lower[0] > -2.5 and result.upper[0] - result.lower[0] > 1e-4
    assert result.upper[1] - result.lower[1] <= 1e-4


def test_incumbent_and_admissible_boxes():
    class HalfDomain(WavyProblem):
        def admissible(self, boxes):
            # Only boxes reaching x_0 <= 0 (the domain is the left half).
            return boxes.centres[:, 0] - boxes.half_widths[:, 0] <= 0.0

    problem = HalfDomain(SHIFTS[0], 1)
    result = search(problem, rtol=0.0, atol=1e-4)
    axis = np.linspace(-1, 0, 4001)[:, None]
    truth = float(wavy(axis, SHIFTS[0]).min())
    assert result.lower[0] <= truth + 1e-12 and result.upper[0] <= truth + 1e-4 + 1e-9
    seeded = search(HalfDomain(SHIFTS[0], 1), rtol=0.0, atol=1e-4, incumbent=truth - 1e-5,
                    incumbent_state={"centre": np.zeros((1, 1))})
    # A better incumbent than any centre is kept; the search only has to prove it.
    assert seeded.upper[0] == truth - 1e-5 and seeded.certified[0]


def test_results_do_not_depend_on_chunk_size():
    a = search(WavyProblem(SHIFTS[2], 2), rtol=0.0, atol=1e-3, chunk=7)
    b = search(WavyProblem(SHIFTS[2], 2), rtol=0.0, atol=1e-3, chunk=1000)
    truth, _ = grid_minimum(SHIFTS[2], 2)
    for r in (a, b):
        assert r.certified[0] and r.lower[0] <= truth + 1e-12 and r.upper[0] <= truth + 1e-3
    again = search(WavyProblem(SHIFTS[2], 2), rtol=0.0, atol=1e-3, chunk=7)
    assert again.upper[0] == a.upper[0] and again.lower[0] == a.lower[0] and again.evaluations == a.evaluations


def test_split_rules():
    box = Boxes.roots(np.array([[0.0, 0.0]]), np.array([[2.0, 1.0]]))
    halves = split_boxes(box, "longest")
    np.testing.assert_array_equal(halves.centres, [[-1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(halves.half_widths, [[1.0, 1.0], [1.0, 1.0]])
    quarters = split_boxes(box, "all")
    assert len(quarters) == 4 and np.all(quarters.half_widths == [1.0, 0.5])
    assert np.all(quarters.depth == 1) and np.all(quarters.parent == 0)
    # The children tile the parent exactly.
    lo = quarters.centres - quarters.half_widths
    hi = quarters.centres + quarters.half_widths
    assert np.allclose(lo.min(0), [-2, -1]) and np.allclose(hi.max(0), [2, 1])
    assert np.isclose(np.prod(2 * quarters.half_widths, axis=1).sum(), 8.0)


def test_best_first_stops_when_its_lowest_box_reaches_the_depth_limit():
    # Lian & Zuo's stopping rule: the bound is that of the lowest box, which
    # cannot rise once that box may not be split; the rest of the tree is not expanded.
    problem = WavyProblem(SHIFTS[0], 2)
    result = search(problem, rtol=0.0, atol=1e-12, selection="best", split="longest", batch=1, max_depth=12)
    truth, _ = grid_minimum(SHIFTS[0], 2)
    assert result.stop_reason == ["max depth"] and not result.certified[0]
    assert result.lower[0] <= truth + 1e-12
    assert result.evaluations < 0.1 * (2 ** 13 - 1)


def test_frontier_keeps_rows_and_state_through_compaction():
    from morphoalign.registration.search import Frontier

    frontier = Frontier(2)
    for k in range(5):
        boxes = Boxes.roots(np.full((100, 2), float(k)), 1.0)
        state = {"tag": np.arange(100) + 100 * k}
        frontier.append(boxes, np.arange(100) + 100.0 * k, np.ones(100, bool), np.ones(100, bool), state)
        rows = frontier.live()
        frontier.remove(rows[frontier.lower[rows] % 3 == 0])
        frontier.tidy()
    rows = frontier.live()
    expected = [v for v in range(500) if v % 3]
    np.testing.assert_array_equal(frontier.lower[rows], expected)
    np.testing.assert_array_equal(frontier.take_state(rows)["tag"], expected)
    np.testing.assert_array_equal(frontier.boxes(rows).centres[:, 0], np.array(expected) // 100)


def test_a_budget_at_the_start_of_a_round_keeps_the_bound():
    # The first round is evaluated, the second is stopped before any box:
    # its boxes keep their parents' bounds (and no state).
    truth, _ = grid_minimum(SHIFTS[0], 2)
    result = search(WavyProblem(SHIFTS[0], 2), rtol=0.0, atol=1e-9, max_evaluations=1, chunk=1)
    assert result.stop_reason == ["evaluation budget"] and result.evaluations == 1
    assert result.lower[0] <= truth
    assert len(result.frontier) == result.live_boxes == 4
    assert result.frontier_state["centre"].shape == (4, 2)


@pytest.mark.parametrize("option, value", [
    ("max_depth", -1), ("max_depth", 2.5), ("rtol", -1e-3), ("rtol", float("nan")), ("atol", float("nan")),
    ("atol", -1.0), ("time_limit", 0.0), ("time_limit", float("nan")), ("max_boxes", 0), ("max_evaluations", -1),
    ("batch", 0), ("chunk", 0), ("min_half_width", float("nan")), ("resolution", -1.0),
])
def test_nonsensical_options_are_refused_naming_the_parameter(option, value):
    problem = WavyProblem(SHIFTS[0], 1)
    with pytest.raises(ParameterError) as info:
        search(problem, **{"rtol": 0.0, "atol": 1e-3, option: value})
    assert info.value.parameter == option and str(info.value).startswith(f"{option}: must be")
    assert problem.calls == 0  # refused before any work


def test_a_spent_evaluation_budget_ends_the_search_at_once():
    # What a seed left of a caller's budget may be 0 (the callers refuse a budget of 0 themselves).
    problem = WavyProblem(SHIFTS[0], 1)
    result = search(problem, rtol=0.0, atol=1e-3, max_evaluations=0)
    assert result.stop_reason == ["evaluation budget"] and problem.calls == 0


class TimedOutHalf(WavyProblem):
    """Leaves the second half of every batch unevaluated (``NaN`` bounds), as a problem past its deadline does."""

    def evaluate(self, boxes, parent_state, incumbent, tolerance):
        result = super().evaluate(boxes, parent_state, incumbent, tolerance)
        if self.calls > 1:
            half = len(boxes) // 2
            result.lower[half:] = np.nan
            result.value[half:] = np.inf
            result.split = np.arange(len(boxes)) < half
        return result


def test_unevaluated_boxes_keep_their_parents_bound():
    truth, _ = grid_minimum(SHIFTS[0], 2)
    result = search(TimedOutHalf(SHIFTS[0], 2), rtol=0.0, atol=1e-3, max_evaluations=200, chunk=8)
    assert np.isfinite(result.lower[0]) and result.lower[0] <= truth + 1e-12
    assert not np.any(np.isnan(result.frontier_lower))


class SlowWavy(WavyProblem):
    """Five milliseconds per box (sleeping, so the timing holds on a busy machine), and a bound too
    weak to prune any box: every round splits all of them."""

    def evaluate(self, boxes, parent_state, incumbent, tolerance):
        time.sleep(0.005 * len(boxes))
        result = super().evaluate(boxes, parent_state, incumbent, tolerance)
        result.lower = result.value - 1e6
        return result


def test_a_chunk_that_would_overrun_the_deadline_is_cut():
    # Breadth first in 2-D: rounds of 1, 4, 16, 64 boxes take 0.43 s, and the fifth (256 boxes, one
    # chunk of 1000) would take 1.3 s more, far past a 0.6 s limit.
    start = time.perf_counter()
    result = search(SlowWavy(SHIFTS[0], 2), rtol=0.0, atol=0.0, time_limit=0.6, chunk=1000)
    elapsed = time.perf_counter() - start
    assert result.stop_reason == ["time limit"] and len(result.evaluations_per_round) == 5
    assert elapsed < 0.6 + 0.3


def _inside(points: np.ndarray, boxes: Boxes) -> np.ndarray:
    """``(points, boxes)`` mask: point i lies in box j (closed boxes)."""
    return np.all(np.abs(points[:, None, :] - boxes.centres[None]) <= boxes.half_widths[None] * (1 + 1e-12), axis=2)


def test_leaves_cover_the_domain_with_valid_bounds():
    """Every point is in a leaf whose bound is at most F there, or F there is at least the floor."""
    shift = SHIFTS[1]
    truth, _ = grid_minimum(shift, 2)
    retain = truth + 0.5
    result = search(WavyProblem(shift, 2), rtol=0.0, atol=1e-2, retain=retain)
    leaves = result.leaves
    assert len(leaves) and np.all(leaves.lower <= retain)
    assert np.isfinite(leaves.floor[0]) and leaves.floor[0] > retain
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (4000, 2))
    values = wavy(points, shift)
    inside = _inside(points, leaves.boxes)
    covered = inside.any(axis=1)
    assert covered.mean() < 1.0  # some of the domain was left under the floor
    assert np.all(values[~covered] >= leaves.floor[0] - 1e-12)
    for i in np.flatnonzero(covered):
        assert values[i] >= leaves.lower[inside[i]].max() - 1e-12
    # A leaf keeps its state; no leaf is one that was split.
    np.testing.assert_array_equal(leaves.state["centre"], leaves.boxes.centres)


def test_a_search_started_from_leaves_certifies_the_same_minimum_for_less():
    shift = SHIFTS[0]
    truth, _ = grid_minimum(shift, 2)
    coarse = search(WavyProblem(shift, 2), rtol=0.0, atol=0.3, retain=truth + 1.0)
    fresh = WavyProblem(shift, 2)
    direct = search(fresh, rtol=0.0, atol=1e-4)
    resumed_problem = WavyProblem(shift, 2)
    resumed = search(resumed_problem, rtol=0.0, atol=1e-4, start=coarse.leaves)
    assert resumed.certified[0] and direct.certified[0]
    assert resumed.lower[0] <= truth + 1e-12 and resumed.upper[0] <= truth + 1e-4 + wavy_rounding_bound(np.zeros((1, 2)))
    assert abs(resumed.upper[0] - direct.upper[0]) <= 1e-4
    assert resumed.evaluations < direct.evaluations


def test_the_floor_of_a_start_enters_the_lower_bound():
    """Leaves whose floor is below every leaf: the search's bound cannot pass the floor."""
    shift = SHIFTS[2]
    truth, _ = grid_minimum(shift, 2)
    coarse = search(WavyProblem(shift, 2), rtol=0.0, atol=0.3, retain=truth + 1.0)
    low = truth - 0.25
    leaves = coarse.leaves
    leaves.floor = np.array([low])
    resumed = search(WavyProblem(shift, 2), rtol=0.0, atol=1e-4, start=leaves)
    assert resumed.lower[0] <= low
    assert not resumed.certified[0] or resumed.upper[0] - low <= 1e-4


def test_a_start_with_no_leaves_keeps_its_floor():
    """Every box above ``retain``: no leaves, and a search started from them reports the floor, not more."""
    shift = SHIFTS[0]
    truth, _ = grid_minimum(shift, 2)
    coarse = search(WavyProblem(shift, 2), rtol=0.0, atol=0.3, retain=-1e9)
    assert len(coarse.leaves) == 0 and coarse.leaves.floor[0] <= truth + 1e-12
    problem = WavyProblem(shift, 2)
    resumed = search(problem, rtol=0.0, atol=1e-4, start=coarse.leaves)
    assert problem.calls == 0
    assert resumed.lower[0] == coarse.leaves.floor[0] and not resumed.certified[0]
