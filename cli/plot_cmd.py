"""``quadfleet plot LOG.mcap [LOG2.mcap ...] [-o DIR]``: the paper's figures from run logs (PNG, PDF or SVG).

Only click is imported at module level (``quadfleet --help`` stays fast); matplotlib and numpy are
imported when the command runs.
"""

from __future__ import annotations

import sys

import click


@click.command()
@click.argument("logs", nargs=-1, metavar="[LOGS]...")
@click.option(
    "-o",
    "--output",
    "outdir",
    metavar="DIR",
    default=None,
    help="Folder for the figures (created if needed; default: figures, or DIR/figures with --montecarlo).",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["png", "pdf", "svg"], case_sensitive=False),
    default="png",
    show_default=True,
    help="File format: PNG (raster) or PDF/SVG (vector, for a paper).",
)
@click.option(
    "--dpi", type=click.IntRange(min=30, max=2400), default=200, show_default=True, help="Resolution of PNG files."
)
@click.option(
    "--montecarlo",
    "mc_dir",
    metavar="DIR",
    default=None,
    help="A 'quadfleet montecarlo' folder: Figs. 10-16 (every run overlaid) and the convergence times.",
)
def plot(logs: tuple[str, ...], outdir: str | None, mc_dir: str | None, fmt: str, dpi: int) -> None:
    """Figures of run logs, as in the paper's figures 4-9, and method overlays of several logs.

    Per LOG: positions against the references, top and side views, 3-D trajectories, every obstacle
    encounter to scale, separations (minimum envelope and closest pairs), formation and attitude errors
    with T_c and T_q, control inputs (thrust, torque), adaptive gains and sliding variables. With several
    LOGs, the methods overlaid. With --montecarlo DIR, the Monte Carlo figures of a study folder (the
    convergence-time distributions against the paper's Table 1). Prints the paths written."""
    from quadfleet.analysis.plots import plot_logs
    from quadfleet.errors import OutputError
    from quadfleet.runlog.reader import LogFormatError

    if not logs and mc_dir is None:
        raise click.UsageError("give LOG files or --montecarlo DIR")
    warn = lambda w: click.echo(f"warning: {w}", err=True)
    try:
        paths = plot_logs(list(logs), outdir or "figures", warn=warn, fmt=fmt, dpi=dpi) if logs else []
        if mc_dir is not None:
            from quadfleet.analysis.mc_plots import plot_montecarlo

            paths += plot_montecarlo(mc_dir, outdir, warn=warn, fmt=fmt, dpi=dpi)
    except (LogFormatError, OutputError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except OSError as exc:
        click.echo(f"error: cannot write the figures to '{outdir or 'figures'}': {exc}", err=True)
        sys.exit(2)
    for p in paths:
        click.echo(str(p))
