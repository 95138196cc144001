"""The ``quadfleet`` command. Heavy modules are imported inside the commands so ``--help`` stays fast.

Exit codes: 0 success, 1 the run diverged or a component failed (the log is finished and says why),
2 bad input (scenario, option, file; nothing is written), 130/143 interrupted by SIGINT/SIGTERM.
"""

from __future__ import annotations

import sys

import click

from quadfleet import __version__

#: the default of ``--max-steps`` (``quadfleet.scenarios.checks.MAX_STEPS``, spelt here so that
#: ``--help`` does not import the scenario modules)
MAX_STEPS = 10_000_000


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
    "(a minute or two, cached afterwards); large fleets also take a while to start"
)


@main.command()
@click.argument("scenario", required=False, default=None)
@click.option(
    "-o",
    "--output",
    metavar="FILE",
    default=None,
    help="MCAP log to write (default: <scenario>.mcap, <scenario>-<method>.mcap with another method).",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a scenario value, e.g. --set outer.k1=0.1 --set method=ftc (repeatable).",
)
@click.option("--overwrite", is_flag=True, help="Replace the log if the file exists (else: an error, exit 2).")
@click.option("--json", "as_json", is_flag=True, help="Print the run's metrics as one JSON object (as analyze --json).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
@click.option(
    "--max-steps",
    type=click.IntRange(min=0),
    default=MAX_STEPS,
    show_default=True,
    help="Refuse a run of more communication steps than this (duration / timing.step); 0: no limit.",
)
def run(
    scenario: str | None,
    output: str | None,
    overrides: tuple[str, ...],
    overwrite: bool,
    as_json: bool,
    quiet: bool,
    max_steps: int,
) -> None:
    """Run SCENARIO (a built-in name or a TOML file; default paper-sim1), write an MCAP log and print the
    key metrics (convergence times, separations, residual, peaks; `quadfleet analyze LOG` prints them all).

    An existing log is never replaced silently: the run stops with exit code 2 unless --overwrite is given.
    The log is written beside its destination (<output>.<pid>.partial) and moved into place when the
    run ends, so an earlier file survives every failure before that; a run killed with SIGKILL leaves
    the partial file, which `quadfleet analyze` reads.
    """
    import shlex

    from quadfleet import api
    from quadfleet.cli.progress import ProgressBar
    from quadfleet.errors import ConnectionError_, OutputError, ScenarioError

    bar = None
    command = shlex.join(["quadfleet", "run", *([scenario] if scenario else []), *(f"--set={o}" for o in overrides)])
    invocation = {"interface": "cli", "command": command, "scenario": scenario or "paper-sim1",
                  "overrides": shlex.join(overrides)}  # fmt: skip
    try:
        limit = max_steps or None
        sc, out = api.prepare(scenario, overrides, output, overwrite, max_steps=limit)  # before the progress bar
        bar = None if quiet else ProgressBar(f"{sc.get('name', 'run')} [{sc['method']}]", float(sc["duration"]),
                                             slow_start_hint=SLOW_START_HINT)  # fmt: skip
        result = api.run(
            scenario,
            overrides,
            output=out,
            overwrite=True,
            progress=None if bar is None else bar.update,
            invocation=invocation,
            max_steps=limit,
        )
    except (ScenarioError, ConnectionError_, OutputError) as exc:
        _fail_input(exc)
        return
    finally:
        if bar is not None:
            bar.close()
    for w in result.metrics.get("warnings", []):
        click.echo(f"warning: {w}", err=True)
    if as_json:
        import json

        out = dict(result.metrics, wall_time_s=result.wall_time, steps=result.steps, exit_code=result.exit_code)
        click.echo(json.dumps(out, indent=2, allow_nan=False, ensure_ascii=False))
    else:
        click.echo(result.summary(), nl=False)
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
        sc = load_scenario(name, overrides, max_steps=None)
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
    """The command as earlier console scripts call it: :func:`quadfleet.cli.entry.entry`."""
    from quadfleet.cli.entry import entry as run_command

    run_command()
