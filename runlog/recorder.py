"""The MCAP run log: self-describing signal topics, the scenario as metadata, Foxglove 3D scene topics.

The numeric topics (``/signals/<component>`` every logged communication step, ``/vehicles/<j>/<component>``)
are fixed-layout CDR messages with a ``ros2msg`` schema generated from the component's variable table
(field names, shapes, units and descriptions in the schema's comments; :mod:`quadfleet.cosim.cdr`):
Foxglove, the ROS 2 tools and ``mcap-ros2-support`` decode them without quadfleet, and writing one is a
few array copies into a preallocated buffer. The 3D scene (``/scene`` and ``/scene/static``,
``foxglove.SceneUpdate``; ``/tf``, ``foxglove.FrameTransforms``) and ``/events`` (``foxglove.Log``) are
JSON with a JSON Schema, serialised with orjson (frames and time base: :mod:`quadfleet.runlog.foxglove`).
Log times are the simulation times in nanoseconds from a fixed start (``time_base`` metadata), so the
same scenario and seed give byte-identical files. Metadata: ``scenario``, ``software``, ``time_base``,
``invocation`` (how the run was started, when the caller says), ``run`` (the final status, written when
the log is finished).
"""

from __future__ import annotations

import json
import os
import queue
import sys
import threading
from collections import deque
from pathlib import Path
from typing import BinaryIO

import numpy as np
import orjson

from quadfleet.components.interface import Component, Variable
from quadfleet.runlog import cdr, foxglove
from quadfleet.runlog.writer import FastMcapWriter

NUMPY = orjson.OPT_SERIALIZE_NUMPY


def _comment(v: Variable) -> str:
    return f"[{v.unit}] {v.description}" if v.unit else v.description


def _log_dtype(dtype: str) -> str:
    """The CDR element type a variable is logged as: bool as int64 0/1 (staged rows are 8-byte words)."""
    return "int64" if dtype == "bool" else dtype


def _camel(name: str) -> str:
    return "".join(part[:1].upper() + part[1:] for part in name.replace(".", "_").split("_") if part)


def signals_layout(
    comp: Component, outputs: list[Variable] | None = None, kind: str = "Signals"
) -> tuple[cdr.CdrLayout, str, str]:
    """CDR layout, schema name and ``ros2msg`` text of a component's ``/signals`` (``kind`` "Signals") or
    ``/detail`` ("Detail") message: ``t`` + the given outputs (``None``: every output)."""
    every = [v for v in comp.variables if v.causality == "output"]
    outputs = every if outputs is None else outputs
    lay = cdr.layout([("t", "float64", ())] + [(v.name, _log_dtype(v.dtype), v.shape) for v in outputs])
    comments = {"t": "[s] simulation time the values refer to"} | {v.name: _comment(v) for v in outputs}
    what = "All outputs" if len(outputs) == len(every) else "The outputs the metrics read"
    head = f"# {what} of component '{comp.name}' ({type(comp).__name__}), one message per logged step\n"
    return lay, f"quadfleet/msg/{_camel(type(comp).__name__)}{kind}", head + cdr.ros2msg_text(lay, comments)


def vehicle_layout(comp: Component, names: list[str]) -> tuple[cdr.CdrLayout, str, str]:
    """CDR layout, schema name and ``ros2msg`` text of one follower's slice of the named internals."""
    vs = [comp.variable(name) for name in names]
    lay = cdr.layout([("t", "float64", ())] + [(v.name, _log_dtype(v.dtype), v.shape[1:]) for v in vs])
    comments = {"t": "[s] simulation time"} | {v.name: _comment(v) for v in vs}
    head = f"# One follower's slice of the internals of '{comp.name}' ({type(comp).__name__})\n"
    return lay, f"quadfleet/msg/{_camel(type(comp).__name__)}Vehicle", head + cdr.ros2msg_text(lay, comments)


#: what ``/signals/<role>`` holds in a compact log (``log.content = "compact"``, the default): the outputs
#: the metrics read at every logged step (``analysis.runseries``: positions, leader, thrust, torque,
#: attitude error); every output of these roles goes to ``/detail/<role>`` at ``log.vehicle_every``.
#: Other components (the fault models) log every output in ``/signals`` either way.
COMPACT_SIGNALS: dict[str, tuple[str, ...]] = {
    "plant": ("position",),
    "leader": ("leader_position",),
    "outer": ("thrust",),
    "inner": ("torque", "attitude_error"),
}
LOG_CONTENTS = ("compact", "full")

#: staged messages per topic before they go to the writer as one block (~1 s of a 1 ms run). Measured
#: (30 s paper-sim1 runs, in-process, interleaved, best of 4): 256 rows 0.724 s, 512 0.668 s, 1024 0.593 s,
#: 2048 0.641 s, 4096 0.689 s (fewer writer calls against tables that leave the CPU caches)
STAGE_ROWS = 1024
#: operations the writer thread may have pending before the caller waits (start_writer_thread)
WRITER_QUEUE = 64
#: uncompressed size at which the writer closes a chunk
CHUNK_BYTES = 1024 * 1024
#: zstd level of the log's chunks. Level 3 compresses a compact 75 s paper-sim1 log (121 MB of chunk data) to
#: 31 MB at ~300 MB/s (level 1: 35 MB at ~600 MB/s; -3: 39 MB at ~1000 MB/s), about the CPU time the
#: full-rate log took at -3. Readers need nothing: the level is not part of the format.
ZSTD_LEVEL = 3
#: the interpreter's switch interval while the writer thread runs (Python's default is 5 ms). The main
#: thread returning from a kernel waits for the GIL until the writer thread yields it, up to this long.
#: Measured (30 s paper-sim1 runs, in-process, interleaved, best/median of 7): 5 ms 0.530/0.630 s,
#: 0.5 ms 0.514/0.638, 0.2 ms 0.445/0.549, 0.1 ms 0.523/0.581
WRITER_SWITCH_INTERVAL = 0.0002


class _SwitchInterval:
    """The process-wide switch interval while any log's writer thread runs: lowered by the first
    thread to start, restored by the last to stop (runs may overlap in threads of one process)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._users = 0
        self._saved = 0.0

    def acquire(self) -> None:
        with self._lock:
            if self._users == 0:
                self._saved = sys.getswitchinterval()
                sys.setswitchinterval(min(self._saved, WRITER_SWITCH_INTERVAL))
            self._users += 1

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            if self._users == 0:
                sys.setswitchinterval(self._saved)


_SWITCH_INTERVAL = _SwitchInterval()


class _StagedTopic:
    """One CDR topic's messages, packed from live source arrays into a staging table, written in blocks.

    The sources are views of component outputs (written in place, by contract). A message is one row of
    ``stage`` (the payload after the CDR header, as 8-byte words); consecutive fields of one dtype are one
    span of the row, filled by one ``np.concatenate(out=)``, so logging a step costs a few C calls per
    topic whatever its number of fields. :meth:`flush` hands the staged rows to
    :meth:`FastMcapWriter.add_message_block` (one packed record array per block).
    """

    def __init__(self, channel: int, lay: cdr.CdrLayout, sources: dict[str, np.ndarray], rows: int | None = None):
        if lay.size % 8 or any(np.dtype(f.dtype).itemsize != 8 for f in lay.fields):
            raise ValueError("staged CDR topics hold 8-byte fields only (float64, int64)")
        self.channel = channel
        self.layout = lay
        if not (lay.fields and lay.fields[0].name == "t" and lay.fields[0].offset == 0):
            raise ValueError("a staged CDR topic starts with its time field 't'")
        rows = STAGE_ROWS if rows is None else rows
        self.stage = np.zeros((rows, lay.size // 8))
        self.stage_int = self.stage.view(np.int64)
        self._tables = [self.stage]
        self._active = 0
        self.rows = rows
        self.count = 0
        self.sequence = 0
        self.time = np.zeros(1)
        flat = {"t": self.time} | {name: np.asarray(a).reshape(-1) for name, a in sources.items()}
        for name, a in flat.items():
            if name != "t" and not np.shares_memory(a, sources[name]):
                raise ValueError(f"log source '{name}' is not a view of its array (not contiguous)")
        self.spans: list[tuple[bool, int, int, list[np.ndarray]]] = []
        fields = lay.fields
        k = 0
        while k < len(fields):
            j = k
            while j + 1 < len(fields) and fields[j + 1].dtype == fields[k].dtype:
                j += 1
            a = fields[k].offset // 8
            b = a + sum(f.count for f in fields[k : j + 1])
            self.spans.append((fields[k].dtype == "int64", a, b, [flat[f.name] for f in fields[k : j + 1]]))
            k = j + 1

    def stage_message(self, t: float) -> bool:
        """Pack the sources' current values as the message of time ``t``; True when the table is full."""
        k = self.count
        self.time[0] = t
        for is_int, a, b, srcs in self.spans:
            dest = (self.stage_int if is_int else self.stage)[k, a:b]
            if len(srcs) == 1:
                np.copyto(dest, srcs[0], casting="unsafe")
            else:
                np.concatenate(srcs, out=dest, casting="unsafe")
        self.count = k + 1
        return self.count == self.rows

    def flush(self, writer: FastMcapWriter) -> None:
        """Write the staged messages as one block and start the table again."""
        write_block(writer, self.channel, self.stage, self.count, self.sequence)
        self.sequence += self.count
        self.count = 0

    def take(self) -> tuple[int, np.ndarray, int, int]:
        """(channel, table, rows, first sequence) of the staged messages, and switch to the other table
        (:meth:`RunLog.start_writer_thread`: the writer thread writes this one meanwhile)."""
        job = (self.channel, self.stage, self.count, self.sequence)
        self.sequence += self.count
        self.count = 0
        self._active = 1 - self._active
        self.stage = self._tables[self._active]
        self.stage_int = self.stage.view(np.int64)
        return job

    def add_second_table(self) -> None:
        """A second staging table, for :meth:`take`."""
        if len(self._tables) == 1:
            self._tables.append(np.zeros_like(self.stage))

    def use_tables(self, tables: list[np.ndarray]) -> None:
        """Stage into ``tables`` (views owned by ``cosim.staging``; the first one current, rows kept)."""
        self._tables = list(tables)
        self._active = 0
        self.stage = self._tables[0]
        self.stage_int = self.stage.view(np.int64)


def write_block(writer: FastMcapWriter, channel: int, stage: np.ndarray, m: int, sequence: int) -> None:
    """Write the first ``m`` rows of a staging table as one block; log times are the ``t`` fields in whole ns.

    ``np.rint`` rounds half to even exactly as ``round`` does, so the times are ``foxglove.log_time_ns(t)``.
    """
    if not m:
        return
    times = np.rint(stage[:m, 0] * 1e9).astype(np.int64)
    payloads = stage[:m].view(np.uint8)  # the words' bytes, after the CDR header
    writer.add_message_block(channel, times, payloads, sequence, prefix=cdr.ENCAPSULATION)


def replace_with_new_file(path: Path) -> None:
    """Remove an earlier regular file at ``path``, so that the log is written to a new file.

    Why not truncate it: on ext4 (``auto_da_alloc``) a file truncated to zero and written again is
    flushed to disk when it is closed, and freeing its old blocks happens in the writing process. An
    earlier 130 MB log made a 75 s run ~0.3-0.5 s slower that way (docs/performance.md). The old
    log is gone either way. Left to ``open``: a symlink or anything else that is not a regular file; a
    file this process may not write (``open`` then fails, as it would have); a file it may not remove
    (a folder it cannot write, someone else's file in a sticky ``/tmp``: ``open`` truncates it).
    """
    if path.is_file() and not path.is_symlink() and os.access(path, os.W_OK):
        try:
            path.unlink()
        except OSError:
            pass


class RunLog:
    """Writes one run's MCAP file. Always call :meth:`finish` (the runner does, on every exit path)."""

    def __init__(self, path: str | Path, scenario_toml: str, software: dict[str, str]):
        self.path = Path(path)
        replace_with_new_file(self.path)
        self._fh: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        self.writer = FastMcapWriter(self._fh, chunk_size=CHUNK_BYTES, compression_level=ZSTD_LEVEL)
        self.writer.start(profile="", library="quadfleet")
        self.writer.add_metadata("scenario", {"toml": scenario_toml})
        self.writer.add_metadata("software", dict(software))
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._signal_msgs: dict[str, _StagedTopic] = {}
        self._vehicle_msgs: dict[str, list[_StagedTopic]] = {}
        self._detail_msgs: dict[str, _StagedTopic] = {}
        self._staged: list[_StagedTopic] = []
        self._full = False  # some staged topic is full: written at the end of the step
        self._ops: queue.Queue | None = None  # the writer thread's work (start_writer_thread)
        self._op_error: BaseException | None = None
        self._op_error_raised = False
        self.table_set = 0  # which of each topic's two staging tables is filling (writer thread)
        self._tables_free = [threading.Event(), threading.Event()]
        for ev in self._tables_free:
            ev.set()
        #: the compiled staging (cosim.staging) holding the topics' row counts while attached
        self.compiled_staging = None
        self._seq = 0
        self._event_ch = self._channel("/events", foxglove.EVENT_SCHEMA)
        self._scene_ch: int | None = None
        self._tf_ch: int | None = None
        self.finished = False

    def _channel(self, topic: str, schema: dict) -> int:
        title = schema["title"]
        data = json.dumps(schema, sort_keys=True).encode()
        key = title + ":" + data.decode()
        if key not in self._schemas:
            self._schemas[key] = self.writer.register_schema(name=title, encoding="jsonschema", data=data)
        ch = self.writer.register_channel(topic=topic, message_encoding="json", schema_id=self._schemas[key])
        self._channels[topic] = ch
        return ch

    def _cdr_channel(self, topic: str, name: str, text: str) -> int:
        data = text.encode()
        key = "ros2msg:" + name + ":" + text
        if key not in self._schemas:
            self._schemas[key] = self.writer.register_schema(name=name, encoding="ros2msg", data=data)
        ch = self.writer.register_channel(topic=topic, message_encoding="cdr", schema_id=self._schemas[key])
        self._channels[topic] = ch
        return ch

    def _write(self, ch: int, t: float, data: bytes) -> None:
        ns = foxglove.log_time_ns(t)
        self.writer.add_message(channel_id=ch, log_time=ns, publish_time=ns, data=data, sequence=self._seq)
        self._seq += 1

    # --- registration -----------------------------------------------------------------------------
    def add_component(
        self,
        comp: Component,
        vehicle_internals: list[str] | None = None,
        signals: list[str] | tuple[str, ...] | None = None,
        detail: bool = False,
    ) -> None:
        """Register ``/signals/<name>``, and ``/detail/<name>`` or ``/vehicles/<j>/<name>`` if asked.

        ``signals``: the outputs ``/signals/<name>`` holds (``None``: every output; names the component does
        not have are left out); ``detail``: also ``/detail/<name>``, every output (staged at the second
        cadence, ``log.vehicle_every``); ``vehicle_internals``: ``/vehicles/<j>/<name>``, follower j's
        slice of the named internals. The messages are packed from the component's output arrays
        themselves (live views: outputs are written in place, by contract), so logging a step copies each
        value once.
        """
        everything = [v for v in comp.variables if v.causality == "output"]
        chosen = everything if signals is None else [v for v in everything if v.name in set(signals)]
        lay, name, text = signals_layout(comp, chosen)
        ch = self._cdr_channel(f"/signals/{comp.name}", name, text)
        self._signal_msgs[comp.name] = self._stage_topic(ch, lay, {v.name: comp.outputs[v.name] for v in chosen})
        if detail:
            dlay, dname, dtext = signals_layout(comp, everything, "Detail")
            dch = self._cdr_channel(f"/detail/{comp.name}", dname, dtext)
            sources = {v.name: comp.outputs[v.name] for v in everything}
            self._detail_msgs[comp.name] = self._stage_topic(dch, dlay, sources)
        if vehicle_internals:
            n = comp.outputs[vehicle_internals[0]].shape[0]
            vlay, vname, vtext = vehicle_layout(comp, vehicle_internals)
            entries = []
            for j in range(n):
                vch = self._cdr_channel(f"/vehicles/{j + 1}/{comp.name}", vname, vtext)
                rows = {
                    name: comp.outputs[name][j : j + 1] if comp.outputs[name].ndim == 1 else comp.outputs[name][j]
                    for name in vehicle_internals
                }
                entries.append(self._stage_topic(vch, vlay, rows))
            self._vehicle_msgs[comp.name] = entries

    def _stage_topic(self, ch: int, lay: cdr.CdrLayout, sources: dict[str, np.ndarray]) -> _StagedTopic:
        topic = _StagedTopic(ch, lay, sources)
        self._staged.append(topic)
        return topic

    def write_staged(self) -> None:
        """Write every staged topic's messages (the end of a step with a full table, the end of the run).

        With the writer thread the tables go to it and staging goes on in the other tables, once the
        thread has written their previous contents.
        """
        staging = self.compiled_staging
        if staging is not None:
            staging.pull()
        if self._ops is None:
            for topic in self._staged:
                topic.flush(self.writer)
        else:
            cur = self.table_set
            jobs = [topic.take() for topic in self._staged]
            self._tables_free[cur].clear()
            self._submit(lambda: self._write_blocks(jobs, cur))
            self.table_set = 1 - cur
            self._tables_free[self.table_set].wait()  # their previous contents are in the file
        self._full = False
        if staging is not None:
            staging.push()

    def _write_blocks(self, jobs: list[tuple[int, np.ndarray, int, int]], tables: int) -> None:
        try:
            for channel, stage, m, sequence in jobs:
                write_block(self.writer, channel, stage, m, sequence)
        finally:
            self._tables_free[tables].set()

    # --- the writer thread ----------------------------------------------------------------------------
    def start_writer_thread(self) -> None:
        """From now on every file write (staged blocks, scene, events, the end) happens on one background
        thread, in the order of the calls, so the file's bytes are those of the synchronous log (tested).

        Pays when the caller leaves the GIL free most of the time, as the compiled loop does (its numba
        kernels release it): the log's Python work, zstd and the file writes overlap with the steps. A
        Python-bound caller would only lose to the thread switching (docs/performance.md). While it
        runs, the switch interval is :data:`WRITER_SWITCH_INTERVAL`.
        """
        if self._ops is not None:
            return
        for topic in self._staged:
            topic.add_second_table()
        self._ops = queue.Queue(maxsize=WRITER_QUEUE)
        self._thread = threading.Thread(target=self._writer_loop, name="quadfleet-log", daemon=True)
        _SWITCH_INTERVAL.acquire()  # released when the thread stops
        try:
            self._thread.start()
        except BaseException:
            _SWITCH_INTERVAL.release()
            self._ops = None
            raise

    def _writer_loop(self) -> None:
        ops = self._ops
        while True:
            op = ops.get()
            if op is None:
                return
            if self._op_error is None:
                try:
                    op()
                except BaseException as exc:  # noqa: BLE001 - raised by the caller's next call
                    self._op_error = exc
            if self._op_error is not None:  # nothing more is written: never keep the caller waiting for a table
                for ev in self._tables_free:
                    ev.set()

    def _submit(self, op) -> None:
        """Queue ``op`` for the writer thread; raise its failure once (later calls drop their work)."""
        if self._op_error is not None:
            if not self._op_error_raised:
                self._op_error_raised = True
                raise self._op_error
            return
        self._ops.put(op)

    def _stop_writer_thread(self) -> None:
        if self._ops is not None:
            self._ops.put(None)
            self._thread.join()
            self._ops = None
            _SWITCH_INTERVAL.release()

    # --- per-step logging ---------------------------------------------------------------------------
    def log_signals(self, name: str, t: float) -> None:
        """Stage the ``/signals/<name>`` message of time ``t`` (written by :meth:`end_step`)."""
        if self._signal_msgs[name].stage_message(t):
            self._full = True

    def log_vehicles(self, comp: Component, t: float) -> None:
        """Stage the ``/detail/<name>`` and ``/vehicles/<j>/<name>`` messages of time ``t`` (the second
        cadence; written by :meth:`end_step`)."""
        detail = self._detail_msgs.get(comp.name)
        if detail is not None and detail.stage_message(t):
            self._full = True
        for topic in self._vehicle_msgs.get(comp.name, ()):
            if topic.stage_message(t):
                self._full = True

    def end_step(self) -> None:
        """After a step's messages are staged: write every staged topic when one of them is full.

        Each topic stages at most one message per step, so no table overflows before this call; the
        messages of one step are never split between blocks by where in the step a table filled up.
        """
        if self._full:
            self.write_staged()

    def staged_topics(self) -> list[tuple[str, str, _StagedTopic]]:
        """(kind, component name, staged topic) of every per-step topic (the compiled loop stages into the
        same tables). Kind ``signals``: staged every ``log.every`` points; ``detail`` and ``vehicles``:
        every ``log.vehicle_every`` points."""
        out = [("signals", name, topic) for name, topic in self._signal_msgs.items()]
        out += [("detail", name, topic) for name, topic in self._detail_msgs.items()]
        out += [("vehicles", name, topic) for name, topics in self._vehicle_msgs.items() for topic in topics]
        return out

    def event(self, t: float, kind: str, message: str) -> None:
        """An ``/events`` message (``foxglove.Log``) of time ``t``: ``kind`` is started, finished, diverged, ..."""
        data = foxglove.event_message(foxglove.stamp(t, self.time_base_ns), kind, message)
        if self._ops is None:
            self._write(self._event_ch, t, data)
        else:
            self._submit(lambda: self._write(self._event_ch, t, data))

    # --- metadata and the time base -----------------------------------------------------------------
    #: the log's time base (ns since 1970 UTC): a log time is this plus the simulation time in ns
    time_base_ns = 0

    def set_start_time(self, start_time: str) -> None:
        """Put simulation time 0 at ``start_time`` (ISO 8601, :func:`foxglove.parse_start_time`) and record
        it in the ``time_base`` metadata. Call before the first message."""
        self.time_base_ns = foxglove.parse_start_time(start_time)
        self.writer.time_offset = self.time_base_ns
        self.writer.add_metadata(
            "time_base",
            {
                "start_time": start_time,
                "start_time_ns": str(self.time_base_ns),
                "definition": "log time (ns) = start_time_ns + round(t * 1e9), t the simulation time in s",
            },
        )

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (string values), e.g. the ``invocation`` (command line, overrides)."""
        self.writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # --- Foxglove 3D scene ----------------------------------------------------------------------------
    def setup_scene(self, obstacles: list[dict], n_vehicles: int, trail_length: int, vehicle_radius: float) -> None:
        """Register ``/scene``, ``/scene/static`` and ``/tf`` for ``n_vehicles`` followers (templates built on
        the first update, which also writes the obstacles to ``/scene/static``, once)."""
        self._scene_ch = self._channel("/scene", foxglove.SCENE_UPDATE_SCHEMA)
        self._static_ch = self._channel("/scene/static", foxglove.SCENE_UPDATE_SCHEMA)
        self._tf_ch = self._channel("/tf", foxglove.FRAME_TRANSFORMS_SCHEMA)
        self._obstacles = obstacles
        self._static_written = False
        # each follower's last positions, as their orjson bytes (serialised once, when they join the trail)
        self._trails: list[deque[bytes]] = [deque(maxlen=max(trail_length, 1)) for _ in range(n_vehicles)]
        self._trail_length = trail_length
        self._vehicle_diameter = max(2 * vehicle_radius, 0.3)
        self._scene_templates: tuple[bytes, list[tuple[bytes, bytes]], bytes] | None = None

    def log_scene(
        self,
        t: float,
        positions: np.ndarray,
        quaternions: np.ndarray,
        leader: np.ndarray,
        links: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """One scene update: the leader, the quadrotors and their trails (``/scene``), their frames (``/tf``).

        ``links`` (optional, with a link-failure model): the active graph ``(adjacency * link_active,
        pinning * leader_link_active)``, (N, N) and (N,); its edges (and the leader links) are drawn as
        one LINE_LIST entity ``links`` (docs/faults.md).

        The messages are filled-in templates (:func:`foxglove.template`): the constant parts are serialised
        once, each number once per call, and a trail point once when it joins the trail. Positions are
        rounded to :data:`foxglove.SCENE_POSITION_DECIMALS` decimals, rotations to
        :data:`foxglove.SCENE_ROTATION_DECIMALS`. The bytes are those of ``orjson.dumps`` of every entity
        built from scratch (tests/test_scene_bytes.py keeps that construction as the oracle).
        """
        assert self._scene_ch is not None and self._tf_ch is not None
        if self._ops is not None:  # the writer thread builds it from copies of the states
            copies = (np.array(positions), np.array(quaternions), np.array(leader))
            links = None if links is None else tuple(np.array(a) for a in links)
            self._submit(lambda: self._scene_now(t, *copies, links))
            return
        self._scene_now(t, positions, quaternions, leader, links)

    def _scene_now(self, t: float, positions: np.ndarray, quaternions: np.ndarray, leader: np.ndarray, links) -> None:
        leader_entity, quads, links_template = self._scene_parts()
        dumps = orjson.dumps
        when = foxglove.stamp(t, self.time_base_ns)
        if not self._static_written:
            self._write(self._static_ch, t, foxglove.static_scene(self._obstacles, when))
            self._static_written = True
        stamp = dumps(when)
        pos_digits, rot_digits = foxglove.SCENE_POSITION_DECIMALS, foxglove.SCENE_ROTATION_DECIMALS
        lp = [round(float(v), pos_digits) for v in np.asarray(leader).reshape(-1)[:3].tolist()]
        leader_at = dumps({"x": lp[0], "y": lp[1], "z": lp[2]})
        entities = [leader_entity % (stamp, leader_at)]
        transforms = [foxglove.ROOT_TRANSFORM_TEMPLATE % stamp]
        trail = self._trail_length > 1
        centres = []
        for j, (p, q) in enumerate(zip(positions.tolist(), quaternions.tolist())):
            p = [round(v, pos_digits) for v in p]
            point = dumps({"x": p[0], "y": p[1], "z": p[2]})
            self._trails[j].append(point)
            centres.append(point)
            label = dumps({"x": p[0], "y": p[1], "z": round(p[2] - 0.5, pos_digits)})  # 0.5 m above (NED z up is -)
            entity, tf = quads[j]
            holes = (stamp, point, b",".join(self._trails[j]), label) if trail else (stamp, point, label)
            entities.append(entity % holes)
            # R(Q) maps ned to body; the body-to-ned rotation R(Q)^T is the Hamilton quaternion (q, eta).
            q = [round(v, rot_digits) for v in q]
            transforms.append(tf % (stamp, point, dumps({"x": q[0], "y": q[1], "z": q[2], "w": q[3]})))
        if links is not None:
            entities.append(links_template % (stamp, foxglove.link_points(centres, leader_at, *links)))
        self._write(self._tf_ch, t, foxglove.TRANSFORMS_TEMPLATE % b",".join(transforms))
        self._write(self._scene_ch, t, foxglove.SCENE_TEMPLATE % b",".join(entities))

    def _scene_parts(self) -> tuple[bytes, list[tuple[bytes, bytes]], bytes]:
        """The scene's templates: the leader, each follower's entity and transform, the links.

        Built on first use (the followers' colours, labels and sizes are fixed).
        """
        if self._scene_templates is None:
            trail = self._trail_length > 1
            quads = [foxglove.quad_templates(j, self._vehicle_diameter, trail) for j in range(len(self._trails))]
            self._scene_templates = (foxglove.leader_template(), quads, foxglove.links_template())
        return self._scene_templates

    # --- closing ------------------------------------------------------------------------------------
    def finish(self, status: str, reason: str, t_end: float, extra: dict[str, str] | None = None) -> None:
        """Write the final ``run`` metadata and the MCAP footer; safe to call once."""
        if self.finished:
            return
        meta = {"status": status, "reason": reason, "t_end": repr(float(t_end))}
        meta.update(extra or {})
        try:
            if self._ops is not None and self._op_error is None:
                self.write_staged()
                self._submit(lambda: self._finish_file(meta))
            elif self._op_error is None:
                self.write_staged()
                self._finish_file(meta)
            self._stop_writer_thread()
            self._raise_writer_error()
        finally:
            self._stop_writer_thread()
            self._fh.close()
            self.finished = True

    def discard(self) -> None:
        """Close and delete the file without finishing it (the run turned out to be bad input)."""
        if self.finished:
            return
        self._op_error = self._op_error or RuntimeError("discarded")  # the writer thread writes nothing more
        self._op_error_raised = True
        self._stop_writer_thread()
        self._fh.close()
        if self.path.is_symlink():  # written through: leave the link, empty what this run wrote there
            open(self.path, "wb").close()
        else:
            self.path.unlink(missing_ok=True)
        self.finished = True

    def _finish_file(self, meta: dict[str, str]) -> None:
        self.writer.add_metadata("run", meta)
        self.writer.finish()

    def _raise_writer_error(self) -> None:
        if self._op_error is not None and not self._op_error_raised:
            self._op_error_raised = True
            raise self._op_error
