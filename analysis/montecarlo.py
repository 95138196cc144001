"""The Monte Carlo study of the paper's Simulation II (Table 1): runs, executors, summary tables.

A study flies R perturbed initial states (``analysis.sampling``: one seeded generator, the
same draws for every method) with each of the chosen methods, one simulation per task; run r also gets
its own scenario seed (:func:`run_seed`), so random fault models (link failures, sensor noise) draw a
new realisation per run, the same for every method. It reports per
method the Remark 6 statistics of the formation convergence time T_c(δ) (mean, population variance with
division by n, min, max) and the failures.

- **One task per run.** :func:`execute_run` runs one scenario (``cosim.runner.run_scenario``), then
  measures it from its MCAP log through the analysis library (``runseries.load_run`` and
  ``report.analyze_run``: T_c(δ, window), attitude T_q, max(T_c, T_q), minimum separation and obstacle
  distance at the full logged rate), and returns a JSON-ready record. It never raises: a run that ends
  in any status but ``completed``, raises, or cannot be analysed is a record with ``outcome = "failed"``
  and its reason. It is the one analysis function that simulates; it imports the runner inside the
  function, on the worker, so the rest of ``quadfleet.analysis`` still never loads the master.
- **Executors.** ``local``: a ``ProcessPoolExecutor`` with the ``spawn`` context (``--workers``
  processes). A worker process that dies (killed, out of memory) breaks the whole pool; the runs it took
  down are retried once in a fresh pool and then one by one in pools of their own, so only the run that
  kills its worker is lost (reported as failed), never the others. ``dask://HOST:PORT``: the same tasks
  through ``distributed.Client(tcp://HOST:PORT).get_executor()``; dask is imported only then. Logs are
  written by the workers to ``DIR/runs/`` (on a cluster of several machines that folder must be shared,
  or use ``--no-logs``: each log goes to the worker's temporary folder and is deleted once analysed).
- **Deterministic results.** Each run is deterministic and the records are sorted by run index, so the
  tables are identical whatever the executor and the number of workers. Everything that depends on the
  execution (wall times, executor, worker count) is kept apart, under ``execution`` in the JSON summary.
- **Outcomes.** ``settled`` (T_c found), ``not_settled`` (the run completed but max_j ‖ξ_j‖ is still
  above δ at the end of the window: a failure for the mean, reported separately) and
  ``failed`` (the run did not complete, raised, or its log could not be analysed). Table 1's
  ``failures`` = ``not_settled`` + ``failed_runs``; ``n`` counts the settled runs the statistics use.

Outputs in the study folder: ``table1.md``, ``table1.csv`` (Table 1), ``summary.json`` (everything),
``runs.csv`` (one line per run), ``samples.json`` (the draws, written before the first run) and, unless
``--no-logs``, ``runs/<method>-<run>.mcap``.
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import csv
import io
import json
import math
import multiprocessing
import os
import re
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadfleet.analysis import metrics
from quadfleet.analysis.report import (
    DEFAULT_ATTITUDE_THRESHOLD,
    DEFAULT_THRESHOLD,
    DEFAULT_WINDOW,
    analyze_run,
    disturbance_hold,
    jsonable,
)
from quadfleet.analysis.runseries import load_run
from quadfleet.analysis.sampling import InitialStateDraws, draw_initial_states
from quadfleet.errors import QuadfleetError, ScenarioError
from quadfleet.seeds import seed_stream

DEFAULT_METHODS = ("aftntsc", "ftc", "ccfc")
DEFAULT_RUNS = 20
#: T_c is also reported at these thresholds
DEFAULT_EXTRA_THRESHOLDS = (0.05, 0.2)
LOCAL = "local"
#: the paper's Table 1 (mean convergence time s, variance s²), quoted beside the measured table
PAPER_TABLE1 = {"aftntsc": (4.73, 0.008), "ftc": (5.59, 0.776)}

SETTLED, NOT_SETTLED, FAILED, NOT_RUN = "settled", "not_settled", "failed", "not_run"
TABLE_COLUMNS = (
    "method",
    "runs",
    "n",
    "mean_s",
    "variance_s2",
    "min_s",
    "max_s",
    "failures",
    "not_settled",
    "failed_runs",
)
RUN_COLUMNS = (
    "index",
    "method",
    "run",
    "outcome",
    "status",
    "convergence_time_s",
    "attitude_convergence_time_s",
    "combined_convergence_time_s",
    "min_separation_m",
    "min_separation_pair",
    "min_obstacle_distance_m",
    "min_obstacle_follower",
    "min_obstacle",
    "steady_residual_m",
    "t_end_s",
    "reason",
    "log",
)


class ExecutorError(QuadfleetError):
    """The executor cannot be used (a malformed ``--executor``, an unreachable Dask scheduler)."""


# --- the study description ------------------------------------------------------------------------------


@dataclass(frozen=True)
class StudySettings:
    """What a study runs. ``duration`` ``None``: each run lasts the convergence window (a later
    ``--set duration=...`` in ``overrides`` wins); ``seed`` ``None``: the scenario's ``seed``."""

    scenario: str | None = None
    methods: tuple[str, ...] = DEFAULT_METHODS
    runs: int = DEFAULT_RUNS
    seed: int | None = None
    overrides: tuple[str, ...] = ()
    duration: float | None = None
    threshold: float = DEFAULT_THRESHOLD
    window: float = DEFAULT_WINDOW
    attitude_threshold: float = DEFAULT_ATTITUDE_THRESHOLD
    extra_thresholds: tuple[float, ...] = DEFAULT_EXTRA_THRESHOLDS
    keep_logs: bool = True
    #: seconds the errors must stay within their thresholds before the window ends (``None``: one period
    #: of the slowest disturbance sine of each method's scenario, ``report.disturbance_hold``)
    hold: float | None = None


@dataclass(frozen=True)
class RunTask:
    """One simulation of the study: the complete scenario (initial state applied) and how to measure it.

    ``index`` orders the records (method-major: method k, run r -> k·R + r − 1); ``run`` is 1-based.
    ``log_path`` ``None``: write the log to a temporary file and delete it after the analysis.
    """

    index: int
    method: str
    run: int
    scenario: dict[str, Any]
    log_path: str | None
    log_name: str | None
    threshold: float
    window: float
    attitude_threshold: float
    thresholds: tuple[float, ...]
    hold: float = 0.0


@dataclass
class Study:
    """A prepared study: validated per-method scenarios, the draws and one task per run."""

    settings: StudySettings
    outdir: Path
    name: str
    seed: int
    duration: float
    draws: InitialStateDraws
    tasks: list[RunTask]
    notes: list[str] = field(default_factory=list)


def _check_settings(s: StudySettings) -> None:
    from quadfleet.components import kernel
    from quadfleet.scenarios.schema import METHODS

    kernel.setting()  # a bad QUADFLEET_NUMBA fails the study before it starts

    if not s.methods:
        raise ScenarioError("--methods", "", "give at least one method")
    for m in s.methods:
        if m not in METHODS:
            raise ScenarioError("--methods", m, f"unknown method (methods: {', '.join(METHODS)})")
    if len(set(s.methods)) != len(s.methods):
        raise ScenarioError("--methods", ",".join(s.methods), "a method is listed twice")
    if isinstance(s.runs, bool) or not isinstance(s.runs, int) or s.runs < 1:
        raise ScenarioError("--runs", s.runs, "must be an integer >= 1")
    if s.seed is not None and (isinstance(s.seed, bool) or not isinstance(s.seed, int) or s.seed < 0):
        raise ScenarioError("--seed", s.seed, "must be an integer >= 0")
    for name, v in (
        ("--threshold", s.threshold),
        ("--window", s.window),
        ("--attitude-threshold", s.attitude_threshold),
    ):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ScenarioError(name, v, "must be a finite number > 0")
    for v in s.extra_thresholds:
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ScenarioError("--extra-thresholds", v, "every threshold must be a finite number > 0")
    if s.hold is not None and not (isinstance(s.hold, (int, float)) and math.isfinite(s.hold) and s.hold >= 0):
        raise ScenarioError("--hold", s.hold, "must be a finite number >= 0")
    if s.duration is not None and not (math.isfinite(s.duration) and s.duration > 0):
        raise ScenarioError("--duration", s.duration, "must be a finite number > 0")
    for o in s.overrides:
        if o.split("=", 1)[0].strip() == "method":
            raise ScenarioError("--set", o, "the methods of a study are chosen with --methods")


#: where a study's default hold time comes from (``report.disturbance_hold``), as its tables say it
DISTURBANCE_HOLD = "one period of the slowest disturbance sine"
#: the entropy word that separates the runs' scenario seeds from other streams of the study seed
RUN_SEED_STREAM = 101


def run_seed(study_seed: int, scenario_seed: int, r: int) -> int:
    """The scenario seed of run ``r`` (0-based): each run's random fault models (link failures, sensor
    noise) get their own realisation, and every method flies run ``r`` with the same one (common random
    numbers, like the initial states). The scenario's own seed is part of it, so ``--set seed=...`` (or a
    sweep over ``seed``) still changes the realisations when ``--seed`` fixes the initial states."""
    return seed_stream(study_seed, RUN_SEED_STREAM, scenario_seed, r)


def run_scenario_dict(base: dict[str, Any], draws: InitialStateDraws, r: int, method: str) -> dict[str, Any]:
    """The scenario of run ``r`` (0-based): ``base`` with the drawn initial positions and quaternions and
    the run's seed (:func:`run_seed`)."""
    sc = copy.deepcopy(base)
    sc["fleet"]["initial_position"] = draws.initial_position[r].tolist()
    sc["fleet"]["initial_quaternion"] = draws.quaternion[r].tolist()
    sc["seed"] = run_seed(draws.seed, int(base.get("seed", 0)), r)
    sc["name"] = f"{base.get('name') or 'scenario'}-mc-{method}-{r + 1:03d}"
    return sc


def log_name(method: str, run: int) -> str:
    """The run log's path relative to the study folder."""
    return f"runs/{method}-{run:03d}.mcap"


def prepare_study(settings: StudySettings, outdir: str | Path) -> Study:
    """Validate everything (scenario per method, gains, overrides, options) and draw the initial states.

    Raises :class:`~quadfleet.errors.ScenarioError` (or ``ConnectionError_``) before anything runs or is
    written.
    """
    from quadfleet.cosim.builder import build_system
    from quadfleet.scenarios.loader import load_scenario
    from quadfleet.scenarios.schema import validate

    _check_settings(settings)
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise ScenarioError("--output", str(outdir), "exists and is not a folder")
    duration = settings.window if settings.duration is None else float(settings.duration)
    bases: dict[str, dict[str, Any]] = {}
    for m in settings.methods:
        sc = load_scenario(settings.scenario, [f"method={m}", f"duration={duration!r}", *settings.overrides])
        build_system(sc)  # the method's gain tables are checked by the components' parameter specs
        bases[m] = sc
    first = bases[settings.methods[0]]
    nominal = np.array(first["fleet"]["initial_position"], dtype=float)
    for m, sc in bases.items():
        if not np.array_equal(np.array(sc["fleet"]["initial_position"], dtype=float), nominal):
            raise ScenarioError("fleet.initial_position", m, "the methods' scenarios start from different positions")
    seed = int(first.get("seed", 0)) if settings.seed is None else int(settings.seed)
    draws = draw_initial_states(nominal, settings.runs, seed)
    holds = {m: disturbance_hold(sc) if settings.hold is None else float(settings.hold) for m, sc in bases.items()}
    tasks = []
    for k, m in enumerate(settings.methods):
        for r in range(settings.runs):
            sc = run_scenario_dict(bases[m], draws, r, m)
            validate(sc)
            name = log_name(m, r + 1) if settings.keep_logs else None
            tasks.append(
                RunTask(
                    index=k * settings.runs + r,
                    method=m,
                    run=r + 1,
                    scenario=sc,
                    log_path=str((outdir / name).resolve()) if name else None,
                    log_name=name,
                    threshold=float(settings.threshold),
                    window=float(settings.window),
                    attitude_threshold=float(settings.attitude_threshold),
                    thresholds=tuple(sorted({float(settings.threshold), *map(float, settings.extra_thresholds)})),
                    hold=holds[m],
                )
            )
    run_duration = float(first["duration"])
    notes = []
    if run_duration < settings.window:
        notes.append(
            f"the runs last {run_duration:g} s, less than the {settings.window:g} s window: the convergence "
            f"times are over [0, {run_duration:g}] s"
        )
    return Study(settings, outdir, str(first.get("name") or "scenario"), seed, run_duration, draws, tasks, notes)


# --- one run (executed on a worker) ---------------------------------------------------------------------


def _measure(path: Path, task: RunTask) -> dict[str, Any]:
    """The run's metrics from its log through the analysis library (never from the simulation)."""
    run = load_run(path, threads=0)  # the workers keep the cores busy: a decompression thread only competes
    rep = analyze_run(run, task.threshold, task.window, task.attitude_threshold, hold=task.hold)
    err = metrics.global_error(run.formation_error_norm)
    by_threshold = {
        f"{d:g}": metrics.settling(run.t, err, d, task.window, hold=task.hold).time for d in task.thresholds
    }
    sep, obs = rep["min_separation"], rep["min_obstacle_distance"]
    keep_sep = ("value_m", "pair", "time_s", "below_repulsion_inner_radius")
    keep_obs = ("value_m", "follower", "obstacle", "time_s", "inside_inner_radius")
    return {
        "convergence_time_s": rep["convergence_time_s"],
        "convergence_reason": rep["convergence_reason"],
        "attitude_convergence_time_s": rep["attitude_convergence_time_s"],
        "attitude_convergence_reason": rep["attitude_convergence_reason"],
        "combined_convergence_time_s": rep["combined_convergence_time_s"],
        "convergence_time_by_threshold_s": by_threshold,
        "window_complete": rep["window_complete"],
        "initial_error_m": rep["initial_error_m"],
        "steady_residual_m": rep["steady_residual_m"],
        "min_separation": {k: sep[k] for k in keep_sep} if sep else None,
        "min_obstacle_distance": {k: obs[k] for k in keep_obs} if obs else None,
        "diverged": rep["diverged"],
        "log_status": rep["status"],
        "analysis_warnings": rep["warnings"],
        "analysis_notes": rep["notes"],
    }


def execute_run(task: RunTask) -> dict[str, Any]:
    """Simulate one run, measure it from its log, return its JSON-ready record (never raises ``Exception``).

    The record holds the run status and reason, the metrics (``None`` where undefined), the log's
    relative path (``None`` with ``--no-logs``) and ``timing`` (wall seconds: ``simulation``, ``analysis``,
    ``total``; the worker's CPU seconds ``cpu``, which other load on the machine does not inflate;
    :func:`run_tasks` moves it to the execution facts).
    """
    from quadfleet.cosim.runner import run_scenario

    wall0, cpu0 = time.perf_counter(), time.process_time()
    rec: dict[str, Any] = {"index": task.index, "method": task.method, "run": task.run, "log": task.log_name}
    tmp = None
    if task.log_path is None:
        fd, tmp = tempfile.mkstemp(prefix=f"quadfleet-mc-{task.method}-{task.run:03d}-", suffix=".mcap")
        os.close(fd)
        path = Path(tmp)
    else:
        path = Path(task.log_path)
        path.unlink(missing_ok=True)  # a stale log of an earlier study must not be analysed
    t_sim = 0.0
    try:
        try:
            # the study's workers keep the cores busy: a chunk thread per run would only compete with them
            res = run_scenario(task.scenario, path, progress=None, handle_signals=False, background_log=False)
            rec.update(status=res.status, reason=res.reason, t_end_s=res.t_end, steps=res.steps)
        except Exception as exc:  # the runner finished the log (if it was open) and re-raised
            rec.update(status="error", reason=f"{type(exc).__name__}: {exc}", t_end_s=None, steps=None)
        t_sim = time.perf_counter() - wall0
        if path.is_file() and path.stat().st_size > 0:
            try:
                rec.update(_measure(path, task))
            except Exception as exc:
                rec["analysis_error"] = f"{type(exc).__name__}: {exc}"
        else:
            rec["analysis_error"] = "no log was written"
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
    total = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    rec["timing"] = {"simulation": t_sim, "analysis": total - t_sim, "total": total, "cpu": cpu}
    return jsonable(rec)


def failed_record(task: RunTask, reason: str, status: str = "error") -> dict[str, Any]:
    """The record of a run whose task did not return one (the worker raised or died)."""
    return {
        "index": task.index,
        "method": task.method,
        "run": task.run,
        "log": task.log_name,
        "status": status,
        "reason": reason,
        "t_end_s": None,
        "steps": None,
        "timing": None,
    }


def classify(rec: dict[str, Any]) -> str:
    """``settled``, ``not_settled`` (completed, never within δ in the window) or ``failed``."""
    if rec.get("status") == NOT_RUN:
        return NOT_RUN
    if rec.get("status") != "completed" or rec.get("analysis_error"):
        return FAILED
    return SETTLED if rec.get("convergence_time_s") is not None else NOT_SETTLED


def failure_reason(rec: dict[str, Any]) -> str:
    """Why a run is not in the mean: its stop reason, the analysis error, or why T_c is undefined."""
    outcome = classify(rec)
    if outcome == FAILED:
        if rec.get("status") != "completed":
            return f"{rec.get('status')}: {rec.get('reason')}"
        return f"analysis failed: {rec.get('analysis_error')}"
    if outcome == NOT_SETTLED:
        return str(rec.get("convergence_reason") or "did not settle")
    return str(rec.get("reason") or "")


# --- executors ------------------------------------------------------------------------------------------

_DASK = re.compile(r"^dask://(?P<host>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.\-]+):(?P<port>\d{1,5})$")


def dask_address(spec: str) -> str | None:
    """``None`` for ``local``; ``tcp://HOST:PORT`` for ``dask://HOST:PORT``; :class:`ExecutorError` otherwise."""
    if spec == LOCAL:
        return None
    m = _DASK.match(spec)
    if m is None or not 0 < int(m["port"]) < 65536:
        raise ExecutorError(f"--executor {spec!r}: expected 'local' or 'dask://HOST:PORT'")
    return f"tcp://{m['host']}:{int(m['port'])}"


def default_workers() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


Collect = Callable[[RunTask, dict[str, Any]], None]


def _drain(futures: dict[cf.Future, RunTask], collect: Collect, broken: list[RunTask] | None) -> None:
    """Hand each finished future's record to ``collect``; tasks of a broken pool go to ``broken``."""
    from concurrent.futures.process import BrokenProcessPool

    for fut in cf.as_completed(futures):
        task = futures[fut]
        try:
            rec = fut.result()
        except BrokenProcessPool:
            if broken is None:
                raise
            broken.append(task)
            continue
        except Exception as exc:
            rec = failed_record(task, f"the task raised {type(exc).__name__}: {exc}")
        collect(task, rec)


def _stop_pool(pool: cf.ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the worker processes this study started (an interrupt)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=10)


def _pool_round(tasks: Sequence[RunTask], workers: int, fn: Callable, collect: Collect) -> list[RunTask]:
    """Run ``tasks`` on one spawn pool; returns the tasks lost to a broken pool (a worker died)."""
    pool = cf.ProcessPoolExecutor(max_workers=max(1, min(workers, len(tasks))), mp_context=_spawn())
    broken: list[RunTask] = []
    try:
        futures = {pool.submit(fn, task): task for task in tasks}
        _drain(futures, collect, broken)
    except BaseException:
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    return sorted(broken, key=lambda t: t.index)


def _spawn():
    return multiprocessing.get_context("spawn")


def _run_local(tasks: Sequence[RunTask], workers: int, fn: Callable, collect: Collect) -> None:
    lost = _pool_round(tasks, workers, fn, collect)
    if lost:  # a worker died: the others' runs were only collateral, retry them together once
        lost = _pool_round(lost, workers, fn, collect)
    for task in lost:  # still broken: one pool per run, so a run that kills its worker takes only itself
        again = _pool_round([task], 1, fn, collect)
        for t in again:
            collect(t, failed_record(t, "the worker process died while running it (killed or out of memory?)"))


def _run_dask(address: str, tasks: Sequence[RunTask], fn: Callable, collect: Collect) -> int:
    try:
        from distributed import Client
    except ImportError as exc:
        raise ExecutorError(f"--executor dask://...: the 'distributed' package is not installed ({exc})") from None
    try:
        client = Client(address, timeout=15, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ExecutorError(f"cannot connect to the Dask scheduler at {address}: {exc}") from None
    try:
        try:
            client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            raise ExecutorError(f"the Dask scheduler at {address} has no workers") from None
        n_workers = len(client.scheduler_info().get("workers", {}))
        executor = client.get_executor(pure=False)
        futures = {executor.submit(fn, task): task for task in tasks}
        try:
            _drain(futures, collect, None)
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
        return n_workers
    finally:
        client.close()


@dataclass
class Execution:
    """How a study was executed (kept out of the result tables: it differs between executions)."""

    executor: str
    workers: int
    wall_time_s: float
    interrupted: bool
    #: per run index: wall seconds of the ``simulation``, the ``analysis``, the ``total``, and ``cpu`` seconds
    run_timing: dict[int, dict[str, float] | None]

    def to_dict(self) -> dict[str, Any]:
        timings = [v for v in self.run_timing.values() if v]
        total = lambda key: float(sum(v[key] for v in timings if v.get(key) is not None))
        return {
            "executor": self.executor,
            "workers": self.workers,
            "wall_time_s": self.wall_time_s,
            "interrupted": self.interrupted,
            "run_time_total_s": total("total"),
            "simulation_time_total_s": total("simulation"),
            "analysis_time_total_s": total("analysis"),
            "cpu_time_total_s": total("cpu"),
            "run_timing_s": [self.run_timing[k] for k in sorted(self.run_timing)],
        }


def run_tasks(
    tasks: Sequence[RunTask],
    executor: str = LOCAL,
    workers: int | None = None,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
    fn: Callable[[RunTask], dict[str, Any]] = execute_run,
) -> tuple[list[dict[str, Any]], Execution]:
    """Execute every task (one per run) and return the records sorted by index, and the execution facts.

    ``progress(done, total, record)`` is called as each run finishes. An interrupt (KeyboardInterrupt,
    also raised for SIGTERM by the CLI) stops the study: the runs not finished get ``not_run`` records
    and ``Execution.interrupted`` is set. ``fn`` must be importable by the workers (a module function).
    """
    address = dask_address(executor)
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ScenarioError("--workers", workers, "must be >= 1")
    records: dict[int, dict[str, Any]] = {}

    def collect(task: RunTask, rec: dict[str, Any]) -> None:
        records[task.index] = rec
        if progress is not None:
            progress(len(records), len(tasks), rec)

    t0 = time.perf_counter()
    interrupted = False
    n_workers = min(workers, len(tasks))
    try:
        if address is None:
            _run_local(tasks, workers, fn, collect)
        else:
            n_workers = _run_dask(address, tasks, fn, collect)
    except KeyboardInterrupt:
        interrupted = True
    wall = time.perf_counter() - t0
    for task in tasks:
        if task.index not in records:
            records[task.index] = failed_record(task, "the study was interrupted before this run finished", NOT_RUN)
    ordered = [records[k] for k in sorted(records)]
    timing = {r["index"]: r.pop("timing", None) for r in ordered}
    return ordered, Execution(executor, n_workers, wall, interrupted, timing)


# --- statistics and tables ------------------------------------------------------------------------------


def _stats_dict(values: Iterable[float | None]) -> dict[str, Any]:
    return jsonable(metrics.population_statistics(values).to_dict())


def _worst(recs: list[dict[str, Any]], key: str) -> dict[str, Any] | None:
    """The smallest ``key`` entry (min separation / obstacle distance) over the completed runs, with its run."""
    have = [r for r in recs if r.get("status") == "completed" and r.get(key)]
    if not have:
        return None
    best = min(have, key=lambda r: r[key]["value_m"])
    return {**best[key], "run": best["run"]}


def method_summary(recs: list[dict[str, Any]], thresholds: Sequence[float]) -> dict[str, Any]:
    """Per-method statistics: T_c (Table 1), T_q, max(T_c, T_q), T_c at every threshold, safety minima."""
    outcome = [classify(r) for r in recs]
    ran = [r for r, o in zip(recs, outcome) if o != NOT_RUN]
    oc = [o for o in outcome if o != NOT_RUN]
    usable = [o != FAILED for o in oc]

    def values(key: str) -> list[float | None]:
        return [r.get(key) if ok else None for r, ok in zip(ran, usable)]

    tc = [r.get("convergence_time_s") if o == SETTLED else None for r, o in zip(ran, oc)]
    by_thr = {
        f"{d:g}": _stats_dict(
            (r.get("convergence_time_by_threshold_s") or {}).get(f"{d:g}") if ok else None for r, ok in zip(ran, usable)
        )
        for d in thresholds
    }
    residuals = [r["steady_residual_m"] for r, o in zip(ran, oc) if o == SETTLED and r.get("steady_residual_m")]
    return {
        "runs": len(ran),
        "not_run": len(recs) - len(ran),
        "settled": oc.count(SETTLED),
        "not_settled": oc.count(NOT_SETTLED),
        "failed_runs": oc.count(FAILED),
        "convergence_time_s": _stats_dict(tc),
        "attitude_convergence_time_s": _stats_dict(values("attitude_convergence_time_s")),
        "combined_convergence_time_s": _stats_dict(values("combined_convergence_time_s")),
        "convergence_time_by_threshold_s": by_thr,
        "max_steady_residual_m": max(residuals) if residuals else None,
        "min_separation": _worst(ran, "min_separation"),
        "min_obstacle_distance": _worst(ran, "min_obstacle_distance"),
    }


def table_rows(per_method: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Table 1: method, runs, n, mean, population variance, min, max of T_c and the failure counts."""
    rows = []
    for m, s in per_method.items():
        st = s["convergence_time_s"]
        rows.append(
            {
                "method": m,
                "runs": s["runs"],
                "n": st["n"],
                "mean_s": st["mean"],
                "variance_s2": st["variance"],
                "min_s": st["min"],
                "max_s": st["max"],
                "failures": s["not_settled"] + s["failed_runs"],
                "not_settled": s["not_settled"],
                "failed_runs": s["failed_runs"],
            }
        )
    return rows


def summarize(study: Study, records: list[dict[str, Any]], execution: Execution | None = None) -> dict[str, Any]:
    """The JSON summary: the study, Table 1, per-method details, failures, every run, the execution."""
    s = study.settings
    for r in records:
        r["outcome"] = classify(r)
    thresholds = study.tasks[0].thresholds if study.tasks else (s.threshold,)
    per_method = {m: method_summary([r for r in records if r["method"] == m], thresholds) for m in s.methods}
    failures = [
        {
            "method": r["method"],
            "run": r["run"],
            "outcome": r["outcome"],
            "status": r.get("status"),
            "reason": failure_reason(r),
        }
        for r in records
        if r["outcome"] in (FAILED, NOT_SETTLED, NOT_RUN)
    ]
    summary = {
        "study": {
            "scenario": study.name,
            "source": s.scenario,
            "methods": list(s.methods),
            "runs_per_method": s.runs,
            "seed": study.seed,
            "generator": "numpy.random.Generator(PCG64(seed))",
            "duration_s": study.duration,
            "threshold_m": s.threshold,
            "window_s": s.window,
            "attitude_threshold": s.attitude_threshold,
            "hold_s": {t.method: t.hold for t in study.tasks},
            "hold_source": "--hold" if s.hold is not None else DISTURBANCE_HOLD,
            "thresholds_m": list(thresholds),
            "overrides": list(s.overrides),
            "logs": "runs/" if s.keep_logs else None,
            "samples": "samples.json",
            "variance": "population variance (divide by n, numpy ddof=0), Remark 6",
            "notes": list(study.notes),
        },
        "table": table_rows(per_method),
        "methods": per_method,
        "failures": failures,
        "runs": records,
    }
    if execution is not None:
        summary["execution"] = execution.to_dict()
    return jsonable(summary)


def _f(x: Any, fmt: str = ".3f") -> str:
    return "—" if x is None else f"{x:{fmt}}"


def _hold_text(study: dict[str, Any]) -> str:
    """The hold-time clause of the T_c definition (the errors within their thresholds for >= H s)."""
    holds = study.get("hold_s") or {}
    values = sorted(set(holds.values()))
    if not values or values == [0.0]:
        return ""
    if len(values) == 1:
        which = f"{values[0]:.3g} s"
    else:
        which = ", ".join(f"{m} {h:.3g} s" for m, h in holds.items())
    source = study.get("hold_source") or DISTURBANCE_HOLD
    return f", for at least the hold time ({which}: {source}; T_q likewise)"


def table_markdown(summary: dict[str, Any]) -> str:
    """Table 1 and the secondary tables as Markdown (no execution details: identical across executors)."""
    st = summary["study"]
    lines = [
        f"# Monte Carlo study (Simulation II): {st['scenario']}, {st['runs_per_method']} runs per method",
        "",
        f"Seed {st['seed']} ({st['generator']}), the same initial states for every method; runs of "
        f"{st['duration_s']:g} s. T_c(δ = {st['threshold_m']:g} m): the time after which "
        f"max_j |p_j - p0 - D_j| stays <= δ until the end of the {st['window_s']:g} s window{_hold_text(st)}. "
        "Variance: population variance (divide by n). n: runs that settled; failures = not settled + failed "
        "runs (not in the mean).",
        "",
        "## Table 1: formation convergence time",
        "",
        "| method | runs | n | mean T_c (s) | variance (s²) | min (s) | max (s) | failures | not settled "
        "| failed runs |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in summary["table"]:
        lines.append(
            f"| {r['method']} | {r['runs']} | {r['n']} | {_f(r['mean_s'])} | {_f(r['variance_s2'], '.4g')} | "
            f"{_f(r['min_s'])} | {_f(r['max_s'])} | {r['failures']} | {r['not_settled']} | {r['failed_runs']} |"
        )
    paper = [f"{m.upper()} {v[0]} s / {v[1]} s²" for m, v in PAPER_TABLE1.items()]
    lines += ["", f"Paper, Table 1 (mean / variance, 20 runs): {', '.join(paper)}.", ""]
    lines += [
        "## Attitude and combined convergence",
        "",
        f"T_q: max_j |q~_j| <= {st['attitude_threshold']:g}; combined: max(T_c, T_q). Over the runs that "
        "completed (n: runs with a value).",
        "",
        "| method | n T_q | mean T_q (s) | variance T_q (s²) | max T_q (s) | n comb. | mean comb. (s) | "
        "variance comb. (s²) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for m, s in summary["methods"].items():
        q, c = s["attitude_convergence_time_s"], s["combined_convergence_time_s"]
        lines.append(
            f"| {m} | {q['n']} | {_f(q['mean'])} | {_f(q['variance'], '.4g')} | {_f(q['max'])} | {c['n']} | "
            f"{_f(c['mean'])} | {_f(c['variance'], '.4g')} |"
        )
    for m in summary["methods"]:
        ran = [r for r in summary["runs"] if r["method"] == m and r.get("outcome") in (SETTLED, NOT_SETTLED)]
        missing = [r for r in ran if r.get("attitude_convergence_time_s") is None]
        if missing:
            first = missing[0]
            reason = str(first.get("attitude_convergence_reason") or "no value").replace("|", "\\|")
            lines += ["", f"{m}: no T_q in {len(missing)} of {len(ran)} completed runs (run {first['run']}: {reason})."]
    thr = st["thresholds_m"]
    lines += [
        "",
        "## T_c at other thresholds",
        "",
        "| method | " + " | ".join(f"δ = {d:g} m: n, mean (s), variance (s²)" for d in thr) + " |",
        "| --- |" + " ---: |" * len(thr),
    ]
    for m, s in summary["methods"].items():
        cells = []
        for d in thr:
            x = s["convergence_time_by_threshold_s"][f"{d:g}"]
            cells.append(f"{x['n']}, {_f(x['mean'])}, {_f(x['variance'], '.4g')}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Safety (completed runs)",
        "",
        "| method | min separation (m) | pair | run | t (s) | min obstacle distance (m) | follower | obstacle | "
        "run | t (s) | max steady residual (m) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for m, s in summary["methods"].items():
        sep, obs = s["min_separation"], s["min_obstacle_distance"]
        sep_cells = (
            f"{sep['value_m']:.3f} | {sep['pair'][0]}–{sep['pair'][1]} | {sep['run']} | {sep['time_s']:.3f}"
            if sep
            else "— | — | — | —"
        )
        obs_cells = (
            f"{obs['value_m']:.3f} | {obs['follower']} | {obs['obstacle']} | {obs['run']} | {obs['time_s']:.3f}"
            if obs
            else "— | — | — | — | —"
        )
        lines.append(f"| {m} | {sep_cells} | {obs_cells} | {_f(s['max_steady_residual_m'], '.3g')} |")
    if summary["failures"]:
        lines += [
            "",
            "## Runs not in the mean",
            "",
            "| method | run | outcome | reason |",
            "| --- | ---: | --- | --- |",
        ]
        for f in summary["failures"]:
            reason = str(f["reason"]).replace("|", "\\|").replace("\n", " ")
            lines.append(f"| {f['method']} | {f['run']} | {f['outcome'].replace('_', ' ')} | {reason} |")
    for n in st["notes"]:
        lines += ["", f"Note: {n}"]
    return "\n".join(lines) + "\n"


def _csv(rows: Iterable[Sequence[Any]], header: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in row])
    return buf.getvalue()


def table_csv(summary: dict[str, Any]) -> str:
    """Table 1 as CSV (full-precision numbers; empty cells where a statistic is undefined)."""
    return _csv(([r[c] for c in TABLE_COLUMNS] for r in summary["table"]), TABLE_COLUMNS)


def runs_csv(summary: dict[str, Any]) -> str:
    """One line per run: outcome, metrics, reason, log."""

    def row(r: dict[str, Any]) -> list[Any]:
        sep, obs = r.get("min_separation") or {}, r.get("min_obstacle_distance") or {}
        pair = sep.get("pair")
        return [
            r["index"],
            r["method"],
            r["run"],
            r["outcome"],
            r.get("status"),
            r.get("convergence_time_s"),
            r.get("attitude_convergence_time_s"),
            r.get("combined_convergence_time_s"),
            sep.get("value_m"),
            f"{pair[0]}-{pair[1]}" if pair else None,
            obs.get("value_m"),
            obs.get("follower"),
            obs.get("obstacle"),
            r.get("steady_residual_m"),
            r.get("t_end_s"),
            failure_reason(r) if r["outcome"] != SETTLED else r.get("reason"),
            r.get("log"),
        ]

    return _csv((row(r) for r in summary["runs"]), RUN_COLUMNS)


#: a JSON list of numbers (and nulls) only, as ``json.dumps(indent=...)`` spreads it over lines (the line
#: breaks make sure it is structure, not text inside a string: JSON strings hold no raw newline)
_NUM = r"(?:-?[0-9][0-9.eE+-]*|null)"
_NUMBER_LIST = re.compile(r"\[\n\s*(" + _NUM + r"(?:,\n\s*" + _NUM + r")*)\n\s*\]")


def dumps_json(obj: Any) -> str:
    """Indented JSON with every innermost list of numbers on one line (vectors and quaternions stay readable)."""
    text = json.dumps(jsonable(obj), indent=2, allow_nan=False, ensure_ascii=False)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text) + "\n"


def write_samples(study: Study) -> Path:
    """``samples.json``: the draws (written before the first run, so an interrupted study keeps them)."""
    study.outdir.mkdir(parents=True, exist_ok=True)
    d = {
        "scenario": study.name,
        "methods": list(study.settings.methods),
        **study.draws.to_dict(),
        "run_seeds": [t.scenario["seed"] for t in study.tasks if t.method == study.settings.methods[0]],
    }
    path = study.outdir / "samples.json"
    path.write_text(dumps_json(d))
    return path


def write_summary(study: Study, summary: dict[str, Any]) -> list[Path]:
    """``summary.json``, ``table1.md``, ``table1.csv`` and ``runs.csv`` in the study folder."""
    out = study.outdir
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "summary.json": dumps_json(summary),
        "table1.md": table_markdown(summary),
        "table1.csv": table_csv(summary),
        "runs.csv": runs_csv(summary),
    }
    paths = []
    for name, text in files.items():
        (out / name).write_text(text, encoding="utf-8")
        paths.append(out / name)
    return paths


def run_study(
    study: Study,
    executor: str = LOCAL,
    workers: int | None = None,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
    fn: Callable[[RunTask], dict[str, Any]] = execute_run,
) -> dict[str, Any]:
    """Run a prepared study, write every output file and return the summary (see the module docstring)."""
    dask_address(executor)  # a malformed --executor fails before anything is written
    write_samples(study)
    if study.settings.keep_logs:
        (study.outdir / "runs").mkdir(parents=True, exist_ok=True)
    records, execution = run_tasks(study.tasks, executor, workers, progress, fn)
    summary = summarize(study, records, execution)
    write_summary(study, summary)
    return summary


# --- robustness sweep: the same study at several values of one scenario key -----------------------------
SWEEP_COLUMNS = ("key", "value", *TABLE_COLUMNS, "min_separation_m", "min_obstacle_distance_m")


@dataclass
class Sweep:
    """A prepared sweep: one :class:`Study` per level of ``key``, each in ``outdir/level-KK``."""

    key: str
    values: tuple[str, ...]
    outdir: Path
    levels: list[Study]


def parse_sweep(text: str) -> tuple[str, tuple[str, ...]]:
    """``KEY=V1,V2,...`` -> (KEY, (V1, V2, ...)); each level adds ``--set KEY=Vi`` to the study.

    The values are kept as text and parsed by the scenario loader like any ``--set`` value (so a value
    holding a comma, e.g. a list, cannot be swept). Raises ScenarioError for a malformed spec, an empty
    or repeated value, or ``method`` (the methods are a study's ``--methods``).
    """
    key, sep, rest = text.partition("=")
    key = key.strip()
    values = tuple(v.strip() for v in rest.split(","))
    if not sep or not key or not rest.strip():
        raise ScenarioError("--sweep", text, "expected KEY=V1,V2,... (e.g. faults.links.failure_rate=0,0.5)")
    if key == "method":
        raise ScenarioError("--sweep", text, "the methods of a study are chosen with --methods")
    if any(not v for v in values):
        raise ScenarioError("--sweep", text, "empty value in the list")
    if len(set(values)) != len(values):
        raise ScenarioError("--sweep", text, "a value is listed twice")
    return key, values


def level_folder(k: int) -> str:
    """Folder of level ``k`` (0-based) inside the sweep folder."""
    return f"level-{k + 1:02d}"


def prepare_sweep(settings: StudySettings, key: str, values: Sequence[str], outdir: str | Path) -> Sweep:
    """Validate and prepare every level: ``settings`` with ``--set key=value`` appended (it wins over an
    earlier override of the same key). Every level draws the same initial states (same seed): common
    random numbers, so the levels differ only by the swept value. Raises before anything runs."""
    from dataclasses import replace

    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise ScenarioError("--output", str(outdir), "exists and is not a folder")
    levels = [
        prepare_study(replace(settings, overrides=(*settings.overrides, f"{key}={v}")), outdir / level_folder(k))
        for k, v in enumerate(values)
    ]
    return Sweep(key, tuple(values), outdir, levels)


def _over_runs(recs: list[dict[str, Any]], key: str) -> float | None:
    """The smallest ``key`` value (m) over every run that has one, failed runs included."""
    vals = [r[key]["value_m"] for r in recs if r.get(key) and r[key].get("value_m") is not None]
    return min(vals) if vals else None


def sweep_rows(sweep: Sweep, summaries: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per level and method: the T_c statistics and failures of Table 1, and the minimum separation and
    obstacle distance over *all* its runs (failed ones included: a collision is the minimum that matters
    in a robustness study; the level's own ``summary.json`` also has the completed-runs minima)."""
    rows = []
    for value, s in zip(sweep.values, summaries):
        for row in s["table"]:
            recs = [r for r in s["runs"] if r["method"] == row["method"]]
            rows.append(
                {
                    "key": sweep.key,
                    "value": value,
                    **row,
                    "min_separation_m": _over_runs(recs, "min_separation"),
                    "min_obstacle_distance_m": _over_runs(recs, "min_obstacle_distance"),
                }
            )
    return rows


def sweep_summary(sweep: Sweep, summaries: Sequence[dict[str, Any]], execution: Execution | None = None) -> dict:
    """The sweep's JSON summary: the key, the levels (value, folder) and one row per level and method."""
    st = summaries[0]["study"] if summaries else {}
    out = {
        "sweep": {
            "key": sweep.key,
            "values": list(sweep.values),
            "levels": [{"value": v, "folder": level_folder(k)} for k, v in enumerate(sweep.values)],
            "scenario": st.get("scenario"),
            "methods": st.get("methods"),
            "runs_per_method": st.get("runs_per_method"),
            "seed": st.get("seed"),
            "duration_s": st.get("duration_s"),
            "threshold_m": st.get("threshold_m"),
            "window_s": st.get("window_s"),
            "hold_s": [lv["study"].get("hold_s") for lv in summaries],  # per level, per method
            "hold_source": st.get("hold_source"),
            "overrides": st.get("overrides", [])[:-1] if st else [],
            "minima": "min separation / obstacle distance over every run of the level, failed runs included",
        },
        "rows": sweep_rows(sweep, summaries),
    }
    if execution is not None:
        out["execution"] = execution.to_dict()
    return jsonable(out)


def _sweep_hold_text(sw: dict[str, Any]) -> str:
    """The hold-time clause of the sweep's T_c definition (one clause if every level has the same holds)."""
    levels = sw.get("hold_s") or []
    if not levels:
        return ""
    if all(h == levels[0] for h in levels):
        return _hold_text({"hold_s": levels[0], "hold_source": sw.get("hold_source")})
    return "; the hold time per level in its summary.json"


def sweep_markdown(summary: dict[str, Any]) -> str:
    """The sweep table as Markdown: one line per level and method."""
    sw = summary["sweep"]
    lines = [
        f"# Robustness sweep of {sw['key']}: {sw['scenario']}, {sw['runs_per_method']} runs per method and level",
        "",
        f"Seed {sw['seed']}, the same initial states at every level; runs of {sw['duration_s']:g} s; "
        f"T_c(δ = {sw['threshold_m']:g} m, window {sw['window_s']:g} s{_sweep_hold_text(sw)}). n: runs that "
        "settled; failures = not settled + failed runs. Minima over every run of the level (failed runs included).",
        "",
        f"| {sw['key']} | method | runs | n | mean T_c (s) | variance (s²) | min (s) | max (s) | failures | "
        "not settled | failed runs | min separation (m) | min obstacle distance (m) |",
        "| ---: | --- |" + " ---: |" * 11,
    ]
    for r in summary["rows"]:
        lines.append(
            f"| {r['value']} | {r['method']} | {r['runs']} | {r['n']} | {_f(r['mean_s'])} | "
            f"{_f(r['variance_s2'], '.4g')} | {_f(r['min_s'])} | {_f(r['max_s'])} | {r['failures']} | "
            f"{r['not_settled']} | {r['failed_runs']} | {_f(r['min_separation_m'])} | "
            f"{_f(r['min_obstacle_distance_m'])} |"
        )
    lines += ["", "Per level: " + ", ".join(f"{lv['value']} -> {lv['folder']}/" for lv in sw["levels"]) + "."]
    return "\n".join(lines) + "\n"


def sweep_csv(summary: dict[str, Any]) -> str:
    """The sweep table as CSV (full precision, empty cells where undefined)."""
    return _csv(([r[c] for c in SWEEP_COLUMNS] for r in summary["rows"]), SWEEP_COLUMNS)


def run_sweep(
    sweep: Sweep,
    executor: str = LOCAL,
    workers: int | None = None,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
    fn: Callable[[RunTask], dict[str, Any]] = execute_run,
) -> dict[str, Any]:
    """Run every level's tasks in one pool, write each level's study files and ``sweep.json``/``.md``/``.csv``.

    The tasks of level k are re-indexed ``k·M + index`` (M tasks per level) for the shared executor and
    given back their own index afterwards, so each level's files are those :func:`run_study` would write.
    """
    from dataclasses import replace

    dask_address(executor)
    m = len(sweep.levels[0].tasks)
    tasks = []
    for k, study in enumerate(sweep.levels):
        write_samples(study)
        if study.settings.keep_logs:
            (study.outdir / "runs").mkdir(parents=True, exist_ok=True)
        tasks += [replace(t, index=k * m + t.index) for t in study.tasks]
    records, execution = run_tasks(tasks, executor, workers, progress, fn)
    summaries = []
    for k, study in enumerate(sweep.levels):
        recs = [r for r in records if r["index"] // m == k]
        timing = {}
        for r in recs:
            timing[r["index"] - k * m] = execution.run_timing.get(r["index"])
            r["index"] -= k * m
        ex = Execution(execution.executor, execution.workers, execution.wall_time_s, execution.interrupted, timing)
        s = summarize(study, recs, ex)
        write_summary(study, s)
        summaries.append(s)
    summary = sweep_summary(sweep, summaries, execution)
    sweep.outdir.mkdir(parents=True, exist_ok=True)
    (sweep.outdir / "sweep.json").write_text(dumps_json(summary), encoding="utf-8")
    (sweep.outdir / "sweep.md").write_text(sweep_markdown(summary), encoding="utf-8")
    (sweep.outdir / "sweep.csv").write_text(sweep_csv(summary), encoding="utf-8")
    return summary
