"""Specimens with known truth, for tests, benchmarks and the demo: synthetic crowns
(:mod:`morphoalign.synthetic.crowns`) and damaged or partial copies of any cloud
(:mod:`morphoalign.synthetic.damage`)."""
