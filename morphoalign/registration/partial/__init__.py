"""Partial matching: ``n_p`` of the points matched one to one, under a rigid motion, certified by quasi branch
and bound over rotation and translation together (:mod:`~morphoalign.registration.partial.search`)."""
