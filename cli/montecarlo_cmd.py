"""``quadfleet montecarlo``: the paper's Simulation II and Table 1 (see ``analysis/montecarlo.py``).

Only click is imported at module level so that ``quadfleet --help`` stays fast; numpy, the simulation
and the analysis are imported when the command runs.
"""

from __future__ import annotations

import sys

import click

_POSITIVE = click.FloatRange(min=0.0, min_open=True)


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(",") if x.strip())


@click.command()
@click.argument("scenario", required=False, default=None)
@click.option("--runs", type=click.IntRange(min=1), default=20, show_default=True, help="Runs per method.")
@click.option(
    "--methods",
    default="aftntsc,ftc,ccfc",
    show_default=True,
    help="Comma-separated methods; every method flies the same initial states.",
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=None,
    help="Seed of the study's PCG64 generator (default: the scenario's seed).",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=None,
    help="Worker processes of the local executor (default: the CPU count; ignored with dask).",
)
@click.option(
    "--executor",
    default="local",
    show_default=True,
    metavar="local|dask://HOST:PORT",
    help="Where the runs execute: local processes, or a Dask distributed scheduler.",
)
@click.option(
    "-o",
    "--output",
    "outdir",
    metavar="DIR",
    default="montecarlo",
    show_default=True,
    help="Study folder: table1.md/.csv, summary.json, runs.csv, samples.json, runs/*.mcap.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the JSON summary on stdout instead of the table.")
@click.option("--no-logs", is_flag=True, help="Analyse each run's log from a temporary file and delete it.")
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a scenario value for every run, e.g. --set duration=20 (runs last --window s by default).",
)
@click.option(
    "--threshold",
    type=_POSITIVE,
    default=0.1,
    show_default=True,
    help="Formation convergence threshold δ (m).",
)
@click.option(
    "--window",
    type=_POSITIVE,
    default=15.0,
    show_default=True,
    help="Convergence window T_w (s); also the run duration unless --set duration=... is given.",
)
@click.option(
    "--attitude-threshold",
    type=_POSITIVE,
    default=0.01,
    show_default=True,
    help="Attitude convergence threshold on max_j |q~_j|.",
)
@click.option(
    "--hold",
    type=click.FloatRange(min=0.0),
    default=None,
    help="T_c and T_q count only if the error stays within its threshold for HOLD s before the window "
    "ends  [default: one period of the slowest disturbance sine, 2π s in paper-sim1; 0 without one]",
)
@click.option(
    "--extra-thresholds",
    default="0.05,0.2",
    show_default=True,
    help="Further δ values (m) at which T_c is also reported (comma-separated; empty for none).",
)
@click.option(
    "--sweep",
    default=None,
    metavar="KEY=V1,V2,...",
    help="Robustness sweep: the same study once per value, with --set KEY=Vi added; writes sweep.md/.csv/.json, "
    "figures/sweep.png and one study folder per level (e.g. --sweep faults.links.failure_rate=0,0.1,0.5).",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace an earlier study in the folder: its tables, summaries and run logs are removed when the "
    "study starts (else: an error, exit 2).",
)
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
@click.option(
    "--max-steps",
    type=click.IntRange(min=0),
    default=10_000_000,
    show_default=True,
    help="Refuse runs of more communication steps than this (duration / timing.step); 0: no limit.",
)
def montecarlo(
    scenario: str | None,
    runs: int,
    methods: str,
    seed: int | None,
    workers: int | None,
    executor: str,
    outdir: str,
    as_json: bool,
    no_logs: bool,
    overrides: tuple[str, ...],
    threshold: float,
    window: float,
    attitude_threshold: float,
    hold: float | None,
    extra_thresholds: str,
    sweep: str | None,
    overwrite: bool,
    quiet: bool,
    max_steps: int,
) -> None:
    """Monte Carlo study (the paper's Simulation II): Table 1 of SCENARIO (default paper-sim1).

    Every run starts from the scenario's positions perturbed by U[-0.5, 0.5] m per axis and a random
    attitude (vector part U[-1/3, 1/3]^3, eta = sqrt(1 - |q|^2)), drawn once from one seeded generator
    and flown by every method. Each run is one task (local processes or a Dask cluster); its log is
    analysed like `quadfleet analyze` does. Table 1: mean convergence time, population variance
    (divide by n), min, max, failures. A run that fails or never settles is counted and listed, never
    dropped. The runs are prepared one at a time as workers take them (a large study starts at once).
    Exit 0 when the study finished (failed runs are results), 2 on bad input or an executor that cannot
    be used (nothing written), 1 if the tables cannot be written, 130/143 when interrupted (the summary
    of the finished runs is still written).
    """
    from quadfleet.analysis.montecarlo import (
        ExecutorError,
        StudySettings,
        classify,
        dask_address,
        dumps_json,
        failure_reason,
        prepare_study,
        run_study,
        table_markdown,
    )
    from quadfleet.cli.progress import ProgressBar
    from quadfleet.errors import ConnectionError_, OutputError, ScenarioError

    def fail(exc: Exception) -> None:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)

    try:
        extra = _floats(extra_thresholds)
    except ValueError:
        fail(ScenarioError("--extra-thresholds", extra_thresholds, "expected comma-separated numbers"))
    settings = StudySettings(
        scenario=scenario,
        methods=tuple(m.strip() for m in methods.split(",") if m.strip()),
        runs=runs,
        seed=seed,
        overrides=overrides,
        threshold=threshold,
        window=window,
        attitude_threshold=attitude_threshold,
        extra_thresholds=extra,
        keep_logs=not no_logs,
        hold=hold,
        max_steps=max_steps or None,
    )
    if sweep is not None:
        _run_sweep_command(settings, sweep, executor, workers, outdir, as_json, quiet, overwrite)
        return
    try:
        dask_address(executor)
        study = prepare_study(settings, outdir, overwrite)
    except (ScenarioError, ConnectionError_, ExecutorError, OutputError) as exc:
        fail(exc)
        return

    total = len(study.tasks)
    bar = None if quiet else ProgressBar(f"montecarlo {study.name} ({len(settings.methods)} x {runs} runs)")
    counts = {"failed": 0, "not_settled": 0, "done": 0}

    def progress(done: int, n: int, rec: dict) -> None:
        counts["done"] = done
        outcome = classify(rec)
        if outcome in counts:
            counts[outcome] += 1
        if bar is not None:
            bar.update(done, n, f"{counts['failed']} failed, {counts['not_settled']} not settled")

    summary = _run_study_command(lambda: run_study(study, executor, workers, progress), bar, counts)

    for r in summary["runs"]:
        if r["outcome"] == "failed":
            click.echo(f"run failed: {r['method']} run {r['run']}: {failure_reason(r)}", err=True)
        elif r["outcome"] == "not_settled":
            click.echo(f"not settled: {r['method']} run {r['run']}: {failure_reason(r)}", err=True)
    ex = summary["execution"]
    finished = sum(r["outcome"] != "not_run" for r in summary["runs"])
    click.echo(
        f"{finished} of {total} runs in {ex['wall_time_s']:.1f} s wall on {ex['workers']} worker(s) "
        f"({ex['executor']}), "
        f"{ex['run_time_total_s']:.1f} s of run time (simulation {ex['simulation_time_total_s']:.1f} s, "
        f"analysis {ex['analysis_time_total_s']:.1f} s; CPU {ex['cpu_time_total_s']:.1f} s); results in {study.outdir}",
        err=True,
    )
    if as_json:
        click.echo(dumps_json(summary), nl=False)
    else:
        click.echo(table_markdown(summary), nl=False)
    if ex["interrupted"]:
        click.echo("interrupted: the summary holds the runs that finished", err=True)
        sys.exit(_interrupt_code(summary))


def _interrupt_code(summary: dict) -> int:
    """130 for SIGINT (or Ctrl-C without a handler), 143 for SIGTERM."""
    return 143 if summary["execution"].get("interrupted_by") == "SIGTERM" else 130


def _run_sweep_command(
    settings,
    spec: str,
    executor: str,
    workers: int | None,
    outdir: str,
    as_json: bool,
    quiet: bool,
    overwrite: bool,
) -> None:
    """``--sweep``: prepare every level, run all their runs in one executor, write the tables and figure."""
    from quadfleet.analysis.montecarlo import (
        ExecutorError,
        classify,
        dask_address,
        dumps_json,
        parse_sweep,
        prepare_sweep,
        run_sweep,
        sweep_markdown,
    )
    from quadfleet.cli.progress import ProgressBar
    from quadfleet.errors import ConnectionError_, OutputError, ScenarioError

    try:
        key, values = parse_sweep(spec)
        dask_address(executor)
        prepared = prepare_sweep(settings, key, values, outdir, overwrite)
    except (ScenarioError, ConnectionError_, ExecutorError, OutputError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    total = sum(len(s.tasks) for s in prepared.levels)
    label = f"sweep {key} ({len(values)} levels x {len(settings.methods)} x {settings.runs} runs)"
    bar = None if quiet else ProgressBar(label)
    counts = {"failed": 0, "done": 0}

    def progress(done: int, n: int, rec: dict) -> None:
        counts["done"] = done
        counts["failed"] += classify(rec) != "settled"
        if bar is not None:
            bar.update(done, n, f"{counts['failed']} failed or not settled")

    summary = _run_study_command(lambda: run_sweep(prepared, executor, workers, progress), bar, counts)
    figure = None
    try:
        from quadfleet.analysis.mc_plots import plot_sweep

        figure = plot_sweep(prepared.outdir)
    except ImportError as exc:  # matplotlib missing: the tables are still written
        click.echo(f"no sweep figure: {exc}", err=True)
    ex = summary["execution"]
    click.echo(
        f"{total} runs in {ex['wall_time_s']:.1f} s wall on {ex['workers']} worker(s); results in {prepared.outdir}"
        + (f", figure {figure}" if figure else ""),
        err=True,
    )
    click.echo(dumps_json(summary) if as_json else sweep_markdown(summary), nl=False)
    if ex["interrupted"]:
        click.echo("interrupted: the tables hold the runs that finished", err=True)
        sys.exit(_interrupt_code(summary))


def _run_study_command(run, bar, counts: dict) -> dict:
    """Run a study (or sweep) and return its summary; the progress bar is closed on every path.

    An interrupt (SIGINT/SIGTERM, turned into ``Interrupted`` by the command's handlers, or Ctrl-C)
    stops the runs and the summary of the finished ones is returned (``execution.interrupted``). An
    executor that cannot be used is bad input (exit 2, nothing written); a study file that cannot be
    written is exit 2 before the first run finished, 1 after (one line either way).
    """
    from quadfleet.analysis.montecarlo import ExecutorError
    from quadfleet.errors import OutputError

    try:
        summary = run()
    except (ExecutorError, OutputError) as exc:
        if bar is not None:
            bar.close()
        click.echo(f"error: {exc}", err=True)
        sys.exit(1 if isinstance(exc, OutputError) and counts.get("done") else 2)
    except BaseException:
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    return summary
