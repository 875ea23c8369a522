"""Assignment kernels, the one place the solvers reach a linear-assignment solver through.

* :mod:`morphoalign.assignment.square`: the square (bijective) problem, by an integer auction with epsilon
  scaling, its inner-product form and warm starts;
* :mod:`morphoalign.assignment.partial`: the k-cardinality (partial) problem and its dual bound.
"""

#: What became of a box (or rotation cube) evaluated with an assignment, in the solvers' status arrays.
SCREENED = 0  #: discarded by the dual bound of its parent's prices, no solve
DISCARDED = 1  #: discarded by an early-stopped solve (the incumbent decided it)
SOLVED = 2  #: solved (exactly, to the target gap, or until it could not be discarded)
TIMED = 3  #: the deadline passed: its bound is what the solve reached (``NaN`` if it never started), not split
