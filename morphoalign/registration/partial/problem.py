"""The partial-matching problem as the shared engine sees it: its root boxes, its evaluation and its bound
(:mod:`morphoalign.registration.search`).
"""

from __future__ import annotations

import numpy as np

from morphoalign.assignment import SCREENED, SOLVED
from morphoalign.errors import ParameterError
from morphoalign.registration.bijective.qbnb import rotations_from_exponential

#: Unit roundoff of float64.
from morphoalign.registration.partial.bounds import make_partial_bound, translation_box
from morphoalign.registration.partial.evaluate import evaluate_boxes
from morphoalign.registration.partial.seed import refine_partial
from morphoalign.registration.search import Boxes, Evaluation


class PartialProblem:
    """The partial problem as a :mod:`~morphoalign.registration.search` problem over ``(r, t)``.

    Boxes are 6-dimensional: exponential coordinates ``r`` (the first three)
    and a translation ``t`` (the last three); the component label ``k``
    selects ``M_k`` (``I``, or ``-I`` for reflections) and the searched
    motion is ``x -> exp([r]) M_k x + t``.  A box's bound is ``F(centre) -
    Delta(rho, delta)`` (:meth:`PartialBound.joint`, ``rho`` and ``delta``
    the Euclidean norms of its rotation and translation half-widths).  State
    per box: its matching and prices (screening of its children) and the
    matching's own best motion (the incumbent's solution).

    Parameters
    ----------
    X, Y : ndarray
        Centred clouds.
    k : int
    reflection : bool
    screen : bool
        Screen children with their parent's prices before solving.
    translation_scale : float, optional
        Length per unit of the translation search coordinates (default:
        balanced against the rotation, see the constructor's comment).
    polish_iterations : int
        Refine each round's best solution by alternation (0: off).
    deadline : float, optional
        The search's deadline (``time.perf_counter()``), also kept inside
        each batch of boxes (:func:`evaluate_boxes`).
    """

    groups = 1
    dimension = 6

    def __init__(self, X, Y, k: int, *, reflection: bool = True, screen: bool = True, translation_scale=None,
                 polish_iterations: int = 0, deadline: float | None = None):
        self.deadline = deadline
        self.X = np.ascontiguousarray(X, dtype=np.float64)
        self.Y = np.ascontiguousarray(Y, dtype=np.float64)
        self.k = int(k)
        self.bound = make_partial_bound(self.X, self.Y, self.k)
        self.components = np.array([np.eye(3), -np.eye(3)]) if reflection else np.eye(3)[None]
        self.screen = screen
        self.polish_iterations = int(polish_iterations)
        self.t_lower, self.t_upper = translation_box(self.X, self.Y, self.k)
        # Search coordinates u = t / scale: with scale^2 = (B + k m^2) / k a
        # unit of u costs the bound about as much as a radian of rotation,
        # so that splitting the longest edge refines what dominates Delta
        # (measured on damaged molars: within 15% of the best factor tried
        # between 0.5 and 1.5; B tightened by the incumbent did worse).
        if translation_scale is None:
            b = self.bound
            translation_scale = np.sqrt((b.constant + b.matches * b.mean_bound**2) / max(b.matches, 1))
        self.scale = float(translation_scale)
        if not 0.0 < self.scale < np.inf:
            raise ParameterError("X", "every point coincides (no translation scale); a partial match needs points "
                                 "that are not all the same")

    def roots(self) -> Boxes:
        count = len(self.components)
        centre = np.r_[np.zeros(3), 0.5 * (self.t_lower + self.t_upper) / self.scale]
        # A translation range of zero width would be a degenerate box: keep it positive.
        half = np.r_[np.full(3, np.pi), np.maximum(0.5 * (self.t_upper - self.t_lower) / self.scale, 1e-12)]
        return Boxes.roots(np.tile(centre, (count, 1)), half, component=np.arange(count))

    def admissible(self, boxes: Boxes) -> np.ndarray:
        gap = np.maximum(np.abs(boxes.centres[:, :3]) - boxes.half_widths[:, :3], 0.0)
        return np.sum(gap * gap, axis=1) <= np.pi * np.pi

    def motions(self, boxes: Boxes) -> tuple[np.ndarray, np.ndarray]:
        """``(exp([r]) M_k, t)`` at each box centre."""
        return (rotations_from_exponential(boxes.centres[:, :3]) @ self.components[boxes.component],
                boxes.centres[:, 3:] * self.scale)

    def evaluate(self, boxes: Boxes, parent_state, incumbent, tolerance) -> Evaluation:
        rotations, translations = self.motions(boxes)
        rho = np.linalg.norm(boxes.half_widths[:, :3], axis=1)
        reach = self.scale * np.linalg.norm(boxes.half_widths[:, 3:], axis=1)
        deltas = self.bound.with_incumbent(float(incumbent[0])).joint(rho, reach)
        parent_prices = parent_state.get("prices", np.zeros((0, len(self.Y))))
        result = evaluate_boxes(self.X, self.Y, self.k, rotations, translations, deltas, float(incumbent[0]),
                                boxes.parent if len(parent_prices) else np.full(len(boxes), -1),
                                parent_prices, screen=self.screen, deadline=self.deadline)
        return Evaluation(lower=result.lower, value=result.value,
                          evaluations=int(np.count_nonzero(result.status != SCREENED)),
                          screened=int(np.count_nonzero(result.status == SCREENED)), split=result.status == SOLVED,
                          state={"row_to_col": result.row_to_col, "prices": result.prices,
                                 "rotation": result.rotation, "translation": result.translation})

    def polish(self, values, state, groups):
        """Alternate matching and fit from the round's best solution (:func:`refine_partial`)."""
        if self.polish_iterations <= 0:
            return None
        R, t = state["rotation"][0], state["translation"][0]
        local = refine_partial(self.X, self.Y, self.k, R, t, max_iterations=self.polish_iterations)
        return (np.array([local.energy]),
                {"row_to_col": local.row_to_col[None], "prices": np.zeros((1, len(self.Y))),
                 "rotation": local.rotation[None], "translation": local.translation[None]},
                local.evaluations)
