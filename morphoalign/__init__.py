"""morphoalign: certified global alignment of specimen surface meshes for morphometrics."""

__version__ = "0.1.0"


def align_pair(P, Q, **kwargs):
    """Align two point clouds; see :func:`morphoalign.registration.pair.align_pair`."""
    from morphoalign.registration.pair import align_pair as _align_pair

    return _align_pair(P, Q, **kwargs)


__all__ = ["align_pair", "__version__"]
