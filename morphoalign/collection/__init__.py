"""Aligning a collection: results store, pair execution, synchronisation and exports.

``read_results(out)`` rebuilds a :class:`CollectionResult` from an ``align``
output folder; ``align_collection`` runs the whole pipeline.
"""

from morphoalign.collection.result import CollectionResult, SyncResult

__all__ = ["CollectionResult", "SyncResult", "align_collection", "export_results", "read_results"]


def __getattr__(name):
    # Imported on first use, so that reading the result types stays light.
    if name in ("align_collection", "export_results", "read_results"):
        from morphoalign.collection import run

        return getattr(run, name)
    raise AttributeError(f"module 'morphoalign.collection' has no attribute {name!r}")
