"""Command-line interface: thin Click wrappers over the library functions.

Options that several commands share are declared once, below, as decorators
(``@points_option``, ``@sampling_option`` ...); their choice lists are the
library's own constants, so a new method, bound, sampling mode or export
format appears here without an edit. Library errors name parameters
(``points``); :data:`FLAGS` turns them into the flags a user typed.
"""

from __future__ import annotations

import os
import re
import time
import warnings
from typing import Any

import click

from morphoalign import __version__
from morphoalign.collection.export import FORMATS, LANDMARK_FRAMES
from morphoalign.collection.fragments import FIT_POINTS
from morphoalign.collection.sync import SYNC_METHODS
from morphoalign.errors import (
    AdvisedError,
    Interrupted,
    MorphoalignError,
    MorphoalignWarning,
    ParameterError,
    StoredResultsMismatch,
)
from morphoalign.registration.bijective.bounds import BOUND_NAMES
from morphoalign.registration.fragment.fit import MAX_LOOKUPS
from morphoalign.registration.pair import CORRESPONDENCES, METHODS, TRANSFORMS
from morphoalign.sampling import DEFAULT_POINTS, SAMPLING_MODES

#: Library parameter -> command-line flag, where the two differ beyond ``_`` -> ``-``.
FLAGS = {"formats": "--format", "reflection": "--no-reflection", "mode": "--sampling", "directory": "DIR",
         "time_limit": "--time-limit", "mse_atol": "--atol", "P": "A", "Q": "B"}


def flag(parameter: str) -> str:
    """The command-line flag of a library parameter (``time_limit`` -> ``--time-limit``)."""
    return FLAGS.get(parameter, "--" + parameter.replace("_", "-"))


def flag_value(parameter: str, value: Any) -> str:
    """A stored parameter value as the user would have typed it (``--no-reflection``, ``no --time-limit``)."""
    if parameter == "reflection":
        return "reflections allowed" if value else "--no-reflection"
    if value is None:
        return f"no {flag(parameter)}"
    return f"{flag(parameter)} {value}"


class UsageProblem(click.ClickException):
    """A bad option value found by the library: one line, exit code 2 (as Click's own usage errors)."""

    exit_code = 2


#: The next step of an :class:`~morphoalign.errors.AdvisedError` (keys: ``errors.ADVICE``), as a command or a flag.
ADVICE = {
    "align first": "run 'morphoalign align' first",
    "align again": "run 'morphoalign align' again",
    "align to finish": "re-run 'morphoalign align' to finish",
    "recursive": f"use {flag('recursive')} for sub-folders",
}


def cli_message(exc: MorphoalignError) -> str:
    """The message of a library error, speaking of flags and commands instead of parameters and functions."""
    if isinstance(exc, ParameterError):
        return exc.render(flag(exc.parameter))
    if isinstance(exc, AdvisedError):
        return exc.render(ADVICE[exc.advice])
    if isinstance(exc, StoredResultsMismatch):
        reason = exc.reason
        if exc.parameter is not None:
            reason = (f"existing results were computed with {flag_value(exc.parameter, exc.stored)}, "
                      f"not {flag_value(exc.parameter, exc.requested)}")
        return f"{exc.out}: {reason}; use a new --out folder or --overwrite"
    return str(exc)


class _Group(click.Group):
    """A Click group that turns user errors into one-line messages (exit code 1, 2 for a bad option value)
    and prints the library's warnings (:class:`MorphoalignWarning`) once each, as ``warning:`` lines."""

    def invoke(self, ctx: click.Context):
        seen: list[str] = []
        shown = warnings.showwarning

        def collect(message, category, *args, **kwargs):
            if issubclass(category, MorphoalignWarning):
                if str(message) not in seen:
                    seen.append(str(message))
            else:
                shown(message, category, *args, **kwargs)

        with warnings.catch_warnings():
            warnings.simplefilter("always", MorphoalignWarning)
            warnings.showwarning = collect
            try:
                return self._invoke(ctx)
            finally:
                for message in seen:
                    click.echo(f"warning: {message}", err=True)

    def _invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except (Interrupted, KeyboardInterrupt) as exc:
            # What is finished is stored; say so, and exit as a shell expects after Ctrl-C.
            click.echo(str(exc) if isinstance(exc, Interrupted) else "interrupted", err=True)
            ctx.exit(130)
        except MorphoalignError as exc:
            if isinstance(exc, ParameterError) and exc.usage:
                raise UsageProblem(cli_message(exc)) from None
            raise click.ClickException(cli_message(exc)) from None
        except OSError as exc:
            # A folder that cannot be created or written (read-only, a file in
            # the way, full disk) is the user's to fix: name the path, no traceback.
            if exc.filename is None:
                raise click.ClickException(str(exc)) from None
            raise click.ClickException(f"{exc.filename}: {exc.strerror or exc}") from None


class SizeType(click.ParamType):
    """``WxH`` in inches (``8x6``, ``7.5x5``) -> ``(W, H)``."""

    name = "WxH"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        match = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*[xX\u00d7]\s*(\d+(?:\.\d*)?)\s*", str(value))
        if not match:
            self.fail(f"expected WIDTHxHEIGHT in inches such as 8x6, got {value!r}", param, ctx)
        return float(match.group(1)), float(match.group(2))


# -- options shared by several commands (declared once) ----------------------------------------------


def points_option(help: str = "Points per specimen.", default: int | None = DEFAULT_POINTS):
    return click.option("--points", "-k", "points", type=click.IntRange(min=4), default=default,
                        show_default=default is not None, help=help)


#: ``--points`` of the commands whose point files keep their own count by default.
STUDY_POINTS_HELP = (f"Points per specimen [default: {DEFAULT_POINTS} sampled from each mesh; a point file's own "
                     "count, every landmark as given].")


sampling_option = click.option(
    "--sampling", type=click.Choice(SAMPLING_MODES), default=SAMPLING_MODES[0], show_default=True,
    help="FPS over an area-weighted surface sample, or over the mesh vertices.")
seed_option = click.option("--seed", type=int, default=0, show_default=True, help="Seed of the dense surface sample.")
recursive_option = click.option("--recursive", is_flag=True, help="Also read meshes in sub-folders.")
strict_option = click.option("--strict", is_flag=True, help="Stop at the first bad file instead of skipping it.")
method_option = click.option(
    "--method", type=click.Choice(METHODS), default=METHODS[0], show_default=True,
    help="qbnb: certified global optimum (quasi branch and bound); local: auto3dgm's principal-axis starts "
         "(fast, no certificate); rpm-htb: Lian and Zuo's branch and bound over rotation and translation, "
         "stopped by depth.")
bound_option = click.option("--bound", type=click.Choice(BOUND_NAMES), default=BOUND_NAMES[0], show_default=True,
                            help="Cube bound of the qBnB search.")
rtol_option = click.option("--rtol", type=click.FloatRange(min=0.0), default=1e-4, show_default=True,
                           help="Certified when energy - lower bound <= max(atol, rtol * energy).")
atol_option = click.option(
    "--atol", type=click.FloatRange(min=0.0), default=None,
    help="Absolute tolerance on the gap (units of the normalised energy, in [0, 4]) [default: the assignment "
         "kernel's resolution, 1e-8 (|P|^2 + |Q|^2)].")
no_reflection_option = click.option("--no-reflection", "no_reflection", is_flag=True,
                                    help="Rotations only (det +1); by default mirror images are allowed (O(3)).")


correspondence_option = click.option(
    "--correspondence", type=click.Choice(CORRESPONDENCES), default=None,
    help="given: point i of every specimen is the same landmark (TPS/geomorph landmark sets): ordinary and "
         "generalised Procrustes over O(d) with that order, mirror images flagged from the determinant. search: "
         "the correspondence is searched with the rotation, certified (outlines, semilandmarks, unordered points, "
         "meshes). [default: given for point files whose specimens all have --points points, else search]")
transform_option = click.option(
    "--transform", type=click.Choice(TRANSFORMS), default=TRANSFORMS[0], show_default=True,
    help="Family of maps from A into B: rigid (rotation or reflection; a translation too with --overlap below 1), "
         "or, for two 2D point sets with --method rpm-htb, similarity or affine (the homogeneous matrix is printed).")
overlap_option = click.option(
    "--overlap", type=click.FloatRange(min=0.0, max=1.0, min_open=True), default=1.0, show_default=True,
    metavar="F",
    help="Fraction of the points matched one to one in each pair (n_p = round(F n)), for damaged or partial "
         "specimens; the rest is left unmatched and each pair gets a translation. 1: every point (bijective). "
         "Below 1 the distances sqrt(E n / n_p) are no longer a metric.")


def time_limit_option(help: str):
    return click.option("--time-limit", "time_limit", type=click.FloatRange(min=0.0, min_open=True), default=None,
                        help=help)


def workers_option(default: int | None, help: str):
    return click.option("--workers", type=click.IntRange(min=1), default=default, show_default=default is not None,
                        help=help)


landmark_frame_option = click.option(
    "--landmark-frame", "landmark_frame", type=click.Choice(LANDMARK_FRAMES), default=None,
    help="Frame of the landmark files: common (the reference's frame at each specimen's size; on aligned/ID.ply) "
         "or original (each mesh file's own coordinates; on the input mesh) [default: the run's choice, else "
         "common].")


def quiet_option(help: str = "Print nothing but errors."):
    return click.option("--quiet", "-q", is_flag=True, help=help)


def _options(*decorators):
    """Apply ``decorators`` in the order they are listed (first = first in ``--help``)."""
    def apply(function):
        for decorator in reversed(decorators):
            function = decorator(function)
        return function
    return apply


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="morphoalign")
@click.pass_context
def cli(ctx: click.Context) -> None:
    """morphoalign: certified global alignment of specimen surface meshes.

    Point it at a folder of meshes (OFF, PLY, OBJ, STL). It samples each
    specimen into a point cloud, aligns every pair with a certified global
    optimum, synchronises the collection into one frame and writes distance
    matrices, transforms, landmarks and reports.

    Start with `morphoalign align DIR --out OUT`; every command has --help.
    """
    ctx.meta.setdefault("started", time.monotonic())


def load_input(path, *, recursive: bool, strict: bool, min_vertices: int, quiet: bool = False):
    """Load specimens for a command, printing one warning line per skipped file."""
    from morphoalign.io.meshes import load_specimens

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = load_specimens(path, recursive=recursive, strict=strict, min_vertices=min_vertices)
    if not quiet:
        for problem in report.problems:
            click.echo(f"warning: skipping {problem}", err=True)
    return report


def names(items, most: int = 10) -> str:
    """``a, b, c`` for a short list; the first ``most`` and how many more for a long one."""
    items = list(items)
    shown = ", ".join(items[:most])
    return shown if len(items) <= most else f"{shown} and {len(items) - most} more"


#: When this process started (set by :func:`main`); None inside a test runner.
_PROCESS_STARTED: float | None = None


def _process_age() -> float | None:
    """Seconds since this process started (Linux), so that the summary counts start-up and imports too."""
    try:
        with open("/proc/self/stat") as fh:
            ticks = int(fh.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as fh:
            uptime = float(fh.read().split()[0])
        return max(uptime - ticks / os.sysconf("SC_CLK_TCK"), 0.0)
    except (OSError, ValueError, IndexError):
        return None


def elapsed(ctx: click.Context) -> float:
    """The real wall time of the command: since the process started when run from the console script, else
    since the command was invoked."""
    if _PROCESS_STARTED is not None:
        return time.monotonic() - _PROCESS_STARTED
    return time.monotonic() - ctx.find_root().meta.setdefault("started", time.monotonic())


#: What stopped an uncertified pair, and the option that lifts it (keys: ``STOP_REASONS``).
STOP_ADVICE = {
    "time limit": "--time-limit: run the same command without it (or with a longer one) to finish them",
    "box limit": "the cap on live boxes (the search's memory, not a time): a larger --rtol or --atol, or fewer "
                 "--points, lets them finish; a longer --time-limit does not",
    "resolution": "the solver's resolution (boxes too small to split, the gap at rounding level): a larger --atol "
                  "certifies them",
    "max depth": "RPM-HTB's depth limit: --method qbnb certifies them",
}


def correspondence_note(correspondence: str, kind: str) -> str:
    """How the points were corresponded, and how to switch, in a line for a summary."""
    if correspondence == "given":
        return ("given: point i of each specimen is the same landmark (Procrustes in the file's order; "
                "--correspondence search for outlines or semilandmarks)")
    if kind == "points":
        return "search: the certified optimum over all correspondences (--correspondence given for landmarks in one order)"
    return "search: the certified optimum over all correspondences"


def echo_skipped(problems) -> None:
    """Repeat the skipped files in a command's closing summary."""
    if problems:
        click.echo(f"skipped {len(problems)} file(s):")
        for problem in problems:
            click.echo(f"  {problem}")


@cli.command("sample", short_help="Farthest-point sample every mesh or point set into a normalised cloud.")
@click.argument("source", type=click.Path(path_type=str))
@_options(
    points_option(),
    click.option("--out", "-o", "out", type=click.Path(dir_okay=False, path_type=str), required=True,
                 help="Output .npz file (ids, points, centroids, scales)."),
    click.option("--csv", "csv_path", type=click.Path(dir_okay=False, path_type=str), default=None,
                 help="Also write the clouds as long-form CSV to this file."),
    sampling_option, seed_option, recursive_option, strict_option, quiet_option(),
)
def sample_command(source, points, out, csv_path, sampling, seed, recursive, strict, quiet):
    """Farthest-point sample every mesh or point set in SOURCE (a folder or one file).

    Each mesh (ID = file stem) is sampled into POINTS points, evenly over its
    surface by default; a point set (TPS, CSV or text, 2D or 3D; every
    specimen of a TPS file) keeps its own points, farthest-point sampled
    when it has more than POINTS. Each cloud is then centred and scaled to
    unit centroid size. The output .npz holds `ids`, `points` (N x K x d,
    normalised, d = 2 or 3), `centroids` (N x d) and `scales` (N,), so that
    the original coordinates are `points * scale + centroid`. Bad files are
    skipped with a warning (use --strict to stop instead).

    Example:

    \b
        morphoalign sample sample_meshes --points 200 --out clouds.npz --csv clouds.csv
    """
    import numpy as np

    from morphoalign.collection.inputs import INPUT_KINDS, load_study, study_kind
    from morphoalign.io.meshes import write_clouds_csv, write_clouds_npz
    from morphoalign.sampling import check_sample_size, required_vertices, sample_specimens

    check_sample_size(points, sampling)
    if study_kind(source, recursive=recursive) == INPUT_KINDS[0]:
        report = load_input(source, recursive=recursive, strict=strict,
                            min_vertices=required_vertices(points, sampling), quiet=quiet)
    else:
        report = load_study(source, points=points, sampling=sampling, recursive=recursive, strict=strict, minimum=1)
        if not quiet:
            for problem in report.problems:
                click.echo(f"warning: skipping {problem}", err=True)
    clouds = sample_specimens(report.specimens, points, mode=sampling, seed=seed)
    ids = report.ids
    stacked = np.stack([c.points for c in clouds])
    centroids = np.stack([c.centroid for c in clouds])
    scales = np.array([c.scale for c in clouds])
    meta = {"points": points, "sampling": sampling, "seed": seed,
            "files": {s.id: {"path": str(s.path), "sha256": s.sha256} for s in report.specimens}}
    write_clouds_npz(out, ids, stacked, centroids, scales, metadata=meta)
    if csv_path:
        write_clouds_csv(csv_path, ids, stacked, centroids, scales)
    if not quiet:
        click.echo(f"sampled {len(ids)} specimens at {points} points ({sampling}) -> {out}"
                   + (f" and {csv_path}" if csv_path else ""))
        echo_skipped(report.problems)


@cli.command("align", short_help="Align all pairs of a folder of meshes into one frame.")
@click.argument("directory", type=click.Path(path_type=str))
@_options(
    click.option("--out", "-o", "out", type=click.Path(file_okay=False, path_type=str), required=True,
                 help="Output folder: results store and exports (resumed when it exists)."),
    points_option(STUDY_POINTS_HELP, default=None), correspondence_option, method_option, bound_option, rtol_option,
    atol_option, no_reflection_option, overlap_option,
    click.option("--reference", default=None, help="Specimen ID whose frame all results use [default: medoid; with --overlap "
                 "below 1, the medoid of the complete specimens]."),
    seed_option, sampling_option, recursive_option, strict_option,
    workers_option(None, "Local worker processes [default: all cores]."),
    click.option("--scheduler", default=None, metavar="ADDRESS",
                 help="Run the pairs on this Dask distributed scheduler (needs morphoalign[dask])."),
    click.option("--sync", type=click.Choice(SYNC_METHODS), default=SYNC_METHODS[0], show_default=True,
                 help="Synchronisation of the pairwise transforms into one frame."),
    time_limit_option("Seconds per pair; a pair that runs out is kept uncertified (its result then depends on "
                      "machine speed)."),
    landmark_frame_option,
    click.option("--landmarks", "landmarks", type=click.IntRange(min=4), default=None, metavar="N",
                 help="Pseudo-landmarks per specimen [default: --points]. More than --points gives dense "
                      "landmarks: the rotations are certified at --points, and each correspondence along the "
                      "minimum spanning tree is refined from there on a nested N-point sample (not certified "
                      "unless --certify-landmarks)."),
    click.option("--certify-landmarks", "certify_landmarks", is_flag=True,
                 help="Also certify each dense correspondence by qBnB at --landmarks points (much slower)."),
    click.option("--overwrite", is_flag=True, help="Discard existing results in OUT and start afresh."),
    click.option("--report/--no-report", "with_report", default=True, show_default=True,
                 help="Write the PNG/HTML report to OUT/report (re-render later with `morphoalign report`)."),
    quiet_option("No progress or summary; only errors and warnings."),
)
@click.pass_context
def align_command(ctx, directory, out, points, method, bound, rtol, atol, no_reflection, reference, seed, sampling,
                  recursive, strict, workers, scheduler, sync, time_limit, landmark_frame, landmarks, certify_landmarks,
                  overwrite, with_report, quiet, overlap, correspondence):
    """Align every pair of specimens in DIRECTORY and write the results to OUT.

    Each mesh (ID = file stem) is sampled into POINTS points; all N(N-1)/2
    pairs are aligned over O(3) with a certificate; the pairwise transforms
    are synchronised into the reference specimen's frame. OUT receives
    distances.csv / energies.csv / distances.npy (+ specimens.txt), pairs.csv,
    transforms.json, aligned/ID.ply and pseudo-landmarks (morphologika, TPS,
    CSV, Slicer markups). Results are stored as each pair finishes in
    OUT/results.sqlite: running the same command again resumes.

    A folder without meshes is read for point files (TPS with one or many
    specimens, CSV, text; 2D or 3D; DIRECTORY may also be one TPS file):
    each specimen keeps its own points (all of them by default;
    farthest-point sampled down to POINTS when it has more), a 2D study is
    aligned over O(2), and aligned.tps replaces aligned/ID.ply. When every
    specimen has the same points in one homologous order (a landmark file),
    the correspondence is taken as given (Procrustes, as gpagen, with mirror
    images flagged); --correspondence search searches it instead (outlines,
    semilandmarks).

    Example:

    \b
        morphoalign align teeth/ --out teeth_aligned --points 200 --workers 4
    """
    from morphoalign.collection.request import StudyRequest
    from morphoalign.collection.run import align_collection

    request = StudyRequest(
        points=points, method=method, bound=bound, rtol=rtol, atol=atol, reflection=not no_reflection, seed=seed,
        sampling=sampling, time_limit=time_limit, overlap=overlap, correspondence=correspondence,
        landmarks=landmarks, certify_landmarks=certify_landmarks, reference=reference, sync=sync,
        landmark_frame=landmark_frame,
    )
    summary = align_collection(directory, out, request, recursive=recursive, strict=strict, workers=workers,
                               quiet=quiet, overwrite=overwrite, scheduler=scheduler)
    for problem in summary.skipped:
        click.echo(f"warning: skipped {problem}", err=True)
    report = None
    if with_report:
        from morphoalign.collection.run import read_results
        from morphoalign.report.build import build_report, previous_settings

        result = read_results(out)
        # the pair, dpi and size of an earlier `report` stay as the user chose them
        report = build_report(result, out, **previous_settings(out, result))
        for problem in report.not_rendered:
            click.echo(f"warning: {problem.title} not rendered: {problem.reason}", err=True)
    if quiet:
        return
    click.echo(f"aligned {len(summary.specimens)} specimens, {summary.pairs_total} pairs "
               f"({summary.pairs_computed} computed, {summary.pairs_resumed} already stored) "
               f"in {elapsed(ctx):.1f} s -> {summary.out}")
    if summary.added and summary.pairs_resumed:
        click.echo(f"added {len(summary.added)} specimen(s): {names(summary.added)}")
    if summary.removed:
        click.echo(f"removed {len(summary.removed)} specimen(s) no longer in {directory} and their "
                   f"{summary.pairs_dropped} pair(s): {names(summary.removed)}")
    if summary.pairs_resolved:
        click.echo(f"solved {summary.pairs_resolved} stored pair(s) again for the tighter tolerance or time limit")
    certified = summary.pairs_total - len(summary.uncertified)
    if summary.kind == "points":
        # (meshes are always searched: nothing to choose)
        click.echo(f"correspondence: {correspondence_note(summary.correspondence, summary.kind)}")
    if summary.correspondence == "given":
        group = f"SO({summary.dimension})" if no_reflection else f"O({summary.dimension})"
        click.echo(f"{summary.pairs_total} pairs fitted exactly by Procrustes over {group}; frames by generalised "
                   "Procrustes")
    elif method != "local":
        click.echo(f"{certified} of {summary.pairs_total} pairs certified to rtol {rtol:g}")
    else:
        click.echo(f"{summary.pairs_total} pairs aligned by the local method (no certificate; --method qbnb certifies)")
    if method != "local" and summary.uncertified and summary.correspondence != "given":
        click.echo(f"{len(summary.uncertified)} pair(s) not certified to --rtol {rtol:g} (each one's stop_reason "
                   "and gap are in pairs.csv):")
        for reason, pairs in summary.stopped_by.items():
            click.echo(f"  {len(pairs)} stopped by {STOP_ADVICE.get(reason, reason)}")
    out_path = summary.out
    slicer = f" and {out_path / 'landmarks'}/ for 3D Slicer" if summary.dimension == 3 else ""
    click.echo(f"distance matrix: {out_path / 'distances.csv'}; landmarks: {out_path / 'landmarks.tps'} "
               f"(also morphologika, CSV{slicer})")
    click.echo(f"reference: {summary.reference}")
    if summary.mirrored:
        click.echo(f"mirrored relative to the reference ({len(summary.mirrored)}): {names(summary.mirrored)}")
    if summary.outliers:
        click.echo(f"placed against their own pairwise alignments (check these): {names(summary.outliers)}")
    if report is not None:
        click.echo(f"report: {report.index}")
    echo_skipped(summary.skipped)


@cli.command("export", short_help="Rewrite the exports of an align run from its results store.")
@click.argument("out", type=click.Path(file_okay=False, path_type=str))
@_options(
    click.option("--format", "formats", type=click.Choice(("all",) + FORMATS), multiple=True, default=("all",),
                 show_default=True, help="Which exports to regenerate (repeatable)."),
    landmark_frame_option,
    quiet_option(),
)
def export_command(out, formats, landmark_frame, quiet):
    """Regenerate the exports in OUT from its results store, without recomputing.

    OUT is the output folder of `morphoalign align`. The formats are: csv
    (distances.csv, energies.csv, distances.npy, specimens.txt, pairs.csv),
    transforms (transforms.json), aligned (aligned/ID.ply, read from the
    original meshes; aligned.tps for a study of point files) and landmarks
    (landmarks.morphologika.txt, landmarks.tps, landmarks.csv,
    landmarks/ID.mrk.json for 3D Slicer), in the frame of --landmark-frame.

    Example:

    \b
        morphoalign export teeth_aligned --format landmarks --landmark-frame original
    """
    from morphoalign.collection.run import export_results

    chosen = FORMATS if "all" in formats else tuple(f for f in FORMATS if f in formats)
    written = export_results(out, chosen, landmark_frame=landmark_frame)
    if not quiet:
        click.echo(f"wrote {len(written)} file(s) in {out} ({', '.join(chosen)})")


@cli.command("report", short_help="Re-render the PNG/HTML report of an align run.")
@click.argument("out", type=click.Path(file_okay=False, path_type=str))
@_options(
    click.option("--pair", nargs=2, type=str, default=None, metavar="A B",
                 help="Pair for the correspondence and convergence figures [default: largest gap]."),
    click.option("--dpi", type=click.IntRange(20, 1200), default=150, show_default=True,
                 help="Pixels per inch of the PNG figures."),
    click.option("--size", type=SizeType(), default="8x6", show_default=True,
                 help="Figure width x height in inches (the gallery grows in height)."),
    quiet_option("Print nothing but errors and warnings."),
)
def report_command(out, pair, dpi, size, quiet):
    """Re-render the report of OUT from its results store, without recomputing.

    Writes OUT/report/index.html (open it in a browser, no network needed)
    with the alignment gallery, the clouds overlay, one pair's
    correspondences, the clustered distance matrix, the MDS with the minimum
    spanning tree and the certificates of every pair, plus pairs.csv and
    specimens.csv. Works without a display; figures that need OpenGL are
    listed with the reason when no off-screen backend is available.

    Example:

    \b
        morphoalign report teeth_aligned --pair 001 007 --dpi 200 --size 10x7
    """
    from morphoalign.collection.run import read_results
    from morphoalign.report.build import build_report

    summary = build_report(read_results(out), out, dpi=dpi, size=size, pair=tuple(pair) if pair else None)
    for problem in summary.not_rendered:
        click.echo(f"warning: {problem.title} not rendered: {problem.reason}", err=True)
    if not quiet:
        click.echo(f"wrote {len(summary.figures)} figure(s) in {summary.seconds:.1f} s -> {summary.index}")


def _parse_per_species(ctx, param, value):
    try:
        return tuple(int(part) for part in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers such as 4,3,3, got {value!r}") from None


@cli.command("make-samples", short_help="Write the synthetic sample collection and its ground truth.")
@click.argument("out", type=click.Path(file_okay=False, path_type=str))
@_options(
    click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
                 help="Seed of the individual variation, noise and placements."),
    click.option("--per-species", "per_species", default="4,3,3", show_default=True, metavar="N,N,N",
                 callback=_parse_per_species, help="Specimens of species alpha, beta, gamma."),
    quiet_option(),
)
def make_samples_command(out, seed, per_species, quiet):
    """Write a synthetic collection of tooth-like crowns with known alignments to OUT.

    Three species of molar-like crowns with cusps (alpha: broad and low, four
    cusps; beta: long and narrow, five; gamma: short and tall, three), each
    specimen with small individual variation and vertex noise, randomly
    rotated (about a third also mirrored), scaled and translated, as binary
    PLY files, plus OUT/truth.json with every specimen's species and exact
    placement: vertex_on_disk = scale * (orthogonal @ vertex_template) +
    translation. The same seed gives byte-identical files.

    Example:

    \b
        morphoalign make-samples sample_meshes --seed 0
    """
    from morphoalign.synthetic.crowns import TRUTH_FILE, make_collection

    specimens = make_collection(out, n_per_species=per_species, seed=seed)
    if not quiet:
        reflected = sum(sp.truth.reflected for sp in specimens)
        click.echo(f"wrote {len(specimens)} specimens ({reflected} reflected) and {TRUTH_FILE} in {out}")


@cli.command("pair", short_help="Align two meshes or point files; print the certified Procrustes distance.")
@click.argument("mesh_a", metavar="A", type=click.Path(dir_okay=False, path_type=str))
@click.argument("mesh_b", metavar="B", type=click.Path(dir_okay=False, path_type=str))
@_options(
    points_option(STUDY_POINTS_HELP, default=None), correspondence_option, method_option, bound_option, rtol_option,
    atol_option, no_reflection_option, overlap_option, transform_option,
    click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=str), default=None,
                 help="Also write the full result (rotation, permutation, bounds, history) to this file."),
    seed_option,
    time_limit_option("Give up after this many seconds and report the gap reached (not certified)."),
    sampling_option,
    workers_option(2, "Threads sharing the cubes of each depth of the search."),
)
def pair_command(mesh_a, mesh_b, points, method, bound, rtol, atol, no_reflection, json_path, seed,
                 time_limit, sampling, workers, overlap, transform, correspondence):
    """Align two meshes A and B and print the certified Procrustes distance.

    Each mesh is sampled into POINTS points spread evenly over its surface
    (farthest-point sampling; --sampling vertices for FPS over the mesh
    vertices), centred and scaled to unit centroid size. A and B may also
    be point files of one specimen each (TPS, CSV or text, 2D or 3D): their
    own points are used, farthest-point sampled down to POINTS when there are
    more, and two 2D specimens are aligned over O(2). The
    orthogonal map R (a rotation, or a reflection unless --no-reflection)
    and the one-to-one correspondence pi minimising

        energy = sum_i |R a_i - b_pi(i)|^2     (between 0 and 4)

    are found by quasi branch and bound over all rotations, which also proves
    a lower bound: the result is certified when energy - lower bound is
    within the tolerance. distance = sqrt(energy) is the Procrustes distance.
    With --overlap F below 1 only n_p = round(F POINTS) pairs are matched
    (the rest of each cloud is left unmatched: damage, missing parts), the
    clouds are centred but keep their size (a damaged specimen's centroid
    size is not its size), the motion includes a translation
    (b - centroid_b = R (a - centroid_a) + translation, in the input's
    units), and distance = sqrt(energy n / n_p) in those units.
    Two 2D point sets may also be fitted by a similarity or an affine map
    (--method rpm-htb --transform similarity|affine, Lian and Zuo's branch
    and bound, stopped by depth); the homogeneous matrix of the map between
    the centred, unit-size clouds is printed and written to --json.

    The summary lists energy, distance, gap, certified, reflection,
    evaluations (assignment problems solved) and seconds; --json writes the
    same keys plus the input names, rotation, permutation and convergence
    history.

    Example:

    \b
        morphoalign pair teeth/001.off teeth/002.off --points 200 --json 001_002.json
    """
    from pathlib import Path

    from morphoalign.collection.filepair import align_files

    pair = align_files(mesh_a, mesh_b, points=points, correspondence=correspondence, method=method, bound=bound,
                       rtol=rtol, atol=atol, reflection=not no_reflection, overlap=overlap, transform=transform,
                       seed=seed, sampling=sampling, time_limit=time_limit, workers=workers)
    result, points = pair.alignment, pair.points
    click.echo(f"{Path(mesh_a).name} vs {Path(mesh_b).name} ({points} points, {result.method}"
               + (f", {result.bound} bound)" if result.method == "qbnb" else ")"))
    click.echo(f"  energy      {result.energy:.6g}")
    click.echo(f"  distance    {result.distance:.6g}")
    click.echo(f"  gap         {result.gap:.3g} (lower bound {result.lower_bound:.6g})")
    if pair.kind == "points":
        click.echo(f"  correspondence {correspondence_note(pair.correspondence, pair.kind)}")
    if pair.partial:
        click.echo(f"  matched     {result.matches} of {points} points (overlap {overlap:g})")
    if transform != TRANSFORMS[0]:
        rows = [" ".join(f"{v: .6g}" for v in row) for row in result.matrix]
        click.echo(f"  matrix      {rows[0]}   ({transform}, centred unit-size clouds: b = matrix [a; 1])")
        for row in rows[1:]:
            click.echo(f"              {row}")
    click.echo(f"  certified   {'yes' if result.certified else 'no'}")
    if not result.certified:
        click.echo(f"  verdict     {pair.summary()['verdict']}")
    click.echo(f"  reflection  {'yes' if result.is_reflection else 'no'}")
    for j, pose in enumerate(result.alternatives, start=1):
        ratio = f" ({pose.energy / result.energy:.3g} x this one's)" if result.energy > 0 else ""
        click.echo(f"  other pose {j}: energy {pose.energy:.6g}{ratio}, {pose.angle:.0f} degrees from this one"
                   + (", mirrored" if pose.is_reflection != result.is_reflection else ""))
    click.echo(f"  evaluations {result.evaluations}")
    click.echo(f"  seconds     {result.seconds:.3f}")
    if json_path:
        try:
            pair.write_document(json_path)
        except MorphoalignError as exc:
            raise MorphoalignError(f"--json {exc}") from None
        click.echo(f"  wrote {json_path}")


@cli.command("fit", short_help="Fit a fragment or partial scan to a complete model (certified closest point).")
@click.argument("fragment", type=click.Path(path_type=str))
@click.argument("model", type=click.Path(dir_okay=False, path_type=str))
@_options(
    points_option("Points farthest-point sampled from the fragment.", default=FIT_POINTS),
    click.option("--trim", type=click.FloatRange(min=0.0, max=1.0, max_open=True), default=0.0, show_default=True,
                 help="Fraction of fragment points allowed to be outliers (the energy sums the best rest)."),
    rtol_option,
    click.option("--atol", "mse_atol", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
                 help="Absolute tolerance PER POINT (squared model units, Go-ICP's MSE threshold): certified when "
                      "energy - lower bound <= max(atol * k, rtol * energy), k the points counted."),
    no_reflection_option,
    click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=str), default=None,
                 help="Also write the full result (inputs, options, rotation, translation, bounds) to this file."),
    click.option("--out", "-o", "out", type=click.Path(file_okay=False, path_type=str), default=None,
                 help="Output folder, per fragment ID: ID.ply (the fragment's sample of --points points, moved into "
                      "the model's frame), ID.aligned.ply (the fragment's own mesh moved, mesh input only), "
                      "ID.matrix.txt (4x4 matrix), ID.tfm (3D Slicer / ITK transform, LPS), ID.json and ID.png; "
                      "and fits.csv for a folder (resumed when it exists). Needed when FRAGMENT is a folder."),
    seed_option,
    time_limit_option("Seconds per fragment search (the model's index, built once for all fragments, is not "
                      "counted); a fit that runs out is reported uncertified, with the gap reached."),
    click.option("--max-lookups", "max_lookups", type=click.FloatRange(min=0.0), default=float(MAX_LOOKUPS),
                 show_default=True, metavar="N",
                 help="Budget per fragment in closest-point look-ups (translation boxes times --points; the default "
                      "is enough to certify 200-point fragments of 20% of a real molar, in 22-29 s on two cores); a fit "
                      "that runs out is reported uncertified, with the gap reached. 0: no budget."),
    workers_option(2, "Threads sharing the translation boxes of each round (the results do not depend on it)."),
    quiet_option(),
)
@click.pass_context
def fit_command(ctx, fragment, model, points, trim, rtol, mse_atol, no_reflection, json_path, out, seed, time_limit,
                max_lookups, workers, quiet):
    """Fit FRAGMENT (a partial specimen) to the complete MODEL and print the certified fit.

    FRAGMENT and MODEL are meshes (PLY, OFF, OBJ, STL) or point files (CSV,
    TPS, or text with one x y z per line after an optional count line, as
    Go-ICP writes them). The fragment is farthest-point sampled to POINTS
    points; the model is used whole (all its vertices, plus a dense surface
    sample for a coarse mesh). The rotation R (a reflection too unless
    --no-reflection) and translation t minimising, over the best 1 - trim of
    the points,

    \b
        energy = sum_i min_j |R p_i + t - q_j|^2

    are found by nested quasi branch and bound, with a proven lower bound on
    exact closest-point distances. It prints energy, RMSE (model units),
    gap, what is proven (certified, the interval holding the minimum, or "no
    bound yet"), the best other distinct poses found, reflection,
    evaluations and seconds. A fit stops uncertified when --max-lookups or
    --time-limit runs out. FRAGMENT may be a folder: every fragment in it
    is fitted to MODEL and OUT/fits.csv lists them all; running the command
    again fits only what is not yet stored.

    Example:

    \b
        morphoalign fit broken_molar.ply molar.ply --out fitted
    """
    from pathlib import Path

    from morphoalign.collection.fragments import fit_fragments, write_document
    from morphoalign.io.meshes import MESH_EXTENSIONS
    from morphoalign.report.fragment import fragment_figure

    def show(result):
        if quiet or not Path(fragment).is_dir():
            return
        f = result.fit
        state = "certified" if f.certified else f.verdict
        click.echo(f"  {result.id}: rmse {f.rmse:.4g}, gap {f.gap:.3g}, {state}"
                   + (", mirrored" if f.is_reflection else "") + (" (stored)" if result.resumed else f", {f.seconds:.1f} s")
                   + (", may not be part of the model (see fits.csv)" if f.warning else ""))

    summary = fit_fragments(fragment, model, out=out, points=points, trim=trim, rtol=rtol, mse_atol=mse_atol,
                            reflection=not no_reflection, time_limit=time_limit,
                            max_lookups=int(max_lookups) or None, seed=seed, workers=workers,
                            figure=fragment_figure if out else None, progress=show)
    if json_path:
        documents = [r.document for r in summary.results]
        try:
            if summary.table is None:
                write_document(json_path, documents[0])
            else:
                write_document(json_path, {"model": str(model), "fragments": documents})
        except MorphoalignError as exc:
            raise MorphoalignError(f"--json {exc}") from None
    if quiet:
        return
    if summary.table is not None:
        certified = sum(r.fit.certified for r in summary.results)
        resumed = sum(r.resumed for r in summary.results)
        click.echo(f"fitted {len(summary.results)} fragment(s) to {Path(model).name} ({summary.model_points} model "
                   f"points; {resumed} already stored), {certified} certified to rtol {rtol:g}, "
                   f"in {elapsed(ctx):.1f} s -> {summary.table}")
    else:
        f = summary.results[0].fit
        click.echo(f"{Path(fragment).name} -> {Path(model).name} ({points} fragment points, "
                   f"{summary.model_points} model points" + (f", trim {trim:g})" if trim else ")"))
        click.echo(f"  energy      {f.energy:.6g}")
        click.echo(f"  rmse        {f.rmse:.6g} (model units)")
        click.echo(f"  gap         {f.gap:.3g} (lower bound {f.lower_bound:.6g})")
        click.echo(f"  certified   {'yes' if f.certified else 'no (' + f.stop_reason + ')'}")
        click.echo(f"  verdict     {f.verdict}")
        click.echo(f"  reflection  {'yes' if f.is_reflection else 'no'}")
        if f.warning:
            click.echo(f"  warning     {f.warning}")
        for j, pose in enumerate(f.alternatives, start=1):
            click.echo(f"  other pose {j}: rmse {pose.rmse:.6g} (energy {pose.energy:.6g}), {pose.angle:.0f} degrees "
                       f"from this one" + (", mirrored" if pose.is_reflection else ""))
        click.echo(f"  evaluations {f.evaluations} translation boxes, {f.outer_evaluations} rotation cubes")
        click.echo(f"  seconds     {f.seconds + summary.index_seconds:.3f} "
                   f"(model index {summary.index_seconds:.3f})")
    if json_path:
        click.echo(f"  wrote {json_path}")
    if out and summary.table is None:
        first = summary.results[0]
        extra = ".aligned.ply, " if first.shape is not None and first.shape.path.suffix.lower() in MESH_EXTENSIONS else ""
        click.echo(f"  wrote {Path(out) / (first.id + '.ply')} (+ {extra}.matrix.txt, .tfm, .json, .png)")


def main() -> None:
    """Console-script entry point."""
    global _PROCESS_STARTED
    age = _process_age()
    if age is not None:
        _PROCESS_STARTED = time.monotonic() - age
    cli()
