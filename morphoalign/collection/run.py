"""Aligning a collection end to end, and reading a finished run back.

``align_collection`` loads a folder of meshes, samples each specimen, aligns
every pair into the results store (resuming what is already there),
synchronises the collection and writes the exports. ``read_results`` rebuilds
a :class:`CollectionResult` from the store alone, so exports and reports can
be regenerated without recomputing anything.
"""

from __future__ import annotations

import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, TextIO

from morphoalign.collection.execution import PairOptions, Progress, default_workers, run_pairs
from morphoalign.collection.export import FORMATS, OUTPUT_FILES, OUTPUT_FOLDERS, write_exports
from morphoalign.collection.landmarks import landmarks_in_common_frame, tree_correspondences
from morphoalign.collection.pairs import all_pairs, medoid, pair_matrices, pending_pairs
from morphoalign.collection.result import CollectionResult
from morphoalign.collection.store import (
    STORE_NAME,
    ResultsStore,
    StoredSpecimen,
    check_compatible,
    store_path,
)
from morphoalign.collection.sync import SYNC_METHODS, alignment_graph, synchronise
from morphoalign.errors import MeshError, MorphoalignError, ParameterError
from morphoalign.io import load_specimens
from morphoalign.registration.bounds import BOUND_NAMES
from morphoalign.registration.pair import METHODS
from morphoalign.sampling import SAMPLING_MODES, check_sample_size, required_vertices, sample_specimens


@dataclass
class AlignSummary:
    """What an ``align`` run did.

    Attributes
    ----------
    out : Path
    specimens : list of str
    skipped : list of MeshError
        Files in the folder that could not be used, with the reason.
    pairs_total, pairs_computed, pairs_resumed : int
        All pairs; pairs solved by this run; pairs found already in the store.
    reference : str
    mirrored : list of str
        Specimens mirrored relative to the reference.
    outliers : list of str
        Specimens with an unusually large synchronisation residual.
    uncertified : list of (str, str)
        Pairs whose optimality gap did not meet the tolerance.
    seconds : float
        Wall-clock time of the whole run.
    """

    out: Path
    specimens: list[str]
    skipped: list[MeshError]
    pairs_total: int
    pairs_computed: int
    pairs_resumed: int
    reference: str
    mirrored: list[str] = field(default_factory=list)
    outliers: list[str] = field(default_factory=list)
    uncertified: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0


def result_parameters(
    *,
    points: int,
    method: str,
    rtol: float,
    reflection: bool,
    seed: int,
    sampling: str,
    time_limit: float | None,
    bound: str = "tight",
    atol: float | None = None,
) -> dict[str, Any]:
    """The parameters that determine the pairwise results (see ``store.RESULT_PARAMETERS``)."""
    return {
        "points": int(points),
        "method": method,
        "bound": bound,
        "rtol": float(rtol),
        "atol": None if atol is None else float(atol),
        "reflection": bool(reflection),
        "seed": int(seed),
        "sampling": sampling,
        "time_limit": None if time_limit is None else float(time_limit),
    }


def _validate(*, points: int, method: str, bound: str, rtol: float, atol: float | None, sampling: str, sync: str,
              time_limit: float | None) -> None:
    """Refuse bad values before anything is read or written (each error names its parameter)."""
    choices = (("sampling", sampling, SAMPLING_MODES), ("method", method, METHODS), ("bound", bound, BOUND_NAMES),
               ("sync", sync, SYNC_METHODS))
    for name, value, allowed in choices:
        if value not in allowed:
            raise ParameterError(name, f"must be one of {', '.join(allowed)}, not {value!r}")
    check_sample_size(points, sampling)
    if not rtol >= 0:
        raise ParameterError("rtol", f"must be non-negative, not {rtol}")
    if atol is not None and not atol >= 0:
        raise ParameterError("atol", f"must be non-negative, not {atol}")
    if time_limit is not None and not time_limit > 0:
        raise ParameterError("time_limit", f"must be positive, not {time_limit}")


def _clear_outputs(out: Path) -> None:
    for name in (STORE_NAME, STORE_NAME + "-wal", STORE_NAME + "-shm", STORE_NAME + "-journal"):
        (out / name).unlink(missing_ok=True)
    for names in OUTPUT_FILES.values():
        for name in names:
            (out / name).unlink(missing_ok=True)
    for folder, _ in OUTPUT_FOLDERS.values():
        if (out / folder).is_dir():
            shutil.rmtree(out / folder)


def align_collection(
    directory: str | Path,
    out: str | Path,
    *,
    points: int = 200,
    method: str = "qbnb",
    bound: str = "tight",
    rtol: float = 1e-4,
    atol: float | None = None,
    reflection: bool = True,
    reference: str | None = None,
    seed: int = 0,
    sampling: str = "surface",
    recursive: bool = False,
    strict: bool = False,
    workers: int | None = None,
    quiet: bool = False,
    overwrite: bool = False,
    sync: str = "spectral",
    scheduler: str | None = None,
    time_limit: float | None = None,
    progress_stream: TextIO | None = None,
) -> AlignSummary:
    """Align every pair of a folder of specimens, synchronise them and write all exports.

    Parameters
    ----------
    directory : path-like
        Folder of meshes (or sub-folders with ``recursive``).
    out : path-like
        Output folder; holds the results store and the exports.
    points : int
        Cloud size ``k`` per specimen.
    method : {"qbnb", "local"}
        Certified global (quasi branch and bound) or local pairwise alignment.
    bound : {"tight", "paper", "lipschitz"}
        Cube bound of the qBnB search.
    rtol, atol : float
        A pair is certified when ``energy - lower_bound <= max(atol, rtol *
        energy)``; ``atol=None`` is the assignment kernel's resolution (see
        :func:`morphoalign.registration.pair.align_pair`).
    reflection : bool
        Search all of O(3); False restricts to rotations.
    reference : str, optional
        Specimen whose frame everything is expressed in (default: medoid of
        the distance matrix).
    seed : int
        Seed of the surface sampling.
    sampling : {"surface", "vertices"}
    recursive, strict : bool
        Passed to :func:`morphoalign.io.load_specimens`.
    workers : int, optional
        Local worker processes (default: all cores).
    quiet : bool
        No progress output.
    overwrite : bool
        Discard an existing store (and exports) in ``out`` first.
    sync : {"spectral", "mst"}
    scheduler : str, optional
        Address of a Dask distributed scheduler to run the pairs on.
    time_limit : float, optional
        Seconds per pair.
    progress_stream : text stream, optional
        Where progress goes (default: standard error).

    Returns
    -------
    AlignSummary

    Notes
    -----
    Resuming: a store whose result-changing parameters, specimen set and
    file contents match is continued; pairs already stored are not
    recomputed. Anything else is refused unless ``overwrite``.
    ``N(N-1)/2`` pair solves, then ``O(N^3)`` synchronisation.

    Worker processes are started with ``spawn``; a script calling this with
    ``workers > 1`` must do so under ``if __name__ == "__main__":``.
    """
    started = time.monotonic()
    _validate(points=points, method=method, bound=bound, rtol=rtol, atol=atol, sampling=sampling, sync=sync,
              time_limit=time_limit)
    directory = Path(directory)
    out = Path(out)
    if directory.is_file():
        raise MorphoalignError(f"{directory}: align needs a folder of at least two meshes, not a file")
    if recursive and directory.is_dir() and out.resolve().is_relative_to(directory.resolve()):
        # The aligned meshes written into OUT would be read back as specimens.
        raise ParameterError("out", f"{out} is inside {directory}, whose sub-folders are read for meshes; "
                                    "choose a folder outside it")
    with warnings.catch_warnings():
        # Skipped files are reported in the summary instead.
        warnings.simplefilter("ignore")
        report = load_specimens(directory, recursive=recursive, strict=strict,
                                min_vertices=required_vertices(points, sampling))
    specimens = report.specimens
    ids = [s.id for s in specimens]
    if reference is not None and reference not in ids:
        raise ParameterError("reference", f"{reference!r} is not a specimen in {directory} (have: {', '.join(ids)})")
    hashes = {s.id: s.sha256 for s in specimens}
    parameters = result_parameters(
        points=points, method=method, rtol=rtol, reflection=reflection, seed=seed, sampling=sampling,
        time_limit=time_limit, bound=bound, atol=atol,
    )
    if out.exists() and not out.is_dir():
        raise MorphoalignError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        _clear_outputs(out)

    with ResultsStore(store_path(out), create=True) as store:
        if store.is_initialised():
            check_compatible(out, store.parameters(), store.specimens(), parameters, hashes)
            store.update_parameters({"reference": reference, "sync": sync})
        else:
            stored = [
                StoredSpecimen(id=s.id, mesh_path=str(Path(s.path).resolve()), sha256=s.sha256, cloud=cloud.points,
                               centroid=cloud.centroid, scale=cloud.scale)
                for s, cloud in zip(specimens, sample_specimens(specimens, points, mode=sampling, seed=seed))
            ]
            store.initialise(
                {
                    **parameters,
                    "reference": reference,
                    "sync": sync,
                    "input": str(directory.resolve()),
                    "sha256": hashes,
                },
                stored,
            )
        clouds = {s.id: s.cloud for s in store.specimens()}
        finished = store.finished_pairs()
        todo = pending_pairs(ids, finished)
        total = len(all_pairs(ids))
        progress = Progress(total, total - len(todo), quiet=quiet, stream=progress_stream)
        if todo:
            progress.start()
        try:
            run_pairs(
                clouds,
                todo,
                PairOptions(method=method, bound=bound, rtol=rtol, atol=atol, reflection=reflection,
                            time_limit=time_limit),
                store.add_pair,
                workers=workers if workers is not None else default_workers(),
                scheduler=scheduler,
                progress=progress,
            )
        finally:
            if todo:
                progress.close()

    result = read_results(out)
    write_exports(out, result, FORMATS)
    return AlignSummary(
        out=out,
        specimens=ids,
        skipped=list(report.problems),
        pairs_total=total,
        pairs_computed=len(todo),
        pairs_resumed=total - len(todo),
        reference=result.sync.reference,
        mirrored=sorted(i for i, m in result.sync.mirrored.items() if m),
        outliers=list(result.sync.outliers),
        uncertified=sorted(k for k, p in result.pairs.items() if not p.certified),
        seconds=time.monotonic() - started,
    )


def read_results(out: str | Path, *, reference: str | None = None, sync: str | None = None) -> CollectionResult:
    """Everything a finished ``align`` run produced, rebuilt from ``out``'s store.

    Parameters
    ----------
    out : path-like
        Output folder of an ``align`` run.
    reference, sync : str, optional
        Override the stored reference specimen / synchronisation method.

    Raises
    ------
    MorphoalignError
        No store, or pairs still missing (the run has not finished).
    """
    out = Path(out)
    with ResultsStore(store_path(out), read_only=True) as store:
        parameters = store.parameters()
        specimens = store.specimens()
        pairs = store.pairs()
    ids = [s.id for s in specimens]
    missing = len(all_pairs(ids)) - len(pairs)
    if missing:
        raise MorphoalignError(
            f"{out}: {missing} of {len(all_pairs(ids))} pairs are not aligned yet; re-run 'morphoalign align' to finish"
        )
    matrices = pair_matrices(ids, pairs)
    sync_method = sync or parameters.get("sync") or "spectral"
    chosen = reference or parameters.get("reference") or medoid(ids, matrices.distances)
    graph = alignment_graph(ids, pairs)
    sync_result = synchronise(graph, chosen, sync_method)
    correspondences = tree_correspondences(graph, chosen)
    clouds = {s.id: s.cloud for s in specimens}
    return CollectionResult(
        specimens=ids,
        parameters=parameters,
        clouds=clouds,
        centroids={s.id: s.centroid for s in specimens},
        scales={s.id: s.scale for s in specimens},
        mesh_paths={s.id: s.mesh_path for s in specimens},
        pairs=pairs,
        energies=matrices.energies,
        distances=matrices.distances,
        sync=sync_result,
        landmarks=landmarks_in_common_frame(clouds, sync_result.transforms, correspondences.order),
        mst_edges=correspondences.tree_edges,
        correspondences=correspondences.order,
    )


def export_results(out: str | Path, formats: Iterable[str] = FORMATS) -> list[Path]:
    """Regenerate exports in ``out`` from its store, without recomputing any pair."""
    return write_exports(out, read_results(out), formats)
