"""The master algorithm's time loop, written once: exchange, steps, log staging, collision bound, scene.

:func:`run_steps` advances a system from communication point ``k0`` to ``k_stop`` (or to the first point
that needs Python: a full log table, a movement the collision bound cannot clear, full scene buffers, a
failed component). One communication step is :func:`master_step`:

* **Gauss-Seidel**: components step one after another in the schedule's order; before its step each
  copies its incoming connections from the outputs as they are at that moment.
* **Jacobi**: every due component copies its inputs first (from the outputs of the previous point),
  then all step: one step of exchange delay on every connection.
* **Multi-rate**: a component with rate ``r`` steps at the points ``k % r == 0``, over ``[t_k, t_k + r h]``,
  with its inputs held (zero-order hold).

After each step :func:`stage_step` copies the logged outputs into the log's staging tables,
:func:`movement_flag` bounds how far the followers moved since the collision monitor last checked them,
and :func:`capture_scene` keeps the states of the 3D scene at its rate.

The same functions run compiled (numba: the loop, every component's step kernel, the staging: one
machine-code loop) when every component has kernel data, and as Python otherwise (an FMU or a Python
component in the system; on the numpy path everything): the components' steps are then the
components' own ``step_status`` or their kernels called from Python. Python does the rest between calls
(``cosim.master``, ``cosim.runner``): writing the tables, the exact collision test, the scene messages,
progress and signals.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.kernel import COMPILED, Views, copy_from_view, copy_views, inline_law, law

if COMPILED:
    from numba import literal_unroll
else:

    def literal_unroll(entries):
        """Iterate over the entries (numba unrolls this loop over components of different types)."""
        return entries


#: flags returned by :func:`run_steps` (after the step they concern)
FULL = 1  # a staging table is full: write the tables before the next step
MONITOR = 2  # the movement bound cannot exclude a collision: run the exact test on this step
SCENES = 4  # the scene buffers are full: write the scenes
FAILED = 8  # a component's step failed (Schedule.cursor says which and its status)


class Entry(NamedTuple):
    """One component in the schedule: its data, its rate and its incoming transfers."""

    data: Any  # the component's kernel data, or the component itself (stepped through step_status)
    rate: int
    index: int  # position in the schedule
    copy_lo: int  # its transfers are dst/src[copy_lo:copy_hi] of the schedule
    copy_hi: int


class Schedule(NamedTuple):
    """What the master needs to step the system: components in order, the copy plans, the grid."""

    groups: tuple  # the entries in order, as tuples of consecutive entries whose data have one type
    dst: Views  # the transfers as 1-D float64 views (int64 values as their bits): dst[c][:] = src[c]
    src: Views
    t0: float
    h: float
    jacobi: bool
    cursor: np.ndarray  # int64 [next point k, index of the failed entry, its status]


class Recording(NamedTuple):
    """The log's staging tables and what each of their columns copies (``cosim.recording``)."""

    stages: np.ndarray  # every topic's table, (rows, width) row-major from table_off[i]
    table_off: np.ndarray  # int64 (topics,)
    rows: int
    counts: np.ndarray  # int64 (topics,) rows filled
    r_block: np.ndarray  # int64 (runs,): source block of run r, -1 for the label time
    r_word: np.ndarray  # first word of run r in its block
    r_len: np.ndarray  # words of run r
    r_ptr: np.ndarray  # runs of topic i: r_ptr[i]:r_ptr[i + 1]
    width: np.ndarray  # int64 (topics,) words per row
    every: np.ndarray  # int64 (topics,) log every k-th communication point
    rate: np.ndarray  # int64 (topics,) the rate of the topic's component
    end_label: np.ndarray  # bool (topics,) outputs refer to the end of the component's step
    blocks: Views  # 1-D float64 views of the logged outputs (int64 outputs as their bit patterns)


class Watch(NamedTuple):
    """The collision monitor's movement bound (``cosim.safety``)."""

    position: np.ndarray  # (N, 3) the plant's positions (live)
    reference: np.ndarray  # (N, 3) the positions of the last exact test
    margins: np.ndarray  # (2,) lower bounds of the obstacle and pair margins there (m)
    slack: float  # relative slack of the bound
    tiny: float  # absolute slack (m)


class SceneCapture(NamedTuple):
    """The states the 3D scene shows, kept every ``every`` points until Python writes them."""

    every: int
    sources: tuple  # 1-D float64 views (positions, quaternions, leader position, link states)
    buffers: tuple  # (rows, size) per source
    count: np.ndarray  # int64 (1,) scene rows filled
    points: np.ndarray  # int64 (rows,) the communication point of each row


@inline_law
def copy_in(sched: Schedule, lo: int, hi: int) -> None:
    """An entry's incoming transfers: the connected outputs into its inputs."""
    for c in range(lo, hi):
        copy_views(sched.dst, c, sched.src, c)


@inline_law
def master_step(sched: Schedule, k: int) -> int:
    """Communication step ``k`` (``t_k = t0 + k h``): transfers and the due components' steps; 0 or FAILED.

    After a failed step the later components of the point do not step (numba compiles no ``return``
    inside a loop over components of different types: a status carries it out).
    """
    t = sched.t0 + k * sched.h
    # (each literal_unroll loop needs variable names of its own: numba refuses a name defined in two)
    if sched.jacobi:
        for early in literal_unroll(sched.groups):
            for m in range(len(early)):
                d = early[m]
                if k % d.rate == 0:
                    copy_in(sched, d.copy_lo, d.copy_hi)
    status = 0
    failed = -1
    for group in literal_unroll(sched.groups):
        for m in range(len(group)):
            e = group[m]
            if status == 0 and k % e.rate == 0:
                if not sched.jacobi:
                    copy_in(sched, e.copy_lo, e.copy_hi)
                status = dispatch.step(e.data, t, sched.h * e.rate)
                if status != 0:
                    failed = e.index
    if status != 0:
        sched.cursor[1] = failed
        sched.cursor[2] = status
        return FAILED
    sched.cursor[0] = k + 1
    return 0


@law
def stage_row(rec: Recording, i: int, label: float) -> int:
    """Topic ``i``'s next row: the label time and the runs ``r_ptr[i]:r_ptr[i + 1]`` of words; FULL when its
    table is full, else 0."""
    col = rec.table_off[i] + rec.counts[i] * rec.width[i]
    for r in range(rec.r_ptr[i], rec.r_ptr[i + 1]):
        n = rec.r_len[r]
        b = rec.r_block[r]
        if b < 0:
            rec.stages[col] = label
        else:
            copy_from_view(rec.stages, col, rec.blocks, b, rec.r_word[r], n)
        col += n
    rec.counts[i] += 1
    return FULL if rec.counts[i] == rec.rows else 0


@law
def stage_step(rec: Recording, k: int, t0: float, h: float) -> int:
    """The log rows of step ``k``: FULL when a table filled up, else 0.

    Topic ``i`` takes a row when its component stepped at ``k`` (``k % rate == 0``) and the time its
    values refer to (``t_k``, or ``t_{k + rate}`` for a component whose outputs are those at the end of
    its step) is a multiple of ``every`` steps.
    """
    flags = 0
    for i in range(rec.counts.shape[0]):
        if k % rec.rate[i] != 0:
            continue
        label_k = k + rec.rate[i] if rec.end_label[i] else k
        if label_k % rec.every[i] == 0:
            flags |= stage_row(rec, i, t0 + label_k * h)
    return flags


@law
def stage_initial(rec: Recording, t0: float) -> int:
    """The log rows of ``t0`` of the components whose outputs are their state (``end_label``: the plant,
    the leader), after the initialisation; the controllers' first rows come with their first step."""
    flags = 0
    for i in range(rec.counts.shape[0]):
        if rec.end_label[i]:
            flags |= stage_row(rec, i, t0)
    return flags


@law
def largest_movement(p: np.ndarray, reference: np.ndarray, slack: float, tiny: float) -> float:
    """An upper bound of ``max_j |p_j - reference_j|``: the largest row norm, inflated by the relative
    ``slack`` and the absolute ``tiny`` beyond every rounding in it; NaN when a position is not finite."""
    moved2 = 0.0
    for j in range(p.shape[0]):
        d0 = p[j, 0] - reference[j, 0]
        d1 = p[j, 1] - reference[j, 1]
        d2 = p[j, 2] - reference[j, 2]
        row2 = d0 * d0 + d1 * d1 + d2 * d2
        if row2 > moved2 or row2 != row2:
            moved2 = row2
    return np.sqrt(moved2) * (1.0 + slack) + tiny


@law
def movement_flag(watch: Watch) -> int:
    """MONITOR when the followers may have moved as far as one of the monitor's margins since its last
    exact test (a collision is then possible); else 0. NaN positions flag."""
    moved = largest_movement(watch.position, watch.reference, watch.slack, watch.tiny)
    if not (moved < watch.margins[0] and moved < watch.margins[1]):
        return MONITOR
    return 0


@law
def capture_scene(scene: SceneCapture, k: int) -> int:
    """At a scene point (``k + 1`` a multiple of ``every``) the sources into the next buffer row; SCENES
    when the buffers are full."""
    if (k + 1) % scene.every != 0:
        return 0
    row = scene.count[0]
    for i in range(len(scene.sources)):
        buffer, source = scene.buffers[i], scene.sources[i]
        for c in range(source.shape[0]):
            buffer[row, c] = source[c]
    scene.points[row] = k + 1
    scene.count[0] = row + 1
    if row + 1 == scene.buffers[0].shape[0]:
        return SCENES
    return 0


@law
def run_steps(sched: Schedule, rec: Recording, watch: Watch, scene: SceneCapture, k0: int, k_stop: int):
    """Steps ``k0, k0 + 1, ...`` until ``k_stop`` or a step that raises a flag.

    Returns ``(k, flags)``: the next point to run and the flags of point ``k - 1`` (0 at ``k_stop``). After
    FAILED, ``k`` is the failing point itself, which is not logged.
    """
    for k in range(k0, k_stop):
        if master_step(sched, k):
            return k, FAILED
        flags = stage_step(rec, k, sched.t0, sched.h)
        flags |= movement_flag(watch)
        flags |= capture_scene(scene, k)
        if flags:
            return k + 1, flags
    return k_stop, 0
