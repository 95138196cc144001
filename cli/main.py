"""The ``quadfleet`` command. Heavy modules are imported inside the commands so ``--help`` stays fast.

Exit codes: 0 success, 1 the run diverged or a component failed (the log is finished and says why),
2 bad input (scenario, option, file; nothing is written), 130/143 interrupted by SIGINT/SIGTERM.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from quadfleet import __version__


def _fail_input(exc: Exception) -> None:
    click.echo(f"error: {exc}", err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="quadfleet")
def main() -> None:
    """Co-simulation of a quadrotor formation under the AFTNTSC controller (and its baselines).

    Start with `quadfleet run` (the paper's Simulation I), then `quadfleet analyze paper-sim1.mcap`.
    """


#: what the progress bar says when a run has not made its first progress after a few seconds
SLOW_START_HINT = (
    "no progress after 3 s: on the first run after an install or a code change numba compiles the kernels "
    "(20-40 s, cached afterwards); large fleets also take a while to start"
)


@main.command()
@click.argument("scenario", required=False, default=None)
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False),
    default=None,
    help="MCAP log to write (default: <scenario name>.mcap).",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a scenario value, e.g. --set outer.k1=0.1 --set method=ftc (repeatable).",
)
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def run(scenario: str | None, output: str | None, overrides: tuple[str, ...], quiet: bool) -> None:
    """Run SCENARIO (a built-in name or a TOML file; default paper-sim1) and write an MCAP log."""
    from quadfleet.cli.progress import ProgressBar
    from quadfleet.cosim.runner import run_scenario
    from quadfleet.errors import ConnectionError_, ScenarioError
    from quadfleet.scenarios.loader import DEFAULT_SCENARIO, load_scenario

    bar = None
    try:
        sc = load_scenario(scenario, overrides)
        out = output or f"{sc.get('name') or (scenario or DEFAULT_SCENARIO)}.mcap"
        if scenario and Path(scenario).is_file() and Path(out).resolve() == Path(scenario).resolve():
            raise ScenarioError("--output", out, "is the scenario file itself")
        bar = None if quiet else ProgressBar(f"{sc.get('name', 'run')} [{sc['method']}]", float(sc["duration"]),
                                             slow_start_hint=SLOW_START_HINT)  # fmt: skip
        result = run_scenario(sc, out, progress=None if bar is None else bar.update)
    except (ScenarioError, ConnectionError_) as exc:
        _fail_input(exc)
        return
    finally:
        if bar is not None:
            bar.close()
    from quadfleet.analysis.report import end_summary  # the wording `quadfleet analyze` uses too

    click.echo(
        f"{end_summary(result.status, result.t_end, result.failed_at)}; {result.steps} steps in "
        f"{result.wall_time:.2f} s wall (real-time factor {result.real_time_factor:.1f}); log: {result.log_path}"
    )
    if result.exit_code != 0:
        click.echo(f"stopped: {result.reason}", err=True)
    sys.exit(result.exit_code)


@main.group()
def scenario() -> None:
    """List and show scenarios."""


@scenario.command("list")
def scenario_list() -> None:
    """The built-in scenarios."""
    from quadfleet.scenarios.loader import builtin_names, load_scenario

    for name in builtin_names():
        sc = load_scenario(name)
        click.echo(f"{name:24s} {sc.get('description', '')}")


@scenario.command("show")
@click.argument("name")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE")
def scenario_show(name: str, overrides: tuple[str, ...]) -> None:
    """Print the resolved scenario NAME (built-in or file) as TOML, with every gain filled in."""
    from quadfleet.cosim.builder import build_system, resolved_scenario
    from quadfleet.errors import ConnectionError_, ScenarioError
    from quadfleet.scenarios.loader import dumps, load_scenario

    try:
        sc = load_scenario(name, overrides)
        click.echo(dumps(resolved_scenario(sc, build_system(sc))), nl=False)
    except (ScenarioError, ConnectionError_) as exc:
        _fail_input(exc)


# commands that live in their own modules (each imports only click at module level, so --help stays fast)
from quadfleet.cli.analyze_cmd import analyze  # noqa: E402
from quadfleet.cli.fmu_cmd import export_fmus  # noqa: E402
from quadfleet.cli.montecarlo_cmd import montecarlo  # noqa: E402
from quadfleet.cli.plot_cmd import plot  # noqa: E402
from quadfleet.cli.scenario_grid import grid  # noqa: E402
from quadfleet.cli.ssp_cmd import export_ssp  # noqa: E402

for _command in (analyze, plot, montecarlo, export_fmus, export_ssp):
    main.add_command(_command)
scenario.add_command(grid)


def entry() -> None:
    """The console script: run the command and exit with its code.

    (quadfleet's FMU library leaves nothing to run at process exit, so a process that loaded FMUs exits
    normally: docs/fmus.md.)"""
    main()
