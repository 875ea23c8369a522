"""The rigid-bijective problem ``min over R in O(d) and permutations pi of sum_i ||R p_i - q_pi(i)||^2``:
quasi branch and bound over rotations (:mod:`~morphoalign.registration.bijective.qbnb`), its cube bounds
(:mod:`~morphoalign.registration.bijective.bounds`), the batched evaluations of ``F(R)``
(:mod:`~morphoalign.registration.bijective.evaluate`) and the local method that seeds it
(:mod:`~morphoalign.registration.bijective.local`)."""
