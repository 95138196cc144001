"""Figures of run logs for a paper or a review (``quadfleet plot``): PNG, PDF or SVG.

Per run (file ``<log stem>_<name>.<format>``, :data:`RUN_FIGURES`):

- ``positions``: p_j per axis against the references p0 + D_j (the paper's Fig. 4);
- ``views``: top view and side view (altitude up) of the flight with the obstacles' radii (Fig. 5);
- ``trajectories_3d``: the same in 3-D, altitude up;
- ``encounters``: each obstacle encounter to scale (in the plane of the closest approach) and the
  distances to the obstacle over the encounter, violations of the inner radius marked (Fig. 7);
- ``separations``: the minimum inter-quadrotor distance over all pairs (envelope) and the closest pairs,
  whole run and the transient where the minimum occurs, violations of the repulsion radius marked (Fig. 6);
- ``formation_errors``: ξ_j per axis and max_j ‖ξ_j‖ with δ and T_c (Fig. 8);
- ``attitude_errors``: the error quaternion over the first seconds (the fleet's spread) and max_j ‖q̃_j‖
  with its threshold and T_q (Fig. 9);
- ``controls``: thrust and torque of every follower, with the first-step peak on its own scale;
- ``adaptive_gains``, ``sliding_variables``: the controller internals, bounds marked (when logged).

With several logs, method overlays (``comparison_<name>``, :data:`COMPARISON_FIGURES`). T_c and T_q are
those of ``quadfleet analyze`` (:func:`quadfleet.analysis.report.analyze_run`, the same defaults).
Legends sit outside the data; a figure is 7.2 in wide (a two-column page).

matplotlib is used through ``matplotlib.figure.Figure`` (Agg canvas): no pyplot, no global backend
switch, and nothing is imported until a figure is made. Long series are reduced to a min/max envelope
per pixel column so that chattering signals keep their extent.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from quadfleet.analysis.metrics import global_error, obstacle_distances, pair_distances, pair_indices, row_norm
from quadfleet.analysis.report import analyze_run
from quadfleet.analysis.runseries import RunSeries, load_run
from quadfleet.files import write_bytes
from quadfleet.runlog.reader import SIGNALS_INNER, SIGNALS_OUTER

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: controller internals the figures use when a log has them (adaptive gains, sliding variables, y and a):
#: a full log's ``/signals``, a compact log's ``/detail``
INTERNALS: dict[str, tuple[str, ...]] = {
    "outer": ("n_gain", "rho", "y", "thrust_vector"),
    "inner": ("s_gain", "x", "a"),
}
PLOT_FIELDS: dict[str, tuple[str, ...]] = {
    SIGNALS_OUTER: INTERNALS["outer"],
    SIGNALS_INNER: INTERNALS["inner"],
    "/detail/outer": INTERNALS["outer"],
    "/detail/inner": INTERNALS["inner"],
}
FORMATS = ("png", "pdf", "svg")
MAX_POINTS = 3000  # per line, after the envelope reduction
DPI = 200  # PNG resolution; vector formats ignore it
WIDTH = 7.2  # in: the width of a two-column page
AXES = ("x", "y", "z")
#: matplotlib settings of every figure (serif text, thin lines, small ticks: a journal's proportions)
STYLE = {
    "font.size": 8.5,
    "axes.titlesize": 9,
    "axes.labelsize": 8.5,
    "legend.fontsize": 7.5,
    "xtick.labelsize": 7.5,
    "ytick.labelsize": 7.5,
    "lines.linewidth": 1.0,
    "axes.linewidth": 0.6,
    "grid.linewidth": 0.4,
    "grid.alpha": 0.35,
    "legend.frameon": False,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.03,
    "pdf.fonttype": 42,  # TrueType in PDFs (editable text, what publishers ask for)
    "svg.fonttype": "none",
    "svg.hashsalt": "quadfleet",  # fixed ids: the same log gives the same SVG file
}
VIOLATION = "#d62728"


@contextlib.contextmanager
def style() -> Iterator[None]:
    """Every figure is made and saved inside this context (:data:`STYLE`)."""
    import matplotlib

    with matplotlib.rc_context(STYLE):
        yield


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
    with np.errstate(invalid="ignore"), warnings_off():
        lo, hi = np.nanmin(yb, axis=1), np.nanmax(yb, axis=1)
    tb = t[:m].reshape(m // size, size)
    t_out = np.stack([tb[:, 0], tb[:, size // 2]], axis=1).reshape(-1)
    y_out = np.stack([lo, hi], axis=1).reshape((-1,) + y.shape[1:])
    if tail:
        t_out = np.concatenate([t_out, t[m:]])
        y_out = np.concatenate([y_out, y[m:]])
    return t_out, y_out


@contextlib.contextmanager
def warnings_off() -> Iterator[None]:
    """No RuntimeWarning for all-NaN buckets or columns (a diverged run's tail)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def _positive(y: np.ndarray) -> np.ndarray:
    """Values for a log-scale axis: non-positive entries (exact zeros) are left out (NaN), not clipped."""
    return np.where(y > 0, y, np.nan)


def _figure(rows: int, cols: int = 1, height: float = 1.7, width: float = WIDTH, **kw) -> tuple[Figure, np.ndarray]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, 0.55 + height * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes[:, 0] if cols == 1 else axes


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(j % 10) for j in range(n)]


def _title(run: RunSeries, what: str) -> str:
    return f"{what} — {run.name} [{run.method}]"


def _suptitle(fig: Figure, title: str, note: str | None = None) -> None:
    """The figure's title at the left (a legend may sit at the right), with a smaller note under it."""
    fig.suptitle(title + (f"\n{note}" if note else ""), x=0.0, ha="left", fontsize=9.5 if not note else 9)


def _legend_outside(fig: Figure, axes: Sequence[Axes] | Axes, **kw) -> None:
    """One legend for the figure, right of the panels (never over the data); duplicates dropped."""
    axes = [axes] if not isinstance(axes, (list, tuple, np.ndarray)) else list(np.ravel(axes))
    seen: dict[str, Any] = {}
    for ax in axes:
        for h, label in zip(*ax.get_legend_handles_labels()):
            if not label.startswith("_") and label not in seen:
                seen[label] = h
    if seen:
        fig.legend(list(seen.values()), list(seen), loc="outside right upper", **kw)


def _follower_lines(ax: Axes, t: np.ndarray, y: np.ndarray, colors: list, **kw) -> None:
    for j in range(y.shape[1]):
        ax.plot(t, y[:, j], color=colors[j], label=f"follower {j + 1}", **kw)


def _mark_time(axes: Sequence[Axes], t: float | None, label: str) -> None:
    """A dotted vertical line at ``t`` on every panel, labelled once."""
    if t is None:
        return
    for k, ax in enumerate(axes):
        ax.axvline(t, color="0.35", ls=":", lw=0.9, label=label if k == 0 else "_")


def _shade(ax: Axes, t: np.ndarray, mask: np.ndarray, label: str) -> None:
    """Shade the time spans where ``mask`` holds (violations)."""
    if not mask.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
        ax.axvspan(t[a], t[min(b, len(t)) - 1], color=VIOLATION, alpha=0.18, lw=0, label=label if k == 0 else "_")


# --- per-run figures ------------------------------------------------------------------------------


def fig_positions(run: RunSeries, report: dict) -> Figure:
    """Fig. 4: p_j per axis (solid) against the leader-defined references p0 + D_j (dashed)."""
    fig, axes = _figure(3, sharex=True)
    colors = _colors(run.n)
    ref = run.leader[:, None, :] + run.offsets[None, :, :]
    for a, ax in enumerate(axes):
        tt, p = envelope(run.t, run.positions[:, :, a])
        _, r = envelope(run.t, ref[:, :, a])
        _follower_lines(ax, tt, p, colors)
        for j in range(run.n):
            ax.plot(tt, r[:, j], color=colors[j], lw=0.7, ls="--", label="_")
        ax.set_ylabel(f"{AXES[a]} (m, NED)")
        ax.grid(True)
    axes[0].plot([], [], color="k", ls="--", lw=0.7, label="reference p0 + D_j")
    axes[-1].set_xlabel("t (s)")
    _legend_outside(fig, axes)
    _suptitle(fig, _title(run, "Positions and formation references"))
    return fig


def _obstacle_circles(ax: Axes, cx: float, cy: float, ob: dict, label: bool) -> None:
    """The body, inner and outer radius of an obstacle around (cx, cy), in data units (to scale)."""
    from matplotlib.patches import Circle

    ax.add_patch(Circle((cx, cy), ob["body_radius"], color="0.35", lw=0, label="obstacle body" if label else "_"))
    ax.add_patch(
        Circle((cx, cy), ob["inner_radius"], fill=False, ec=VIOLATION, lw=0.9, label="inner radius" if label else "_")
    )
    ax.add_patch(
        Circle(
            (cx, cy),
            ob["outer_radius"],
            fill=False,
            ec="tab:orange",
            lw=0.8,
            ls="--",
            label="outer radius" if label else "_",
        )  # fmt: skip
    )


def _obstacle_ellipses(ax: Axes, cx: float, cy: float, ob: dict, label: bool) -> None:
    """:func:`_obstacle_circles` on unequal axes: cross-sections to the axes' scales (ellipses on screen)."""
    from matplotlib.patches import Ellipse

    ax.add_patch(Ellipse((cx, cy), 2 * ob["body_radius"], 2 * ob["body_radius"], color="0.35", lw=0,
                         label="obstacle body" if label else "_"))  # fmt: skip
    ax.add_patch(Ellipse((cx, cy), 2 * ob["inner_radius"], 2 * ob["inner_radius"], fill=False, ec=VIOLATION, lw=0.9,
                         label="inner radius" if label else "_"))  # fmt: skip
    ax.add_patch(Ellipse((cx, cy), 2 * ob["outer_radius"], 2 * ob["outer_radius"], fill=False, ec="tab:orange",
                         lw=0.8, ls="--", label="outer radius" if label else "_"))  # fmt: skip


def fig_views(run: RunSeries, report: dict) -> Figure:
    """Top view (north over east) and side view (altitude over east, up) of the flight, obstacles as their
    radii. The side view is to scale; the top view's north axis is stretched (the fleet is narrow)."""
    fig, axes = _figure(2, height=2.0, sharex=True)
    colors = _colors(run.n)
    _, p = envelope(run.t, run.positions.reshape(len(run.t), -1), max_points=2000)
    p = p.reshape(len(p), run.n, 3)
    _, lead = envelope(run.t, run.leader, max_points=2000)
    top, side = axes
    for j in range(run.n):
        top.plot(p[:, j, 1], p[:, j, 0], color=colors[j], lw=0.9, label=f"follower {j + 1}")
        side.plot(p[:, j, 1], -p[:, j, 2], color=colors[j], lw=0.9, label="_")
        for ax, (a, b) in ((top, (1, 0)), (side, (1, 2))):
            sgn = -1.0 if b == 2 else 1.0
            ax.plot(run.positions[0, j, a], sgn * run.positions[0, j, b], "o", color=colors[j], ms=3, label="_")
    top.plot(lead[:, 1], lead[:, 0], color="k", ls="--", lw=0.8, label="leader p0")
    side.plot(lead[:, 1], -lead[:, 2], color="k", ls="--", lw=0.8, label="_")
    for k, ob in enumerate(run.obstacles):
        c = ob["center"]
        _obstacle_ellipses(top, c[1], c[0], ob, k == 0)
        _obstacle_circles(side, c[1], -c[2], ob, False)
        side.annotate(f"O{k + 1}", (c[1], -c[2] + ob["outer_radius"]), xytext=(0, 2), textcoords="offset points",
                      ha="center", va="bottom", fontsize=7)  # fmt: skip
    side.set_aspect("equal", adjustable="datalim")
    top.set_ylabel("north x (m)")
    side.set_ylabel("altitude −z (m)")
    side.set_xlabel("east y (m)")
    top.set_title("top view (north stretched)", loc="left")
    side.set_title("side view (to scale; o: start)", loc="left")
    for ax in axes:
        ax.grid(True)
    _legend_outside(fig, axes)
    _suptitle(fig, _title(run, "Flight with the obstacles' inner and outer radii"))
    return fig


def _sphere(ax, center: np.ndarray, radius: float, color, alpha: float) -> None:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 13))
    ax.plot_surface(
        center[0] + radius * np.cos(u) * np.sin(v),
        center[1] + radius * np.sin(u) * np.sin(v),
        center[2] + radius * np.cos(v),
        color=color,
        alpha=alpha,
        linewidth=0,
        shade=True,
    )


def fig_trajectories(run: RunSeries, report: dict) -> Figure:
    """Fig. 5 in 3-D: east, north, altitude (up); obstacles as spheres of their inner radius. The east
    (flight) axis is compressed to fit the page (spheres drawn in the same box look flattened)."""
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3-D projection)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(WIDTH, 3.6), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    colors = _colors(run.n)
    _, p = envelope(run.t, run.positions.reshape(len(run.t), -1), max_points=1500)
    p = p.reshape(len(p), run.n, 3)
    enu = lambda q: (q[..., 1], q[..., 0], -q[..., 2])  # noqa: E731  (east, north, up)
    for j in range(run.n):
        ax.plot(*enu(p[:, j]), color=colors[j], lw=1.0, label=f"follower {j + 1}")
        ax.scatter(*enu(run.positions[0, j]), color=colors[j], marker="o", s=8)
    _, lead = envelope(run.t, run.leader, max_points=1500)
    ax.plot(*enu(lead), color="k", ls="--", lw=0.8, label="leader p0")
    for ob in run.obstacles:
        c = ob["center"]
        _sphere(ax, np.array(enu(c)), ob["inner_radius"], VIOLATION, 0.45)
    pts = np.concatenate([run.positions.reshape(-1, 3), run.obstacle_centers])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = max([ob["outer_radius"] for ob in run.obstacles if np.isfinite(ob["outer_radius"])], default=1.0)
    ax.set_xlim(lo[1] - pad, hi[1] + pad)
    ax.set_ylim(lo[0] - pad, hi[0] + pad)
    ax.set_zlim(-hi[2] - pad, -lo[2] + pad)
    spans = np.array([hi[1] - lo[1], hi[0] - lo[0], hi[2] - lo[2]]) + 2 * pad
    ax.set_box_aspect((min(spans[0] / spans[2], 3.0), max(spans[1] / spans[2], 0.35), 1.0), zoom=1.1)
    ax.view_init(elev=20, azim=-60)
    from matplotlib.ticker import MaxNLocator

    ax.yaxis.set_major_locator(MaxNLocator(2))
    ax.set_xlabel("east y (m)")
    ax.set_ylabel("north x (m)")
    ax.set_zlabel("altitude −z (m)")
    _legend_outside(fig, [ax])
    _suptitle(fig, _title(run, "Trajectories (o start; red: obstacle inner radius)"))
    return fig


def _encounter_window(t: np.ndarray, d: np.ndarray, reach: float, k: int) -> slice:
    """The samples around index ``k`` during which some follower is within ``reach`` of the obstacle."""
    near = np.nanmin(d, axis=1) <= reach
    if not near[k]:
        lo, hi = max(0, k - 1), min(len(t), k + 2)
    else:
        lo = k
        while lo > 0 and near[lo - 1]:
            lo -= 1
        hi = k
        while hi + 1 < len(t) and near[hi + 1]:
            hi += 1
        hi += 1
    span = max(t[hi - 1] - t[lo], 2.0)  # at least 2 s, and as much again on either side
    a = int(np.searchsorted(t, t[lo] - 0.5 * span))
    b = int(np.searchsorted(t, t[hi - 1] + 0.5 * span, side="right"))
    return slice(a, b)


def fig_encounters(run: RunSeries, report: dict) -> Figure | None:
    """Each obstacle encounter: the closest follower's path in the plane of its closest approach (through the
    obstacle centre, spanned by its velocity and the miss direction: the true distance at the closest
    point, the sphere's great circle to scale), and every follower's distance over the encounter."""
    if not run.obstacles:
        return None
    from matplotlib.figure import Figure

    k_obs = len(run.obstacles)
    fig = Figure(figsize=(WIDTH, 4.6), layout="constrained")
    axes = fig.subplots(2, k_obs, squeeze=False, height_ratios=[1.25, 1.0])
    d = obstacle_distances(run.positions, run.obstacle_centers)  # (T, N, K)
    colors = _colors(run.n)
    for o, ob in enumerate(run.obstacles):
        geo, dist = axes[0, o], axes[1, o]
        dk = d[:, :, o]
        if not np.isfinite(dk).any():
            geo.set_visible(False)
            continue
        with warnings_off():
            k, j = np.unravel_index(int(np.nanargmin(dk)), dk.shape)
        win = _encounter_window(run.t, dk, ob["outer_radius"] + 2.0, int(k))
        c = ob["center"]
        rel = run.positions[win] - c  # (W, N, 3)
        kk = k - win.start
        miss = run.positions[k, j] - c
        vel = np.diff(run.positions[max(k - 1, 0) : k + 2, j], axis=0).mean(axis=0)
        u = vel - miss * (vel @ miss) / max(miss @ miss, 1e-300)  # the flight direction at the closest point
        u = u / (np.linalg.norm(u) or 1.0)
        w = miss / (np.linalg.norm(miss) or 1.0)
        reach = ob["outer_radius"] * 2.2
        # only the closest follower: another's path projected onto this plane would look closer than it is
        geo.plot(rel[:, j] @ u, rel[:, j] @ w, color=colors[j], lw=1.3, label="_")
        _obstacle_circles(geo, 0.0, 0.0, ob, o == 0)
        dmin = float(dk[k, j])
        bad = dmin < ob["inner_radius"]
        geo.plot(rel[kk, j] @ u, rel[kk, j] @ w, "x", color=VIOLATION if bad else "k", ms=6, mew=1.2, label="_")
        geo.set_xlim(-reach * 1.6, reach * 1.6)
        geo.set_ylim(-reach, reach)
        geo.set_aspect("equal")
        geo.set_title(f"obstacle {o + 1}, follower {j + 1}\n{dmin:.3f} m at {run.t[k]:.2f} s"
                      + (" INSIDE" if bad else ""), loc="left", color=VIOLATION if bad else "k")  # fmt: skip
        geo.set_xlabel("along the path (m)")
        geo.grid(True)
        tt = run.t[win]
        for i in range(run.n):
            if np.nanmin(dk[win, i]) <= reach:
                dist.plot(tt, dk[win, i], color=colors[i], lw=1.3 if i == j else 0.8, label="_")
        dist.axhline(ob["inner_radius"], color=VIOLATION, lw=0.9, label="_")
        dist.axhline(ob["outer_radius"], color="tab:orange", lw=0.8, ls="--", label="_")
        _shade(dist, tt, np.nanmin(dk[win], axis=1) < ob["inner_radius"], "inside the inner radius")
        dist.plot(run.t[k], dmin, "x", color=VIOLATION if bad else "k", ms=6, mew=1.2, label="_")
        dist.set_ylim(0, reach * 1.15)
        dist.set_xlabel("t (s)")
        dist.grid(True)
    axes[0, 0].set_ylabel("miss direction (m)")
    axes[1, 0].set_ylabel("distance to centre (m)")
    for i in range(run.n):
        axes[1, 0].plot([], [], color=colors[i], label=f"follower {i + 1}")
    _legend_outside(fig, np.ravel(axes))
    _suptitle(fig, _title(run, "Obstacle encounters"),
              "top: the closest follower in the plane of its closest approach (x), to scale;\n"
              "bottom: the distance of every follower near the obstacle (thick: the closest)")  # fmt: skip
    return fig


def fig_separations(run: RunSeries, report: dict, pairs: int = 3, zoom: float = 5.0) -> Figure | None:
    """Fig. 6: min over all pairs of ‖p_i − p_j‖ (the envelope) and the ``pairs`` closest pairs, over the whole
    run and over ``zoom`` s around the closest approach; the repulsion radii; spans below the inner one."""
    if run.n < 2:
        return None
    d = pair_distances(run.positions)
    ii, jj = pair_indices(run.n)
    with warnings_off():
        d_min = np.nanmin(d, axis=1)
        order = np.argsort(np.nanmin(d, axis=0))[:pairs]
    k = int(np.nanargmin(d_min))
    fig, axes = _figure(1, 2, height=2.6, gridspec_kw={"width_ratios": [1.6, 1.0]})
    axes = np.ravel(axes)
    lo = max(run.t[0], run.t[k] - 0.5 * zoom)
    near = slice(int(np.searchsorted(run.t, lo)), int(np.searchsorted(run.t, lo + zoom, side="right")))
    windows = ((axes[0], slice(None)), (axes[1], near))
    r_in, r_out = run.repulsion_radii
    pair_colors = ["tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:olive"]
    for ax, sel in windows:
        for c, p in enumerate(order):
            tp, dp = envelope(run.t[sel], d[sel, p])
            ax.plot(tp, dp, color=pair_colors[c % len(pair_colors)], lw=0.8,
                    label=f"pair {ii[p] + 1}–{jj[p] + 1} (min {np.nanmin(d[:, p]):.3f} m)")  # fmt: skip
        tt, env = envelope(run.t[sel], d_min[sel])
        ax.plot(tt, env, color="k", lw=1.6, alpha=0.8, zorder=3, label="min over all pairs")
        if r_in is not None:
            ax.axhline(r_in, color=VIOLATION, ls="--", lw=0.9, label=f"repulsion inner radius {r_in:g} m")
            _shade(ax, run.t[sel], d_min[sel] < r_in, "below the inner radius")
        if r_out is not None:
            ax.axhline(r_out, color="tab:orange", ls=":", lw=0.9, label=f"repulsion outer radius {r_out:g} m")
        ax.plot(run.t[k], d_min[k], "x", color="k", ms=6, mew=1.2, zorder=4, label="_")
        ax.set_xlabel("t (s)")
        ax.grid(True)
        shown = d_min[sel][np.isfinite(d_min[sel])]  # a diverged run's distances end in inf and NaN
        top = max(1.5 * (r_out or 0.0), 1.15 * float(shown.max()) if shown.size else 1.0)
        ax.set_ylim(0, top)
    p_min = int(np.nanargmin(d[k]))
    axes[0].set_ylabel("inter-quadrotor distance (m)")
    axes[0].set_title("whole run", loc="left")
    axes[1].set_title(f"{zoom:g} s around the minimum:\n{d_min[k]:.3f} m, pair {ii[p_min] + 1}–{jj[p_min] + 1}\n"
                      f"at t = {run.t[k]:.3f} s", loc="left")  # fmt: skip
    _legend_outside(fig, axes)
    _suptitle(fig, _title(run, "Inter-quadrotor separation"))
    return fig


def fig_formation_errors(run: RunSeries, report: dict) -> Figure:
    """Fig. 8: ξ_j = p_j − p0 − D_j per axis, and max_j ‖ξ_j‖ on a log scale with δ and T_c."""
    fig, axes = _figure(4, height=1.45, sharex=True)
    colors = _colors(run.n)
    for a in range(3):
        tt, e = envelope(run.t, run.xi[:, :, a])
        _follower_lines(axes[a], tt, e, colors, lw=0.9)
        axes[a].set_ylabel(rf"$\xi_{AXES[a]}$ (m)")
        axes[a].grid(True)
    err = global_error(run.formation_error_norm)
    tt, e = envelope(run.t, err)
    axes[3].semilogy(tt, _positive(e), color="k", lw=1.0, label=r"$\mathrm{max}_j \|\xi_j\|$")
    delta = report["threshold_m"]
    axes[3].axhline(delta, color=VIOLATION, ls="--", lw=0.9, label=f"δ = {delta:g} m")
    t_c = report["convergence_time_s"]
    _mark_time(list(axes), t_c, f"T_c = {t_c:.3f} s" if t_c is not None else "_")
    axes[3].set_ylabel("max error (m)")
    axes[3].grid(True, which="both")
    axes[-1].set_xlabel("t (s)")
    _legend_outside(fig, axes)
    _suptitle(fig, _title(run, "Position formation errors"))
    return fig


def fig_attitude_errors(run: RunSeries, report: dict, zoom: float = 3.0) -> Figure | None:
    """Fig. 9: the error quaternion Q̃ = (q̃1, q̃2, q̃3, η̃) over the first ``zoom`` s (the fleet's mean, its
    min–max band over followers), and max_j ‖q̃_j‖ over the whole run with the threshold and T_q."""
    att = run.attitude_error()
    if att is None:
        return None
    t, q = att
    fig, axes = _figure(2, height=2.0)
    sel = t <= t[0] + zoom
    names = (r"$\tilde q_1$", r"$\tilde q_2$", r"$\tilde q_3$", r"$\tilde\eta$")
    comp_colors = ["tab:blue", "tab:orange", "tab:green", "tab:red"]
    for c in range(4):
        band = q[sel, :, c]
        axes[0].fill_between(t[sel], band.min(axis=1), band.max(axis=1), color=comp_colors[c], alpha=0.25, lw=0,
                             label="_")  # fmt: skip
        axes[0].plot(t[sel], band.mean(axis=1), color=comp_colors[c], lw=1.0, label=names[c])
    spread = float(np.nanmax(np.ptp(q[sel], axis=1))) if sel.any() else 0.0
    if spread <= 1e-9:
        axes[0].set_title(f"first {zoom:g} s (the {run.n} followers' errors coincide)", loc="left")
    else:
        axes[0].set_title(f"first {zoom:g} s: mean, band min–max over the {run.n} followers", loc="left")
    axes[1].set_title("whole run", loc="left")
    axes[0].set_xlabel("t (s)")
    axes[0].grid(True)
    tt, e = envelope(t, global_error(row_norm(q[..., :3])))
    axes[1].semilogy(tt, _positive(e), color="k", lw=0.9, label=r"$\mathrm{max}_j \|\tilde q_j\|$")
    thr = report["attitude_threshold"]
    axes[1].axhline(thr, color=VIOLATION, ls="--", lw=0.9, label=f"threshold {thr:g}")
    t_q = report["attitude_convergence_time_s"]
    _mark_time([axes[0], axes[1]] if t_q is not None and t_q <= zoom else [axes[1]], t_q,
               f"T_q = {t_q:.3f} s" if t_q is not None else "_")  # fmt: skip
    axes[1].set_xlabel("t (s), whole run")
    axes[1].grid(True, which="both")
    _legend_outside(fig, axes)
    _suptitle(fig, _title(run, "Attitude (quaternion) errors"))
    return fig


def _readable_top(t: np.ndarray, mag: np.ndarray, skip: float) -> float:
    """An upper y limit that shows the signal after its first ``skip`` s (the first-step peak cut off)."""
    keep = t >= t[0] + skip
    vals = mag[keep] if keep.any() else mag
    vals = vals[np.isfinite(vals)]
    return float(vals.max()) * 1.08 if vals.size else 1.0


def fig_controls(run: RunSeries, report: dict, skip: float = 0.5) -> Figure | None:
    """Thrust ‖U_j‖ (N) and torque ‖Γ_j‖ (N·m) of every follower: the whole run on a scale that leaves out
    the first ``skip`` s (the first-step peak, from rest far from the formation, is annotated), and the
    first ``skip`` s on a log scale."""
    panels = []
    for comp, name, label, unit in (("outer", "thrust", "thrust (N)", "N"),
                                    ("inner", "torque", r"torque $\|\Gamma_j\|$ (N·m)", "N·m")):  # fmt: skip
        s = run.field(comp, name)
        if s is not None:
            v = s[name]
            panels.append((s.t, np.abs(v) if v.ndim == 2 else row_norm(v), label, unit))
    if not panels:
        return None
    fig, axes = _figure(len(panels), 2, height=1.9, gridspec_kw={"width_ratios": [2.6, 1.0]})
    colors = _colors(run.n)
    for row, (t, mag, label, unit) in enumerate(panels):
        whole, first = axes[row, 0], axes[row, 1]
        with warnings_off():
            spread = float(np.nanmax(np.nanmax(mag, axis=1) - np.nanmin(mag, axis=1)))
        same = spread <= 1e-6 * max(float(np.nanmax(mag)), 1e-300)  # identical followers: one line, said so
        shown = mag[:, :1] if same else mag
        tt, m = envelope(t, shown)
        notes = []
        if same:
            whole.plot(tt, m[:, 0], color="k", lw=0.8, label="_")
            notes.append("every follower alike (one curve)")
        else:
            _follower_lines(whole, tt, m, colors, lw=0.8)
        top = _readable_top(t, mag, skip)
        whole.set_ylim(0, top)
        k, j = np.unravel_index(int(np.nanargmax(mag)), mag.shape)
        if mag[k, j] > top:
            notes.append(f"peak {mag[k, j]:.4g} {unit} at t = {t[k]:.3f} s (follower {j + 1}) off scale")
        whole.set_title("\n".join(notes), loc="left", fontsize=7.5)
        whole.set_ylabel(label)
        whole.grid(True)
        sel = t <= t[0] + skip
        for i in range(shown.shape[1]):
            first.semilogy(t[sel], _positive(shown[sel, i]), color="k" if same else colors[i], lw=0.8)
        first.set_title(f"first {skip:g} s (log)", loc="left")
        first.grid(True, which="both")
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    _legend_outside(fig, axes[:, 0])
    _suptitle(fig, _title(run, "Control inputs"))
    return fig


def _gain_bound(run: RunSeries, loop: str, key: str) -> float | None:
    gains = run.scenario.get("controllers", {}).get(run.method, {}).get(loop, {})
    value = gains.get(key) if isinstance(gains, dict) else None
    return float(value) if isinstance(value, (int, float)) else None


def _internals_figure(
    run: RunSeries, report: dict, specs: Sequence[tuple[str, str, str, bool, str | None]], what: str
) -> Figure | None:
    """One panel per (loop, field, label, log scale, bound key) the log has: ‖field_j‖ per follower."""
    panels = []
    for loop, name, label, log, bound in specs:
        s = run.field(loop, name)
        if s is None:
            continue
        v = s[name]
        panels.append((s.t, np.abs(v) if v.ndim == 2 else row_norm(v), label, log,
                       _gain_bound(run, loop, bound) if bound else None))  # fmt: skip
    if not panels:
        return None
    fig, axes = _figure(len(panels), height=1.6, sharex=True)
    colors = _colors(run.n)
    for ax, (t, mag, label, log, bound) in zip(axes, panels):
        tt, m = envelope(t, mag)
        for j in range(m.shape[1]):
            y = _positive(m[:, j]) if log else m[:, j]
            ax.plot(tt, y, color=colors[j], lw=0.8, label=f"follower {j + 1}")
        if log:
            ax.set_yscale("log")
        if bound is not None:
            at = np.isfinite(mag) & (mag >= bound * (1 - 1e-9))
            ax.axhline(bound, color=VIOLATION, ls="--", lw=0.9, label="_")
            reached = f" (reached {at.any(axis=1).mean():.0%} of the time)" if at.any() else ""
            ax.annotate(f"bound {bound:g}{reached}", (0.995, bound), xycoords=("axes fraction", "data"),
                        ha="right", va="top", fontsize=7, color=VIOLATION)  # fmt: skip
        ax.set_ylabel(label)
        ax.grid(True, which="both")
    t_c = report["convergence_time_s"]
    _mark_time(list(axes), t_c, f"T_c = {t_c:.3f} s" if t_c is not None else "_")
    axes[-1].set_xlabel("t (s)")
    _legend_outside(fig, axes)
    _suptitle(fig, _title(run, what))
    return fig


def fig_adaptive_gains(run: RunSeries, report: dict) -> Figure | None:
    """The adaptive switching gains n_j (outer, eq. 20–22) and s_j (inner, eq. 61–63), their caps marked."""
    return _internals_figure(
        run,
        report,
        [
            ("outer", "n_gain", "outer gain n (m/s²)", False, "n_max"),
            ("inner", "s_gain", "inner gain s (rad/s²)", False, "s_max"),
        ],  # fmt: skip
        "Adaptive gains",
    )


def fig_sliding_variables(run: RunSeries, report: dict) -> Figure | None:
    """‖ρ_j‖, ‖y_j‖ (outer, eq. 8, 11) and ‖x_j‖, ‖a_j‖ (inner, eq. 52) on log scales, when logged."""
    return _internals_figure(
        run,
        report,
        [
            ("outer", "rho", "‖ρ‖ (m/s²)", True, None),
            ("outer", "y", "‖y‖ (m/s)", True, None),
            ("inner", "x", "‖x‖ (rad/s)", True, None),
            ("inner", "a", "‖a‖ (rad)", True, None),
        ],
        "Sliding and dynamic variables",
    )


RUN_FIGURES: dict[str, Callable[[RunSeries, dict], Figure | None]] = {
    "positions": fig_positions,
    "views": fig_views,
    "trajectories_3d": fig_trajectories,
    "encounters": fig_encounters,
    "separations": fig_separations,
    "formation_errors": fig_formation_errors,
    "attitude_errors": fig_attitude_errors,
    "controls": fig_controls,
    "adaptive_gains": fig_adaptive_gains,
    "sliding_variables": fig_sliding_variables,
}


# --- comparisons of several runs -------------------------------------------------------------------


def run_labels(runs: Sequence[RunSeries]) -> list[str]:
    """Legend labels: the method, with the file name where two runs share a method."""
    methods = [r.method for r in runs]
    return [m if methods.count(m) == 1 else f"{m} ({r.log.path.stem})" for m, r in zip(methods, runs)]


def _method_colors(n: int) -> list:
    return ["k", "tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown"][:n] + _colors(max(0, n - 6))


def fig_compare_errors(runs: Sequence[RunSeries], reports: Sequence[dict]) -> Figure:
    """Figs. 8–9 as a method overlay: max_j ‖ξ_j‖ and max_j ‖q̃_j‖ of every run (log scales), T_c marked."""
    fig, axes = _figure(2, height=2.1)
    colors = _method_colors(len(runs))
    for run, rep, label, c in zip(runs, reports, run_labels(runs), colors):
        tt, e = envelope(run.t, global_error(run.formation_error_norm))
        axes[0].semilogy(tt, _positive(e), lw=0.9, color=c, label=label)
        if rep["convergence_time_s"] is not None:
            axes[0].axvline(rep["convergence_time_s"], color=c, ls=":", lw=0.8, label="_")
        att = run.attitude_error()
        if att is not None:
            tq, eq = envelope(att[0], global_error(row_norm(att[1][..., :3])))
            axes[1].semilogy(tq, _positive(eq), lw=0.9, color=c, label="_")
    delta = reports[0]["threshold_m"]
    axes[0].axhline(delta, color=VIOLATION, ls="--", lw=0.8, label=f"δ = {delta:g} m")
    axes[1].axhline(reports[0]["attitude_threshold"], color=VIOLATION, ls="-.", lw=0.8,
                    label=f"attitude threshold {reports[0]['attitude_threshold']:g}")  # fmt: skip
    axes[0].set_ylabel(r"$\mathrm{max}_j \|\xi_j\|$ (m)")
    axes[1].set_ylabel(r"$\mathrm{max}_j \|\tilde q_j\|$")
    for ax in axes:
        ax.set_xlabel("t (s)")
        ax.grid(True, which="both")
    axes[0].set_title("position formation error (dotted: T_c)", loc="left")
    axes[1].set_title("attitude error", loc="left")
    _legend_outside(fig, axes)
    _suptitle(fig, "Method comparison: " + ", ".join(run_labels(runs)))
    return fig


def fig_compare_separations(runs: Sequence[RunSeries], reports: Sequence[dict]) -> Figure | None:
    """The minimum inter-quadrotor distance (over all pairs) of every run, and the closest obstacle distance."""
    if all(r.n < 2 for r in runs):
        return None
    fig, axes = _figure(2, height=1.9, sharex=True)
    colors = _method_colors(len(runs))
    for run, label, c in zip(runs, run_labels(runs), colors):
        if run.n >= 2:
            with warnings_off():
                tt, dm = envelope(run.t, np.nanmin(pair_distances(run.positions), axis=1))
            axes[0].plot(tt, dm, color=c, lw=0.9, label=label)
        if run.obstacles:
            with warnings_off():
                d_obs = np.nanmin(obstacle_distances(run.positions, run.obstacle_centers), axis=(1, 2))
            tt, do = envelope(run.t, d_obs)
            axes[1].plot(tt, do, color=c, lw=0.9, label="_")
    r_in, _ = runs[0].repulsion_radii
    if r_in is not None:
        axes[0].axhline(r_in, color=VIOLATION, ls="--", lw=0.8, label=f"repulsion inner radius {r_in:g} m")
    if runs[0].obstacles:
        ri = runs[0].obstacles[0]["inner_radius"]
        axes[1].axhline(ri, color=VIOLATION, ls="-.", lw=0.8, label=f"obstacle inner radius {ri:g} m")
        axes[1].set_ylim(0, 4 * runs[0].obstacles[0]["outer_radius"])
    axes[0].set_ylim(bottom=0)
    axes[0].set_ylabel("min pair distance (m)")
    axes[1].set_ylabel("min obstacle distance (m)")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(True)
    _legend_outside(fig, axes)
    _suptitle(fig, "Method comparison: closest approaches")
    return fig


def fig_compare_controls(runs: Sequence[RunSeries], reports: Sequence[dict], skip: float = 0.5) -> Figure | None:
    """max_j thrust and max_j ‖Γ_j‖ of every run (the first ``skip`` s left off the scale)."""
    fig, axes = _figure(2, height=1.9, sharex=True)
    colors = _method_colors(len(runs))
    drawn = False
    for row, (comp, name, label) in enumerate((("outer", "thrust", "max thrust (N)"),
                                                ("inner", "torque", "max ‖Γ‖ (N·m)"))):  # fmt: skip
        top = 0.0
        for run, lab, c in zip(runs, run_labels(runs), colors):
            s = run.field(comp, name)
            if s is None:
                continue
            v = s[name]
            mag = global_error(np.abs(v) if v.ndim == 2 else row_norm(v))
            tt, m = envelope(s.t, mag)
            axes[row].plot(tt, m, color=c, lw=0.8, label=lab if row == 0 else "_")
            top = max(top, _readable_top(s.t, mag, skip))
            drawn = True
        axes[row].set_ylim(0, top or 1.0)
        axes[row].set_ylabel(label)
        axes[row].grid(True)
    if not drawn:
        return None
    axes[1].set_xlabel("t (s)")
    axes[0].set_title(f"scale from t = {skip:g} s (the first-step peaks are off it)", loc="left")
    _legend_outside(fig, axes)
    _suptitle(fig, "Method comparison: control inputs")
    return fig


COMPARISON_FIGURES: dict[str, Callable[[Sequence[RunSeries], Sequence[dict]], Figure | None]] = {
    "errors": fig_compare_errors,
    "separations": fig_compare_separations,
    "controls": fig_compare_controls,
}


def _unique_stems(paths: Sequence[Path]) -> list[str]:
    stems = [p.stem for p in paths]
    return [s if stems.count(s) == 1 else f"{s}-{k + 1}" for k, s in enumerate(stems)]


def make_folder(path: Path) -> None:
    """Create the figures' folder (and its parents); OutputError naming it if the OS refuses."""
    from quadfleet.errors import OutputError
    from quadfleet.files import describe

    if path.exists() and not path.is_dir():
        raise OutputError(path, "is a file, expected a folder", "--output")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(path, describe(exc), "--output") from None


def check_format(fmt: str) -> str:
    fmt = fmt.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"unknown figure format '{fmt}' (formats: {', '.join(FORMATS)})")
    return fmt


def save(fig: Figure, path: Path, dpi: int | None = None) -> Path:
    """Save ``fig`` as its file name's format (PNG at ``dpi``, default :data:`DPI`), written
    beside ``path`` and moved into place (never a half-written figure), :class:`~quadfleet.errors.OutputError`
    if it cannot be written."""
    buf = io.BytesIO()
    with style():
        fig.savefig(buf, format=path.suffix.lstrip(".").lower(), dpi=dpi or DPI, metadata=_file_metadata(path))
    return write_bytes(path, buf.getvalue())


def _file_metadata(path: Path) -> dict[str, Any]:
    """No creation date in PDF and SVG files (the same log gives the same file)."""
    suffix = path.suffix.lower()
    if suffix == ".pdf":
        return {"CreationDate": None, "Creator": "quadfleet"}
    if suffix == ".svg":
        return {"Date": None, "Creator": "quadfleet"}
    return {"Software": "quadfleet"}


def plot_runs(
    runs: Sequence[RunSeries],
    paths: Sequence[Path],
    outdir: str | Path,
    fmt: str = "png",
    dpi: int | None = None,
    reports: Sequence[dict] | None = None,
) -> list[Path]:
    """Write every figure of every run and, for several runs, the comparisons; returns the paths written."""
    fmt = check_format(fmt)
    outdir = Path(outdir)
    make_folder(outdir)
    reports = list(reports) if reports is not None else [analyze_run(run) for run in runs]
    written = []
    # a diverged run's series hold inf and NaN: they are plotted as gaps, without numpy's warnings
    with style(), np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for stem, run, rep in zip(_unique_stems([Path(p) for p in paths]), runs, reports):
            for name, make in RUN_FIGURES.items():
                fig = make(run, rep)
                if fig is not None:
                    written.append(save(fig, outdir / f"{stem}_{name}.{fmt}", dpi))
        if len(runs) > 1:
            for name, make in COMPARISON_FIGURES.items():
                fig = make(runs, reports)
                if fig is not None:
                    written.append(save(fig, outdir / f"comparison_{name}.{fmt}", dpi))
    return written


def plot_logs(
    paths: Sequence[str | Path],
    outdir: str | Path,
    warn: Callable[[str], None] | None = None,
    fmt: str = "png",
    dpi: int | None = None,
) -> list[Path]:
    """Write every figure of every log (``<stem>_<figure>.<fmt>``) and, for several logs, the comparisons
    (``comparison_<figure>.<fmt>``) into ``outdir``; returns the paths written. ``warn`` receives the
    readers' warnings (truncated or damaged logs are plotted as far as they could be read)."""
    fmt = check_format(fmt)
    paths = [Path(p) for p in paths]
    runs = [load_run(p, PLOT_FIELDS) for p in paths]  # every log is read before the folder is made
    for path, run in zip(paths, runs):
        for w in run.log.warnings:
            if warn is not None:
                warn(f"{path}: {w}")
    return plot_runs(runs, paths, outdir, fmt, dpi)
