"""The run log's per-step staging in one numba call (``jit_kernels.stage_step``) instead of a few numpy calls
per topic.

The runner stages every per-step message (``/signals/*``, ``/vehicles/*``) into the staging tables of
``mcap_log._StagedTopic``: in Python that is ~16 small numpy copies per step (~15 µs at N = 6). A
:class:`CompiledStaging` maps every column of every table to the output word it copies (the topics'
sources are views of the components' output arrays) and does the whole step's staging in one kernel
call, into the same tables, with the same bytes (tests/test_compiled_loop.py): the master path calls
:meth:`stage` once per step; the compiled loop calls the kernel inside its own loop.

:func:`compiled_staging` returns one where it applies: the numba kernels are on, every component
steps at every communication point (the labels and the due topics of a step are then fixed), and
every source is a contiguous 8-byte output array. Otherwise None, and the runner stages in Python.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from quadfleet.components import jit


def _address(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def _words(a: np.ndarray) -> np.ndarray:
    """A flat float64 view of a C-contiguous 8-byte array (int64 values as their bit patterns)."""
    return a.reshape(-1).view(np.float64)


class CompiledStaging:
    """The ``stage_step`` arguments for a run's staged topics, and the counts shared with the topics.

    While attached (:meth:`attach`) the kernel's ``counts`` array is the topics' row counts: the log
    pulls them into the topics before it writes the tables and pushes the reset counts back after.
    """

    def __init__(self, log, comps: dict, log_every: int, vehicle_every: int, module: ModuleType):
        self.kernel = module.stage_step
        self.full_flag = module.FULL
        self.topics = [topic for _kind, _name, topic in log.staged_topics()]
        names = list(dict.fromkeys(name for _kind, name, _topic in log.staged_topics()))
        blocks = [a for n in names for a in comps[n].outputs.values()]
        for a in blocks:
            if a.dtype.itemsize != 8 or not a.flags.c_contiguous:
                raise ValueError("an output that is not a contiguous 8-byte array")
        # per topic: its runs of words (the label time, or consecutive words of one output block)
        r_block, r_word, r_len, r_ptr, g_ptr, every, end = [], [], [], [0], [0], [], []
        for kind, name, topic in log.staged_topics():
            width = 0
            for _is_int, _a, _b, srcs in topic.spans:
                for s in srcs:
                    if s is topic.time:
                        bi, offset, size = -1, 0, 1
                    else:
                        bi = next((i for i, a in enumerate(blocks) if np.shares_memory(a, s)), None)
                        if bi is None or not s.flags.c_contiguous:
                            raise ValueError(f"a source of '{name}' outside its outputs")
                        offset, size = (_address(s) - _address(blocks[bi])) // 8, s.size
                    width += size
                    if bi >= 0 and len(r_block) > r_ptr[-1] and r_block[-1] == bi and r_word[-1] + r_len[-1] == offset:
                        r_len[-1] += size  # continues the previous run
                    else:
                        r_block.append(bi)
                        r_word.append(offset)
                        r_len.append(size)
            r_ptr.append(len(r_block))
            g_ptr.append(g_ptr[-1] + width)
            if g_ptr[-1] - g_ptr[-2] != topic.stage.shape[1]:
                raise ValueError(
                    f"staged topic of '{name}': {topic.stage.shape[1]} words, mapped {g_ptr[-1] - g_ptr[-2]}"
                )
            every.append(log_every if kind == "signals" else vehicle_every)
            end.append(getattr(comps[name], "OUTPUTS_AT", "start") == "end")
        self.counts = np.zeros(len(self.topics), dtype=np.int64)
        # every topic's two staging tables (the second for the log's writer thread) as row-major views of
        # two flat buffers, their current rows copied over
        rows = self.topics[0].stage.shape[0]
        sizes = [rows * t.stage.shape[1] for t in self.topics]
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.flat = [np.zeros(sum(sizes)), np.zeros(sum(sizes))]
        for topic, off, size in zip(self.topics, offsets, sizes):
            if topic.stage.shape[0] != rows:
                raise ValueError("staged topics with different numbers of rows")
            views = [f[off : off + size].reshape(topic.stage.shape) for f in self.flat]
            views[0][...] = topic.stage
            topic.use_tables(views)
        self.log = log
        ints = (np.array(a, dtype=np.int64) for a in (r_block, r_word, r_len, r_ptr, g_ptr, every))
        #: the kernel's arguments after (t, h)
        self.args = (self.flat[0], offsets, rows, self.counts, *ints, np.array(end, dtype=bool),
                     tuple(_words(a) for a in blocks))  # fmt: skip

    def attach(self, log) -> None:
        """Take over the topics' row counts (the log pulls and pushes them around writing the tables)."""
        self.push()
        log.compiled_staging = self

    def push(self) -> None:
        """The topics' counts and current tables into the kernel's arguments (after the log wrote them)."""
        for i, topic in enumerate(self.topics):
            self.counts[i] = topic.count
        self.args = (self.flat[self.log.table_set], *self.args[1:])

    def pull(self) -> None:
        for i, topic in enumerate(self.topics):
            topic.count = int(self.counts[i])

    def stage(self, t: float, h: float) -> bool:
        """Stage the rows of the step ``[t, t + h]``; True when a table is full (write them now)."""
        return bool(self.kernel(t, h, *self.args) & self.full_flag)


def compiled_staging(log, system, master, log_every: int, vehicle_every: int) -> CompiledStaging | None:
    """A :class:`CompiledStaging` for this run, or None where the Python staging must do (module docstring)."""
    kernels = jit.kernels()
    if kernels is None or any(master.rates[n] != 1 for n in system.order):
        return None
    try:
        return CompiledStaging(log, system.components, log_every, vehicle_every, kernels)
    except ValueError:
        return None
