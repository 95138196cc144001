"""PNG figures of run logs in the style of the paper's Figs. 4–9 (and the adaptive gains / sliding variables).

Per run: positions against the references p0 + D_j (Fig. 4), 3-D trajectories with the obstacles as
spheres of their inner radius (Fig. 5), inter-quadrotor distances (Fig. 6) and obstacle distances
(Fig. 7) with the barrier radii, formation errors (Fig. 8) and quaternion errors (Fig. 9), adaptive
gains and sliding variables when the log has them. With several logs, a method comparison of the
formation and attitude errors. Each figure is a function ``RunSeries -> Figure | None`` listed in
:data:`RUN_FIGURES` (comparisons in :data:`COMPARISON_FIGURES`), so further figure sets (the Monte
Carlo study) plug in beside them.

matplotlib is used through ``matplotlib.figure.Figure`` (Agg canvas): no pyplot, no global backend
switch, and nothing is imported until a figure is made. Long series are reduced to a min/max
envelope per pixel column so that chattering signals keep their extent.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from quadfleet.analysis.metrics import (
    convergence_time,
    global_error,
    obstacle_distances,
    pair_distances,
    pair_indices,
    row_norm,
)
from quadfleet.analysis.report import disturbance_hold
from quadfleet.analysis.runseries import RunSeries, load_run
from quadfleet.runlog.reader import SIGNALS_INNER, SIGNALS_OUTER

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: controller internals the figures use when a log has them (adaptive gains, sliding variables, y and a)
PLOT_FIELDS: dict[str, tuple[str, ...]] = {
    SIGNALS_OUTER: ("n_gain", "rho", "y"),
    SIGNALS_INNER: ("s_gain", "x", "a"),
}
MAX_POINTS = 3000  # per line, after the envelope reduction
DPI = 110
AXES = ("x", "y", "z")


def envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Reduce (T,) or (T, k) series to at most ``max_points`` samples keeping each bucket's min and max.

    Every bucket of consecutive samples contributes its minimum and its maximum (per column), placed
    at the bucket's first and middle time, so extremes survive the reduction.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(t)
    if n <= max_points:
        return t, y
    buckets = max(1, max_points // 2)
    size = int(np.ceil(n / buckets))
    m = (n // size) * size
    tail = n - m
    shape = (m // size, size) + y.shape[1:]
    yb = y[:m].reshape(shape)
    with np.errstate(invalid="ignore"):
        lo, hi = np.nanmin(yb, axis=1), np.nanmax(yb, axis=1)
    tb = t[:m].reshape(m // size, size)
    t_out = np.stack([tb[:, 0], tb[:, size // 2]], axis=1).reshape(-1)
    y_out = np.stack([lo, hi], axis=1).reshape((-1,) + y.shape[1:])
    if tail:
        t_out = np.concatenate([t_out, t[m:]])
        y_out = np.concatenate([y_out, y[m:]])
    return t_out, y_out


def _positive(y: np.ndarray) -> np.ndarray:
    """Values for a log-scale axis: non-positive entries (exact zeros) are left out (NaN), not clipped."""
    return np.where(y > 0, y, np.nan)


def _figure(rows: int, cols: int = 1, height: float = 2.2, width: float = 9.0, **kw) -> tuple[Figure, np.ndarray]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, 0.8 + height * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes[:, 0] if cols == 1 else axes


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(j % 10) for j in range(n)]


def _title(run: RunSeries, what: str) -> str:
    return f"{what} — {run.name} [{run.method}]"


def _legend(ax, **kw) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(fontsize=8, **kw)


# --- per-run figures ------------------------------------------------------------------------------


def fig_positions(run: RunSeries) -> Figure:
    """Fig. 4: p_j per axis (solid) against the leader-defined references p0 + D_j (dashed)."""
    fig, axes = _figure(3, sharex=True)
    colors = _colors(run.n)
    ref = run.leader[:, None, :] + run.offsets[None, :, :]
    for a, ax in enumerate(axes):
        tt, p = envelope(run.t, run.positions[:, :, a])
        _, r = envelope(run.t, ref[:, :, a])
        for j in range(run.n):
            ax.plot(tt, p[:, j], color=colors[j], lw=1.2, label=f"follower {j + 1}")
            ax.plot(tt, r[:, j], color=colors[j], lw=0.9, ls="--")
        ax.set_ylabel(f"{AXES[a]} (m)")
        ax.grid(alpha=0.3)
    axes[0].plot([], [], color="k", ls="--", lw=0.9, label="reference p0 + D_j")
    _legend(axes[0], ncol=4, loc="best")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(_title(run, "Positions and formation references"))
    return fig


def _sphere(ax, center: np.ndarray, radius: float, color) -> None:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 13))
    ax.plot_surface(
        center[0] + radius * np.cos(u) * np.sin(v),
        center[1] + radius * np.sin(u) * np.sin(v),
        center[2] + radius * np.cos(v),
        color=color,
        alpha=0.35,
        linewidth=0,
        shade=True,
    )


def fig_trajectories(run: RunSeries) -> Figure:
    """Fig. 5: 3-D trajectories, the leader's path, the obstacles as spheres of their inner radius."""
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3-D projection)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 7.5), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    colors = _colors(run.n)
    _, p = envelope(run.t, run.positions.reshape(len(run.t), -1), max_points=1500)
    p = p.reshape(len(p), run.n, 3)
    for j in range(run.n):
        ax.plot(p[:, j, 0], p[:, j, 1], p[:, j, 2], color=colors[j], lw=1.3, label=f"follower {j + 1}")
        ax.scatter(*run.positions[0, j], color=colors[j], marker="o", s=18)
        ax.scatter(*run.positions[-1, j], color=colors[j], marker="^", s=24)
    _, lead = envelope(run.t, run.leader, max_points=1500)
    ax.plot(lead[:, 0], lead[:, 1], lead[:, 2], color="k", ls="--", lw=1.0, label="leader p0")
    for k, ob in enumerate(run.obstacles):
        _sphere(ax, ob["center"], ob["inner_radius"], "tab:red")
        ax.text(*(ob["center"] + np.array([0.0, 0.0, ob["inner_radius"] * 1.3])), f"obstacle {k + 1}", fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    # true geometry (equal scales) across the flight direction, so the spheres look round; the box is
    # narrower in x than in z when the formation is flat, and the flight direction y is compressed
    pts = np.concatenate([run.positions.reshape(-1, 3), run.obstacle_centers])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    radius = max([ob["inner_radius"] for ob in run.obstacles if np.isfinite(ob["inner_radius"])], default=0.0)
    mid = 0.5 * (lo + hi)
    half_z = 0.5 * (hi[2] - lo[2]) + radius + 0.5
    half_x = max(0.5 * (hi[0] - lo[0]) + 2.0 * radius, 0.3 * half_z, 1.0)
    ax.set_xlim(mid[0] - half_x, mid[0] + half_x)
    ax.set_zlim(mid[2] - half_z, mid[2] + half_z)
    ax.set_ylim(lo[1] - radius, hi[1] + radius)
    y_box = float(np.clip((hi[1] - lo[1] + 2 * radius) / (2 * half_z), 1.0, 3.0))
    ax.set_box_aspect((half_x / half_z, y_box, 1.0))
    ax.view_init(elev=18, azim=-35)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(3))
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(_title(run, "Trajectories (o start, ^ end; red spheres: obstacle inner radius)"))
    return fig


def fig_separations(run: RunSeries) -> Figure | None:
    """Fig. 6: ‖p_i − p_j‖ of every pair with the repulsion band's radii."""
    if run.n < 2:
        return None
    fig, (ax,) = _figure(1, height=4.2)
    d = pair_distances(run.positions)
    ii, jj = pair_indices(run.n)
    tt, dd = envelope(run.t, d)
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    for p in range(d.shape[1]):
        ax.plot(tt, dd[:, p], lw=1.0, color=cmap(p % 20), label=f"{ii[p] + 1}–{jj[p] + 1}")
    r_in, r_out = run.repulsion_radii
    if r_in is not None:
        ax.axhline(r_in, color="tab:red", ls="--", lw=1.2, label=f"repulsion inner radius {r_in:g} m")
    if r_out is not None:
        ax.axhline(r_out, color="tab:orange", ls=":", lw=1.2, label=f"repulsion outer radius {r_out:g} m")
    k, p = np.unravel_index(int(np.nanargmin(d)), d.shape)
    ax.plot(run.t[k], d[k, p], "kx", ms=8)
    ax.annotate(
        f"min {d[k, p]:.2f} m (pair {ii[p] + 1}–{jj[p] + 1}, t = {run.t[k]:.2f} s)",
        (run.t[k], d[k, p]),
        xytext=(10, -14),
        textcoords="offset points",
        fontsize=8,
    )
    ax.set_ylim(bottom=0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=6, loc="upper right")
    ax.set_title(_title(run, "Inter-quadrotor distances"))
    return fig


def fig_obstacle_distances(run: RunSeries) -> Figure | None:
    """Fig. 7: ‖p_j − c_k‖ per obstacle (one panel each), with its inner and outer radius."""
    if not run.obstacles:
        return None
    fig, axes = _figure(len(run.obstacles), height=2.3, sharex=True)
    d = obstacle_distances(run.positions, run.obstacle_centers)
    colors = _colors(run.n)
    for k, (ax, ob) in enumerate(zip(axes, run.obstacles)):
        tt, dk = envelope(run.t, d[:, :, k])
        for j in range(run.n):
            ax.plot(tt, dk[:, j], color=colors[j], lw=1.1, label=f"follower {j + 1}")
        ax.axhline(ob["inner_radius"], color="tab:red", ls="--", lw=1.2, label=f"inner radius {ob['inner_radius']:g} m")
        ax.axhline(
            ob["outer_radius"], color="tab:orange", ls=":", lw=1.2, label=f"outer radius {ob['outer_radius']:g} m"
        )
        top = 4.0 * (ob["outer_radius"] if np.isfinite(ob["outer_radius"]) else float(np.nanmin(d[:, :, k])) + 1.0)
        ax.set_ylim(0, top)
        ax.set_ylabel(f"to obstacle {k + 1} (m)")
        ax.grid(alpha=0.3)
        i, j = np.unravel_index(int(np.nanargmin(d[:, :, k])), d[:, :, k].shape)  # time index, follower
        ax.set_title(
            f"obstacle {k + 1}: min {d[i, j, k]:.2f} m (follower {j + 1}, t = {run.t[i]:.2f} s)", fontsize=9, loc="left"
        )
    _legend(axes[0], ncol=4, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(_title(run, "Quadrotor–obstacle distances"))
    return fig


def fig_formation_errors(run: RunSeries, threshold: float = 0.1, window: float = 15.0) -> Figure:
    """Fig. 8: ξ_j = p_j − p0 − D_j per axis, and max_j ‖ξ_j‖ on a log scale with δ and T_c(δ) marked."""
    fig, axes = _figure(4, sharex=True)
    colors = _colors(run.n)
    for a in range(3):
        tt, e = envelope(run.t, run.xi[:, :, a])
        for j in range(run.n):
            axes[a].plot(tt, e[:, j], color=colors[j], lw=1.1, label=f"follower {j + 1}")
        axes[a].set_ylabel(rf"$\xi_{AXES[a]}$ (m)")
        axes[a].grid(alpha=0.3)
    _legend(axes[0], ncol=6, loc="upper right")
    err = global_error(run.formation_error_norm)
    tt, e = envelope(run.t, err)
    axes[3].semilogy(tt, _positive(e), color="k", lw=1.1, label=r"$\mathrm{max}_j \|\xi_j\|$")
    axes[3].axhline(threshold, color="tab:red", ls="--", lw=1.0, label=f"δ = {threshold:g} m")
    t_c = convergence_time(run.t, err, threshold, window, hold=disturbance_hold(run.scenario))  # as `analyze`
    if t_c is not None:
        for ax in axes:
            ax.axvline(t_c, color="0.4", ls=":", lw=1.0)
        axes[3].plot([], [], color="0.4", ls=":", lw=1.0, label=f"T_c = {t_c:.2f} s (window {window:g} s)")
    axes[3].set_ylabel("max error (m)")
    axes[3].grid(alpha=0.3, which="both")
    _legend(axes[3], loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(_title(run, "Position formation errors"))
    return fig


def fig_attitude_errors(run: RunSeries, threshold: float = 0.01, zoom: float = 3.0) -> Figure | None:
    """Fig. 9: the error quaternion Q̃ = (q̃1, q̃2, q̃3, η̃) over the first ``zoom`` s, and max_j ‖q̃_j‖."""
    att = run.attitude_error()
    if att is None:
        return None
    t, q = att
    fig, axes = _figure(5, height=1.9)
    colors = _colors(run.n)
    sel = t <= t[0] + zoom
    names = (r"$\tilde q_1$", r"$\tilde q_2$", r"$\tilde q_3$", r"$\tilde\eta$")
    for c in range(4):
        for j in range(run.n):
            axes[c].plot(t[sel], q[sel, j, c], color=colors[j], lw=1.1, label=f"follower {j + 1}")
        axes[c].set_ylabel(names[c])
        axes[c].grid(alpha=0.3)
        if c:
            axes[c].sharex(axes[0])
    axes[0].set_title(f"first {zoom:g} s", fontsize=9, loc="left")
    _legend(axes[0], ncol=6, loc="upper right")
    axes[3].set_xlabel("t (s)")
    tt, e = envelope(t, global_error(row_norm(q[..., :3])))
    axes[4].semilogy(tt, _positive(e), color="k", lw=1.0, label=r"$\mathrm{max}_j \|\tilde q_j\|$")
    axes[4].axhline(threshold, color="tab:red", ls="--", lw=1.0, label=f"threshold {threshold:g}")
    axes[4].set_ylabel(r"$\mathrm{max}_j \|\tilde q_j\|$")
    axes[4].set_xlabel("t (s), whole run")
    axes[4].grid(alpha=0.3, which="both")
    _legend(axes[4], loc="upper right")
    fig.suptitle(_title(run, "Attitude (quaternion) errors"))
    return fig


def _controller_panels(run: RunSeries, specs: Sequence[tuple[str, str, str, bool]]) -> list[tuple]:
    """The (series, field, label, log-scale) entries a log has, with the field's per-follower magnitude."""
    out = []
    for topic_attr, name, label, log in specs:
        s = getattr(run, topic_attr)
        if s is None or name not in s:
            continue
        v = s[name]
        mag = np.abs(v) if v.ndim == 2 else row_norm(v)
        out.append((s.t, mag, label, log))
    return out


def fig_adaptive_gains(run: RunSeries) -> Figure | None:
    """The adaptive switching gains n_j (outer, eq. 20–22) and s_j (inner, eq. 61–63), when logged."""
    panels = _controller_panels(
        run, [("outer", "n_gain", "outer gain n (m/s²)", False), ("inner", "s_gain", "inner gain s (rad/s²)", False)]
    )
    return _panel_figure(run, panels, "Adaptive gains") if panels else None


def fig_sliding_variables(run: RunSeries) -> Figure | None:
    """‖ρ_j‖, ‖y_j‖ (outer, eq. 8, 11) and ‖x_j‖, ‖a_j‖ (inner, eq. 52) on log scales, when logged."""
    panels = _controller_panels(
        run,
        [
            ("outer", "rho", "‖ρ‖ (m/s²)", True),
            ("outer", "y", "‖y‖ (m/s)", True),
            ("inner", "x", "‖x‖ (rad/s)", True),
            ("inner", "a", "‖a‖ (rad)", True),
        ],
    )
    return _panel_figure(run, panels, "Sliding and dynamic variables") if panels else None


def _panel_figure(run: RunSeries, panels: list[tuple], what: str) -> Figure:
    fig, axes = _figure(len(panels), sharex=True)
    colors = _colors(run.n)
    for ax, (t, mag, label, log) in zip(axes, panels):
        tt, m = envelope(t, mag)
        for j in range(m.shape[1]):
            if log:
                ax.semilogy(tt, _positive(m[:, j]), color=colors[j], lw=1.0, label=f"follower {j + 1}")
            else:
                ax.plot(tt, m[:, j], color=colors[j], lw=1.0, label=f"follower {j + 1}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    _legend(axes[0], ncol=6, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(_title(run, what))
    return fig


RUN_FIGURES: dict[str, Callable[[RunSeries], Figure | None]] = {
    "positions": fig_positions,
    "trajectories_3d": fig_trajectories,
    "inter_distances": fig_separations,
    "obstacle_distances": fig_obstacle_distances,
    "formation_errors": fig_formation_errors,
    "attitude_errors": fig_attitude_errors,
    "adaptive_gains": fig_adaptive_gains,
    "sliding_variables": fig_sliding_variables,
}


# --- comparisons of several runs -------------------------------------------------------------------


def run_labels(runs: Sequence[RunSeries]) -> list[str]:
    """Legend labels: the method, with the file name where two runs share a method."""
    methods = [r.method for r in runs]
    return [m if methods.count(m) == 1 else f"{m} ({r.log.path.stem})" for m, r in zip(methods, runs)]


def fig_compare_errors(runs: Sequence[RunSeries], threshold: float = 0.1, att_threshold: float = 0.01) -> Figure:
    """Figs. 8–9 as a method comparison: max_j ‖ξ_j‖ and max_j ‖q̃_j‖ of every run (log scales)."""
    fig, axes = _figure(2, height=3.0)
    for run, label in zip(runs, run_labels(runs)):
        tt, e = envelope(run.t, global_error(run.formation_error_norm))
        axes[0].semilogy(tt, _positive(e), lw=1.1, label=label)
        att = run.attitude_error()
        if att is not None:
            tq, eq = envelope(att[0], global_error(row_norm(att[1][..., :3])))
            axes[1].semilogy(tq, _positive(eq), lw=1.1, label=label)
    axes[0].axhline(threshold, color="k", ls="--", lw=0.9, label=f"δ = {threshold:g} m")
    axes[1].axhline(att_threshold, color="k", ls="--", lw=0.9, label=f"threshold {att_threshold:g}")
    axes[0].set_ylabel(r"$\mathrm{max}_j \|\xi_j\|$ (m)")
    axes[1].set_ylabel(r"$\mathrm{max}_j \|\tilde q_j\|$")
    for ax in axes:
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3, which="both")
        _legend(ax, loc="upper right")
    axes[0].set_title("Position formation error", fontsize=10, loc="left")
    axes[1].set_title("Attitude error", fontsize=10, loc="left")
    fig.suptitle("Method comparison: " + ", ".join(run_labels(runs)))
    return fig


def fig_compare_followers(runs: Sequence[RunSeries]) -> Figure:
    """Per-follower ‖ξ_j‖ of every run, one panel per run with a shared log scale."""
    fig, axes = _figure(len(runs), height=2.4, sharex=True, sharey=True)
    for ax, run, label in zip(axes, runs, run_labels(runs)):
        colors = _colors(run.n)
        tt, e = envelope(run.t, run.formation_error_norm)
        for j in range(run.n):
            ax.semilogy(tt, _positive(e[:, j]), color=colors[j], lw=1.0, label=f"follower {j + 1}")
        ax.set_ylabel(r"$\|\xi_j\|$ (m)")
        ax.set_title(label, fontsize=10, loc="left")
        ax.grid(alpha=0.3, which="both")
    _legend(axes[0], ncol=6, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("Formation errors per follower and method")
    return fig


COMPARISON_FIGURES: dict[str, Callable[[Sequence[RunSeries]], Figure]] = {
    "errors": fig_compare_errors,
    "followers": fig_compare_followers,
}


def _unique_stems(paths: Sequence[Path]) -> list[str]:
    stems = [p.stem for p in paths]
    return [s if stems.count(s) == 1 else f"{s}-{k + 1}" for k, s in enumerate(stems)]


def save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


def plot_logs(paths: Sequence[str | Path], outdir: str | Path, warn: Callable[[str], None] | None = None) -> list[Path]:
    """Write every figure of every log (``<stem>_<figure>.png``) and, for several logs, the comparisons
    (``comparison_<figure>.png``) into ``outdir``; returns the paths written. ``warn`` receives the
    readers' warnings (truncated or damaged logs are plotted as far as they could be read)."""
    outdir = Path(outdir)
    paths = [Path(p) for p in paths]
    runs = [load_run(p, PLOT_FIELDS) for p in paths]
    outdir.mkdir(parents=True, exist_ok=True)  # only once every log was read: a bad log leaves no folder
    for path, run in zip(paths, runs):
        for w in run.log.warnings:
            if warn is not None:
                warn(f"{path}: {w}")
    written = []
    for stem, run in zip(_unique_stems(paths), runs):
        for name, make in RUN_FIGURES.items():
            fig = make(run)
            if fig is not None:
                written.append(save(fig, outdir / f"{stem}_{name}.png"))
    if len(runs) > 1:
        for name, make in COMPARISON_FIGURES.items():
            written.append(save(make(runs), outdir / f"comparison_{name}.png"))
    return written
