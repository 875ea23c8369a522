"""Rigid closest-point fitting of a fragment to a complete model: the nested certified search
(:mod:`~morphoalign.registration.fragment.fit`), its bounds (:mod:`~morphoalign.registration.fragment.bounds`)
and the model's closest-point index (:mod:`~morphoalign.registration.fragment.closest`)."""
