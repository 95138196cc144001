"""``quadfleet scenario grid --followers N [--seed S] [-o FILE.toml]``: a generated N-follower scenario as TOML.

The scenario is ``quadfleet.scenarios.generator.grid_scenario`` (lattice formation, lattice-neighbour graph,
pinned followers spread over the lattice, obstacles along the leader's path; docs/scaling.md); run it with
``quadfleet run FILE.toml``. Only click is imported at module level (``quadfleet --help`` stays fast).
"""

from __future__ import annotations

import sys

import click


@click.command("grid")
@click.option("-n", "--followers", type=click.IntRange(min=1), required=True, help="Number of followers N.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Initial perturbation seed.")
@click.option(
    "--spacing", type=float, default=4.0, show_default=True, help="Lattice spacing (m), >= repulsion outer radius."
)
@click.option(
    "--perturbation",
    type=float,
    default=1.0,
    show_default=True,
    help="Radius (m) of the random initial offset from each lattice slot.",
)
@click.option("--pinned", type=click.IntRange(min=1), default=None, help="Followers pinned to the leader [N^(1/3)].")
@click.option("--obstacles", type=click.IntRange(min=0), default=3, show_default=True, help="Number of obstacles.")
@click.option(
    "--placement",
    type=click.Choice(["gaps", "paths"]),
    default="gaps",
    show_default=True,
    help="gaps: every follower's nominal path clear of the obstacles' outer radius; paths: inside one column's band.",
)
@click.option("--duration", type=float, default=None, help="Simulated time (s) [that of paper-sim1].")
@click.option(
    "-o",
    "--output",
    metavar="FILE",
    default="-",
    help="TOML file to write (default: standard output).",
)
def grid(
    followers: int,
    seed: int,
    spacing: float,
    perturbation: float,
    pinned: int | None,
    obstacles: int,
    placement: str,
    duration: float | None,
    output: str,
) -> None:
    """Write a generated scenario for N followers on a lattice (sparse graph, obstacles along the path)."""
    from quadfleet.errors import OutputError, ScenarioError
    from quadfleet.files import write_text
    from quadfleet.scenarios.generator import grid_scenario
    from quadfleet.scenarios.loader import dumps

    try:
        sc = grid_scenario(
            followers,
            seed,
            spacing=spacing,
            perturbation=perturbation,
            pinned=pinned,
            obstacles=obstacles,
            placement=placement,
            duration=duration,
        )
    except ScenarioError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    text = dumps(sc)
    if output == "-":
        click.echo(text, nl=False)
        return
    try:
        write_text(output, text)  # beside the destination, then moved into place: never half-written
    except OutputError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    click.echo(f"wrote {output}: {sc['description']}", err=True)
