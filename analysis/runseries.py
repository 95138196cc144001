"""One run's physical time series, read from its log and put on a common time grid.

Joins the plant's positions with the leader's p0 (both labelled with the time their values refer to),
the formation offsets and obstacles of the scenario stored in the log, and the controller topics, so
that the metrics (``analysis.metrics``), the report and the plots all see the same arrays.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadfleet.analysis.metrics import formation_error_series, row_norm
from quadfleet.runlog.reader import (
    EVENTS,
    SIGNALS_INNER,
    SIGNALS_LEADER,
    SIGNALS_OUTER,
    SIGNALS_PLANT,
    LogData,
    LogFormatError,
    Series,
    read_log,
)
from quadfleet.runlog.scanner import DECOMPRESS_THREADS

#: fields every analysis needs, and the ones the report uses when the log has them
REQUIRED_FIELDS: dict[str, tuple[str, ...]] = {SIGNALS_PLANT: ("position",), SIGNALS_LEADER: ("leader_position",)}
REPORT_FIELDS: dict[str, tuple[str, ...]] = {SIGNALS_OUTER: ("thrust",), SIGNALS_INNER: ("torque", "attitude_error")}


def align(src_ns: np.ndarray, values: np.ndarray, dst_ns: np.ndarray) -> np.ndarray:
    """``values`` sampled at ``src_ns`` evaluated at ``dst_ns`` (all times in ns, sorted).

    Times present in both grids are taken exactly (the usual case: the plant and the leader are logged
    at the same communication points); others are interpolated linearly; times outside the source
    range are NaN.
    """
    if len(src_ns) == len(dst_ns) and np.array_equal(src_ns, dst_ns):
        return values.copy()
    out = np.full((len(dst_ns),) + values.shape[1:], np.nan)
    if len(src_ns) == 0:
        return out
    idx = np.searchsorted(src_ns, dst_ns)
    inside = (dst_ns >= src_ns[0]) & (dst_ns <= src_ns[-1])
    exact = inside & (idx < len(src_ns))
    exact[exact] = src_ns[idx[exact]] == dst_ns[exact]
    out[exact] = values[idx[exact]]
    interp = inside & ~exact
    if interp.any():
        hi = idx[interp]
        lo = hi - 1
        w = (dst_ns[interp] - src_ns[lo]) / (src_ns[hi] - src_ns[lo])
        w = w.reshape((-1,) + (1,) * (values.ndim - 1))
        out[interp] = values[lo] * (1.0 - w) + values[hi] * w
    return out


def _get(d: Mapping[str, Any] | None, *keys: str, default: Any = None) -> Any:
    node: Any = d
    for k in keys:
        if not isinstance(node, Mapping) or k not in node:
            return default
        node = node[k]
    return node


class ScenarioFacts:
    """What a run's scenario metadata says (name, method, duration, step, radii) and its events, for an
    object with a ``log`` (:class:`LogData`): shared by :class:`RunSeries` (the whole series) and
    ``analysis.runstream.RunSummary`` (one pass, reductions only)."""

    log: LogData

    @property
    def scenario(self) -> dict:
        return self.log.scenario or {}

    @property
    def name(self) -> str:
        return str(self.scenario.get("name") or self.log.path.stem)

    @property
    def method(self) -> str:
        return str(self.scenario.get("method", "unknown"))

    @property
    def duration(self) -> float | None:
        d = self.scenario.get("duration")
        return float(d) if isinstance(d, (int, float)) else None

    @property
    def step(self) -> float | None:
        """The plant's integration step from the scenario (communication step x plant rate), if given."""
        h = _get(self.scenario, "timing", "step")
        if not isinstance(h, (int, float)):
            return None
        rate = _get(self.scenario, "timing", "rates", "plant", default=1)
        return float(h) * (int(rate) if isinstance(rate, int) else 1)

    @property
    def repulsion_radii(self) -> tuple[float | None, float | None]:
        av = self.scenario.get("avoidance", {})
        inner, outer = av.get("repulsion_inner_radius"), av.get("repulsion_outer_radius")
        return (
            float(inner) if isinstance(inner, (int, float)) else None,
            float(outer) if isinstance(outer, (int, float)) else None,
        )

    @property
    def events(self) -> list[dict]:
        return self.log.messages.get(EVENTS, [])


@dataclass
class RunSeries(ScenarioFacts):
    """A run's series on the plant's logged grid ``t`` (plus the controller topics on their own grids)."""

    log: LogData
    t: np.ndarray  # (T,) s
    t_ns: np.ndarray
    positions: np.ndarray  # (T, N, 3) m
    leader: np.ndarray  # (T, 3) m, p0 at the plant times
    offsets: np.ndarray  # (N, 3) m, D_j
    xi: np.ndarray  # (T, N, 3) m, formation errors p_j - p0 - D_j
    obstacles: list[dict] = field(default_factory=list)
    outer: Series | None = None
    inner: Series | None = None

    @property
    def n(self) -> int:
        return self.positions.shape[1]

    @property
    def obstacle_centers(self) -> np.ndarray:
        return np.array([o["center"] for o in self.obstacles], dtype=float).reshape(-1, 3)

    # --- derived series ------------------------------------------------------------------------------
    @property
    def formation_error_norm(self) -> np.ndarray:
        """‖ξ_j(t)‖, (T, N)."""
        return row_norm(self.xi)

    def attitude_error(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(t, Q̃ (T, N, 4)) from the inner loop's ``attitude_error`` at its sample times, if logged."""
        if self.inner is None or "attitude_error" not in self.inner:
            return None
        return self.inner.t, self.inner["attitude_error"]

    def field(self, component: str, name: str) -> Series | None:
        """The series of ``component`` that holds output ``name``: ``/signals/<component>`` (every logged
        step) when it has it, else ``/detail/<component>`` (a compact log's lower-rate topic with every
        output); ``None`` if neither was read with that field."""
        for topic in (f"/signals/{component}", f"/detail/{component}"):
            s = self.log.series.get(topic)
            if s is not None and name in s and len(s):
                return s
        return None


def obstacles_of(scenario: dict | None) -> list[dict]:
    out = []
    for k, ob in enumerate(_get(scenario, "obstacles", default=[]) or [], start=1):
        try:
            center = np.array(ob["center"], dtype=float).reshape(3)
            out.append(
                {
                    "center": center,
                    "inner_radius": float(ob.get("inner_radius", np.nan)),
                    "outer_radius": float(ob.get("outer_radius", np.nan)),
                    "body_radius": float(ob.get("body_radius", np.nan)),
                }
            )
        except (KeyError, TypeError, ValueError):
            raise LogFormatError(f"obstacle {k} of the scenario metadata has no valid centre") from None
    return out


def load_run(
    path: str | Path, extra: Mapping[str, Iterable[str]] | None = None, threads: int = DECOMPRESS_THREADS
) -> RunSeries:
    """Read a log and build its :class:`RunSeries`; ``extra`` asks for more fields per topic (plots);
    ``threads``: decompression threads (0: decompress in the calling thread).

    Raises :class:`~quadfleet.runlog.reader.LogFormatError` for a file that is not MCAP, lacks
    the plant or leader signals or the scenario metadata, or whose offsets do not fit the fleet.
    """
    want: dict[str, set[str]] = {}
    for spec in (REQUIRED_FIELDS, REPORT_FIELDS, extra or {}):
        for topic, names in spec.items():
            want.setdefault(topic, set()).update(names)
    log = read_log(path, want, threads=threads)
    plant = log.require(SIGNALS_PLANT, "position")
    leader = log.require(SIGNALS_LEADER, "leader_position")
    if log.scenario is None:
        raise LogFormatError(f"{log.path}: no scenario metadata (the resolved scenario the run used)")
    positions = plant["position"]
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise LogFormatError(f"{log.path}: '/signals/plant' position has shape {positions.shape[1:]}, expected (N, 3)")
    offsets = np.array(_get(log.scenario, "formation", "offsets", default=[]), dtype=float)
    if offsets.shape != positions.shape[1:]:
        raise LogFormatError(
            f"{log.path}: formation.offsets has shape {offsets.shape}, the plant logs {positions.shape[1]} followers"
        )
    with np.errstate(over="ignore", invalid="ignore"):  # a diverged leader: NaN/inf, no warnings
        p0 = align(leader.t_ns, leader["leader_position"], plant.t_ns)
    # plant samples outside the leader's time range (a log cut between two topics' messages) are dropped
    inside = (plant.t_ns >= leader.t_ns[0]) & (plant.t_ns <= leader.t_ns[-1])
    if not inside.any():
        raise LogFormatError(f"{log.path}: the plant and leader signals do not overlap in time")
    t_ns = plant.t_ns[inside]
    positions = positions[inside]
    p0 = p0[inside]
    with np.errstate(over="ignore", invalid="ignore"):
        xi = formation_error_series(positions, p0, offsets)
    return RunSeries(
        log=log,
        t=t_ns / 1e9,
        t_ns=t_ns,
        positions=positions,
        leader=p0,
        offsets=offsets,
        xi=xi,
        obstacles=obstacles_of(log.scenario),
        outer=log.series.get(SIGNALS_OUTER),
        inner=log.series.get(SIGNALS_INNER),
    )
