"""The statistics of a study's records: Table 1 (T_c per method), the other convergence times, safety minima.

Per method the population statistics of the formation convergence time T_c(δ) (mean, variance with
division by n, min, max; ``metrics.population_statistics``) over the runs that settled, and the
failures: ``not_settled`` (the run completed but max_j ‖ξ_j‖ is still above δ at the end of the
window), ``failed`` (the run did not complete, raised, or its log could not be analysed). Table 1's
``failures`` = ``not_settled`` + ``failed_runs``; ``n`` counts the settled runs the statistics use.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from quadfleet.analysis import metrics
from quadfleet.analysis.montecarlo.executors import Execution
from quadfleet.analysis.montecarlo.study import DISTURBANCE_HOLD, Study
from quadfleet.analysis.montecarlo.worker import FAILED, NOT_RUN, NOT_SETTLED, SETTLED, classify, failure_reason
from quadfleet.analysis.report import jsonable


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
    thresholds = study.tasks.thresholds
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
