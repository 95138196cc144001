"""Figures of a Monte Carlo study folder (``quadfleet plot --montecarlo DIR``), as the paper's Figs. 10–16.

Per method of the study, one figure per error component with one panel per follower and every run of
the study overlaid: the formation errors ξ_j = p_j − p0 − D_j per axis (Figs. 10–12, over the
convergence window) and the error quaternion Q̃_j = (q̃1, q̃2, q̃3, η̃) (Figs. 13–16, over the first
seconds, where the attitude converges). Besides them: the distributions of the convergence times per
method (Table 1 as a picture: a box over every run, mean ± σ, the paper's Table 1 values beside them,
failures counted) and max_j ‖ξ_j‖ of every run, the methods overlaid, on a log scale with δ.

Everything is read from the study folder: ``summary.json`` (the runs, their outcomes and T_c) and the run
logs in ``runs/`` (through ``runseries.load_run``, as ``quadfleet plot`` does). Runs that failed are
left out of the overlays (their states may be unbounded) with a warning; a study run with ``--no-logs``
only gets the convergence-time figure. The figure helpers of ``analysis.plots`` are reused.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from quadfleet.analysis.metrics import global_error
from quadfleet.analysis.plots import (
    VIOLATION,
    _colors,
    _figure,
    _legend_outside,
    _method_colors,
    _positive,
    _suptitle,
    check_format,
    envelope,
    make_folder,
    save,
    style,
)
from quadfleet.analysis.runseries import RunSeries, load_run
from quadfleet.runlog.reader import LogFormatError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: (paper figure, file key, axis label, source, component)
COMPONENTS: tuple[tuple[int, str, str, str, int], ...] = (
    (10, "x_error", r"$\xi_x$ (m)", "position", 0),
    (11, "y_error", r"$\xi_y$ (m)", "position", 1),
    (12, "z_error", r"$\xi_z$ (m)", "position", 2),
    (13, "q1_error", r"$\tilde q_1$", "attitude", 0),
    (14, "q2_error", r"$\tilde q_2$", "attitude", 1),
    (15, "q3_error", r"$\tilde q_3$", "attitude", 2),
    (16, "eta_error", r"$\tilde\eta$", "attitude", 3),
)
DEFAULT_ATTITUDE_ZOOM = 3.0  # s: the attitude converges within about 0.5 s
OVERLAY_POINTS = 1500  # per line after the envelope reduction (many runs share a panel)


def load_summary(study_dir: str | Path) -> dict[str, Any]:
    """The study's ``summary.json``; :class:`LogFormatError` if the folder holds no readable summary."""
    path = Path(study_dir) / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LogFormatError(f"{study_dir}: no summary.json (not a 'quadfleet montecarlo' folder)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LogFormatError(f"{path}: cannot read the study summary ({exc})") from None
    if not isinstance(summary, dict) or not {"study", "runs", "methods"} <= set(summary):
        raise LogFormatError(f"{path}: not a Monte Carlo summary (keys study, methods, runs expected)")
    return summary


def _grid_figure(rows: int, cols: int) -> tuple[Figure, np.ndarray]:
    """A grid of panels with shared axes and fixed margins (constrained layout would double the drawing
    time of these many-tick grids)."""
    from matplotlib.figure import Figure

    height = 0.9 + 2.3 * rows
    fig = Figure(figsize=(11.0, height))
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True, sharey=True)
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.55 / height, top=1 - 0.55 / height, wspace=0.06, hspace=0.28)
    return fig, axes.reshape(-1)


class ComponentOverlays:
    """Figs. 10–16 of one method: a figure per component, a panel per follower, every run overlaid."""

    def __init__(self, method: str, followers: int, window: float, attitude_zoom: float):
        self.method = method
        self.n = followers
        self.window = window
        self.zoom = attitude_zoom
        self.colors = _colors(followers)
        self.runs = 0
        self.t_end = {"position": 0.0, "attitude": 0.0}  # the longest span plotted, for the titles
        cols = min(3, followers)
        rows = math.ceil(followers / cols)
        self.figures: list[tuple[Figure, np.ndarray]] = []
        for _ in COMPONENTS:
            self.figures.append(_grid_figure(rows, cols))

    def add(self, run: RunSeries) -> None:
        """Overlay one run's error components (position over the window, attitude over the zoom)."""
        if run.n != self.n:
            raise LogFormatError(f"{run.log.path}: {run.n} followers, the study's first run has {self.n}")
        sel = run.t <= run.t[0] + self.window
        att = run.attitude_error()
        for (_no, _key, _label, source, c), (_fig, axes) in zip(COMPONENTS, self.figures):
            if source == "position":
                t, y = envelope(run.t[sel], run.xi[sel, :, c], OVERLAY_POINTS)
            elif att is not None:
                ts, q = att
                keep = ts <= ts[0] + self.zoom
                t, y = envelope(ts[keep], q[keep, :, c], OVERLAY_POINTS)
            else:
                continue
            for j in range(self.n):
                axes[j].plot(t, y[:, j], color=self.colors[j], lw=0.7, alpha=0.6)
            if len(t):
                self.t_end[source] = max(self.t_end[source], float(t[-1] - t[0]))
        self.runs += 1

    def finish(self) -> list[tuple[str, Figure]]:
        """Labels and titles; returns (file key, figure) pairs."""
        out = []
        for (fig_no, key, label, source, _c), (fig, axes) in zip(COMPONENTS, self.figures):
            for j, ax in enumerate(axes):
                if j >= self.n:
                    ax.set_visible(False)
                    continue
                ax.set_title(f"follower {j + 1}", fontsize=9, loc="left")
                ax.grid(alpha=0.3)
                ax.axhline(0.0, color="k", lw=0.6)
            cols = min(3, self.n)
            for ax in axes[: self.n][-cols:]:
                ax.set_xlabel("t (s)")
            for ax in axes[: self.n : cols]:
                ax.set_ylabel(label)
            span = f"first {self.t_end[source]:.3g} s"
            fig.suptitle(
                f"Fig. {fig_no}: {label.split(' (')[0]} of every follower, {self.runs} Monte Carlo runs "
                f"({span}) — {self.method}"
            )
            out.append((f"fig{fig_no}_{key}", fig))
        return out


#: the paper's Table 1 (Simulation II): mean and variance of T_c per method (docs/reproduction.md); CCFC has none
PAPER_TABLE1: dict[str, tuple[float, float]] = {"aftntsc": (4.73, 0.008), "ftc": (5.59, 0.776)}


def fig_convergence_times(summary: dict[str, Any]) -> Figure:
    """The distributions of T_c and T_q per method: a box (quartiles, whiskers to the extremes) over every
    run's value (dots), the mean ± population σ as Table 1 gives it, the paper's Table 1 value beside it
    (T_c), and the runs without a value counted under each method."""
    from matplotlib.lines import Line2D

    fig, axes = _figure(1, 2, height=2.9)
    axes = np.asarray(axes).reshape(-1)
    methods = list(summary["methods"])
    runs = summary["runs"]
    colors = _method_colors(len(methods))
    for ax, key, what in (
        (axes[0], "convergence_time_s", "formation T_c"),
        (axes[1], "attitude_convergence_time_s", "attitude T_q"),
    ):
        labels = []
        for k, m in enumerate(methods):
            mine = [r for r in runs if r["method"] == m]
            vals = np.array([r[key] for r in mine if r.get(key) is not None], dtype=float)
            missing = len(mine) - len(vals)
            labels.append(f"{m}\n{len(vals)}/{len(mine)}")
            if len(vals):
                ax.boxplot(vals, positions=[k], widths=0.45, whis=(0, 100), showfliers=False, patch_artist=True,
                           boxprops={"facecolor": colors[k], "alpha": 0.25, "lw": 0.8},
                           medianprops={"color": colors[k], "lw": 1.2})  # fmt: skip
                jitter = (np.arange(len(vals)) % 9 - 4) * 0.025
                ax.plot(k + jitter, vals, "o", ms=2.5, color=colors[k], alpha=0.8)
                mean, std = float(vals.mean()), float(vals.std())  # population σ (ddof = 0), as Table 1
                ax.errorbar(k + 0.32, mean, yerr=std, fmt="s", color="k", ms=3.5, capsize=3, lw=0.9)
                ax.annotate(f"{mean:.3f} s\nσ² {std**2:.2g} s²", (k + 0.38, mean), fontsize=7, va="center")
            paper = PAPER_TABLE1.get(m) if key == "convergence_time_s" else None
            if paper is not None:
                p_mean, p_var = paper
                ax.errorbar(k - 0.32, p_mean, yerr=math.sqrt(p_var), fmt="D", color=VIOLATION, ms=3.5, capsize=3,
                            lw=0.9, mfc="white")  # fmt: skip
                ax.annotate(f"paper\n{p_mean:g} s\nσ² {p_var:g}", (k - 0.38, p_mean), fontsize=7, va="center",
                            ha="right", color=VIOLATION)  # fmt: skip
            if missing and not len(vals):
                ax.annotate("none settled", (k, 0.04), xycoords=("data", "axes fraction"), ha="center", va="bottom",
                            fontsize=7, rotation=90)  # fmt: skip
        ax.set_xticks(range(len(methods)), labels)
        ax.set_xlabel("method (runs settled / runs)")
        ax.set_xlim(-0.9, len(methods) - 0.1)
        ax.set_ylabel(f"{what} (s)")
        ax.grid(True, axis="y")
    st = summary["study"]
    axes[0].set_title(f"δ = {st['threshold_m']:g} m, window {st['window_s']:g} s", loc="left")
    axes[1].set_title(f"threshold {st['attitude_threshold']:g}", loc="left")
    handles = [
        Line2D([], [], marker="s", color="k", ls="", ms=3.5, label="this study: mean ± σ"),
        Line2D([], [], marker="D", color=VIOLATION, mfc="white", ls="", ms=3.5, label="paper Table 1: mean ± σ"),
        Line2D([], [], marker="o", color="0.4", ls="", ms=2.5, label="one run"),
    ]
    fig.legend(handles=handles, loc="outside right upper")
    _suptitle(fig, f"Monte Carlo convergence times: {st['scenario']}, {st['runs_per_method']} runs per method")
    return fig


def fig_global_errors(curves: dict[str, list[tuple[np.ndarray, np.ndarray]]], threshold: float) -> Figure:
    """max_j ‖ξ_j‖ of every run, the methods overlaid (a colour each), log scale, with δ."""
    fig, axes = _figure(1, height=2.8)
    ax = axes[0]
    colors = _method_colors(len(curves))
    for c, (m, lines) in zip(colors, curves.items()):
        for k, (t, e) in enumerate(lines):
            ax.semilogy(
                t, _positive(e), lw=0.6, alpha=0.5, color=c, label=f"{m} ({len(lines)} runs)" if k == 0 else "_"
            )
    ax.axhline(threshold, color=VIOLATION, ls="--", lw=0.9, label=f"δ = {threshold:g} m")
    ax.set_ylabel(r"$\mathrm{max}_j \|\xi_j\|$ (m)")
    ax.set_xlabel("t (s)")
    ax.grid(True, which="both")
    _legend_outside(fig, [ax])
    _suptitle(fig, "Monte Carlo formation error of every run, methods overlaid")
    return fig


def plot_montecarlo(
    study_dir: str | Path,
    outdir: str | Path | None = None,
    warn: Callable[[str], None] | None = None,
    attitude_zoom: float = DEFAULT_ATTITUDE_ZOOM,
    fmt: str = "png",
    dpi: int | None = None,
) -> list[Path]:
    """Write the study's figures (``mc_*.<fmt>``) into ``outdir`` (default ``DIR/figures``); returns the paths."""
    fmt = check_format(fmt)
    with style():
        return _plot_montecarlo(Path(study_dir), outdir, warn, attitude_zoom, fmt, dpi)


def _plot_montecarlo(study_dir, outdir, warn, attitude_zoom, fmt, dpi) -> list[Path]:
    summary = load_summary(study_dir)
    outdir = Path(outdir) if outdir is not None else study_dir / "figures"
    make_folder(outdir)
    say = warn or (lambda _msg: None)
    st = summary["study"]
    window = float(st["window_s"])
    written = [save(fig_convergence_times(summary), outdir / f"mc_convergence_times.{fmt}", dpi)]
    curves: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for m in summary["methods"]:
        overlays: ComponentOverlays | None = None
        for r in (r for r in summary["runs"] if r["method"] == m):
            label = f"{m} run {r['run']}"
            if r.get("outcome") in ("failed", "not_run"):
                say(f"{label}: left out of the overlays ({r.get('outcome')}: {r.get('status')})")
                continue
            if not r.get("log"):
                continue
            path = study_dir / r["log"]
            if not path.is_file():
                say(f"{label}: log {path} not found")
                continue
            try:
                run = load_run(path)
            except LogFormatError as exc:
                say(f"{label}: {exc}")
                continue
            for w in run.log.warnings:
                say(f"{path}: {w}")
            if overlays is None:
                overlays = ComponentOverlays(m, run.n, window, attitude_zoom)
            overlays.add(run)
            sel = run.t <= run.t[0] + window
            curves.setdefault(m, []).append(
                envelope(run.t[sel], global_error(run.formation_error_norm[sel]), OVERLAY_POINTS)
            )
        if overlays is not None:
            for key, fig in overlays.finish():
                written.append(save(fig, outdir / f"mc_{m}_{key}.{fmt}", dpi))
    if curves:
        fig = fig_global_errors(curves, float(st["threshold_m"]))
        written.append(save(fig, outdir / f"mc_global_errors.{fmt}", dpi))
    else:
        say(f"{study_dir}: no run logs (a --no-logs study?): only the convergence-time figure was drawn")
    return written


# --- robustness sweep (``quadfleet montecarlo --sweep``) -------------------------------------------------
#: (row key of ``sweep.json``, axis label) of the sweep figure's panels
SWEEP_PANELS = (
    ("mean_s", "mean T_c (s), bars min–max"),
    ("failures", "failures (not settled + failed)"),
    ("min_separation_m", "min separation (m)"),
    ("min_obstacle_distance_m", "min obstacle distance (m)"),
)


def _level_positions(values: list[str]) -> tuple[np.ndarray, list[str] | None]:
    """x of each level: the numbers themselves if every value is a number, else 0, 1, ... with labels."""
    try:
        return np.array([float(v) for v in values]), None
    except ValueError:
        return np.arange(len(values), dtype=float), values


#: one marker and line style per method, so that methods whose lines coincide stay visible
SWEEP_STYLES = (("o", "-", 7.0), ("s", "--", 4.5), ("^", ":", 4.5), ("D", "-.", 4.0))


def fig_sweep(summary: dict[str, Any]) -> Figure:
    """Each sweep metric against the swept value, one line per method (``None`` values left out; a level
    where a method has no settled run is marked "none settled" on the T_c panel)."""
    sw = summary["sweep"]
    values = [str(v) for v in sw["values"]]
    x, labels = _level_positions(values)
    methods = list(dict.fromkeys(r["method"] for r in summary["rows"]))
    fig, axes = _figure(2, 2, height=3.0, width=10.0)
    axes = np.asarray(axes).reshape(-1)
    colors = _colors(len(methods))
    pad = 0.05 * (x.max() - x.min()) if len(x) > 1 and x.max() > x.min() else 0.5
    for ax, (key, label) in zip(axes, SWEEP_PANELS):
        for k, (c, m) in enumerate(zip(colors, methods)):
            marker, line, size = SWEEP_STYLES[k % len(SWEEP_STYLES)]
            rows = {str(r["value"]): r for r in summary["rows"] if r["method"] == m}
            pts = [(xi, rows[v]) for xi, v in zip(x, values) if v in rows and rows[v].get(key) is not None]
            if key == "mean_s":
                none = [xi for xi, v in zip(x, values) if v in rows and rows[v].get(key) is None]
                shift = (k - (len(methods) - 1) / 2) * 10.0  # points: the methods' notes side by side
                for xi in none:
                    ax.annotate(f"{m}: none settled", (xi, 0.04), xycoords=("data", "axes fraction"),
                                xytext=(shift, 0), textcoords="offset points", ha="center", va="bottom",
                                fontsize=7, rotation=90, color=c)  # fmt: skip
            if not pts:
                continue
            xs = np.array([p[0] for p in pts])
            ys = np.array([float(p[1][key]) for p in pts])
            ax.plot(xs, ys, marker=marker, ls=line, ms=size, color=c, label=m,
                    mfc="none" if k == 0 else c, mew=1.3)  # fmt: skip
            if key == "mean_s":
                lo = ys - np.array([float(p[1]["min_s"]) for p in pts])
                hi = np.array([float(p[1]["max_s"]) for p in pts]) - ys
                ax.errorbar(xs, ys, yerr=[lo, hi], fmt="none", ecolor=c, capsize=3, alpha=0.7)
        ax.set_xlim(x.min() - pad, x.max() + pad)
        if labels is not None:
            ax.set_xticks(x, labels)
        else:
            ax.set_xticks(x)
        ax.set_xlabel(sw["key"])
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(
        f"Robustness sweep of {sw['key']}: {sw['scenario']}, {sw['runs_per_method']} runs per method and level"
    )
    return fig


def plot_sweep(sweep_dir: str | Path, outdir: str | Path | None = None) -> Path:
    """Write ``sweep.png`` (default into ``DIR/figures``) from the sweep folder's ``sweep.json``."""
    sweep_dir = Path(sweep_dir)
    path = sweep_dir / "sweep.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LogFormatError(f"{sweep_dir}: no sweep.json (not a 'quadfleet montecarlo --sweep' folder)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LogFormatError(f"{path}: cannot read the sweep summary ({exc})") from None
    outdir = Path(outdir) if outdir is not None else sweep_dir / "figures"
    make_folder(outdir)
    return save(fig_sweep(summary), outdir / "sweep.png")
