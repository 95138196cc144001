"""A run log measured in one pass: every reduction the report needs, memory linear in the followers.

``quadfleet analyze`` needs, of the whole run, only: the global formation error E(t) = max_j ‖ξ_j(t)‖
and whether the plant state is finite at each plant sample, the attitude error max_j ‖q̃_j‖ at each
inner-loop sample, per sample the largest thrust and torque and whose they are, the closest pair of
followers and the closest approach to each obstacle. :func:`scan_run` computes them while the log is
read (``runlog.reader.stream_log``): each block of plant samples is joined with the leader's samples
(as ``runseries.load_run`` does: exact times taken as they are, others interpolated, plant samples
outside the leader's time range dropped), reduced, and dropped. What is kept is a few (T,) arrays of
scalars and, for the pair search, one block of positions (``analysis.pairsearch``): a 75 s log of 384
followers is measured in well under 2 GB, 2000 followers in a fraction of it.

The numbers are those of the whole-series computation (:func:`summarize_run` of a
``runseries.RunSeries``; the tests compare both), which remains for logs a single pass cannot read in
time order (JSON writers, messages out of order, metadata after the data): :func:`measure_run` falls
back to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadfleet.analysis import metrics
from quadfleet.analysis.runseries import (
    REPORT_FIELDS,
    REQUIRED_FIELDS,
    RunSeries,
    ScenarioFacts,
    align,
    load_run,
    obstacles_of,
)
from quadfleet.runlog.reader import (
    SIGNALS_INNER,
    SIGNALS_LEADER,
    SIGNALS_OUTER,
    SIGNALS_PLANT,
    LogData,
    LogFormatError,
    NotStreamable,
    stream_log,
)
from quadfleet.runlog.scanner import DECOMPRESS_THREADS

#: bytes of positions gathered before a block is reduced (bounds the memory for large fleets)
BLOCK_BYTES = 16 << 20
#: samples per block at most (a block's samples are searched together for the closest pair)
BLOCK_ROWS = 1024


@dataclass
class RunSummary(ScenarioFacts):
    """A run reduced to what ``analysis.report.analyze_run`` needs (times in s, followers 1-based)."""

    log: LogData
    n: int
    t: np.ndarray  # (T,) plant sample times
    error: np.ndarray  # (T,) E(t) = max_j ‖p_j − p0 − D_j‖
    finite: np.ndarray  # (T,) bool: every plant position finite
    separation: metrics.PairMinimum | None
    obstacle_minima: list[metrics.ObstacleMinimum]
    obstacles: list[dict] = field(default_factory=list)
    #: (t_q, max_j ‖q̃_j‖) at the inner loop's samples, if it logs ``attitude_error``
    attitude: tuple[np.ndarray, np.ndarray] | None = None
    thrust: metrics.PeakSeries | None = None
    torque: metrics.PeakSeries | None = None
    outer_samples: int = 0
    inner_samples: int = 0


def _attitude_error(q: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        return metrics.global_error(metrics.row_norm(q[..., :3]))


def _formation_error(positions: np.ndarray, p0: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        xi = metrics.formation_error_series(positions, p0, offsets)
        return metrics.global_error(metrics.row_norm(xi))


def summarize_run(run: RunSeries) -> RunSummary:
    """The reductions of a whole-series :class:`RunSeries` (the reference :func:`scan_run` agrees with)."""
    att = run.attitude_error()
    thrust = torque = None
    if run.outer is not None and "thrust" in run.outer:
        thrust = metrics.PeakSeries()
        thrust.update(run.outer.t, run.outer["thrust"])
    if run.inner is not None and "torque" in run.inner:
        torque = metrics.PeakSeries()
        torque.update(run.inner.t, run.inner["torque"])
    with np.errstate(over="ignore", invalid="ignore"):
        error = metrics.global_error(run.formation_error_norm)
    return RunSummary(
        log=run.log,
        n=run.n,
        t=run.t,
        error=error,
        finite=np.all(np.isfinite(run.positions), axis=(1, 2)),
        separation=metrics.min_pair_separation(run.t, run.positions),
        obstacle_minima=metrics.per_obstacle_minima(run.t, run.positions, run.obstacle_centers),
        obstacles=run.obstacles,
        attitude=None if att is None else (att[0], _attitude_error(att[1])),
        thrust=thrust,
        torque=torque,
        outer_samples=len(run.outer) if run.outer is not None else 0,
        inner_samples=len(run.inner) if run.inner is not None else 0,
    )


class _Reducer:
    """The stream consumers of one pass: joins plant and leader blocks and reduces them."""

    def __init__(self, path: Path):
        self.path = path
        self.metadata: dict = {}
        self.ready = False
        self.plant_t: list[np.ndarray] = []  # queued plant blocks, not yet joined with the leader
        self.plant_p: list[np.ndarray] = []
        self.leader_t = np.zeros(0, dtype=np.int64)  # leader samples still needed for the join
        self.leader_p = np.zeros((0, 3))
        self.leader_first: int | None = None
        self.last = {topic: -(1 << 62) for topic in (SIGNALS_PLANT, SIGNALS_LEADER, SIGNALS_OUTER, SIGNALS_INNER)}
        self.t_ns: list[np.ndarray] = []
        self.error: list[np.ndarray] = []
        self.finite: list[np.ndarray] = []
        self.done = 0  # plant samples reduced
        self.att_t: list[np.ndarray] = []
        self.att: list[np.ndarray] = []
        self.thrust: metrics.PeakSeries | None = None
        self.torque: metrics.PeakSeries | None = None

    def attach(self, result) -> None:
        self.metadata = result.metadata  # filled in as the scan meets the metadata records

    def _in_order(self, topic: str, t_ns: np.ndarray) -> None:
        if len(t_ns) and (t_ns[0] < self.last[topic] or np.any(np.diff(t_ns) < 0)):
            raise NotStreamable(f"{self.path}: '{topic}' messages out of time order")
        if len(t_ns):
            self.last[topic] = int(t_ns[-1])

    def _setup(self, n: int) -> None:
        """From the scenario metadata (written before the data): offsets, obstacles, trackers."""
        import tomllib

        text = self.metadata.get("scenario", {}).get("toml")
        if text is None:
            raise NotStreamable(f"{self.path}: no scenario metadata before the data")
        try:
            scenario = tomllib.loads(text)
        except tomllib.TOMLDecodeError:
            raise NotStreamable(f"{self.path}: scenario metadata not readable") from None
        offsets = np.array((scenario.get("formation") or {}).get("offsets", []), dtype=float)
        if offsets.shape != (n, 3):
            raise NotStreamable(f"{self.path}: offsets do not fit the fleet")  # worded by the full reader
        self.n = n
        self.offsets = offsets
        self.obstacles = obstacles_of(scenario)
        centers = np.array([o["center"] for o in self.obstacles], dtype=float).reshape(-1, 3)
        self.pairs = metrics.PairMinimumTracker()
        self.obstacle_minima = metrics.ObstacleMinimaTracker(centers)
        self.rows = max(1, min(BLOCK_ROWS, BLOCK_BYTES // max(1, n * 3 * 8)))
        self.ready = True

    # --- the consumers --------------------------------------------------------------------------------
    def plant(self, t_ns: np.ndarray, fields: dict[str, np.ndarray]) -> None:
        self._in_order(SIGNALS_PLANT, t_ns)
        positions = fields.get("position")
        if positions is None or positions.ndim != 3 or positions.shape[2] != 3:
            raise NotStreamable(f"{self.path}: no (N, 3) plant positions")  # worded by the full reader
        if not self.ready:
            self._setup(positions.shape[1])
        elif positions.shape[1] != self.n:
            raise NotStreamable(f"{self.path}: the number of followers changes")
        self.plant_t.append(t_ns)
        self.plant_p.append(positions)
        self._join()

    def leader(self, t_ns: np.ndarray, fields: dict[str, np.ndarray]) -> None:
        self._in_order(SIGNALS_LEADER, t_ns)
        if "leader_position" not in fields or not len(t_ns):
            return
        if self.leader_first is None:
            self.leader_first = int(t_ns[0])
        self.leader_t = np.concatenate([self.leader_t, t_ns])
        self.leader_p = np.concatenate([self.leader_p, fields["leader_position"]])
        self._join()

    def outer(self, t_ns: np.ndarray, fields: dict[str, np.ndarray]) -> None:
        self._in_order(SIGNALS_OUTER, t_ns)
        if "thrust" in fields:
            self.thrust = self.thrust or metrics.PeakSeries()
            self.thrust.update(t_ns / 1e9, fields["thrust"])

    def inner(self, t_ns: np.ndarray, fields: dict[str, np.ndarray]) -> None:
        self._in_order(SIGNALS_INNER, t_ns)
        t = t_ns / 1e9
        if "torque" in fields:
            self.torque = self.torque or metrics.PeakSeries()
            self.torque.update(t, fields["torque"])
        if "attitude_error" in fields:
            self.att_t.append(t)
            self.att.append(_attitude_error(fields["attitude_error"]))

    # --- the join ----------------------------------------------------------------------------------------
    def _join(self, final: bool = False) -> None:
        """Reduce the queued plant samples that the leader's samples cover (all of them at the end)."""
        if not self.plant_t or not self.ready or self.leader_first is None:
            return
        t_ns = np.concatenate(self.plant_t)
        pos = np.concatenate(self.plant_p) if len(self.plant_p) > 1 else self.plant_p[0]
        keep = t_ns >= self.leader_first  # before the leader's first sample: outside its range, dropped
        t_ns, pos = t_ns[keep], pos[keep]
        covered = int(np.searchsorted(t_ns, self.leader_t[-1], side="right"))
        if not final and covered < min(len(t_ns), self.rows):  # wait for a full block (or the end)
            self.plant_t, self.plant_p = [t_ns], [pos]
            return
        for b in range(0, covered, self.rows):
            self._reduce(t_ns[b : min(b + self.rows, covered)], pos[b : min(b + self.rows, covered)])
        rest_t, rest_p = t_ns[covered:], pos[covered:]
        self.plant_t, self.plant_p = ([rest_t], [rest_p]) if len(rest_t) else ([], [])
        if covered:  # keep the leader samples from the last one at or before the last reduced time
            last = int(np.searchsorted(self.leader_t, t_ns[covered - 1], side="right")) - 1
            first = int(np.searchsorted(self.leader_t, self.leader_t[max(last, 0)], side="left"))
            self.leader_t, self.leader_p = self.leader_t[first:], self.leader_p[first:]

    def _reduce(self, t_ns: np.ndarray, positions: np.ndarray) -> None:
        with np.errstate(over="ignore", invalid="ignore"):
            p0 = align(self.leader_t, self.leader_p, t_ns)
        t = t_ns / 1e9
        self.t_ns.append(t_ns)
        self.error.append(_formation_error(positions, p0, self.offsets))
        self.finite.append(np.all(np.isfinite(positions), axis=(1, 2)))
        self.pairs.update(t, positions, self.done)
        self.obstacle_minima.update(t, positions, self.done)
        self.done += len(t_ns)

    def summary(self, log: LogData) -> RunSummary:
        self._join(final=True)
        t_ns = np.concatenate(self.t_ns) if self.t_ns else np.zeros(0, dtype=np.int64)
        return RunSummary(
            log=log,
            n=self.n,
            t=t_ns / 1e9,
            error=np.concatenate(self.error) if self.error else np.zeros(0),
            finite=np.concatenate(self.finite) if self.finite else np.zeros(0, dtype=bool),
            separation=self.pairs.result(),
            obstacle_minima=self.obstacle_minima.result(),
            obstacles=self.obstacles,
            attitude=(np.concatenate(self.att_t), np.concatenate(self.att)) if self.att_t else None,
            thrust=self.thrust,
            torque=self.torque,
            outer_samples=log.counts.get(SIGNALS_OUTER, 0),
            inner_samples=log.counts.get(SIGNALS_INNER, 0),
        )


def scan_run(path: str | Path, threads: int = DECOMPRESS_THREADS) -> RunSummary:
    """Measure a log in one pass (:class:`NotStreamable` if it cannot be read that way; the whole-file
    path :func:`measure_run` then applies)."""
    path = Path(path)
    red = _Reducer(path)
    fields = {topic: set(names) for topic, names in {**REQUIRED_FIELDS}.items()}
    for topic, names in REPORT_FIELDS.items():
        fields.setdefault(topic, set()).update(names)
    consumers = {
        SIGNALS_PLANT: red.plant,
        SIGNALS_LEADER: red.leader,
        SIGNALS_OUTER: red.outer,
        SIGNALS_INNER: red.inner,
    }
    log = stream_log(path, {topic: (fields[topic], consumers[topic]) for topic in consumers}, on_scan=red.attach,
                     threads=threads)  # fmt: skip
    if not red.ready or log.scenario is None or red.done == 0:
        # no plant sample, no leader overlap or no scenario: the whole-file reader says which
        raise NotStreamable(f"{path}: nothing to measure in one pass")
    return red.summary(log)


def measure_run(path: str | Path, threads: int = DECOMPRESS_THREADS) -> RunSummary:
    """The reductions of a log: one pass (:func:`scan_run`) when the log allows it, else the whole
    series (``runseries.load_run``), which also words every reason a log cannot be analysed."""
    try:
        return scan_run(path, threads)
    except NotStreamable:
        return summarize_run(load_run(path, threads=threads))


__all__ = ["RunSummary", "LogFormatError", "measure_run", "scan_run", "summarize_run"]
