"""``quadfleet plot LOG.mcap [LOG2.mcap ...] [-o DIR]``: the paper's figures from run logs, as PNG files.

Only click is imported at module level (``quadfleet --help`` stays fast); matplotlib and numpy are
imported when the command runs.
"""

from __future__ import annotations

import sys

import click


@click.command()
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option(
    "-o",
    "--output",
    "outdir",
    type=click.Path(file_okay=False),
    default="figures",
    show_default=True,
    help="Folder for the PNG files (created if needed).",
)
def plot(logs: tuple[str, ...], outdir: str) -> None:
    """PNG figures of run logs, as in the paper's figures 4-9, and a comparison of several logs.

    Per LOG: positions against the references, 3-D trajectories with the obstacles, inter-quadrotor
    and obstacle distances, formation and quaternion errors, adaptive gains and sliding variables
    (when logged). Prints the paths written."""
    from quadfleet.analysis.logreader import LogFormatError
    from quadfleet.analysis.plots import plot_logs

    try:
        paths = plot_logs(list(logs), outdir, warn=lambda w: click.echo(f"warning: {w}", err=True))
    except LogFormatError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except OSError as exc:
        click.echo(f"error: cannot write the figures to '{outdir}': {exc}", err=True)
        sys.exit(2)
    for p in paths:
        click.echo(str(p))
