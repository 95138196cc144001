"""Robustness sweeps: the same study at several values of one scenario key (``--sweep KEY=V1,V2,...``).

Each level is a study of its own (``level-KK/``, the files :func:`~quadfleet.analysis.montecarlo.run.
run_study` writes) with ``--set KEY=Vi`` added; every level draws the same initial states (common random
numbers), and all their runs go through one executor. ``sweep.json``/``.md``/``.csv`` list, per level and
method, Table 1's row and the minimum separation and obstacle distance over every run of the level.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from quadfleet.analysis.montecarlo.executors import LOCAL, Execution, open_executor
from quadfleet.analysis.montecarlo.outputs import (
    TABLE_COLUMNS,
    _csv,
    _f,
    _hold_text,
    dumps_json,
    make_folder,
    write_summary,
)
from quadfleet.analysis.montecarlo.run import prepare_files, temporary_logs
from quadfleet.analysis.montecarlo.statistics import summarize
from quadfleet.analysis.montecarlo.study import (
    RunTask,
    Study,
    StudySettings,
    TaskChain,
    earlier_study,
    prepare_study,
    refuse_earlier,
    with_folders,
)
from quadfleet.analysis.montecarlo.worker import execute_run
from quadfleet.analysis.report import jsonable
from quadfleet.errors import ScenarioError
from quadfleet.files import write_text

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


def prepare_sweep(
    settings: StudySettings, key: str, values: Sequence[str], outdir: str | Path, overwrite: bool = False
) -> Sweep:
    """Validate and prepare every level: ``settings`` with ``--set key=value`` appended (it wins over an
    earlier override of the same key). Every level draws the same initial states (same seed): common
    random numbers, so the levels differ only by the swept value. Raises before anything runs; a level
    folder holding an earlier study is an error unless ``overwrite`` (``prepare_study``)."""
    from dataclasses import replace

    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise ScenarioError("--output", str(outdir), "exists and is not a folder")
    earlier = earlier_study(outdir)  # an earlier study or sweep in the sweep's own folder
    k = len(values)
    while (outdir / level_folder(k)).is_dir():  # the levels of an earlier sweep beyond this one's
        level = outdir / level_folder(k)
        earlier += with_folders(earlier_study(level), outdir) + (level,)
        k += 1
    refuse_earlier(outdir, earlier, overwrite)
    levels = [
        prepare_study(
            replace(settings, overrides=(*settings.overrides, f"{key}={v}")), outdir / level_folder(k), overwrite
        )
        for k, v in enumerate(values)
    ]
    levels[0] = replace(levels[0], replaces=earlier + levels[0].replaces)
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
    """Run every level's tasks in one executor, write each level's study files and ``sweep.json``/``.md``/``.csv``.

    The tasks of level k are re-indexed ``k·M + index`` (M tasks per level) for the shared executor and
    given back their own index afterwards, so each level's files are those ``run_study`` would write.
    """
    m = len(sweep.levels[0].tasks)
    with open_executor(executor, workers) as ex:
        for study in sweep.levels:
            prepare_files(study)
        lists = [study.tasks.with_offset(k * m) for k, study in enumerate(sweep.levels)]
        with temporary_logs(lists, ex) as lists:
            tasks = TaskChain(lists)
            records, execution = ex.run(tasks, len(tasks), progress, fn)
    summaries = []
    for k, study in enumerate(sweep.levels):
        recs = [r for r in records if r["index"] // m == k]
        timing = {}
        for r in recs:
            timing[r["index"] - k * m] = execution.run_timing.get(r["index"])
            r["index"] -= k * m
        ex_k = Execution(execution.executor, execution.workers, execution.wall_time_s, execution.interrupted, timing,
                         execution.signum)  # fmt: skip
        s = summarize(study, recs, ex_k)
        write_summary(study, s)
        summaries.append(s)
    summary = sweep_summary(sweep, summaries, execution)
    make_folder(sweep.outdir)
    write_text(sweep.outdir / "sweep.json", dumps_json(summary))
    write_text(sweep.outdir / "sweep.md", sweep_markdown(summary))
    write_text(sweep.outdir / "sweep.csv", sweep_csv(summary))
    return summary
