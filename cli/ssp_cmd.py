"""``quadfleet export-ssp SCENARIO -o system.ssp``: the scenario's system as an SSP 1.0 package of FMI 2.0 FMUs.

The system is built natively (so a bad value fails here, as for ``quadfleet run``, before anything is
written), every component's FMI 2.0 FMU is built or taken from the build cache, and the package is written
by ``quadfleet.cosim.ssp.write_ssp`` (the scenario's values as SSV parameter sets) and then checked with
``quadfleet.cosim.ssp.check_ssp`` (SSP 1.0 XML schemas, cross-references). The FMUs are not instantiated
here. Needs ``layout = "fleet"``. Exit codes: 0 written and well formed, 1 written with problems,
2 bad input (nothing written).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import click

#: characters XML 1.0 cannot hold (control characters other than tab, newline, carriage return; surrogates)
_NOT_XML = re.compile("[^\t\n\r\x20-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def xml_text(text: str) -> str:
    """``text`` with the characters XML 1.0 cannot hold replaced by U+FFFD (the SSD's description; the
    scenario inside the package, ``resources/scenario.toml``, keeps it exactly)."""
    return _NOT_XML.sub("\ufffd", text)


def export_system_ssp(sc: dict, output: str | Path, protect=()) -> tuple[Path, list[str]]:
    """Write the validated scenario ``sc`` as an SSP of FMI 2.0 FMUs; return (path, problems found).

    The package is written beside ``output`` and moved over it once complete (``quadfleet.files``):
    an earlier file survives any failure; ``protect``: files it must not be (the scenario's chain).
    """
    from quadfleet.cosim.builder import resolved_scenario
    from quadfleet.cosim.runner import check_output_path
    from quadfleet.cosim.ssp import check_ssp, scenario_fmus, write_ssp
    from quadfleet.errors import OutputError
    from quadfleet.files import AtomicOutput, check_destination, describe
    from quadfleet.scenarios.loader import dumps

    out = check_output_path(Path(output), protect)
    system, fmus = scenario_fmus(sc)
    with AtomicOutput(check_destination(out), str(out), "--output") as new:
        staging = new.temp.with_name(f".{new.temp.name}.tmp")  # write_ssp's own temporary file
        try:
            write_ssp(
                system,
                fmus,
                new.temp,
                name=str(sc.get("name") or "quadfleet"),
                description=xml_text(str(sc.get("description", ""))),
                stop_time=float(sc["duration"]),
                scenario_toml=dumps(resolved_scenario(sc, system)),
            )
        except OSError as exc:
            raise OutputError(str(out), describe(exc)) from None
        finally:
            staging.unlink(missing_ok=True)
        problems = check_ssp(new.temp)
    return out, problems


@click.command("export-ssp")
@click.argument("scenario", required=False, default=None)
@click.option(
    "-o",
    "--output",
    metavar="FILE",
    default=None,
    help="SSP file to write (default: <scenario name>.ssp).",
)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a scenario value (repeatable).")
def export_ssp(scenario: str | None, output: str | None, overrides: tuple[str, ...]) -> None:
    """Export SCENARIO (default paper-sim1) as an SSP 1.0 package: SSD, SSV parameter sets, FMI 2.0 FMUs."""
    from quadfleet.errors import ConnectionError_, OutputError, ScenarioError
    from quadfleet.scenarios.loader import DEFAULT_SCENARIO, load_scenario, protected_files

    try:
        sc = load_scenario(scenario, overrides, max_steps=None)
        out = output or f"{sc.get('name') or (scenario or DEFAULT_SCENARIO)}.ssp"
        path, problems = export_system_ssp(sc, out, protected_files(scenario))
    except (ScenarioError, ConnectionError_, OutputError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    if problems:
        click.echo(f"PROBLEMS  {path}: {len(problems)} found", err=True)
        for p in problems:
            click.echo(f"          - {p}", err=True)
        sys.exit(1)
    size = path.stat().st_size / 1e6
    click.echo(f"ok        {path} ({size:.1f} MB): SSP 1.0, schemas and cross-references checked")
