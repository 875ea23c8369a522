"""Aligning a collection: results store, pair execution, synchronisation and exports.

``read_results(out)`` rebuilds a :class:`CollectionResult` from an ``align``
output folder; ``align_collection`` runs the whole pipeline for a
``StudyRequest``; ``align_files`` aligns two files.
"""

from morphoalign.collection.result import CollectionResult, SyncResult

__all__ = ["CollectionResult", "StudyRequest", "SyncResult", "align_collection", "align_files", "export_results",
           "read_results"]

#: Names imported on first use -> the module that defines them.
_LAZY = {"align_collection": "run", "export_results": "run", "read_results": "run", "StudyRequest": "request",
         "align_files": "filepair"}


def __getattr__(name):
    # Imported on first use, so that reading the result types stays light.
    if name in _LAZY:
        from importlib import import_module

        return getattr(import_module(f"morphoalign.collection.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'morphoalign.collection' has no attribute {name!r}")
