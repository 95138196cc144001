"""The ``quadfleet analyze`` report: every metric of one run log as a JSON-ready dict, and as a table.

Definitions (docs/reproduction.md): formation convergence time T_c(δ) of E(t) = max_j ‖p_j − p0 − D_j‖ ("enters
and stays" within the window, default δ = 0.1 m, T_w = 15 s: before the first obstacle), the attitude
convergence time T_q of max_j ‖q̃_j‖ (q̃ the vector part of the inner loop's ``attitude_error``,
threshold 0.01), their maximum; the minimum separation over all follower pairs and the minimum
follower–obstacle distance at every logged plant sample; the steady formation residual; peak thrust
and torque; how the run ended.

Steady residual: the largest E(t) over the last ``residual_span`` seconds of the window, or from T_c
if that is later (by definition E ≤ δ from T_c on, so the maximum over [T_c, T_w] alone would just
be ≈ δ and say nothing about the steady state). A run that completed without settling gets it too,
over the last span (how far from the formation it stays), when the window is at least that long;
runs that stopped early and did not settle get none.

Hold time: T_c and T_q count only if the error stays within its threshold for at least ``hold``
seconds before the window ends; by default one period 2π/ω of the run's slowest disturbance sine
(:func:`disturbance_hold`, 2π s in paper-sim1), since under a periodic disturbance an error that
oscillates across the threshold dips below it for part of every period (docs/deviations.md).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from quadfleet.analysis import metrics
from quadfleet.analysis.runseries import RunSeries
from quadfleet.analysis.runstream import RunSummary, measure_run, summarize_run
from quadfleet.runlog import foxglove
from quadfleet.runlog.reader import time_base_ns

DEFAULT_THRESHOLD = 0.1  # m: well above the sliding-mode residual, a tenth of the obstacle margin
DEFAULT_WINDOW = 15.0  # s, before the first avoidance activation at 16.8 s
DEFAULT_ATTITUDE_THRESHOLD = 0.01  # ‖q̃‖, about 1.15°
DEFAULT_RESIDUAL_SPAN = 5.0  # s


def disturbance_hold(scenario: dict[str, Any] | None) -> float:
    """One period 2π/ω of the scenario's slowest active disturbance sine (0 without a disturbance).

    The default hold time of the convergence times: only an error that stays within its threshold
    for a whole period of the slowest excitation has shown that it converged rather than dipped.
    """
    dist = (scenario or {}).get("disturbance") or {}
    if not dist.get("enabled", False):
        return 0.0
    periods = []
    for part in ("force", "torque"):
        amplitude = np.asarray(dist.get(f"{part}_amplitude", 0.0), dtype=float)
        omega = float(dist.get(f"{part}_frequency", 0.0))
        if np.any(amplitude != 0.0) and omega > 0.0 and math.isfinite(omega):
            periods.append(2.0 * math.pi / omega)
    return max(periods, default=0.0)


def _num(x: float | None) -> float | None:
    """JSON-safe float: NaN and inf become None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def jsonable(obj: Any) -> Any:
    """A copy of ``obj`` that ``json.dumps(allow_nan=False)`` accepts: numpy scalars and arrays become
    Python numbers and lists, non-finite floats become None, tuples lists."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _num(float(obj))
    return obj


def round_significant(x: float | None, digits: int = 9) -> float | None:
    """``x`` rounded to ``digits`` significant digits (None for None or non-finite): a rate computed as
    1 / median step (999.9999999999991 Hz from 1 ms steps) is reported as the 1000.0 Hz it is."""
    x = _num(x)
    return None if x is None else float(f"{x:.{digits}g}")


def end_summary(status: str, t_end: float | None, failed_at: float | None = None, duration: float | None = None) -> str:
    """How a run ended, in the words both ``quadfleet run`` and ``quadfleet analyze`` print.

    ``t_end`` is the last completed time; ``failed_at`` the time the failure names. A divergence found
    inside a step (the plant's health check) names the end of the failing (sub-)step, after ``t_end``:
    "diverged in the step from 0.240 s (failing at t = 0.260 s), 0.240 s completed", so the two
    times cannot be mistaken for two divergences. Otherwise (a crash found in the last completed state,
    a component error at the start of its step, a completed or interrupted run) one time is enough:
    "diverged at t = 0.260 s". ``duration`` adds " of D s".
    """
    of = f" of {duration:g} s" if duration is not None else ""
    if t_end is None or not math.isfinite(t_end):
        return f"{status} (end time unknown)"
    if failed_at is not None and math.isfinite(failed_at) and failed_at > t_end + metrics.TIME_EPS:
        return (
            f"{status} in the step from {t_end:.3f} s (failing at t = {failed_at:.3f} s), {t_end:.3f} s{of} completed"
        )
    return f"{status} at t = {t_end:.3f} s{of}"


#: the time in a :class:`quadfleet.errors.DivergenceError` message (logs written before the ``failed_at``
#: metadata key)
_DIVERGED_AT = re.compile(r"run diverged at t = ([-+0-9.eE]+) s")


def _failed_at(meta: dict[str, str], reason: str) -> float | None:
    """The failure time of the ``run`` metadata (``failed_at``; older logs: the divergence message's)."""
    text = meta.get("failed_at")
    if text is None:
        m = _DIVERGED_AT.search(reason)
        text = m.group(1) if m else None
    try:
        return None if text is None else float(text)
    except ValueError:
        return None


def _max_or_none(*xs: float | None) -> float | None:
    return None if any(x is None for x in xs) else max(xs)  # type: ignore[type-var]


#: the name a run gives its log while writing it (``quadfleet.files.partial_path``): ``<name>.<pid>.partial``
_PARTIAL_NAME = re.compile(r"^(?P<dest>.+)\.(?P<pid>\d+)\.partial$")


def partial_note(path: str | Path) -> str | None:
    """What a file named like a run's partial log is (None for other names)."""
    m = _PARTIAL_NAME.match(Path(path).name)
    if m is None:
        return None
    return (
        f"'{Path(path).name}' is the partial log of a run (process {m['pid']}) that was writing "
        f"'{m['dest']}' and did not finish (killed?); it is read as far as it was written"
    )


def run_status(run: RunSummary) -> dict[str, Any]:
    """How the run ended: the ``run`` metadata, the ``/events``, non-finite states, a truncated file.

    ``partial``: the log does not hold the whole run (no ``run`` record, cut or damaged, or ended by an
    OS error while it was written).
    """
    meta = run.log.run
    t_last = float(run.t[-1]) if len(run.t) else math.nan
    base = time_base_ns(run.log.metadata)
    events = []
    for e in run.events:
        t, kind, message = foxglove.event_fields(e, base)
        events.append({"time_s": _num(t), "kind": kind, "message": message})
    finite = run.finite
    nonfinite_at = float(run.t[np.argmin(finite)]) if not finite.all() else None
    if meta is not None:
        status = meta.get("status", "unknown")
        reason = meta.get("reason", "")
        try:
            t_end = float(meta.get("t_end", "nan"))
        except ValueError:
            t_end = t_last
        failed_at = _failed_at(meta, reason) if status != "completed" else None
    else:
        status = "unfinished"
        reason = (
            "the log has no 'run' record: the writer never finished it (the process was killed, or the "
            f"file was cut); its data end at t = {t_last:.3f} s"
        )
        t_end = t_last
        failed_at = None
    diverged = status == "diverged" or any(e["kind"] == "diverged" for e in events) or nonfinite_at is not None
    if nonfinite_at is not None and status != "diverged":
        reason = f"{reason}; the plant state is not finite from t = {nonfinite_at:.3f} s".lstrip("; ")
    duration = run.duration
    step = run.step or 0.0
    short = duration is not None and (t_last < duration - 0.5 * step - metrics.TIME_EPS)
    stopped_early = status != "completed" or short or not run.log.complete
    partial = meta is None or not run.log.complete or status == "output_error"
    return {
        "status": status,
        "reason": reason,
        "t_end_s": _num(t_end),
        "failed_at_s": _num(failed_at),
        "last_sample_s": _num(t_last),
        "duration_s": duration,
        "diverged": bool(diverged),
        "stopped_early": bool(stopped_early),
        "log_complete": bool(run.log.complete),
        "partial": bool(partial),
        "events": events,
    }


def _sampling(run: RunSummary) -> tuple[dict[str, Any], list[str]]:
    notes = []
    dt = float(np.median(np.diff(run.t))) if len(run.t) > 1 else math.nan
    out = {
        "plant_samples": len(run.t),
        "plant_rate_hz": round_significant(1.0 / dt) if dt > 0 else None,
        "outer_samples": run.outer_samples,
        "inner_samples": run.inner_samples,
    }
    step = run.step
    if step and dt > 1.5 * step:
        notes.append(
            f"the plant is logged every {dt:.4g} s but steps every {step:.4g} s: the separations and "
            "distances are minima over the logged samples only"
        )
    return out, notes


def analyze_run(
    run: RunSummary | RunSeries,
    threshold: float = DEFAULT_THRESHOLD,
    window: float = DEFAULT_WINDOW,
    attitude_threshold: float = DEFAULT_ATTITUDE_THRESHOLD,
    residual_span: float = DEFAULT_RESIDUAL_SPAN,
    hold: float | None = None,
) -> dict[str, Any]:
    """Every metric of one run as a JSON-ready dict (followers, pairs and obstacles 1-based).

    ``hold`` (s): how long the errors must stay within their thresholds before the window ends for
    T_c and T_q to count; ``None``: :func:`disturbance_hold` of the run's scenario. ``run``: the
    one-pass reductions (``runstream.RunSummary``) or a whole series (reduced here first).
    """
    if isinstance(run, RunSeries):
        run = summarize_run(run)
    hold = disturbance_hold(run.scenario) if hold is None else float(hold)
    status = run_status(run)
    sampling, notes = _sampling(run)
    warnings = list(run.log.warnings)
    note = partial_note(run.log.path)
    if note is not None:
        warnings.append(note)
    out: dict[str, Any] = {
        "log": str(run.log.path),
        "scenario": run.name,
        "method": run.method,
        "actuation": run.scenario.get("actuation"),
        "followers": run.n,
        **status,
        "sampling": sampling,
        "threshold_m": threshold,
        "window_s": window,
        "attitude_threshold": attitude_threshold,
        "hold_s": hold,
    }

    # --- convergence (§6.1) ---------------------------------------------------------------------
    err = run.error
    pos = metrics.settling(run.t, err, threshold, window, hold=hold)
    out["initial_error_m"] = _num(err[0]) if len(err) else None
    out["window_end_s"] = _num(pos.window_end)
    out["window_complete"] = pos.window_complete
    if not pos.window_complete:
        notes.append(
            f"the log ends at {pos.window_end:.3f} s, before the end of the {window:g} s convergence window: "
            "the convergence times are over the shorter window"
        )
    out["convergence_time_s"] = _num(pos.time)
    out["convergence_reason"] = pos.reason
    if hold > 0 and pos.window_end - float(run.t[0] if len(run.t) else 0.0) <= hold:
        notes.append(
            f"the window ({pos.window_end:.3f} s of log) is not longer than the hold time {hold:.3g} s: no "
            "convergence time can be reported; use a longer window or --hold"
        )

    att = run.attitude
    if att is None:
        out["attitude_convergence_time_s"] = None
        out["attitude_convergence_reason"] = "the log has no inner-loop attitude_error"
        att_err = None
    else:
        t_q, att_err = att
        s_q = metrics.settling(t_q, att_err, attitude_threshold, window, hold=hold)
        out["attitude_convergence_time_s"] = _num(s_q.time)
        out["attitude_convergence_reason"] = s_q.reason
    out["combined_convergence_time_s"] = _max_or_none(out["convergence_time_s"], out["attitude_convergence_time_s"])

    # --- steady residual ------------------------------------------------------------------------
    # over the last span of the window, from T_c if later; for a run that completed without settling
    # over the last span too (how far from the formation it stays), if the window is that long
    a: float | None = None
    if pos.time is not None:
        a = max(pos.time, pos.window_end - residual_span)
    elif status["status"] == "completed" and len(run.t) and pos.window_end - residual_span >= float(run.t[0]):
        a = pos.window_end - residual_span
    out["steady_residual_m"] = None if a is None else _num(metrics.residual(run.t, err, a, pos.window_end))
    out["steady_residual_interval_s"] = None if a is None else [a, pos.window_end]
    if att is not None and a is not None:
        out["steady_attitude_residual"] = _num(metrics.residual(att[0], att_err, a, pos.window_end))
    out.setdefault("steady_attitude_residual", None)

    # --- safety (§6.2) --------------------------------------------------------------------------
    r_in, r_out = run.repulsion_radii
    sep = run.separation
    if sep is None:
        out["min_separation"] = None
    else:
        d = sep.to_dict()
        d["repulsion_inner_radius_m"] = r_in
        d["below_repulsion_inner_radius"] = bool(r_in is not None and sep.value_m < r_in)
        out["min_separation"] = d
    per = run.obstacle_minima
    obs = min(per, key=lambda m: m.value_m) if per else None  # = metrics.min_obstacle_distance
    out["min_obstacle_distance"] = _obstacle_entry(run, obs) if obs is not None else None
    out["obstacle_minima"] = [_obstacle_entry(run, m) for m in per]

    # --- peaks ----------------------------------------------------------------------------------
    t_c = pos.time
    for key, series in (("thrust_N", run.thrust), ("torque_Nm", run.torque)):
        if series is None:
            out[f"peak_{key}"] = None
            out[f"peak_{key}_after_convergence"] = None
            continue
        p = series.peak()
        out[f"peak_{key}"] = p.to_dict() if p else None
        q = series.peak(start=t_c) if t_c is not None else None
        out[f"peak_{key}_after_convergence"] = q.to_dict() if q else None

    out["notes"] = notes
    out["warnings"] = warnings
    return jsonable(out)


def _obstacle_entry(run: RunSummary, m: metrics.ObstacleMinimum) -> dict[str, Any]:
    d = m.to_dict()
    ob = run.obstacles[m.obstacle - 1]
    d["inner_radius_m"] = _num(ob["inner_radius"])
    d["body_radius_m"] = _num(ob["body_radius"])
    d["inside_inner_radius"] = bool(math.isfinite(ob["inner_radius"]) and m.value_m < ob["inner_radius"])
    return d


def analyze_log(
    path: str | Path,
    threshold: float = DEFAULT_THRESHOLD,
    window: float = DEFAULT_WINDOW,
    attitude_threshold: float = DEFAULT_ATTITUDE_THRESHOLD,
    residual_span: float = DEFAULT_RESIDUAL_SPAN,
    hold: float | None = None,
) -> dict[str, Any]:
    """Read a log (only the topics the report needs, in one pass: ``runstream.measure_run``) and analyse
    it; see :func:`analyze_run`."""
    return analyze_run(measure_run(path), threshold, window, attitude_threshold, residual_span, hold)


# --- the human-readable table -------------------------------------------------------------------------


def _s(x: float | None, unit: str = "s", fmt: str = ".3f") -> str:
    return "—" if x is None else f"{x:{fmt}} {unit}"


def format_table(r: dict[str, Any]) -> str:
    """The report as an aligned two-column table (what ``quadfleet analyze`` prints without --json)."""
    rows: list[tuple[str, str]] = []
    add = lambda k, v: rows.append((k, v))  # noqa: E731
    add("log", r["log"])
    add(
        "scenario / method",
        f"{r['scenario']} / {r['method']} ({r.get('actuation') or '?'} actuation), {r['followers']} followers",
    )
    head = end_summary(r["status"], r["t_end_s"], r.get("failed_at_s"), r.get("duration_s"))
    add("run", head + (f": {r['reason']}" if r["reason"] else ""))
    add("diverged / stopped early", f"{'yes' if r['diverged'] else 'no'} / {'yes' if r['stopped_early'] else 'no'}")
    if r.get("partial"):
        why = "not finished by its run" if r["status"] in ("unfinished", "output_error") else "cut or damaged"
        add("partial log", f"{why}: the metrics are over what it holds, up to t = {_s(r['last_sample_s'])}")
    smp = r["sampling"]
    rate = f" ({smp['plant_rate_hz']:.0f} Hz)" if smp.get("plant_rate_hz") else ""
    add("samples", f"plant {smp['plant_samples']}{rate}, outer {smp['outer_samples']}, inner {smp['inner_samples']}")
    rows.append(("", ""))
    win = f"window {r['window_s']:g} s" + (f", held >= {r['hold_s']:.3g} s" if r.get("hold_s") else "")
    add(
        f"formation convergence T_c({r['threshold_m']:g} m)",
        _s(r["convergence_time_s"]) + (f"  ({r['convergence_reason']})" if r["convergence_reason"] else f"  ({win})"),
    )
    add(
        f"attitude convergence T_q({r['attitude_threshold']:g})",
        _s(r["attitude_convergence_time_s"])
        + (f"  ({r['attitude_convergence_reason']})" if r["attitude_convergence_reason"] else f"  ({win})"),
    )
    add("combined max(T_c, T_q)", _s(r["combined_convergence_time_s"]))
    if r.get("initial_error_m") is not None:
        add("initial formation error", _s(r["initial_error_m"], "m", ".3f"))
    iv = r.get("steady_residual_interval_s")
    span = f"  (max over {iv[0]:.2f}–{iv[1]:.2f} s)" if iv else ""
    add("steady formation residual", _s(r["steady_residual_m"], "m", ".3g") + span)
    if r.get("steady_attitude_residual") is not None:
        add("steady attitude residual (max |q~|)", f"{r['steady_attitude_residual']:.3g}")
    rows.append(("", ""))
    sep = r["min_separation"]
    if sep is None:
        add("min inter-quadrotor separation", "— (fewer than two followers)")
    else:
        lim = sep.get("repulsion_inner_radius_m")
        extra = (
            f"  (repulsion inner radius {lim:g} m{', BELOW' if sep['below_repulsion_inner_radius'] else ''})"
            if lim is not None
            else ""
        )
        add(
            "min inter-quadrotor separation",
            f"{sep['value_m']:.3f} m, pair {sep['pair'][0]}–{sep['pair'][1]} at t = {sep['time_s']:.3f} s{extra}",
        )
    ob = r["min_obstacle_distance"]
    if ob is None:
        add("min quadrotor–obstacle distance", "— (no obstacles)")
    else:
        for m in r["obstacle_minima"]:
            inside = ", INSIDE" if m["inside_inner_radius"] else ""
            add(
                f"  obstacle {m['obstacle']}",
                f"{m['value_m']:.3f} m, follower {m['follower']} at t = "
                f"{m['time_s']:.3f} s  (inner radius {m['inner_radius_m']:g} m{inside})",
            )
        add(
            "min quadrotor–obstacle distance",
            f"{ob['value_m']:.3f} m, follower {ob['follower']}, obstacle {ob['obstacle']} at t = {ob['time_s']:.3f} s",
        )
    rows.append(("", ""))
    for key, label, unit in (("thrust_N", "peak thrust", "N"), ("torque_Nm", "peak torque", "N·m")):
        p, q = r[f"peak_{key}"], r[f"peak_{key}_after_convergence"]
        if p is None:
            add(label, "— (not logged)")
            continue
        add(label, f"{p['value']:.4g} {unit}, follower {p['follower']} at t = {p['time_s']:.3f} s")
        if q is not None:
            add(f"{label} after T_c", f"{q['value']:.4g} {unit}, follower {q['follower']} at t = {q['time_s']:.3f} s")
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}".rstrip() for k, v in rows]
    for n in r.get("notes", []):
        lines.append(f"note: {n}")
    for e in r.get("events", []):
        if e["kind"] not in ("started", "finished"):
            lines.append(f"event at {_s(e['time_s'])}: {e['kind']}: {e['message']}")
    return "\n".join(lines) + "\n"


# --- the few lines `quadfleet run` ends with ---------------------------------------------------------------


def format_summary(r: dict[str, Any], wall_time: float | None = None, steps: int | None = None) -> str:
    """The key metrics of a report in a few lines: how the run ended (with the wall time when given),
    T_c and T_q, the steady residual, the closest approaches, the peaks after T_c, the log."""
    head = end_summary(r["status"], r["t_end_s"], r.get("failed_at_s"), r.get("duration_s"))
    if steps is not None and wall_time is not None:
        rtf = (r["t_end_s"] or 0.0) / wall_time if wall_time > 0 else float("inf")
        head += f"; {steps} steps in {wall_time:.2f} s wall (real-time factor {rtf:.1f})"
    lines = [f"{head}; log: {r['log']}"]
    if r.get("analysed") is False:  # the log holds too little to measure (quadfleet.api.run)
        return "\n".join(lines) + "\n"
    tc, tq = r["convergence_time_s"], r["attitude_convergence_time_s"]
    conv = f"T_c({r['threshold_m']:g} m) {_s(tc)}" + ("" if tc is not None else " (not settled)")
    no_attitude = r.get("attitude_convergence_reason") == "the log has no inner-loop attitude_error"
    conv += f", T_q({r['attitude_threshold']:g}) {_s(tq)}" + ("" if tq is not None or no_attitude else " (not settled)")
    if r.get("steady_residual_m") is not None:
        conv += f", steady residual {r['steady_residual_m']:.3g} m"
    lines.append(conv)
    sep = r.get("min_separation")
    if sep is not None:
        below = ", BELOW the repulsion inner radius" if sep.get("below_repulsion_inner_radius") else ""
        lines.append(
            f"min separation {sep['value_m']:.3f} m (pair {sep['pair'][0]}–{sep['pair'][1]}, "
            f"t = {sep['time_s']:.3f} s{below})"
        )
    ob = r.get("min_obstacle_distance")
    if ob is not None:
        inside = [m["obstacle"] for m in r.get("obstacle_minima", []) if m.get("inside_inner_radius")]
        note = f"; inside the inner radius of obstacle {', '.join(map(str, inside))}" if inside else ""
        lines.append(
            f"min obstacle distance {ob['value_m']:.3f} m (follower {ob['follower']}, obstacle {ob['obstacle']}, "
            f"t = {ob['time_s']:.3f} s{note})"
        )
    peaks = []
    for key, label, unit in (("thrust_N", "thrust", "N"), ("torque_Nm", "torque", "N·m")):
        p, q = r.get(f"peak_{key}"), r.get(f"peak_{key}_after_convergence")
        if p is not None:
            after = f" ({q['value']:.4g} {unit} after T_c)" if q else ""
            peaks.append(f"peak {label} {p['value']:.4g} {unit}{after}")
    if peaks:
        lines.append(", ".join(peaks))
    return "\n".join(lines) + "\n"
