"""``quadfleet analyze LOG.mcap``: the paper's metrics from a run log (never re-simulates).

Only click is imported at module level so that ``quadfleet --help`` stays fast; numpy and the
analysis modules are imported when the command runs.
"""

from __future__ import annotations

import math
import sys

import click

_POSITIVE = click.FloatRange(min=0.0, min_open=True)


def _finite(ctx: click.Context, param: click.Parameter, value: float | None) -> float | None:
    """Reject NaN and infinities, which click's FloatRange lets through (they compare false)."""
    if value is not None and not math.isfinite(value):
        raise click.BadParameter(f"{value!r} is not a finite number", ctx=ctx, param=param)
    return value


@click.command()
@click.argument("log")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout instead of the table.")
@click.option(
    "--threshold",
    type=_POSITIVE,
    default=0.1,
    show_default=True,
    callback=_finite,
    help="Formation convergence threshold δ (m): max_j |p_j - p0 - D_j| <= δ.",
)
@click.option(
    "--window",
    type=_POSITIVE,
    default=15.0,
    show_default=True,
    callback=_finite,
    help="Convergence window T_w (s) from the start; the default ends before the first obstacle.",
)
@click.option(
    "--attitude-threshold",
    type=_POSITIVE,
    default=0.01,
    show_default=True,
    callback=_finite,
    help="Attitude convergence threshold on max_j |q~_j| (vector part of the error quaternion).",
)
@click.option(
    "--residual-span",
    type=_POSITIVE,
    default=5.0,
    show_default=True,
    callback=_finite,
    help="The steady residual is the max error over the last SPAN seconds of the window.",
)
@click.option(
    "--hold",
    type=click.FloatRange(min=0.0),
    default=None,
    callback=_finite,
    help="T_c and T_q count only if the error stays within its threshold for HOLD s before the window "
    "ends  [default: one period of the run's slowest disturbance sine, 2π s in paper-sim1; 0 without one]",
)
def analyze(
    log: str,
    as_json: bool,
    threshold: float,
    window: float,
    attitude_threshold: float,
    residual_span: float,
    hold: float | None,
) -> None:
    """The paper's metrics of a run log: convergence times, separations, residual, peaks.

    Reads LOG only (never re-simulates): formation and attitude convergence times, minimum
    inter-quadrotor separation and quadrotor-obstacle distance, steady residual, peak thrust and
    torque, and how the run ended. Followers, pairs and obstacles are numbered from 1. A truncated
    or damaged log is analysed as far as it can be read (with a warning); a file that is not a
    quadfleet MCAP log is an error (exit 2).
    """
    import json

    from quadfleet.analysis.report import analyze_log, format_table
    from quadfleet.runlog.reader import LogFormatError

    try:
        result = analyze_log(
            log,
            threshold=threshold,
            window=window,
            attitude_threshold=attitude_threshold,
            residual_span=residual_span,
            hold=hold,
        )
    except LogFormatError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    for w in result["warnings"]:
        click.echo(f"warning: {w}", err=True)
    if as_json:
        click.echo(json.dumps(result, indent=2, allow_nan=False, ensure_ascii=False))
    else:
        click.echo(format_table(result), nl=False)
