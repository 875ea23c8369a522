r"""One branch-and-bound engine over boxes of any dimension, shared by every solver.

A *problem* minimises a function ``F`` over a box of ``R^D`` (rotation
angles, exponential coordinates, translations, transformation parameters).
It supplies the boxes to start from, how to evaluate a batch of boxes (a
certified lower bound and a feasible value for each) and, optionally, which
boxes are outside its domain; the engine does the rest: the frontier, the
incumbent, the certified lower bound, pruning, parking, splitting, budgets
and the stopping rule.  Rigid-bijective qBnB, closest-point fitting, partial
matching and RPM-HTB are all problems of this one loop.

Bounds.  ``evaluate`` returns for each box ``B`` a number ``lower(B)`` that
is at most the minimum of ``F`` over ``B`` *whenever ``B`` contains a global
minimiser* (a quasi-lower bound, Dym & Kovalsky 2019; a true lower bound on
``B`` qualifies too), and a value ``value(B)`` of ``F`` at some feasible
point found while evaluating it (``inf`` if none was computed).  Because the live and parked boxes
always cover every global minimiser that has not been ruled out, and a box
containing a minimiser ``x*`` has ``lower(B) <= F(x*)``,

.. math:: \mathrm{lb} = \min_{B \text{ live or parked}} \mathrm{lower}(B) \le F^*,

a certified lower bound, and ``ub = min value`` is an upper bound.  A box
with ``lower(B) > ub`` holds no global minimiser and is discarded.  A box
with ``ub - tol(ub) < lower(B) <= ub`` is *parked*: its bound is kept in
``lb`` and it is never split, since certification does not need it refined
(``u - tol(u)`` does not decrease with ``u`` for ``rtol < 1``, so it stays
settled for every later, smaller incumbent).  The search stops when
``ub - lb <= tol(ub) = max(atol, rtol * ub)``: certified.

Groups.  A problem may run ``G`` independent searches together (each box
carries its group): one incumbent, lower bound and stopping test per group,
all advanced by the same rounds, so a problem whose evaluation itself is a
small search (the translations under each rotation of a closest-point fit)
evaluates its inner searches vectorised, many at a time.  A group can also
stop once its lower bound exceeds ``stop_above`` (its caller's question is
decided).

Selection.  ``"breadth"`` splits every live box each round (one round is
one depth; Dym & Kovalsky's Algorithm 1).  ``"best"`` splits the ``batch``
live boxes of lowest lower bound (Lian & Zuo's Algorithm 1 with
``batch=1``).  Splitting is ``"all"`` (``2^D`` children halving every edge,
for cubes) or ``"longest"`` (two children bisecting the longest edge).

Budgets.  ``max_evaluations`` (as counted by the problem), ``time_limit``
(seconds), ``max_boxes`` (live boxes, which bounds memory) and
``max_depth`` end the search uncertified.  The deadline is checked before
every chunk, and a chunk that would run past it at the last chunk's rate
is cut to what fits, so the limit is kept to about one box's evaluation
(a problem may also stop inside a chunk, see :class:`Evaluation`).  Boxes
whose edges are all below ``min_half_width`` are not split, and a group
whose gap is below
``resolution`` (the precision of the problem's own bounds) stops, both
with the reason ``"resolution"``.  When a budget stops a
round half way, the boxes not yet evaluated keep their parent's lower
bound, which is valid for them (the parent contained them).  The
evaluation budget and the deadline are a :class:`Budget` (the one place a
``time_limit`` becomes a deadline), which a solver may share with the
search; a problem that spends it itself (``spends_budget``, the fragment
fit's rotation search, whose boxes are counted in another unit) is neither
cut nor stopped by it, and the search only reports its reason.

Inherited frontiers.  A search may hand its *leaves* to another one
(``retain``, :class:`Leaves`): every box of its final partition that was
not split, live, parked or discarded, whose bound is at most ``retain``,
with that bound and its state, and per group the smallest bound of the
ones above ``retain`` (the ``floor``).  A search given ``start=leaves``
begins from those boxes instead of the problem's roots: they are
evaluated as the children of their own rows (``parent_state`` is the
leaves' state, so a problem can keep a bound it carries there), a box
left unevaluated keeps its leaf's bound, and the floor enters each group's
lower bound as a parked box would.  The leaves and the boxes left out
(each bounded below by the floor) cover the domain, so the start is valid
whenever each leaf's bound, and the floor, still bound what they covered
for the new search: the caller's claim (a nested search's outer cube
inherits its parent's inner leaves, whose bounds hold on every sub-cube;
see the fragment fit).

Determinism.  Boxes are evaluated in a fixed order in fixed-size chunks,
and the incumbent is updated between chunks, so the result depends only on
the inputs and options (not on threads inside ``evaluate``); only a chunk
cut short by a deadline about to pass depends on the machine's speed, as
every result stopped by a time limit does.

Cost.  ``O(m D)`` bookkeeping per round for ``m`` live boxes, plus the
problem's evaluations; memory ``O(m (D + s))`` for ``s`` numbers of state
per box.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from itertools import product
from typing import Protocol

import numpy as np

from morphoalign.errors import ParameterError
from morphoalign.registration.result import STOP_REASONS, tolerance_of

SELECTIONS = ("breadth", "best")
SPLITS = ("all", "longest")

#: Stop reason of a group whose lower bound passed its ``stop_above``.
DECIDED = "decided"


#: What each search option must be: ``(test, words)``; ``None`` (no budget) always passes.
_OPTION_RULES = {
    "rtol": (lambda v: 0.0 <= v < np.inf, "a finite non-negative number"),
    "atol": (lambda v: 0.0 <= v < np.inf, "a finite non-negative number"),
    "resolution": (lambda v: 0.0 <= v < np.inf, "a finite non-negative number"),
    "min_half_width": (lambda v: 0.0 <= v < np.inf, "a finite non-negative number"),
    "time_limit": (lambda v: v > 0.0, "a positive number of seconds"),
    "max_evaluations": (lambda v: v >= 1 and v == int(v), "a whole number at least 1"),
    "evaluations_left": (lambda v: v >= 0 and v == int(v), "a whole number at least 0"),
    "max_boxes": (lambda v: v >= 1 and v == int(v), "a whole number at least 1"),
    "batch": (lambda v: v >= 1 and v == int(v), "a whole number at least 1"),
    "chunk": (lambda v: v >= 1 and v == int(v), "a whole number at least 1"),
    "max_depth": (lambda v: v >= 0 and v == int(v), "a whole number at least 0"),
    "max_lookups": (lambda v: v >= 1 and v == int(v), "a whole number at least 1"),
    "workers": (lambda v: v >= 1 and v == int(v), "a whole number at least 1"),
}

#: The parameter an internal rule speaks for.
_NAMES = {"evaluations_left": "max_evaluations"}


def check_search_options(**options) -> None:
    """Raise :class:`~morphoalign.errors.ParameterError` naming the first nonsensical search option.

    Every solver's budgets and tolerances pass through here before any work,
    with the caller's parameter names: ``rtol``, ``atol``, ``resolution``
    and ``min_half_width`` must be finite and ``>= 0``; ``time_limit``
    ``> 0`` (``inf`` means none); ``max_evaluations``, ``max_boxes``,
    ``batch`` and ``chunk`` whole numbers ``>= 1``; ``max_depth`` a whole
    number ``>= 0``; ``evaluations_left`` (what a seed left of a
    ``max_evaluations``, reported under that name) a whole number ``>= 0``.
    ``NaN`` fails every rule (each is a comparison, false
    for ``NaN``); ``None`` means no budget and passes.  ``atol`` and
    ``resolution`` may be arrays (one value per group), checked entrywise.
    """
    for name, value in options.items():
        if value is None:
            continue
        test, words = _OPTION_RULES[name]
        name = _NAMES.get(name, name)
        try:
            values = np.asarray(value, dtype=np.float64).reshape(-1)
            ok = bool(len(values)) and all(test(float(v)) for v in values)
        except (TypeError, ValueError, OverflowError):
            ok = False
        if not ok:
            raise ParameterError(name, f"must be {words}, not {value!r}")


@dataclass
class Boxes:
    """A batch of axis-aligned boxes (rows).

    Attributes
    ----------
    centres : ndarray, shape (m, D)
    half_widths : ndarray, shape (m, D)
        Half the edge length along each axis (a cube when all are equal).
    group : ndarray of int64, shape (m,)
        Which of the problem's independent searches the box belongs to.
    component : ndarray of int64, shape (m,)
        A problem-defined label inherited by the children (e.g. which
        component of ``O(d)`` the box parametrises).
    depth : ndarray of int64, shape (m,)
        Number of splits from the root box.
    parent : ndarray of int64, shape (m,)
        Row of the parents' state this box was split from, ``-1`` for roots.
    """

    centres: np.ndarray
    half_widths: np.ndarray
    group: np.ndarray
    component: np.ndarray
    depth: np.ndarray
    parent: np.ndarray

    def __len__(self) -> int:
        return int(self.centres.shape[0])

    def take(self, index) -> "Boxes":
        """The rows ``index`` (an index array, mask or slice)."""
        return Boxes(self.centres[index], self.half_widths[index], self.group[index],
                     self.component[index], self.depth[index], self.parent[index])

    @classmethod
    def roots(cls, centres, half_widths, *, group=None, component=None) -> "Boxes":
        """Root boxes (depth 0, no parent); ``group`` and ``component`` default to 0."""
        centres = np.atleast_2d(np.asarray(centres, dtype=np.float64))
        m = len(centres)
        half_widths = np.broadcast_to(np.asarray(half_widths, dtype=np.float64), centres.shape).copy()
        group = np.zeros(m, np.int64) if group is None else np.asarray(group, dtype=np.int64).reshape(m)
        component = np.zeros(m, np.int64) if component is None else np.asarray(component, dtype=np.int64).reshape(m)
        return cls(centres.copy(), half_widths, group, component, np.zeros(m, np.int64), np.full(m, -1, np.int64))


@dataclass
class Evaluation:
    """What a problem learnt about a batch of ``m`` boxes.

    Attributes
    ----------
    lower : ndarray, shape (m,)
        Certified (quasi-)lower bound of each box (see the module docstring);
        ``NaN`` for a box the problem left unevaluated (its deadline passed
        inside the batch): the box keeps its parent's bound.
    value : ndarray, shape (m,)
        ``F`` at a feasible point found while evaluating each box (not
        necessarily inside it; ``inf`` when none); used only as an incumbent.
    state : dict of str -> ndarray
        Per-box arrays (leading dimension ``m``): what the children are
        warm-started from and what reconstructs the solution of ``value``.
    evaluations : int
        Work done, in the problem's unit (counted against ``max_evaluations``).
    split : ndarray of bool, shape (m,), optional
        False for boxes that must not be split (the problem decided them);
        such a box is kept only for its bound.
    screened : int
        Boxes decided without a full evaluation (for statistics).
    """

    lower: np.ndarray
    value: np.ndarray
    state: dict[str, np.ndarray] = field(default_factory=dict)
    evaluations: int = 0
    split: np.ndarray | None = None
    screened: int = 0


class Problem(Protocol):
    """What :func:`search` needs from a problem (see the module docstring)."""

    dimension: int
    groups: int

    def roots(self) -> Boxes: ...

    def evaluate(self, boxes: Boxes, parent_state: dict[str, np.ndarray], incumbent: np.ndarray,
                 tolerance: np.ndarray) -> Evaluation: ...


@dataclass
class Budget:
    """What a search may spend: evaluations (in the problem's unit) and time (a ``time.perf_counter()`` deadline).

    :meth:`start` is the one place a ``time_limit`` becomes a deadline; a
    solver that searches in several steps (a seed, the search, an inner
    search per box) shares one budget between them.  Once spent it stays
    spent (:attr:`reason`), the evaluation budget checked before the time.
    """

    max_evaluations: int | None = None
    deadline: float | None = None
    spent: int = 0
    reason: str = ""

    @classmethod
    def start(cls, *, time_limit: float | None = None, deadline: float | None = None,
              max_evaluations: int | None = None, now: float | None = None) -> "Budget":
        """A budget of ``max_evaluations`` ending at ``now + time_limit`` or ``deadline``, the earlier."""
        if time_limit is not None:
            now = time.perf_counter() if now is None else now
            deadline = now + time_limit if deadline is None else min(deadline, now + time_limit)
        return cls(max_evaluations=max_evaluations, deadline=deadline)

    def spend(self, evaluations: int) -> None:
        self.spent += int(evaluations)

    def left(self) -> int | None:
        """Evaluations left (None: no evaluation budget)."""
        return None if self.max_evaluations is None else max(self.max_evaluations - self.spent, 0)

    def exhausted(self) -> bool:
        """True once the evaluation budget is spent or the deadline passed (and from then on)."""
        if not self.reason:
            if self.max_evaluations is not None and self.spent >= self.max_evaluations:
                self.reason = "evaluation budget"
            elif self.deadline is not None and time.perf_counter() > self.deadline:
                self.reason = "time limit"
        return bool(self.reason)


@dataclass
class SearchResult:
    """Outcome of :func:`search`, per group (arrays of length ``G``).

    Attributes
    ----------
    upper, lower : ndarray, shape (G,)
        Best value found and certified lower bound (``lower <= upper`` once
        a value was found; ``upper`` is ``inf`` for a group with none).
    certified : ndarray of bool, shape (G,)
        ``upper - lower <= max(atol, rtol * upper)``.
    stop_reason : list of str
        Per group: one of :data:`morphoalign.registration.result.STOP_REASONS`
        or :data:`DECIDED`.
    best_state : dict of str -> ndarray
        The state row of each group's best value (leading dimension ``G``;
        rows of groups without a value are zeros).
    best_centre : ndarray, shape (G, D)
        Centre of the box whose evaluation gave ``upper``.
    best_component : ndarray of int64, shape (G,)
    evaluations : int
        Total, in the problem's unit.
    screened : int
    evaluations_per_round : list of int
    history : list of (int, ndarray, ndarray)
        ``(evaluations so far, upper, lower)`` after each round.
    rounds : int
    live_boxes : int
        Boxes alive when the search stopped (not counting parked ones).
    frontier : Boxes
        Those boxes, with ``frontier_lower`` and ``frontier_state`` (e.g. to
        polish the incumbent from the most promising ones).
    """

    upper: np.ndarray
    lower: np.ndarray
    certified: np.ndarray
    stop_reason: list[str]
    best_state: dict[str, np.ndarray]
    best_centre: np.ndarray
    best_component: np.ndarray
    evaluations: int
    screened: int
    evaluations_per_round: list[int]
    history: list[tuple[int, np.ndarray, np.ndarray]]
    rounds: int
    live_boxes: int
    frontier: Boxes | None = None
    frontier_lower: np.ndarray | None = None
    frontier_state: dict[str, np.ndarray] = field(default_factory=dict)
    #: What each round spent of the budget (the problem's own spending for a ``spends_budget`` problem).
    spent_per_round: list[int] = field(default_factory=list)
    #: The partition's boxes with bounds at most ``retain`` (None when not asked for).
    leaves: Leaves | None = None


@dataclass
class Leaves:
    """The unsplit boxes a search left, each with its bound and state (:func:`search`'s ``retain`` and ``start``).

    Attributes
    ----------
    boxes : Boxes
        Every box of the final partition with ``lower <= retain`` of its group
        (live, parked or discarded), in a fixed order.
    lower : ndarray, shape (m,)
    state : dict of str -> ndarray
        Their state rows (leading dimension ``m``).
    floor : ndarray, shape (G,)
        Per group, the smallest bound of the boxes left out (``inf`` when none):
        the part of the domain the leaves do not cover is bounded below by it.
    """

    boxes: Boxes
    lower: np.ndarray
    state: dict[str, np.ndarray]
    floor: np.ndarray

    def __len__(self) -> int:
        return len(self.boxes)


def split_boxes(boxes: Boxes, rule: str) -> Boxes:
    """Children of every box, parent-major; ``children.parent`` indexes ``boxes``.

    ``"all"``: the ``2^D`` boxes halving every edge; ``"longest"``: the two
    halves along the longest edge (the first such axis on ties).
    """
    m, d = boxes.centres.shape
    if rule == "all":
        offsets = np.array(list(product((-1.0, 1.0), repeat=d)))
        k = len(offsets)
        half = 0.5 * boxes.half_widths
        centres = (boxes.centres[:, None, :] + half[:, None, :] * offsets[None]).reshape(-1, d)
        half_widths = np.repeat(half, k, axis=0)
    elif rule == "longest":
        k = 2
        axis = np.argmax(boxes.half_widths, axis=1)
        half_widths = boxes.half_widths.copy()
        rows = np.arange(m)
        half_widths[rows, axis] *= 0.5
        step = np.zeros((m, d))
        step[rows, axis] = half_widths[rows, axis]
        centres = np.stack([boxes.centres - step, boxes.centres + step], axis=1).reshape(-1, d)
        half_widths = np.repeat(half_widths, k, axis=0)
    else:
        raise ValueError(f"unknown split {rule!r}; choose one of {', '.join(SPLITS)}")
    return Boxes(centres, half_widths, np.repeat(boxes.group, k), np.repeat(boxes.component, k),
                 np.repeat(boxes.depth + 1, k), np.repeat(np.arange(m, dtype=np.int64), k))


class Frontier:
    """The live boxes of a search: geometry, bound, whether each may be split, and each one's state.

    Rows live in arrays that grow geometrically; removed rows are only marked
    dead and are compacted away once they make up half of the arrays.  A
    round therefore costs ``O(live boxes)`` of vectorised bookkeeping plus
    copying the state of the boxes it adds or splits, never a copy of the
    whole frontier's state (which matters for best-first searches, whose
    rounds split one box of a large frontier).
    """

    _FIELDS = ("centres", "half_widths", "group", "component", "depth", "parent", "lower", "split", "evaluated",
               "alive")

    def __init__(self, dimension: int):
        self.size = 0
        self.dead = 0
        self.centres = np.zeros((0, dimension))
        self.half_widths = np.zeros((0, dimension))
        self.group = np.zeros(0, dtype=np.int64)
        self.component = np.zeros(0, dtype=np.int64)
        self.depth = np.zeros(0, dtype=np.int64)
        self.parent = np.zeros(0, dtype=np.int64)
        self.lower = np.zeros(0)
        self.split = np.zeros(0, dtype=bool)
        self.evaluated = np.zeros(0, dtype=bool)
        self.alive = np.zeros(0, dtype=bool)
        self.state: dict[str, np.ndarray] = {}

    def live(self) -> np.ndarray:
        """Rows of the live boxes, in the order they were added."""
        return np.flatnonzero(self.alive[: self.size])

    def boxes(self, rows) -> Boxes:
        return Boxes(self.centres[rows], self.half_widths[rows], self.group[rows], self.component[rows],
                     self.depth[rows], self.parent[rows])

    def take_state(self, rows) -> dict[str, np.ndarray]:
        return {key: value[rows] for key, value in self.state.items()}

    def append(self, boxes: Boxes, lower: np.ndarray, split: np.ndarray, evaluated: np.ndarray,
               state: dict[str, np.ndarray]) -> None:
        m = len(boxes)
        if not m:
            return
        if self.size == 0 and not self.state and state:
            self.state = {key: np.zeros((0,) + v.shape[1:], dtype=v.dtype) for key, v in state.items()}
        self._reserve(m)
        rows = slice(self.size, self.size + m)
        self.centres[rows] = boxes.centres
        self.half_widths[rows] = boxes.half_widths
        self.group[rows] = boxes.group
        self.component[rows] = boxes.component
        self.depth[rows] = boxes.depth
        self.parent[rows] = boxes.parent
        self.lower[rows] = lower
        self.split[rows] = split
        self.evaluated[rows] = evaluated
        self.alive[rows] = True
        for key, value in self.state.items():
            # Boxes a budget stopped before evaluation carry no state: zeros.
            value[rows] = state[key] if key in state else 0
        self.size += m

    def remove(self, rows) -> None:
        """Mark rows dead (row numbers of the others stay valid until :meth:`tidy`)."""
        rows = np.asarray(rows, dtype=np.int64)
        self.alive[rows] = False
        self.dead += len(rows)

    def tidy(self) -> None:
        """Compact the arrays once dead rows are half of them (renumbers the live rows)."""
        if self.dead > 64 and 2 * self.dead > self.size:
            self._compact()

    def _reserve(self, extra: int) -> None:
        need = self.size + extra
        capacity = len(self.lower)
        if need <= capacity:
            return
        capacity = max(need, 2 * capacity, 64)
        for name in self._FIELDS:
            setattr(self, name, _grown(getattr(self, name), capacity, self.size))
        self.state = {key: _grown(value, capacity, self.size) for key, value in self.state.items()}

    def _compact(self) -> None:
        rows = self.live()
        for name in self._FIELDS:
            array = getattr(self, name)
            array[: len(rows)] = array[rows]
        for value in self.state.values():
            value[: len(rows)] = value[rows]
        self.alive[len(rows): self.size] = False
        self.size = len(rows)
        self.dead = 0


def _grown(array: np.ndarray, capacity: int, used: int) -> np.ndarray:
    out = np.zeros((capacity,) + array.shape[1:], dtype=array.dtype)
    out[:used] = array[:used]
    return out


def _group_min(values: np.ndarray, group: np.ndarray, groups: int) -> np.ndarray:
    out = np.full(groups, np.inf)
    if len(values):
        np.minimum.at(out, group, values)
    return out


def search(problem: Problem, *, rtol: float = 1e-4, atol=0.0, max_evaluations: int | None = None,
           time_limit: float | None = None, deadline: float | None = None, max_boxes: int | None = None,
           max_depth: int | None = None, min_half_width: float = 0.0, selection: str = "breadth",
           split: str = "all", batch: int = 1, chunk: int = 256, park: bool = True, resolution=0.0,
           stop_above=None, retain=None, start: Leaves | None = None,
           incumbent=None, incumbent_state: dict[str, np.ndarray] | None = None,
           budget: Budget | None = None) -> SearchResult:
    """Minimise a problem's ``F`` by branch and bound over boxes (see the module docstring).

    Parameters
    ----------
    problem : Problem
        ``dimension`` ``D``, ``groups`` ``G``, ``roots()``, ``evaluate(...)``
        and optionally ``admissible(boxes) -> bool mask`` (boxes to keep
        after a split) and ``polish(values, state, group) -> (values, state,
        evaluations)`` (called once per round with each group's best state
        of the round, e.g. for a local refinement of the incumbent).
    rtol : float
        Relative tolerance on ``ub - lb``.
    atol : float or ndarray, shape (G,)
        Absolute tolerance (per group), in the units of ``F``.
    max_evaluations : int, optional
        Budget in the problem's evaluation unit.
    time_limit : float, optional
        Seconds from the call; ``deadline`` (a ``time.perf_counter()``
        value) is the same as an absolute time.  The earlier one counts.
    max_boxes : int, optional
        Largest number of live boxes; the search stops (``"box limit"``)
        rather than hold more.
    max_depth : int, optional
        Boxes at this depth are not split; the search stops (``"max depth"``)
        when no live box can be split.
    min_half_width : float
        Boxes whose half-widths are all below this are not split (``"resolution"``).
    selection : {"breadth", "best"}
    split : {"all", "longest"}
    batch : int
        Boxes split per round with ``selection="best"``.
    chunk : int
        Boxes per call of ``evaluate`` (budgets and the incumbent are
        checked between calls).
    park : bool
        Park settled boxes (keep only their bound) instead of splitting them.
    resolution : float or ndarray, shape (G,)
        A group whose gap ``ub - lb`` is at most this (but above its
        tolerance) stops with ``"resolution"``: its bounds are not precise
        enough to close the gap further.
    stop_above : float or ndarray, shape (G,), optional
        A group stops (``"decided"``) once its lower bound exceeds this.
    retain : float or ndarray, shape (G,), optional
        Return the :class:`Leaves` of the search: every unsplit box whose
        bound is at most this (per group), whatever became of it.
    start : Leaves, optional
        Begin from these boxes (a partition of what is not ruled out, with
        their bounds, state and floor) instead of ``problem.roots()``; see
        "Inherited frontiers" in the module docstring.
    incumbent : float or ndarray, shape (G,), optional
        Known values of ``F`` (upper bounds) to start from; with
        ``incumbent_state`` holding their state rows (leading dimension ``G``).
    budget : Budget, optional
        A budget shared with the caller, instead of ``max_evaluations``,
        ``time_limit`` and ``deadline``.  A problem with ``spends_budget =
        True`` spends it itself (its evaluations are in another unit) and
        keeps every box's bound when it runs out: the search then neither
        spends, cuts nor stops on it, and only reports its reason.

    Returns
    -------
    SearchResult

    Raises
    ------
    ParameterError
        A nonsensical tolerance or budget (:func:`check_search_options`).
    """
    # max_evaluations may be 0 here: a solver passes what its seed left of the caller's budget.
    check_search_options(rtol=rtol, atol=atol, time_limit=time_limit, max_boxes=max_boxes, max_depth=max_depth,
                         min_half_width=min_half_width, batch=batch, chunk=chunk, resolution=resolution,
                         evaluations_left=max_evaluations)
    if selection not in SELECTIONS:
        raise ValueError(f"unknown selection {selection!r}; choose one of {', '.join(SELECTIONS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    called = time.perf_counter()
    if budget is None:
        budget = Budget.start(time_limit=time_limit, deadline=deadline, max_evaluations=max_evaluations, now=called)
    deadline = budget.deadline
    # A problem that spends the budget itself is neither cut nor stopped by it here.
    engine_spends = not getattr(problem, "spends_budget", False)
    G = int(problem.groups)
    D = int(problem.dimension)
    atol = np.broadcast_to(np.asarray(atol, dtype=np.float64), (G,)).copy()
    resolution = np.broadcast_to(np.asarray(resolution, dtype=np.float64), (G,)).copy()
    stop_above = None if stop_above is None else np.broadcast_to(np.asarray(stop_above, np.float64), (G,)).copy()
    admissible = getattr(problem, "admissible", None)
    polish = getattr(problem, "polish", None)

    upper = np.full(G, np.inf) if incumbent is None else np.broadcast_to(
        np.asarray(incumbent, dtype=np.float64), (G,)).copy()
    best_state: dict[str, np.ndarray] = {} if incumbent_state is None else {
        k: np.array(v) for k, v in incumbent_state.items()}
    best_centre = np.full((G, D), np.nan)
    best_component = np.full(G, -1, dtype=np.int64)
    lower = np.full(G, -np.inf)
    parked = np.full(G, np.inf)
    done = np.zeros(G, dtype=bool)
    reasons = [""] * G
    evaluations = 0
    screened = 0
    per_round: list[int] = []
    spent_per_round: list[int] = []
    history: list[tuple[int, np.ndarray, np.ndarray]] = []
    budget_reason = ""
    seconds_per_box = 0.0  # of the last chunk: cuts a chunk that would overrun the deadline

    frontier = Frontier(D)
    retain = None if retain is None else np.broadcast_to(np.asarray(retain, np.float64), (G,)).copy()
    kept: list[tuple[Boxes, np.ndarray, dict[str, np.ndarray]]] = []
    floor = np.full(G, np.inf)
    if start is None:
        pending = problem.roots()
        if admissible is not None and len(pending):
            pending = pending.take(np.asarray(admissible(pending), dtype=bool))
        pending_parent_lower = np.full(len(pending), -np.inf)
        parent_state: dict[str, np.ndarray] = {}
    else:
        # The leaves are evaluated as the children of their own rows.
        b = start.boxes
        pending = Boxes(b.centres, b.half_widths, b.group, b.component, b.depth, np.arange(len(b), dtype=np.int64))
        pending_parent_lower = np.asarray(start.lower, dtype=np.float64).copy()
        parent_state = dict(start.state)
        floor = np.minimum(floor, start.floor)
        parked = np.minimum(parked, start.floor)

    def keep_leaves(rows: np.ndarray) -> None:
        # Unsplit boxes leaving the frontier: kept as leaves, or under the floor.
        if retain is None or not len(rows):
            return
        lows, groups = frontier.lower[rows], frontier.group[rows]
        inside = lows <= retain[groups]
        if inside.any():
            kept.append((frontier.boxes(rows[inside]), lows[inside], frontier.take_state(rows[inside])))
        if not inside.all():
            np.minimum.at(floor, groups[~inside], lows[~inside])

    def adopt(values: np.ndarray, state: dict[str, np.ndarray], boxes: Boxes) -> None:
        # Per group, the best new value replaces the incumbent if lower
        # (first minimiser on ties: deterministic).
        nonlocal best_state
        if not np.any(values < upper[boxes.group]):
            return  # the common case, without the sort below
        for k in _group_argmin(values, boxes.group, G):
            g = boxes.group[k]
            if values[k] < upper[g]:
                upper[g] = values[k]
                best_centre[g] = boxes.centres[k]
                best_component[g] = boxes.component[k]
                if not best_state:
                    best_state = {key: np.zeros((G,) + v.shape[1:], dtype=v.dtype) for key, v in state.items()}
                for key, v in state.items():
                    best_state[key][g] = v[k]

    def stop_groups(mask: np.ndarray, reason: str) -> None:
        for g in np.flatnonzero(mask & ~done):
            done[g], reasons[g] = True, reason

    while True:
        # -- evaluate the pending boxes, chunk by chunk ---------------------
        m = len(pending)
        new_lower = pending_parent_lower.copy()
        new_value = np.full(m, np.inf)
        new_split = np.zeros(m, dtype=bool)
        chunk_states: list[dict[str, np.ndarray]] = []
        kept_rows: list[np.ndarray] = []
        evaluated = 0
        round_evaluations = 0
        spent_before = budget.spent
        while evaluated < m:
            if engine_spends and budget.exhausted():
                budget_reason = budget.reason
                break
            size = min(chunk, m - evaluated)
            if engine_spends and budget.max_evaluations is not None:
                size = min(size, budget.left())
            if engine_spends and deadline is not None and seconds_per_box > 0.0:
                # A chunk that would run past the deadline is cut to what fits (one box at least).
                fits = int((deadline - time.perf_counter()) / seconds_per_box)
                size = max(1, min(size, fits))
            rows = slice(evaluated, evaluated + size)
            boxes = pending.take(rows)
            began = time.perf_counter()
            result = problem.evaluate(boxes, parent_state, upper.copy(), tolerance_of(upper, rtol, atol))
            seconds_per_box = (time.perf_counter() - began) / size
            # NaN: a box the problem did not get to before the deadline keeps its parent's bound.
            new_lower[rows] = np.where(np.isnan(result.lower), new_lower[rows], result.lower)
            new_value[rows] = result.value
            new_split[rows] = True if result.split is None else result.split
            evaluations += int(result.evaluations)
            round_evaluations += int(result.evaluations)
            if engine_spends:
                budget.spend(result.evaluations)
            screened += int(result.screened)
            adopt(result.value, result.state, boxes)
            if retain is None:
                # A box already above its group's incumbent is pruned below without being read again
                # (no leaves are kept): its state is not stored.
                alive_here = ~(new_lower[rows] > upper[boxes.group])
                kept_rows.append(np.flatnonzero(alive_here) + evaluated)
                chunk_states.append({key: value[alive_here] for key, value in result.state.items()}
                                    if not alive_here.all() else result.state)
            else:
                kept_rows.append(np.arange(evaluated, evaluated + size))
                chunk_states.append(result.state)
            evaluated += size
        kept_rows.append(np.arange(evaluated, m))
        stored = np.concatenate(kept_rows)
        new_state = _stack_states(chunk_states, m - evaluated)
        if polish is not None and evaluated:
            values = new_value[stored[stored < evaluated]]
            groups_here = pending.group[stored[stored < evaluated]]
            best_rows = _group_argmin(values, groups_here, G)
            if len(best_rows):
                polished = polish(values[best_rows], {k: v[best_rows] for k, v in new_state.items()},
                                  groups_here[best_rows])
                if polished is not None:
                    p_values, p_state, p_evaluations = polished
                    evaluations += int(p_evaluations)
                    round_evaluations += int(p_evaluations)
                    if engine_spends:
                        budget.spend(p_evaluations)
                    adopt(np.asarray(p_values, dtype=np.float64), p_state,
                          pending.take(stored[stored < evaluated][best_rows]))
        per_round.append(round_evaluations)
        spent_per_round.append(budget.spent - spent_before)
        frontier.tidy()
        frontier.append(pending.take(stored), new_lower[stored], new_split[stored], stored < evaluated, new_state)

        # -- the bound of every group after this round ----------------------
        rows = frontier.live()
        lows, groups = frontier.lower[rows], frontier.group[rows]
        frontier_lower = np.minimum(_group_min(lows, groups, G), parked)
        # A group without boxes has ruled out everything but its incumbent;
        # the bound of a group that has stopped stays as it was.
        lower = np.where(done, lower, np.maximum(lower, np.minimum(frontier_lower, upper)))
        history.append((evaluations, upper.copy(), lower.copy()))
        tolerance = tolerance_of(upper, rtol, atol)
        with np.errstate(invalid="ignore"):
            stop_groups(np.isfinite(upper) & (upper - lower <= tolerance), "certified")
            stop_groups(np.isfinite(upper) & (upper - lower <= resolution), "resolution")
        if stop_above is not None:
            stop_groups(lower > stop_above, DECIDED)
        if budget_reason or evaluated < m or done.all():
            break

        # -- prune, park and choose the boxes to split ------------------------
        bound = upper[groups]
        alive = (lows <= bound) & ~done[groups]
        with np.errstate(invalid="ignore"):
            settled = alive & (lows > bound - tolerance[groups]) & park
        if settled.any():
            np.minimum.at(parked, groups[settled], lows[settled])
        keep = alive & ~settled
        keep_leaves(rows[~keep])
        frontier.remove(rows[~keep])
        rows, lows, groups = rows[keep], lows[keep], groups[keep]
        deep = np.zeros(len(rows), dtype=bool) if max_depth is None else frontier.depth[rows] >= max_depth
        fine = np.zeros(len(rows), dtype=bool) if min_half_width <= 0 else \
            np.max(frontier.half_widths[rows], axis=1) < min_half_width
        splittable = frontier.split[rows] & frontier.evaluated[rows] & ~deep & ~fine
        if selection == "best":
            # The lowest box holds the group's bound: once it cannot be split
            # the bound cannot rise, and splitting the others would only
            # refine boxes that certification does not need.
            lowest = _group_argmin(lows, groups, G)
            blocked = lowest[~splittable[lowest]]
            stop_groups(np.isin(np.arange(G), groups[blocked[deep[blocked]]]), "max depth")
            stop_groups(np.isin(np.arange(G), groups[blocked]), "resolution")
            if done.all():
                break
            splittable &= ~done[groups]
        candidates = np.flatnonzero(splittable)
        if selection == "best" and len(candidates) > batch:
            order = np.lexsort((candidates, lows[candidates]))
            candidates = np.sort(candidates[order[:batch]])
        if not len(candidates):
            # Nothing can be refined: the remaining gap is what the depth
            # limit or the resolution allows.
            stop_groups(np.isin(np.arange(G), groups[deep]), "max depth")
            stop_groups(np.ones(G, dtype=bool), "resolution")
            break
        selected = rows[candidates]
        children = split_boxes(frontier.boxes(selected), split)
        if admissible is not None and len(children):
            children = children.take(np.asarray(admissible(children), dtype=bool))
        if max_boxes is not None and len(rows) - len(selected) + len(children) > max_boxes:
            budget_reason = "box limit"
            break
        parent_state = frontier.take_state(selected)
        pending_parent_lower = frontier.lower[selected][children.parent]
        frontier.remove(selected)
        pending = children

    if not engine_spends:
        budget_reason = budget_reason or budget.reason
    for g in range(G):
        if not done[g]:
            reasons[g] = budget_reason or "resolution"
    certified = np.array([r == "certified" for r in reasons])
    rows = frontier.live()
    keep_leaves(rows)
    leaves = None if retain is None else _gather_leaves(kept, floor, D)
    rows = rows[frontier.lower[rows] <= upper[frontier.group[rows]]]
    assert all(r in STOP_REASONS or r == DECIDED for r in reasons)
    return SearchResult(upper=upper, lower=lower, certified=certified, stop_reason=reasons,
                        best_state=best_state, best_centre=best_centre, best_component=best_component,
                        evaluations=evaluations, screened=screened, evaluations_per_round=per_round,
                        history=history, rounds=len(per_round), live_boxes=len(rows),
                        frontier=frontier.boxes(rows), frontier_lower=frontier.lower[rows],
                        frontier_state=frontier.take_state(rows), spent_per_round=spent_per_round,
                        leaves=leaves)


def _gather_leaves(kept: list, floor: np.ndarray, dimension: int) -> Leaves:
    """One :class:`Leaves` from the batches kept, ordered by group (stable: fixed order within a group)."""
    if not kept:
        empty = Boxes.roots(np.zeros((0, dimension)), np.zeros(dimension))
        return Leaves(empty, np.zeros(0), {}, floor)
    parts = [b for b, _, _ in kept]
    boxes = Boxes(*(np.concatenate([getattr(b, name) for b in parts])
                    for name in ("centres", "half_widths", "group", "component", "depth", "parent")))
    lower = np.concatenate([lo for _, lo, _ in kept])
    state = {key: np.concatenate([st[key] for _, _, st in kept]) for key in kept[0][2]}
    order = np.argsort(boxes.group, kind="stable")
    return Leaves(boxes.take(order), lower[order], {k: v[order] for k, v in state.items()}, floor)


def _stack_states(chunks: list[dict[str, np.ndarray]], missing: int) -> dict[str, np.ndarray]:
    """The state of a round's boxes from its chunks (zero rows for the ``missing`` unevaluated ones)."""
    if not chunks or not chunks[0]:
        return {}
    if len(chunks) == 1 and not missing:
        return chunks[0]
    out = {}
    for key, first in chunks[0].items():
        parts = [c[key] for c in chunks]
        if missing:
            parts.append(np.zeros((missing,) + first.shape[1:], dtype=first.dtype))
        out[key] = np.concatenate(parts)
    return out


def _group_argmin(values: np.ndarray, group: np.ndarray, groups: int) -> np.ndarray:
    """Row of the smallest finite value of each group present (first on ties)."""
    finite = np.isfinite(values)
    if not finite.any():
        return np.zeros(0, dtype=np.int64)
    rows = np.flatnonzero(finite)
    order = rows[np.lexsort((rows, values[rows], group[rows]))]
    first = np.ones(len(order), dtype=bool)
    first[1:] = group[order[1:]] != group[order[:-1]]
    return order[first]
