"""Pairwise registration: local and certified global alignment of point clouds."""

from morphoalign.registration.result import PairAlignment

__all__ = ["PairAlignment"]
