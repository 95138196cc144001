"""``quadfleet export-fmus``: build co-simulation FMUs of the components and validate each with fmpy.

Each FMU is built (or taken from the build cache, ``quadfleet.fmus.build``), copied to
``DIR/quadfleet_<component>_fmi<version>.fmu`` and checked with ``fmpy.validate_fmu``. The exit code is
0 when every FMU was built and has no problems, 1 otherwise, 2 for bad options.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from quadfleet.components.registry import COMPONENTS


@click.command("export-fmus")
@click.option(
    "-o",
    "--output",
    "out_dir",
    metavar="DIR",
    default=".",
    show_default=True,
    help="Folder to write the FMUs to (created if missing).",
)
@click.option(
    "--fmi", "fmi", type=click.Choice(["2", "3", "both"]), default="2", show_default=True, help="FMI version(s)."
)
@click.option(
    "--agents", type=click.IntRange(min=1), default=6, show_default=True, help="Number of followers N (structural)."
)
@click.option(
    "--actuation",
    type=click.Choice(["force", "thrust"]),
    default="force",
    show_default=True,
    help="Plant/outer-loop actuation (structural).",
)
@click.option(
    "--component",
    "components",
    multiple=True,
    metavar="NAME",
    help="Component to export (repeatable; default: every one that imports): " + ", ".join(COMPONENTS) + ".",
)
def export_fmus(out_dir: str, fmi: str, agents: int, actuation: str, components: tuple[str, ...]) -> None:
    """Export the components as co-simulation FMUs (quadfleet's own FMU library) and validate them with fmpy."""
    from quadfleet.errors import OutputError, ScenarioError
    from quadfleet.files import write_bytes
    from quadfleet.fmus.build import COMPONENTS, build_fmu, unavailable_components, validate

    unknown = [c for c in components if c not in COMPONENTS]
    if unknown:
        raise click.BadParameter(
            f"unknown component(s) {', '.join(unknown)}; choose from {', '.join(COMPONENTS)}",
            param_hint="--component",
        )
    if components:
        names = list(dict.fromkeys(components))
    else:
        missing = unavailable_components()
        for name, why in missing.items():
            click.echo(f"skipped   {name}: does not import ({why})", err=True)
        names = [c for c in COMPONENTS if c not in missing]
    versions = (2, 3) if fmi == "both" else (int(fmi),)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        click.echo(f"error: --output = '{out}': cannot create the folder ({exc.strerror})", err=True)
        sys.exit(2)
    failures = 0
    for name in names:
        for version in versions:
            label = f"{name} (FMI {version}.0)"
            try:
                cached = build_fmu(name, fmi_version=version, n_agents=agents, actuation=actuation)
            except ScenarioError as exc:
                failures += 1
                hint = ""
                if agents != 6:
                    hint = (
                        " (the component's default values are for six followers: export it with "
                        "quadfleet.fmus.build.build_fmu(..., parameters={...}) giving values for N agents)"
                    )
                click.echo(f"FAILED    {label}: {exc}{hint}", err=True)
                continue
            except Exception as exc:  # noqa: BLE001 - report every failure, export the others
                failures += 1
                click.echo(f"FAILED    {label}: {type(exc).__name__}: {exc}", err=True)
                continue
            target = out / f"quadfleet_{name}_fmi{version}.fmu"
            try:  # beside the destination, then moved into place: never a half-written FMU
                write_bytes(target, Path(cached).read_bytes())
            except OutputError as exc:
                click.echo(f"error: {exc}", err=True)
                sys.exit(2)
            problems = validate(target)
            if problems:
                failures += 1
                click.echo(f"PROBLEMS  {target}: {len(problems)} found by fmpy validate", err=True)
                for p in problems:
                    click.echo(f"          - {p}", err=True)
            else:
                size = target.stat().st_size / 1e6
                click.echo(f"ok        {target} ({size:.1f} MB): fmpy validate found no problems")
    if failures:
        click.echo(f"{failures} FMU(s) failed", err=True)
        sys.exit(1)
