"""The per-step work of a run besides the master's: what the step loop stages, bounds and captures.

* :func:`staging_plan`: the log's per-step topics (``RunLog.staged_topics``) as one
  :class:`~quadfleet.cosim.steploop.Recording`: two flat buffers hold every topic's two staging tables,
  and every column of a table is a word of a component output, copied in runs of consecutive words.
* :func:`movement_watch`: the collision monitor's bound on the plant's positions.
* :func:`scene_capture`: the buffers that keep the 3D scene's states between the scene updates.
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.kernel import views
from quadfleet.cosim import steploop
from quadfleet.cosim.safety import MONITOR_SLACK, MONITOR_TINY, SafetyMonitor
from quadfleet.runlog.recorder import STAGE_ROWS, RunLog

#: scene updates the step loop keeps before Python writes them (at 20 Hz and 1 ms: 800 steps)
SCENE_ROWS = 16


def _address(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def _words(a: np.ndarray) -> np.ndarray:
    """A flat float64 view of a C-contiguous 8-byte array (int64 values as their bit patterns)."""
    return a.reshape(-1).view(np.float64)


def _root(a: np.ndarray) -> np.ndarray:
    """The array that owns ``a``'s memory (the contiguous block a component's ports are views of)."""
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def staging_plan(
    log: RunLog, components: dict, rates: dict[str, int], every: dict[str, int], python: bool = True
) -> steploop.Recording:
    """The staging of ``log``'s per-step topics; binds the topics' tables to the plan's buffers.

    ``every`` gives the logging cadence per topic kind (``signals``, ``vehicles``). A topic is due when
    its component steps; its rows are labelled with the time the values refer to. ``python``: the step
    loop runs as Python (its tables of sources must then hold the arrays, see ``kernel.views``).
    """
    topics = log.staged_topics()
    blocks: list[np.ndarray] = []
    block_of: dict[int, int] = {}

    def locate(src: np.ndarray) -> tuple[int, int]:
        """(block, first word) of a source: the block is its owner's memory, as 8-byte words."""
        root = _root(src)
        if not (root.flags.c_contiguous and root.dtype.itemsize == 8):
            root = src
        key = id(root)
        if key not in block_of:
            block_of[key] = len(blocks)
            blocks.append(_words(root))
        b = block_of[key]
        return b, (_address(src) - _address(blocks[b])) // 8

    r_block, r_word, r_len, r_ptr = [], [], [], [0]
    for topic in topics:
        r_block.append(-1)  # the label time
        r_word.append(0)
        r_len.append(1)
        for src in topic.sources:
            if not src.flags.c_contiguous or src.dtype.itemsize != 8:
                raise ValueError(f"a log source of '{topic.component}' is not a contiguous 8-byte array")
            b, w = locate(src)
            if r_block[-1] == b and r_word[-1] + r_len[-1] == w and len(r_block) > r_ptr[-1] + 1:
                r_len[-1] += src.size  # continues the previous run
            else:
                r_block.append(b)
                r_word.append(w)
                r_len.append(src.size)
        r_ptr.append(len(r_block))
    widths = [t.width for t in topics]
    sizes = [STAGE_ROWS * w for w in widths]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64) if topics else np.zeros(0, np.int64)
    total = max(int(sum(sizes)), 1)
    buffers = [np.zeros(total), np.zeros(total)]
    for topic, off, size in zip(topics, offsets, sizes):
        topic.tables = [buf[off : off + size].reshape(STAGE_ROWS, topic.width) for buf in buffers]
    counts = np.zeros(len(topics), dtype=np.int64)
    log.staging_counts = counts
    log.staging_buffers = buffers
    ints = lambda values: np.array(values, dtype=np.int64)  # noqa: E731
    return steploop.Recording(
        stages=buffers[log.table_set],
        table_off=offsets,
        rows=STAGE_ROWS,
        counts=counts,
        r_block=ints(r_block),
        r_word=ints(r_word),
        r_len=ints(r_len),
        r_ptr=ints(r_ptr),
        width=ints(widths),
        every=ints([every[t.kind] for t in topics]),
        rate=ints([rates[t.component] for t in topics]),
        end_label=np.array([getattr(components[t.component], "OUTPUTS_AT", "start") == "end" for t in topics]),
        blocks=views(blocks, python=python),
    )


def stage_message(recording: steploop.Recording, topic: int, t: float) -> bool:
    """Stage one row of topic ``topic`` (its sources' current values, labelled ``t``) outside the step loop;
    True when a table is full (write the tables before the next row)."""
    return bool(steploop.stage_row(recording, topic, t))


def write_tables(log: RunLog, recording: steploop.Recording) -> steploop.Recording:
    """Write the staged rows; the recording to go on with (the other table set with the writer thread)."""
    table_set = log.write_staged(recording.counts)
    return recording._replace(stages=log.staging_buffers[table_set])


def movement_watch(monitor: SafetyMonitor, positions: np.ndarray) -> steploop.Watch:
    """The step loop's view of ``monitor``: its reference positions and margins, on the live positions."""
    return steploop.Watch(positions, monitor.reference, monitor.margins, MONITOR_SLACK, MONITOR_TINY)


def scene_capture(every: int, sources: list[np.ndarray]) -> steploop.SceneCapture:
    """Buffers for :data:`SCENE_ROWS` scene updates of the (flattened) ``sources``."""
    flat = [np.ascontiguousarray(s).reshape(-1) for s in sources]
    for s, f in zip(sources, flat):
        if not np.shares_memory(s, f):
            raise ValueError("a scene source is not a contiguous array")
    buffers = tuple(np.zeros((SCENE_ROWS, f.size)) for f in flat)
    return steploop.SceneCapture(
        int(every), tuple(flat), buffers, np.zeros(1, dtype=np.int64), np.zeros(SCENE_ROWS, dtype=np.int64)
    )
