"""A study's files: Table 1 as Markdown and CSV, one line per run, the JSON summary, the draws.

Every file is written beside its place and moved there when complete (``quadfleet.files``), so an
interrupted or failing study never leaves a half-written table; ``samples.json`` (the draws) is written
run by run, without holding them all.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from quadfleet.analysis.montecarlo.study import DISTURBANCE_HOLD, Study
from quadfleet.analysis.montecarlo.worker import NOT_SETTLED, SETTLED, failure_reason
from quadfleet.analysis.report import jsonable
from quadfleet.errors import OutputError
from quadfleet.files import AtomicOutput, check_destination, write_text

#: the paper's Table 1 (mean convergence time s, variance s²), quoted beside the measured table
PAPER_TABLE1 = {"aftntsc": (4.73, 0.008), "ftc": (5.59, 0.776)}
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
    "peak_thrust_N",
    "peak_torque_Nm",
    "t_end_s",
    "reason",
    "log",
)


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
            r.get("peak_thrust_N"),
            r.get("peak_torque_Nm"),
            r.get("t_end_s"),
            failure_reason(r) if r["outcome"] != SETTLED else r.get("reason"),
            r.get("log"),
        ]

    return _csv((row(r) for r in summary["runs"]), RUN_COLUMNS)


#: a JSON list of numbers (and nulls) only, as ``json.dumps(indent=...)`` spreads it over lines (the line
#: breaks make sure it is structure, not text inside a string: JSON strings hold no raw newline)
_NUM = r"(?:-?[0-9][0-9.eE+-]*|null)"
_NUMBER_LIST = re.compile(r"\[\n\s*(" + _NUM + r"(?:,\n\s*" + _NUM + r")*)\n\s*\]")


def _one_line_lists(text: str) -> str:
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text)


def dumps_json(obj: Any) -> str:
    """Indented JSON with every innermost list of numbers on one line (vectors and quaternions stay readable)."""
    return _one_line_lists(json.dumps(jsonable(obj), indent=2, allow_nan=False, ensure_ascii=False)) + "\n"


def make_folder(path: Path, what: str = "--output") -> None:
    """Create a study folder (and its parents): OutputError naming it if the OS refuses."""
    from quadfleet.files import describe

    if path.exists() and not path.is_dir():
        raise OutputError(path, "is a file, expected a folder", what)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(path, describe(exc), what) from None


def remove_files(paths: Iterable[Path], what: str = "--output") -> None:
    """Delete these files (those already gone are fine) and these folders if they are empty by then:
    OutputError naming the first file the OS keeps."""
    from quadfleet.files import describe

    for path in paths:
        if path.is_dir():
            try:
                path.rmdir()
            except OSError:  # not empty: it holds files that are not the study's
                pass
            continue
        try:
            path.unlink(missing_ok=True)
        except OSError as exc:
            raise OutputError(path, describe(exc), what) from None


def write_samples(study: Study) -> Path:
    """``samples.json``: the draws (before the first run, so an interrupted study keeps them), run by run."""
    make_folder(study.outdir)
    draws = study.draws
    head = {"scenario": study.name, "methods": list(study.settings.methods), **draws.header()}
    text = dumps_json({**head, "draws": [], "run_seeds": []})
    before, after = text.split('"draws": [],', 1)
    _, seeds_tail = after.split('"run_seeds": []', 1)
    path = study.outdir / "samples.json"
    with AtomicOutput(check_destination(path), str(path)) as out:
        out.write(before.encode())
        out.write(b'"draws": [')
        for r in range(draws.runs):
            entry = json.dumps(draws.entry(r), indent=2).replace("\n", "\n    ")
            out.write((("," if r else "") + "\n    " + _one_line_lists(entry)).encode())
        out.write(b'\n  ],\n  "run_seeds": [')
        for r, seed in enumerate(study.tasks.seeds()):
            out.write(((", " if r else "") + str(seed)).encode())
        out.write(("]" + seeds_tail).encode())
    return path


def write_summary(study: Study, summary: dict[str, Any]) -> list[Path]:
    """``summary.json``, ``table1.md``, ``table1.csv`` and ``runs.csv`` in the study folder (each complete
    or not there: written beside and moved into place)."""
    out = study.outdir
    make_folder(out)
    files = {
        "summary.json": dumps_json(summary),
        "table1.md": table_markdown(summary),
        "table1.csv": table_csv(summary),
        "runs.csv": runs_csv(summary),
    }
    return [write_text(out / name, text) for name, text in files.items()]
