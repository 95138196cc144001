"""One run of a study, on a worker: simulate, measure from the log, return a JSON-ready record.

:func:`execute_run` never raises an ``Exception``: a run that ends in any status but ``completed``,
raises, or cannot be analysed is a record with its status and reason (``classify`` then says
``failed``). It is the one analysis function that simulates; it imports the runner inside the function,
on the worker, so the rest of ``quadfleet.analysis`` never loads the master. A ``--no-logs`` run writes
its log to a temporary folder and removes it on every exit path, an interrupt included: local workers
turn SIGTERM (how the study stops them) into :class:`~quadfleet.errors.Interrupted`
(:func:`init_worker`), so the ``finally`` blocks run before the process ends (:func:`guarded`).
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import time
from pathlib import Path
from typing import Any

from quadfleet.analysis import metrics
from quadfleet.analysis.montecarlo.study import RunTask
from quadfleet.analysis.report import analyze_run, jsonable
from quadfleet.analysis.runstream import measure_run
from quadfleet.errors import Interrupted

SETTLED, NOT_SETTLED, FAILED, NOT_RUN = "settled", "not_settled", "failed", "not_run"


def _measure(path: Path, task: RunTask) -> dict[str, Any]:
    """The run's metrics from its log through the analysis library (never from the simulation)."""
    run = measure_run(path, threads=0)  # the workers keep the cores busy: a decompression thread only competes
    rep = analyze_run(run, task.threshold, task.window, task.attitude_threshold, hold=task.hold)
    by_threshold = {
        f"{d:g}": metrics.settling(run.t, run.error, d, task.window, hold=task.hold).time for d in task.thresholds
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
        "peak_thrust_N": (rep["peak_thrust_N"] or {}).get("value"),
        "peak_torque_Nm": (rep["peak_torque_Nm"] or {}).get("value"),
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
    ``executors.run_tasks`` moves it to the execution facts).
    """
    from quadfleet.cosim.runner import run_scenario

    wall0, cpu0 = time.perf_counter(), time.process_time()
    rec: dict[str, Any] = {"index": task.index, "method": task.method, "run": task.run, "log": task.log_name}
    own_temp = None
    if task.log_path is None:
        folder = task.temp_dir
        if folder is None:  # a worker of another machine (dask): a folder of its own, removed below
            folder = own_temp = tempfile.mkdtemp(prefix="quadfleet-mc-")
        path = Path(folder) / f"{task.method}-{task.run:03d}-{task.index}.mcap"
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
        if task.log_path is None:
            path.unlink(missing_ok=True)
        if own_temp is not None:
            shutil.rmtree(own_temp, ignore_errors=True)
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


# --- local worker processes ---------------------------------------------------------------------------------


def _stop(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def init_worker() -> None:
    """A local worker process: Ctrl-C is the study's to handle (the terminal sends SIGINT to the whole
    process group), SIGTERM (the study stopping its workers) unwinds the run so its files are removed."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop)


def guarded(fn, task: RunTask) -> dict[str, Any]:
    """``fn(task)`` in a local worker; after an interrupt has unwound it, the process ends at once (it
    must not take another queued task)."""
    try:
        return fn(task)
    except Interrupted as exc:
        os._exit(exc.exit_code)
