"""Aligning a collection end to end, and reading a finished run back.

``align_collection`` loads a folder of meshes, samples each specimen, aligns
every pair into the results store (resuming what is already there),
synchronises the collection and writes the exports. ``read_results`` rebuilds
a :class:`CollectionResult` from the store alone, so exports and reports can
be regenerated without recomputing anything.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, TextIO

from morphoalign.collection.completeness import coverage, damaged_specimens, prefer_complete, preferred_reference
from morphoalign.collection.execution import PairOptions, Progress, default_workers, run_pairs
from morphoalign.collection.export import (
    FORMATS,
    LANDMARK_FRAMES,
    OUTPUT_FILES,
    OUTPUT_FOLDERS,
    remove_specimen_files,
    write_exports,
)
from morphoalign.collection.inputs import INPUT_KINDS, is_point_file, load_study, sample_clouds
from morphoalign.collection.landmarks import graph_at_poses, landmarks_in_common_frame, tree_correspondences
from morphoalign.collection.pairs import all_pairs, needs_solving, pair_matrices, pending_pairs, restate
from morphoalign.collection.request import StudyRequest, is_partial_study
from morphoalign.collection.result import CollectionResult
from morphoalign.collection.store import (
    REQUEST_PARAMETERS,
    STORE_NAME,
    ResultsStore,
    StoredSpecimen,
    StudyChanges,
    check_compatible,
    relative_mesh_path,
    store_path,
)
from morphoalign.collection.sync import (
    PROCRUSTES_SYNC,
    alignment_graph,
    minimum_spanning_tree,
    synchronise,
)
from morphoalign.errors import AdvisedError, Interrupted, MeshError, MorphoalignError, ParameterError, StoredResultsMismatch
from morphoalign.registration.pair import CORRESPONDENCES
from morphoalign.sampling import DEFAULT_POINTS, sample_points


@dataclass
class AlignSummary:
    """What an ``align`` run did.

    Attributes
    ----------
    out : Path
    specimens : list of str
    skipped : list of MeshError or PointFileError
        Files in the folder that could not be used, with the reason.
    pairs_total, pairs_computed, pairs_resumed : int
        All pairs; pairs solved by this run (new or solved again); pairs
        taken from the store as they were.
    pairs_resolved : int
        Of ``pairs_computed``, stored pairs solved again for a tighter request
        (a smaller tolerance, no or a longer time limit).
    added, removed : list of str
        Specimens new to the store, and stored specimens no longer in the
        folder (dropped with their pairs).
    pairs_dropped : int
        Stored pairs of the removed specimens.
    reference : str
    mirrored : list of str
        Specimens mirrored relative to the reference.
    outliers : list of str
        Specimens with an unusually large synchronisation residual.
    uncertified : list of (str, str)
        Pairs whose optimality gap did not meet the tolerance.
    stopped_by : dict of str -> list of (str, str)
        The uncertified pairs by the reason their search stopped (one of
        :data:`~morphoalign.registration.result.STOP_REASONS`).
    seconds : float
        Wall-clock time of the whole run.
    dimension : int
        3, or 2 for a study of plane point files.
    points : int
        Points per specimen (the request, or its default for the inputs).
    correspondence : {"search", "given"}
        How the pairs were corresponded (see
        :func:`~morphoalign.collection.inputs.choose_correspondence`).
    kind : {"meshes", "points"}
        What the study is made of.
    """

    out: Path
    specimens: list[str]
    skipped: list[MeshError]
    pairs_total: int
    pairs_computed: int
    pairs_resumed: int
    reference: str
    pairs_resolved: int = 0
    added: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    pairs_dropped: int = 0
    mirrored: list[str] = field(default_factory=list)
    outliers: list[str] = field(default_factory=list)
    uncertified: list[tuple[str, str]] = field(default_factory=list)
    stopped_by: dict[str, list[tuple[str, str]]] = field(default_factory=dict)
    seconds: float = 0.0
    dimension: int = 3
    points: int = DEFAULT_POINTS
    correspondence: str = CORRESPONDENCES[0]
    kind: str = INPUT_KINDS[0]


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
    overlap: float = 1.0,
    correspondence: str = "search",
) -> dict[str, Any]:
    """The parameters that determine the pairwise results (see ``store.RESULT_PARAMETERS``):
    :meth:`StudyRequest.result_parameters` of the request of these values."""
    return StudyRequest(points=points, method=method, rtol=rtol, reflection=reflection, seed=seed, sampling=sampling,
                        time_limit=time_limit, bound=bound, atol=atol, overlap=overlap,
                        correspondence=correspondence).result_parameters()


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
    request: StudyRequest | None = None,
    *,
    recursive: bool = False,
    strict: bool = False,
    workers: int | None = None,
    quiet: bool = False,
    overwrite: bool = False,
    scheduler: str | None = None,
    progress_stream: TextIO | None = None,
    **parameters: Any,
) -> AlignSummary:
    """Align every pair of a folder of specimens, synchronise them and write all exports.

    Parameters
    ----------
    directory : path-like
        Folder of meshes (or sub-folders with ``recursive``), or of 2D or 3D
        point files (TPS, CSV, text; see :mod:`morphoalign.collection.inputs`),
        or one point file holding several specimens.  Point specimens are
        sampled from their own points: all of them, as given, when they
        number ``points``, their farthest-point sample when more; the
        pairs of a 2D study are aligned over O(2).
    out : path-like
        Output folder; holds the results store and the exports.
    request : StudyRequest, optional
        What the study asks (default: ``StudyRequest()``, or the request of
        ``parameters``).
    **parameters
        Instead of ``request``: its fields as keywords, as follows.
    points : int, optional
        Cloud size ``k`` per specimen (default:
        :data:`~morphoalign.sampling.DEFAULT_POINTS` for meshes, the
        specimens' own count for point files).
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
        the distance matrix; with overlap below 1, the medoid of the complete
        specimens, :mod:`morphoalign.collection.completeness`).
    seed : int
        Seed of the surface sampling.
    sampling : {"surface", "vertices"}
    recursive, strict : bool
        Passed to :func:`morphoalign.io.meshes.load_specimens`.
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
    landmark_frame : {"common", "original"}, optional
        Frame of the landmark files (see
        :func:`morphoalign.collection.export.landmark_coordinates`); kept in
        the store for later exports. Default: the stored choice, else
        ``"common"``.
    landmarks : int, optional
        Pseudo-landmarks per specimen (default: ``points``).  More than
        ``points`` gives dense landmarks: each specimen gets a nested
        ``landmarks``-point sample (its first ``points`` points are the
        search cloud), and along each edge of the minimum spanning tree the
        dense correspondence starts from the pair's certified rotation, takes
        the exact assignment there and refines it by alternating assignment
        and Procrustes (:func:`dense_correspondences`).  The rotations and
        distances stay those certified at ``points``; the dense
        correspondences are local refinements unless ``certify_landmarks``.
    certify_landmarks : bool
        Certify each dense correspondence too (a qBnB search at
        ``landmarks`` points seeded with the refinement; much slower).
    progress_stream : text stream, optional
        Where progress goes (default: standard error).
    overlap : float
        Fraction ``F`` in ``(0, 1]`` of each specimen's points matched in
        every pair: ``n_p = round(F points)`` one-to-one matches, the rest of
        both clouds left unmatched (damaged or partially preserved
        specimens; :func:`morphoalign.registration.pair.align_pair`).  The
        pairwise alignments then carry translations, synchronised with the
        rotations (:func:`morphoalign.collection.sync.synchronise`) and
        applied by every export, and the distances are ``sqrt(E n / n_p)``
        at unit centroid size, which for ``F < 1`` is no longer a metric.
        ``F = 1`` (the default) is the bijective problem.  Fixed for the
        life of a study.
    correspondence : {"search", "given"}, optional
        ``"search"``: each pair's permutation is part of its certified
        optimum (meshes, outlines, semilandmarks, unordered points).
        ``"given"``: point ``i`` of every specimen is the same landmark (TPS
        and geomorph landmark sets); each pair is the ordinary Procrustes fit
        over O(d) and the frames are those of generalised Procrustes
        analysis, mirrored specimens found from the determinant.  Default:
        ``"given"`` for point files whose specimens all have ``points``
        points, else ``"search"``
        (:func:`~morphoalign.collection.inputs.choose_correspondence`).
        Fixed for the life of a study.

    Returns
    -------
    AlignSummary

    Notes
    -----
    Resuming and growing: a store with the same fixed parameters (points,
    method, bound, reflection, seed, sampling) is continued. Specimens new
    to the folder are sampled and aligned against all others; specimens no
    longer there are dropped with their pairs; stored pairs that do not meet
    a tighter request (a smaller ``rtol`` or ``atol``, no or a longer
    ``time_limit``) are solved again, from their stored rotation; every other
    stored pair is kept as it is. Specimens are matched by ID, and a kept specimen whose file content
    changed is refused, as is a folder that shares no specimen with the
    store, unless ``overwrite``. ``N(N-1)/2`` pair solves, then ``O(N^3)``
    synchronisation.

    Worker processes are started with ``spawn``; a script calling this with
    ``workers > 1`` must do so under ``if __name__ == "__main__":``.
    """
    started = time.monotonic()
    if request is not None and parameters:
        raise ParameterError("request", f"give a request or its parameters ({', '.join(parameters)}), not both")
    request = (request if request is not None else StudyRequest(**parameters)).validate()
    directory = Path(directory)
    out = Path(out)
    if directory.is_file() and not is_point_file(directory):
        raise MorphoalignError(f"{directory}: align needs a folder of at least two meshes, not a file")
    if recursive and directory.is_dir() and out.resolve().is_relative_to(directory.resolve()):
        # The aligned meshes written into OUT would be read back as specimens.
        raise ParameterError("out", f"{out} is inside {directory}, whose sub-folders are read for meshes; "
                                    "choose a folder outside it")
    report = load_study(directory, points=request.points, sampling=request.sampling, recursive=recursive,
                        strict=strict)
    # A study being continued keeps its correspondence (stores older than the choice searched it).
    stored_correspondence = None if request.correspondence is not None or overwrite else \
        _stored_parameter(out, "correspondence")
    request = request.for_study(report, stored_correspondence)
    if report.kind == INPUT_KINDS[1] and out.resolve() == directory.resolve():
        # The landmark and aligned TPS files written into OUT would be read back as specimens.
        raise ParameterError("out", f"{out} is the folder whose point files are read; choose another folder")
    specimens = report.specimens
    ids = [s.id for s in specimens]
    if request.reference is not None and request.reference not in ids:
        raise ParameterError("reference", f"{request.reference!r} is not a specimen in {directory} "
                                          f"(have: {', '.join(ids)})")
    parameters = request.result_parameters()
    if report.kind != INPUT_KINDS[0]:
        # Only point-set studies say so, so that a mesh study's store stays as it was.
        parameters["inputs"] = report.kind
    if out.exists() and not out.is_dir():
        raise MorphoalignError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        _clear_outputs(out)

    options = request.pair_options()
    tolerances = {"rtol": options.rtol, "atol": options.atol, "time_limit": options.time_limit}
    with ResultsStore(store_path(out), create=True) as store:
        changes, dropped = _prepare_store(store, out, directory, specimens, request, parameters)
        clouds = {s.id: s.cloud for s in store.specimens()}
        stored = store.stored_pairs()
        again = {k for k, pair in stored.items() if needs_solving(pair, options)}
        todo = sorted(set(pending_pairs(ids, stored)) | again)
        total = len(all_pairs(ids))
        progress = Progress(total, total - len(todo), quiet=quiet, stream=progress_stream)

        def save(a: str, b: str, alignment) -> None:
            (store.replace_pair if (a, b) in again else store.add_pair)(a, b, alignment, **tolerances)

        if todo:
            progress.start()
        try:
            # A pair solved again continues from its stored rotation.
            seeds = {k: stored[k].alignment.rotation for k in again}
            run_pairs(clouds, todo, options, save, workers=workers if workers is not None else default_workers(),
                      scheduler=scheduler, progress=progress, seeds=seeds)
        except KeyboardInterrupt:
            progress.close()
            todo = []  # the bar is closed
            raise Interrupted(len(store.finished_pairs()), total, out) from None
        finally:
            if todo:
                progress.close()
        try:
            dense_correspondences(store, specimens, options, workers=workers, scheduler=scheduler,
                                  quiet=quiet, progress_stream=progress_stream)
        except KeyboardInterrupt:
            raise Interrupted(total, total, out) from None

    try:
        result = read_results(out)
        write_exports(out, result, FORMATS, landmark_frame=stored_landmark_frame(result))
    except KeyboardInterrupt:
        raise Interrupted(total, total, out) from None
    return AlignSummary(
        out=out,
        specimens=ids,
        skipped=list(report.problems),
        pairs_total=total,
        pairs_computed=len(todo),
        pairs_resumed=total - len(todo),
        pairs_resolved=len(again),
        added=changes.added if changes.kept else [],
        removed=changes.removed,
        pairs_dropped=dropped,
        reference=result.sync.reference,
        mirrored=sorted(i for i, m in result.sync.mirrored.items() if m),
        outliers=list(result.sync.outliers),
        uncertified=sorted(k for k, p in result.pairs.items() if not p.certified),
        stopped_by=_stopped_by(result.pairs),
        seconds=time.monotonic() - started,
        dimension=result.dimension,
        points=request.points,
        correspondence=request.correspondence,
        kind=report.kind,
    )


def _stopped_by(pairs) -> dict[str, list[tuple[str, str]]]:
    """The uncertified pairs grouped by why their search stopped."""
    grouped: dict[str, list[tuple[str, str]]] = {}
    for key in sorted(pairs):
        if not pairs[key].certified:
            grouped.setdefault(pairs[key].stop_reason, []).append(key)
    return grouped


def _stored_parameter(out: Path, name: str) -> Any:
    """A parameter of the study already in ``out`` (None when there is none yet)."""
    if not store_path(out).is_file():
        return None
    try:
        with ResultsStore(store_path(out), read_only=True) as store:
            return store.parameters().get(name) if store.is_initialised() else None
    except MorphoalignError:
        # A store that a run killed before its first commit: the run opening it for writing makes it anew.
        return None


def _stored_specimens(specimens, directory: Path, request: StudyRequest) -> list[StoredSpecimen]:
    clouds = sample_clouds(specimens, request.points, sampling=request.sampling, seed=request.seed,
                           partial=request.is_partial)
    return [StoredSpecimen(id=s.id, mesh_path=str(Path(s.path).resolve()), sha256=s.sha256, cloud=cloud.points,
                           centroid=cloud.centroid, scale=cloud.scale,
                           relative_path=relative_mesh_path(s.path, directory))
            for s, cloud in zip(specimens, clouds)]


def _prepare_store(store: ResultsStore, out: Path, directory: Path, specimens, request: StudyRequest,
                   parameters: dict) -> tuple[StudyChanges, int]:
    """Initialise the store, or bring it to the folder's specimens: sample the added ones, drop the removed
    ones with their pairs, record where every mesh is now and the run's request (``parameters``, its
    :meth:`~StudyRequest.result_parameters` and the kind of inputs) and choices."""
    choices = request.choice_parameters()
    hashes = {s.id: s.sha256 for s in specimens}
    where = {
        "input": str(directory.resolve()),
        # The input folder seen from OUT: a study folder moved or copied as a whole still finds its meshes.
        "input_from_out": Path(os.path.relpath(directory.resolve(), out.resolve())).as_posix(),
        "sha256": hashes,
    }
    if not store.is_initialised():
        store.initialise({**parameters, **choices, **where},
                         _stored_specimens(specimens, directory, request))
        return StudyChanges(added=sorted(hashes), removed=[], kept=[]), 0
    stored_parameters = store.parameters()
    kinds = (stored_parameters.get("inputs", INPUT_KINDS[0]), parameters.get("inputs", INPUT_KINDS[0]))
    if kinds[0] != kinds[1]:
        raise StoredResultsMismatch(out, f"the existing results are of {kinds[0]}, {directory} holds {kinds[1]}")
    changes = check_compatible(out, stored_parameters, store.specimens(), parameters, hashes)
    added = [s for s in specimens if s.id in set(changes.added)]
    store.add_specimens(_stored_specimens(added, directory, request))
    dropped = store.remove_specimens(changes.removed)
    remove_specimen_files(out, changes.removed)
    store.update_locations({s.id: (str(Path(s.path).resolve()), relative_mesh_path(s.path, directory))
                            for s in specimens})
    # Without a landmark frame asked for, a later run keeps the earlier choice.
    choices = {**choices, "landmark_frame": choices["landmark_frame"] or stored_parameters.get("landmark_frame")}
    if choices["certify_landmarks"] != bool(stored_parameters.get("certify_landmarks", False)):
        store.clear_landmark_pairs()
    store.update_parameters({**{k: parameters[k] for k in REQUEST_PARAMETERS}, **choices, **where})
    return changes, dropped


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
        stored = store.stored_pairs()
    rtol = float(parameters.get("rtol") or 0.0)
    pairs = {k: restate(pair.alignment, rtol, parameters.get("atol")) for k, pair in stored.items()}
    ids = [s.id for s in specimens]
    missing = len(all_pairs(ids)) - len(pairs)
    if missing:
        raise AdvisedError(f"{out}: {missing} of {len(all_pairs(ids))} pairs are not aligned yet", "align to finish")
    matrices = pair_matrices(ids, pairs)
    sync_method = sync or parameters.get("sync") or "spectral"
    graph = alignment_graph(ids, pairs)
    partial = is_partial_study(parameters)
    clouds = {s.id: s.cloud for s in specimens}
    covered, damaged = {}, []
    if partial:
        # A damaged specimen lacks surface its partners have: complete ones are preferred as the reference and
        # damaged ones are leaves of the landmark tree.
        covered = coverage(graph, clouds)
        damaged = damaged_specimens(covered)
    chosen = reference or parameters.get("reference") or preferred_reference(ids, matrices.distances, damaged)
    if parameters.get("correspondence") == "given":
        # Landmarks in one order: the frames are generalised Procrustes of the clouds, as gpagen's.
        sync_result = synchronise(graph, chosen, PROCRUSTES_SYNC, clouds=clouds,
                                  reflection=bool(parameters.get("reflection", True)))
    else:
        sync_result = synchronise(graph, chosen, sync_method, translations=partial)
    count = landmark_count(parameters)
    if count > int(parameters["points"]):
        with ResultsStore(store_path(out), read_only=True) as store:
            landmark_clouds = store.landmark_clouds(count)
            dense = alignment_graph(ids, store.landmark_pairs(count))
        if sorted(landmark_clouds) != ids:
            raise AdvisedError(f"{out}: the {count}-point landmark clouds are not all sampled", "align again")
        correspondences = tree_correspondences(graph, chosen, dense)
    else:
        landmark_clouds = clouds
        # Landmarks cross each pair at the pose the frames gave it.
        posed = graph_at_poses(graph, sync_result.other_poses, clouds) if sync_result.other_poses else graph
        correspondences = tree_correspondences(prefer_complete(posed, damaged) if damaged else posed, chosen,
                                               clouds=clouds if partial else None, on_surface=partial)
    return CollectionResult(
        specimens=ids,
        parameters=parameters,
        clouds=clouds,
        centroids={s.id: s.centroid for s in specimens},
        scales={s.id: s.scale for s in specimens},
        mesh_paths={s.id: str(mesh_location(out, parameters, s)) for s in specimens},
        pairs=pairs,
        energies=matrices.energies,
        distances=matrices.distances,
        sync=sync_result,
        landmarks=landmarks_in_common_frame(landmark_clouds, sync_result.transforms, correspondences.order,
                                            sync_result.translations),
        mst_edges=correspondences.tree_edges,
        correspondences=correspondences.order,
        landmark_clouds=landmark_clouds,
        filled_landmarks=correspondences.filled if partial else {},
        coverage=covered,
        damaged=damaged,
    )


def landmark_count(parameters: dict) -> int:
    """Pseudo-landmarks per specimen of a run: its ``landmarks`` parameter, else its ``points``."""
    return int(parameters.get("landmarks") or parameters["points"])


def dense_correspondences(store: ResultsStore, specimens, options: PairOptions, *, workers: int | None = None,
                          scheduler: str | None = None, quiet: bool = True,
                          progress_stream: TextIO | None = None) -> int:
    """Compute what dense pseudo-landmarks need and the store lacks; returns the correspondences computed.

    For a run whose ``landmarks`` exceed its ``points``: each specimen's
    nested ``landmarks``-point sample, expressed in the normalised frame of
    its search cloud (``(x - centroid) / scale``, so its first ``points``
    rows are the search cloud bit for bit), and, for each edge ``(a, b)`` of
    the minimum spanning tree of the certified pairs, the correspondence of
    the two dense clouds: the exact assignment at the pair's certified
    rotation, refined by alternating assignment and Procrustes
    (``align_pair(..., method="local", initial_rotation=R_ab)``), or, with
    ``certify_landmarks``, certified by qBnB from there.  Only the ``N - 1``
    tree edges are needed, since landmarks are composed along the tree.
    Each result is committed as it finishes, so an interrupted run resumes.
    """
    parameters = store.parameters()
    points, count = int(parameters["points"]), landmark_count(parameters)
    if count <= points:
        return 0
    stored = {s.id: s for s in store.specimens()}
    have = store.landmark_clouds(count)
    meshes = {s.id: s for s in specimens}
    missing = [sid for sid in sorted(stored) if sid not in have]
    if missing:
        dense = {}
        for sid in missing:
            # Ordered by FPS even when all of a point set's points are kept, so that its first rows are the search cloud.
            raw = sample_points(meshes[sid], count, mode=parameters["sampling"], seed=int(parameters["seed"]),
                                keep_order=False)
            dense[sid] = (raw - stored[sid].centroid) / stored[sid].scale
        store.add_landmark_clouds(dense)
        have.update(dense)
    ids = sorted(stored)
    pairs = {k: p.alignment for k, p in store.stored_pairs().items()}
    tree = minimum_spanning_tree(alignment_graph(ids, pairs))
    done = store.landmark_pairs(count)
    todo = sorted(tuple(sorted(e)) for e in tree.edges if tuple(sorted(e)) not in done)
    if not todo:
        return 0
    certify = bool(parameters.get("certify_landmarks"))
    dense_options = PairOptions(method="qbnb" if certify else "local", bound=options.bound, rtol=options.rtol,
                                atol=options.atol, reflection=options.reflection,
                                time_limit=options.time_limit if certify else None)
    progress = Progress(len(todo), 0, quiet=quiet, stream=progress_stream, label="dense correspondences")
    progress.start()
    # A refinement takes a fraction of a second: worker processes would cost
    # more to start than they save; certified ones are worth spreading.
    if not certify:
        workers, scheduler = 1, None
    try:
        run_pairs(have, todo, dense_options, store.add_landmark_pair,
                  workers=workers if workers is not None else default_workers(), scheduler=scheduler,
                  progress=progress, seeds={k: pairs[k].rotation for k in todo})
    finally:
        progress.close()
    return len(todo)


def mesh_location(out: Path, parameters: dict, specimen: StoredSpecimen) -> Path:
    """Where ``specimen``'s mesh is: in the input folder of the last run, else in the folder at the same
    place relative to ``out`` (a study folder moved or copied whole), else at the path last seen; the first
    that exists (the first of them when none does)."""
    relative = specimen.relative_path or Path(specimen.mesh_path).name
    candidates = []
    if parameters.get("input"):
        candidates.append(Path(parameters["input"]) / relative)
    if parameters.get("input_from_out") is not None:
        candidates.append(Path(out) / parameters["input_from_out"] / relative)
    candidates.append(Path(specimen.mesh_path))
    return next((c for c in candidates if c.is_file()), candidates[0])


def stored_landmark_frame(result: CollectionResult) -> str:
    """The landmark frame chosen for a run (``"common"`` unless one was asked for)."""
    return result.parameters.get("landmark_frame") or LANDMARK_FRAMES[0]


def export_results(out: str | Path, formats: Iterable[str] = FORMATS, *, landmark_frame: str | None = None) -> list[Path]:
    """Regenerate exports in ``out`` from its store, without recomputing any pair.

    ``landmark_frame`` (``"common"`` or ``"original"``) overrides the run's
    choice for this export.
    """
    result = read_results(out)
    return write_exports(out, result, formats, landmark_frame=landmark_frame or stored_landmark_frame(result))
