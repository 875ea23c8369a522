"""Command-line interface: thin Click wrappers over the library functions."""

from __future__ import annotations

import click

from morphoalign import __version__
from morphoalign.errors import MorphoalignError


class _Group(click.Group):
    """A Click group that turns user errors into one-line messages (exit code 1)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except MorphoalignError as exc:
            raise click.ClickException(str(exc)) from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="morphoalign")
def cli() -> None:
    """morphoalign: certified global alignment of specimen surface meshes.

    Point it at a folder of meshes (OFF, PLY, OBJ, STL). It samples each
    specimen into a point cloud, aligns every pair with a certified global
    optimum, synchronises the collection into one frame and writes distance
    matrices, transforms, landmarks and reports.
    """


def load_input(path, *, recursive: bool, strict: bool, min_vertices: int, quiet: bool = False):
    """Load specimens for a command, printing one warning line per skipped file."""
    import warnings

    from morphoalign.io import load_specimens

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = load_specimens(path, recursive=recursive, strict=strict, min_vertices=min_vertices)
    if not quiet:
        for problem in report.problems:
            click.echo(f"warning: skipping {problem}", err=True)
    return report


def echo_skipped(report) -> None:
    """Repeat the skipped files in a command's closing summary."""
    if report.problems:
        click.echo(f"skipped {len(report.problems)} file(s):")
        for problem in report.problems:
            click.echo(f"  {problem}")


@cli.command("sample")
@click.argument("source", type=click.Path(path_type=str))
@click.option("--points", "-k", "points", type=click.IntRange(min=3), default=200, show_default=True,
              help="Points per specimen.")
@click.option("--out", "-o", "out", type=click.Path(dir_okay=False, path_type=str), required=True,
              help="Output .npz file (ids, points, centroids, scales).")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False, path_type=str), default=None,
              help="Also write the clouds as long-form CSV to this file.")
@click.option("--sampling", type=click.Choice(["surface", "vertices"]), default="surface", show_default=True,
              help="FPS over an area-weighted surface sample, or over the mesh vertices.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the dense surface sample.")
@click.option("--recursive", is_flag=True, help="Also read meshes in sub-folders.")
@click.option("--strict", is_flag=True, help="Stop at the first bad file instead of skipping it.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def sample_command(source, points, out, csv_path, sampling, seed, recursive, strict, quiet):
    """Farthest-point sample every mesh in SOURCE (a folder or one file).

    Each specimen (ID = file stem) is sampled into POINTS points, evenly over
    its surface by default, then centred and scaled to unit centroid size.
    The output .npz holds `ids`, `points` (N x K x 3, normalised),
    `centroids` (N x 3) and `scales` (N,), so that the original coordinates
    are `points * scale + centroid`. Bad files are skipped with a warning
    (use --strict to stop instead).

    Example:

        morphoalign sample sample_meshes --points 200 --out clouds.npz --csv clouds.csv
    """
    import numpy as np

    from morphoalign.io import write_clouds_csv, write_clouds_npz
    from morphoalign.sampling import sample_specimen

    report = load_input(source, recursive=recursive, strict=strict, min_vertices=points, quiet=quiet)
    clouds = [sample_specimen(s, points, mode=sampling, seed=seed) for s in report.specimens]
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
        echo_skipped(report)


def main() -> None:
    """Console-script entry point."""
    cli()
