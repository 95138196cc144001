"""``quadfleet export-ssp SCENARIO -o system.ssp``: the scenario's system as an SSP 1.0 package of FMI 2.0 FMUs.

The system is built natively (so a bad value fails here, as for ``quadfleet run``, before anything is
written), every component's FMI 2.0 FMU is built or taken from the build cache, and the package is written
by ``quadfleet.cosim.ssp.write_ssp`` (the scenario's values as SSV parameter sets) and then checked with
``quadfleet.cosim.ssp.check_ssp`` (SSP 1.0 XML schemas, cross-references). The FMUs are not instantiated
here. Needs ``layout = "fleet"``. Exit codes: 0 written and well formed, 1 written with problems,
2 bad input (nothing written).
"""

from __future__ import annotations

import sys
from pathlib import Path

import click


def export_system_ssp(sc: dict, output: str | Path) -> tuple[Path, list[str]]:
    """Write the validated scenario ``sc`` as an SSP of FMI 2.0 FMUs; return (path, problems found)."""
    from quadfleet.cosim.builder import resolved_scenario
    from quadfleet.cosim.runner import check_output_path
    from quadfleet.cosim.ssp import check_ssp, scenario_fmus, write_ssp
    from quadfleet.scenarios.loader import dumps

    out = check_output_path(Path(output))
    system, fmus = scenario_fmus(sc)
    path = write_ssp(
        system,
        fmus,
        out,
        name=str(sc.get("name") or "quadfleet"),
        description=str(sc.get("description", "")),
        stop_time=float(sc["duration"]),
        scenario_toml=dumps(resolved_scenario(sc, system)),
    )
    return path, check_ssp(path)


@click.command("export-ssp")
@click.argument("scenario", required=False, default=None)
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False),
    default=None,
    help="SSP file to write (default: <scenario name>.ssp).",
)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a scenario value (repeatable).")
def export_ssp(scenario: str | None, output: str | None, overrides: tuple[str, ...]) -> None:
    """Export SCENARIO (default paper-sim1) as an SSP 1.0 package: SSD, SSV parameter sets, FMI 2.0 FMUs."""
    from quadfleet.errors import ConnectionError_, ScenarioError
    from quadfleet.scenarios.loader import DEFAULT_SCENARIO, load_scenario

    try:
        sc = load_scenario(scenario, overrides)
        out = output or f"{sc.get('name') or (scenario or DEFAULT_SCENARIO)}.ssp"
        path, problems = export_system_ssp(sc, out)
    except (ScenarioError, ConnectionError_) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    if problems:
        click.echo(f"PROBLEMS  {path}: {len(problems)} found", err=True)
        for p in problems:
            click.echo(f"          - {p}", err=True)
        sys.exit(1)
    size = path.stat().st_size / 1e6
    click.echo(f"ok        {path} ({size:.1f} MB): SSP 1.0, schemas and cross-references checked")
