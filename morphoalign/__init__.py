"""morphoalign: certified global alignment of specimen surface meshes for morphometrics.

The stable library API is :data:`__all__`:

* :func:`align_pair` and its result :class:`PairAlignment`: the certified
  optimal alignment of two point clouds (2-D or 3-D), every point matched or
  ``matches`` of them (``overlap``), rigid or (2-D, RPM-HTB) similarity and affine;
* :func:`load_mesh` and :func:`sample_specimen`: a specimen's mesh and its
  farthest-point sample;
* :func:`align_collection` and :func:`read_results`: the whole pipeline on a
  folder of meshes, and a finished run read back;
* :func:`fit_fragment` and its result :class:`FragmentFit`: the certified
  rigid closest-point fit of a fragment or partial scan to a complete model.

Names are imported on first use, so ``import morphoalign`` stays light (the
numerical kernels compile only when a solver is first called).
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

__version__ = "0.1.0"

#: Public name -> module that defines it.
_EXPORTS = {
    "align_pair": "morphoalign.registration.pair",
    "PairAlignment": "morphoalign.registration.result",
    "load_mesh": "morphoalign.io.meshes",
    "sample_specimen": "morphoalign.sampling",
    "align_collection": "morphoalign.collection.run",
    "read_results": "morphoalign.collection.run",
    "fit_fragment": "morphoalign.registration.fragment.fit",
    "FragmentFit": "morphoalign.registration.fragment.fit",
}

__all__ = [
    "FragmentFit",
    "PairAlignment",
    "align_collection",
    "align_pair",
    "fit_fragment",
    "load_mesh",
    "read_results",
    "sample_specimen",
    "__version__",
]

if TYPE_CHECKING:  # what static analysers and IDEs see
    from morphoalign.collection.run import align_collection, read_results
    from morphoalign.io.meshes import load_mesh
    from morphoalign.registration.fragment.fit import FragmentFit, fit_fragment
    from morphoalign.registration.pair import align_pair
    from morphoalign.registration.result import PairAlignment
    from morphoalign.sampling import sample_specimen


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'morphoalign' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
