"""The domain of a search over rotations, O(3) included: cubes of exponential coordinates, one copy per component.

A rotation is ``exp([r])`` for ``r`` in the ball of radius ``pi``; the
searches cover it by cubes of ``[-pi, pi]^3`` and drop those wholly outside
the ball.  With reflections a second copy (component 1) parametrises
``-exp([r])``, the mirror images.  Shared by the nested searches (the
fragment fit, the partial search), whose outer problems are these cubes.
"""

from __future__ import annotations

import numpy as np

from morphoalign.registration.bijective.qbnb import rotations_from_exponential
from morphoalign.registration.search import Boxes


def cube_roots(reflection: bool) -> Boxes:
    """The root cube ``[-pi, pi]^3``, and its mirrored copy (component 1) with ``reflection``."""
    copies = 2 if reflection else 1
    return Boxes.roots(np.zeros((copies, 3)), np.pi, component=np.arange(copies))


def in_rotation_ball(boxes: Boxes) -> np.ndarray:
    """Cubes meeting the ball ``||r|| <= pi`` (the others hold no rotation that is needed)."""
    gap = np.maximum(np.abs(boxes.centres) - boxes.half_widths, 0.0)
    return np.sum(gap * gap, axis=1) <= np.pi * np.pi


def cube_rotations(boxes: Boxes) -> np.ndarray:
    """``exp([r_c])``, or ``-exp([r_c])`` on component 1, at each cube's centre: shape (m, 3, 3)."""
    signs = np.where(boxes.component == 1, -1.0, 1.0)
    return signs[:, None, None] * rotations_from_exponential(boxes.centres)


def drop_unneeded_leaves(store: dict, parent_state) -> list:
    """Remove from ``store`` (leaves by id) every entry the round's parents do not name; returns the removed.

    A nested search keeps each cube's inner leaves for its children; once a
    new round splits new parents (``parent_state["leaves"]``, their ids),
    only their leaves can be inherited.
    """
    needed = set(np.asarray(parent_state.get("leaves", []), dtype=np.int64).tolist())
    return [store.pop(key) for key in [key for key in store if key not in needed]]
