"""The compiled time loop: many communication steps of the standard AFTNTSC system in one numba call.

A step of ``paper-sim1`` through the master costs ~75 µs, of which the kernels themselves are ~13 µs:
the rest is Python (the master's copies and calls, the components' argument marshalling, numba's
dispatch of ~100 arguments per step, the log staging and the safety monitor). :func:`run_block` does
exactly what :class:`quadfleet.cosim.master.Master` (Gauss-Seidel, every rate 1) and the runner's
per-step logging do, for the components whose whole step is one kernel of
:mod:`quadfleet.components.jit_kernels` — the same kernels, on the components' own buffers, called
with the arguments the components give (``compiled_step_args``) — so the results and the log are
those of the master path bit for bit (tests/test_compiled_loop.py). The orchestration, the eligibility
rules and what stays in Python (the scene, the exact safety test, flushing the log, progress, signals)
are in :mod:`quadfleet.cosim.compiled_loop`.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from quadfleet.components.jit_kernels import (
    consensus_outer_step,
    inner_step,
    leader_outputs,
    outer_step_force,
    plant_step,
    tracking_inner_step,
)

_jit = nb.njit(cache=True, nogil=True)
_inline = nb.njit(cache=True, nogil=True, inline="always")

#: the roles of the components in ``order`` (the master's Gauss-Seidel order)
OUTER, INNER, PLANT, LEADER = 0, 1, 2, 3
#: flags returned by :func:`run_block` after the step they concern
FULL = 1  # a staged log table is full: write the tables before the next step
MONITOR = 2  # the movement bound cannot exclude a crash: run the exact safety test on this step
PLANT_FAILED = 4  # the plant's health check failed in this step (its outputs are those before it)


@_inline
def _stage_rows(t, h, stages, counts, g_block, g_word, g_ptr, every, end_label, blocks):
    """The run log's rows of the step ``[t, t + h]``: :data:`FULL` when a staging table filled up, else 0.

    Each staged topic ``i`` whose label time (``t``, or ``t + h`` where ``end_label``) is a multiple of
    ``every[i]`` steps takes row ``counts[i]`` of ``stages[i]``: column ``c`` of it is the label time
    (``g_block < 0``) or ``blocks[g_block][g_word]`` over ``g_ptr[i] : g_ptr[i + 1]`` (every output as
    8-byte words): what the runner's Python staging (``mcap_log._StagedTopic``) writes, one value
    copied once. Inlined into the block loops (a call would copy the tuples of arrays every step);
    :func:`stage_step` is the master path's entry point.
    """
    flags = 0
    for i in range(len(counts)):
        label = t + h if end_label[i] else t
        if int(np.rint(label / h)) % every[i] != 0:
            continue
        row = stages[i][counts[i]]
        for c in range(g_ptr[i], g_ptr[i + 1]):
            b = g_block[c]
            row[c - g_ptr[i]] = label if b < 0 else blocks[b][g_word[c]]
        counts[i] += 1
        if counts[i] == stages[i].shape[0]:
            flags |= FULL
    return flags


@_jit
def stage_step(t, h, stages, counts, g_block, g_word, g_ptr, every, end_label, blocks):
    """:func:`_stage_rows` for the master path (``cosim.staging``): one call per communication step."""
    return _stage_rows(t, h, stages, counts, g_block, g_word, g_ptr, every, end_label, blocks)


@_inline
def _copy_in(r, copy_dst, copy_src, copy_ptr):
    """The master's transfers into role ``r`` (its copy plan, flattened views)."""
    for c in range(copy_ptr[r], copy_ptr[r + 1]):
        copy_dst[c][:] = copy_src[c]


@_inline
def _monitor_flag(mon_p, mon_ref, mon_margins, mon_sum_bound, mon_slack, mon_tiny):
    """:data:`MONITOR` when ``SafetyMonitor.check``'s movement bound cannot exclude a crash, else 0."""
    moved2 = 0.0
    n = mon_p.shape[0]
    if mon_sum_bound:
        for j in range(n):
            for c in range(3):
                d = mon_p[j, c] - mon_ref[j, c]
                moved2 += d * d
    else:
        for j in range(n):
            row2 = 0.0
            for c in range(3):
                d = mon_p[j, c] - mon_ref[j, c]
                row2 += d * d
            if row2 > moved2 or row2 != row2:
                moved2 = row2
    moved = math.sqrt(moved2) * (1.0 + mon_slack) + mon_tiny
    if not (moved < mon_margins[0] and moved < mon_margins[1]):
        return MONITOR
    return 0


@_jit
def run_block(k0, k_stop, t0, h, order, copy_dst, copy_src, copy_ptr, outer_args, inner_args, inner_branch,
              plant_args, leader_args, mon_p, mon_ref, mon_margins, mon_sum_bound, mon_slack, mon_tiny,
              stages, counts, g_block, g_word, g_ptr, every, end_label, blocks):  # fmt: skip
    """Steps ``k0, k0 + 1, ...`` (times ``t0 + k h``) of the AFTNTSC system until ``k_stop`` or a step
    that raises a flag.

    Per step, for each role in ``order``: its incoming transfers ``copy_dst[c][:] = copy_src[c]`` for
    ``c`` in ``copy_ptr[role] : copy_ptr[role + 1]`` (the master's copy plan, flattened views), then its
    kernel (``outer_step_force``, ``inner_step``, ``plant_step``, ``leader_outputs``). Then the log rows
    (:func:`_stage_rows`) and the safety monitor's movement bound (``SafetyMonitor.check`` without its
    exact part).

    Returns ``(k, flags, substep)``: the next step to run, the flags of step ``k - 1`` (0 when
    ``k_stop`` was reached without one) and, with ``PLANT_FAILED``, the failing plant sub-step (then
    ``k`` is the failing step itself, which is not logged).
    """
    for k in range(k0, k_stop):
        t = t0 + k * h
        for r in order:
            _copy_in(r, copy_dst, copy_src, copy_ptr)
            if r == OUTER:
                outer_step_force(*outer_args)
            elif r == INNER:
                inner_step(*inner_args)
                inner_branch[:] = 0
            elif r == PLANT:
                failed = plant_step(t, h, *plant_args)
                if failed >= 0:
                    return k, PLANT_FAILED, failed
            else:
                leader_outputs(t + h, *leader_args)
        flags = _stage_rows(t, h, stages, counts, g_block, g_word, g_ptr, every, end_label, blocks)
        flags |= _monitor_flag(mon_p, mon_ref, mon_margins, mon_sum_bound, mon_slack, mon_tiny)
        if flags:
            return k + 1, flags, -1
    return k_stop, 0, -1


@_jit
def run_block_consensus(k0, k_stop, t0, h, order, copy_dst, copy_src, copy_ptr, outer_args, inner_args,
                        inner_branch, plant_args, leader_args, mon_p, mon_ref, mon_margins, mon_sum_bound,
                        mon_slack, mon_tiny, stages, counts, g_block, g_word, g_ptr, every, end_label,
                        blocks):  # fmt: skip
    """:func:`run_block` for the CCFC and FTC baselines: ``consensus_outer_step`` and
    ``tracking_inner_step`` (whose ``branch`` output stays 0) in place of the AFTNTSC kernels."""
    for k in range(k0, k_stop):
        t = t0 + k * h
        for r in order:
            _copy_in(r, copy_dst, copy_src, copy_ptr)
            if r == OUTER:
                consensus_outer_step(*outer_args)  # 0: every link is up (the loop covers no link model)
            elif r == INNER:
                tracking_inner_step(*inner_args)
            elif r == PLANT:
                failed = plant_step(t, h, *plant_args)
                if failed >= 0:
                    return k, PLANT_FAILED, failed
            else:
                leader_outputs(t + h, *leader_args)
        flags = _stage_rows(t, h, stages, counts, g_block, g_word, g_ptr, every, end_label, blocks)
        flags |= _monitor_flag(mon_p, mon_ref, mon_margins, mon_sum_bound, mon_slack, mon_tiny)
        if flags:
            return k + 1, flags, -1
    return k_stop, 0, -1
