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
