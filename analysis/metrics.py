"""The paper's performance metrics of time series (docs/reproduction.md), whole or block by block.

Every function takes the sample times ``t`` (T,) in s and fleet arrays whose first axis is time and
second the follower, vectorised over the series (no per-sample Python loops). Followers, pairs and
obstacles are reported 1-based, as in the paper. They are shared by ``quadfleet analyze`` and the
Monte Carlo study.

- :func:`settling` / :func:`convergence_time`: "enters and stays" convergence time T_c(δ) (§6.1);
- :func:`min_pair_separation`, :func:`min_obstacle_distance`: the safety metrics (§6.2);
- :func:`peak`: the largest magnitude of a signal (thrust, torque) with follower and time;
- :func:`population_statistics`: mean and population variance (divide by n, Remark 6, §6.3).

The safety minima and the peaks also come as trackers fed block by block (:class:`PairMinimumTracker`,
:class:`ObstacleMinimaTracker`, :class:`PeakSeries`), so that a log is measured in one pass with memory
linear in the followers (``analysis.runstream``); the whole-series functions are those trackers fed
once, so both give the same numbers, ties included. Non-finite values (a diverged run) count as
missing, and no numpy warning is raised for them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from quadfleet.analysis import pairsearch

#: time tolerance when comparing sample times with a window end (sample times are multiples of 1 ns)
TIME_EPS = 1e-9
#: time samples per block in the pairwise-distance minimum (bounds the memory for large fleets)
BLOCK = 8192


def row_norm(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (whole series at once)."""
    return np.sqrt((x * x).sum(axis=-1))


def formation_error_series(positions: np.ndarray, leader_positions: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """The true formation error xi_j(t) = p_j(t) - p0(t) - D_j: (T, N, 3) from (T, N, 3), (T, 3), (N, 3)."""
    return positions - leader_positions[:, None, :] - offsets[None, :, :]


def global_error(err: np.ndarray) -> np.ndarray:
    """E(t) = max_j e_j(t) for (T, N) per-follower errors; a (T,) series is returned unchanged.

    A NaN of any follower makes E(t) NaN (a non-finite state is never "settled").
    """
    err = np.asarray(err, dtype=float)
    if err.ndim == 1:
        return err
    return err.max(axis=tuple(range(1, err.ndim)))


@dataclass(frozen=True)
class Settling:
    """Result of :func:`settling`: ``time`` is ``None`` when the error does not settle, with ``reason``."""

    time: float | None
    reason: str | None
    window_end: float
    #: the log reaches the requested window end (otherwise the window was cut at the last sample)
    window_complete: bool


def settling(
    t: np.ndarray,
    err: np.ndarray,
    delta: float,
    window: float | None = None,
    interpolate: bool = True,
    hold: float = 0.0,
) -> Settling:
    """ "Enters and stays" time T(δ) = inf{t ∈ [t0, T_w] : E(τ) ≤ δ for all τ ∈ [t, T_w]},
    counted only if E stays within δ for at least ``hold`` seconds before the window ends.

    ``err`` is E(t) (T,) or the per-follower errors (T, N) (then E = max over followers). The window
    ``[t0, t0 + window]`` starts at the first sample (``None``: the whole series); a log that ends
    earlier is cut at its last sample (``window_complete`` False). NaN counts as above δ. On the
    sample grid the answer is the first sample after the last one above δ; with ``interpolate`` the
    final downward crossing of δ is located linearly between those two samples (at 1 kHz a sub-ms
    refinement; it makes T_c independent of the logging rate). A crossing that comes back above δ
    before the window ends does not count. Returns ``time=None`` if E is above δ (or NaN) at the end of
    the window, if there are no samples, or if T_w - T < ``hold``: an error that oscillates across δ
    (a periodic disturbance's forced response) dips below it for part of each period, and a window that
    happens to end in a dip would otherwise report that phase as convergence (docs/deviations.md).
    """
    t = np.asarray(t, dtype=float)
    e = global_error(err)
    if t.shape != e.shape[:1] or t.ndim != 1:
        raise ValueError(f"t {t.shape} and err {np.shape(err)} do not match")
    if len(t) == 0:
        return Settling(None, "no samples", math.nan, False)
    t_end = t[0] + window if window is not None else t[-1]
    n = int(np.searchsorted(t, t_end + TIME_EPS, side="right"))
    complete = window is None or t[-1] >= t_end - TIME_EPS
    w_end = float(t[n - 1]) if n else float(t[0])
    if n == 0:
        return Settling(None, "no samples in the window", w_end, complete)
    tw, ew = t[:n], e[:n]
    above = ~(ew <= delta)  # NaN -> above
    if above[-1]:
        what = "not finite" if not np.isfinite(ew[-1]) else f"{ew[-1]:.4g} > {delta:g}"
        return Settling(
            None,
            f"error still above the threshold at the end of the window (t = {tw[-1]:.3f} s: {what})",
            w_end,
            complete,
        )
    hits = np.flatnonzero(above)
    if len(hits) == 0:
        t_c = float(tw[0])
    else:
        k = int(hits[-1])
        t_c = float(tw[k + 1])
        if interpolate and np.isfinite(ew[k]):
            frac = (ew[k] - delta) / (ew[k] - ew[k + 1])  # e[k] > δ ≥ e[k+1], so 0 < frac ≤ 1
            t_c = float(tw[k] + frac * (tw[k + 1] - tw[k]))
    if w_end - t_c < hold - TIME_EPS:
        return Settling(
            None,
            f"within the threshold only for the last {w_end - t_c:.3f} s of the window (from t = {t_c:.3f} s), "
            f"less than the hold time {hold:.3g} s: not shown to converge (a dip, or a window too short to tell)",
            w_end,
            complete,
        )
    return Settling(t_c, None, w_end, complete)


def convergence_time(
    t: np.ndarray, err: np.ndarray, delta: float, window: float | None = None, **options: Any
) -> float | None:
    """T_c(δ) of :func:`settling` (``None`` if the error never stays below δ within the window);
    ``options``: its ``interpolate`` and ``hold``."""
    return settling(t, err, delta, window, **options).time


def residual(t: np.ndarray, err: np.ndarray, start: float, end: float) -> float | None:
    """max E(t) over start ≤ t ≤ end (``None`` if no sample lies there; NaN if E is not finite there)."""
    t = np.asarray(t, dtype=float)
    e = global_error(err)
    sel = (t >= start - TIME_EPS) & (t <= end + TIME_EPS)
    if not sel.any():
        return None
    v = e[sel]
    return float(v.max()) if np.all(np.isfinite(v)) else math.nan


# --- safety metrics (§6.2) --------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairMinimum:
    """The closest approach of two followers: distance, the pair (1-based, i < j), time."""

    value_m: float
    pair: tuple[int, int]
    time_s: float
    index: int

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pair"] = list(self.pair)
        del d["index"]
        return d


@dataclass(frozen=True)
class ObstacleMinimum:
    """The closest approach of a follower to an obstacle centre: distance, follower, obstacle (1-based), time."""

    value_m: float
    follower: int
    obstacle: int
    time_s: float
    index: int

    def to_dict(self) -> dict:
        d = asdict(self)
        del d["index"]
        return d


def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """0-based (i, j), i < j, of every follower pair, in the order of :func:`pair_distances`."""
    return np.triu_indices(n, 1)


def pair_distances(positions: np.ndarray) -> np.ndarray:
    """‖p_i − p_j‖ for every pair i < j (all pairs, not only graph neighbours): (T, N(N−1)/2)."""
    i, j = pair_indices(positions.shape[1])
    return row_norm(positions[:, i, :] - positions[:, j, :])


def _squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Σ_axis (a − b)² over the last axis of two broadcastable arrays, one coordinate at a time (fewer and
    smaller temporaries than forming the difference vectors)."""
    d2 = np.square(a[..., 0] - b[..., 0])
    for c in range(1, a.shape[-1]):
        d2 += np.square(a[..., c] - b[..., c])
    return d2


def _argmin_finite(d2: np.ndarray) -> int:
    """Flat index of the smallest finite entry (-1 if there is none); NaN entries are skipped."""
    k = int(np.argmin(d2))
    if np.isnan(d2.flat[k]):  # argmin stops at the first NaN
        d2 = np.where(np.isnan(d2), np.inf, d2)
        k = int(np.argmin(d2))
    return k if np.isfinite(d2.flat[k]) else -1


class PairMinimumTracker:
    """The minimum separation over all pairs (:func:`min_pair_separation`) of a series given in blocks
    (``update`` in time order); the pair search is ``analysis.pairsearch`` (O(N) memory per block)."""

    def __init__(self) -> None:
        self._d2 = math.inf
        self._found: tuple[int, int, int, float] | None = None  # sample index, i, j (0-based), time

    def update(self, t: np.ndarray, positions: np.ndarray, first_index: int = 0) -> None:
        """The samples ``first_index``, ... of the series: times (B,), positions (B, N, 3)."""
        if len(t) == 0 or positions.shape[1] < 2:
            return
        with np.errstate(over="ignore", invalid="ignore"):
            got = pairsearch.block_minimum(positions, self._d2)
        if got is not None:
            d2, k, i, j = got
            self._d2 = d2
            self._found = (first_index + k, i, j, float(t[k]))

    def result(self) -> PairMinimum | None:
        if self._found is None:
            return None
        k, i, j, time = self._found
        return PairMinimum(math.sqrt(self._d2), (i + 1, j + 1), time, k)


def min_pair_separation(t: np.ndarray, positions: np.ndarray) -> PairMinimum | None:
    """min over t and all pairs i < j of ‖p_i(t) − p_j(t)‖ (``None`` for fewer than two followers).

    Computed at every given sample (the full logged rate); non-finite samples are skipped. Ties: the
    earliest sample, then the pair first in (i, j) order.
    """
    t = np.asarray(t, dtype=float)
    n = positions.shape[1]
    if n < 2 or len(t) == 0:
        return None
    tracker = PairMinimumTracker()
    for b in range(0, len(t), BLOCK):
        tracker.update(t[b : b + BLOCK], positions[b : b + BLOCK], b)
    return tracker.result()


def obstacle_distances(positions: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """‖p_j(t) − c_k‖ for every follower and obstacle centre: (T, N, K)."""
    centers = np.asarray(centers, dtype=float).reshape(-1, 3)
    return np.sqrt(_squared_distances(positions[:, :, None, :], centers[None, None, :, :]))


class ObstacleMinimaTracker:
    """The closest approach to each obstacle centre (:func:`per_obstacle_minima`) of a series given in
    blocks (``update`` in time order); memory: one entry per obstacle."""

    def __init__(self, centers: np.ndarray):
        self.centers = np.asarray(centers, dtype=float).reshape(-1, 3)
        self._best: list[tuple[float, int, int, float] | None] = [None] * len(self.centers)

    def update(self, t: np.ndarray, positions: np.ndarray, first_index: int = 0) -> None:
        if len(t) == 0 or positions.shape[1] == 0:
            return
        with np.errstate(over="ignore", invalid="ignore"):
            for o, center in enumerate(self.centers):
                d2 = _squared_distances(positions, center[None, None, :])  # (B, N)
                flat = _argmin_finite(d2)
                if flat < 0:
                    continue
                k, j = divmod(flat, d2.shape[1])
                best = self._best[o]
                if best is None or d2[k, j] < best[0]:
                    self._best[o] = (float(d2[k, j]), first_index + k, j, float(t[k]))

    def result(self) -> list[ObstacleMinimum]:
        """Per obstacle that some finite sample came near, in obstacle order."""
        return [
            ObstacleMinimum(math.sqrt(b[0]), b[2] + 1, o + 1, b[3], b[1])
            for o, b in enumerate(self._best)
            if b is not None
        ]


def per_obstacle_minima(t: np.ndarray, positions: np.ndarray, centers: np.ndarray) -> list[ObstacleMinimum]:
    """The closest approach to each obstacle (over all followers and times), obstacle by obstacle.

    Obstacles that no finite sample comes near (all NaN) are left out.
    """
    t = np.asarray(t, dtype=float)
    tracker = ObstacleMinimaTracker(centers)
    tracker.update(t, positions)
    return tracker.result()


def min_obstacle_distance(t: np.ndarray, positions: np.ndarray, centers: np.ndarray) -> ObstacleMinimum | None:
    """min over t, followers j and obstacles k of ‖p_j(t) − c_k‖ (``None`` without obstacles or samples)."""
    per = per_obstacle_minima(t, positions, centers)
    return min(per, key=lambda m: m.value_m) if per else None


# --- peaks ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Peak:
    """The largest magnitude of a fleet signal: value, follower (1-based), time."""

    value: float
    follower: int
    time_s: float

    def to_dict(self) -> dict:
        return asdict(self)


def magnitudes(values: np.ndarray) -> np.ndarray:
    """|x_j(t)| of scalars (T, N) or ‖x_j(t)‖ of vectors (T, N, d); non-finite magnitudes are -inf."""
    with np.errstate(over="ignore", invalid="ignore"):
        mag = np.abs(values) if values.ndim == 2 else row_norm(values)
    return np.where(np.isfinite(mag), mag, -np.inf)


class PeakSeries:
    """Per sample, the largest magnitude over the followers and which follower (the first) has it:
    what :func:`peak` needs, kept as (T,) arrays so that peaks after any start time can be taken later
    (``peak(start)``), from a series given in blocks (``update`` in time order)."""

    def __init__(self) -> None:
        self._t: list[np.ndarray] = []
        self._max: list[np.ndarray] = []
        self._who: list[np.ndarray] = []

    def update(self, t: np.ndarray, values: np.ndarray) -> None:
        if len(t) == 0:
            return
        mag = magnitudes(values)
        if mag.shape[1] == 0:
            return
        who = np.argmax(mag, axis=1)
        self._t.append(np.asarray(t, dtype=float))
        self._max.append(mag[np.arange(len(who)), who])
        self._who.append(who)

    def peak(self, start: float | None = None) -> Peak | None:
        """The peak over the samples at or after ``start`` (all of them for None)."""
        if not self._t:
            return None
        t, m, who = (np.concatenate(x) for x in (self._t, self._max, self._who))
        if start is not None:
            keep = t >= start - TIME_EPS
            t, m, who = t[keep], m[keep], who[keep]
        if m.size == 0:
            return None
        k = int(np.argmax(m))
        if not np.isfinite(m[k]):
            return None
        return Peak(float(m[k]), int(who[k]) + 1, float(t[k]))


def peak(t: np.ndarray, values: np.ndarray, start: float | None = None) -> Peak | None:
    """max over t ≥ start and followers of |x_j(t)| (scalars, (T, N)) or ‖x_j(t)‖ (vectors, (T, N, d)).

    Non-finite samples are skipped; ``None`` if nothing finite remains. Ties: the earliest sample, then
    the first follower.
    """
    series = PeakSeries()
    series.update(np.asarray(t, dtype=float), values)
    return series.peak(start)


# --- statistics over runs (§6.3) -------------------------------------------------------------------------


@dataclass(frozen=True)
class PopulationStatistics:
    """Remark 6 statistics of the runs that produced a value; ``failures`` counts the others."""

    n: int
    failures: int
    mean: float
    variance: float
    min: float
    max: float

    def to_dict(self) -> dict:
        return asdict(self)


def population_statistics(values: Iterable[float | None]) -> PopulationStatistics:
    """x̄ = Σx/n and s² = Σ(x − x̄)²/n (population variance, numpy ddof=0), min and max.

    ``None``, NaN and infinite entries (runs that never converged) are failures: counted, not
    averaged. With no valid value the statistics are NaN.

    Equal values give exactly x̄ = x and s² = 0 (the rounded mean of twenty 4.7 s is 4.700000000000001,
    whose plain two-pass variance is 7.9e-31). Otherwise the corrected two-pass formula around the
    accurately summed mean, s² = (Σd² − (Σd)²/n)/n with d = x − x̄ (``math.fsum``): the second term
    removes the error of the rounded mean, and the result is never below 0.
    """
    raw = [math.nan if v is None else float(v) for v in values]
    x = np.array(raw, dtype=float)
    ok = x[np.isfinite(x)]
    failures = int(len(x) - len(ok))
    n = len(ok)
    if n == 0:
        return PopulationStatistics(0, failures, math.nan, math.nan, math.nan, math.nan)
    lo, hi = float(ok.min()), float(ok.max())
    if lo == hi:
        return PopulationStatistics(n, failures, lo, 0.0, lo, hi)
    mean = min(max(math.fsum(ok) / n, lo), hi)
    d = ok - mean
    var = max((math.fsum(d * d) - math.fsum(d) ** 2 / n) / n, 0.0)
    return PopulationStatistics(n, failures, mean, var, lo, hi)
