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
import queue
import sys
import threading
from collections import deque
from pathlib import Path

import numpy as np
import orjson

from quadfleet.components.interface import Component, Variable
from quadfleet.errors import OutputError
from quadfleet.files import AtomicOutput, check_destination
from quadfleet.runlog import cdr, foxglove
from quadfleet.runlog.writer import FastMcapWriter, error_tail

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
#: zstd level of the log's chunks. Level 1 compresses the compact 75 s paper-sim1 log to 40 MB (level 3:
#: 37 MB) at about twice the speed; the difference shows where the data hardly compress, as with sensing
#: noise (paper-sim1 with noise on every signal: 116 MB at level 1, 109 MB at level 3, the run ~25 % faster
#: at level 1). Readers need nothing: the level is not part of the format.
ZSTD_LEVEL = 1
#: the interpreter's switch interval while the writer thread runs (Python's default is 5 ms). The main
#: thread returning from a kernel waits for the GIL until the writer thread yields it, up to this long.
#: Measured (30 s paper-sim1 runs, in-process, interleaved, best/median of 7): 5 ms 0.530/0.630 s,
#: 0.5 ms 0.514/0.638, 0.2 ms 0.445/0.549, 0.1 ms 0.523/0.581
WRITER_SWITCH_INTERVAL = 0.0002
#: how many complete units back (chunks, metadata) a failed log may be cut to fit its end
ERROR_TAIL_ATTEMPTS = 8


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


class StagedTopic:
    """One CDR topic of per-step messages: its channel, layout and the source arrays of its fields.

    A message is one row of a staging table: the label time, then the fields as 8-byte words in layout
    order. The sources are live views of component outputs (written in place, by contract). The rows are
    filled by the step loop (``quadfleet.cosim.steploop.stage_step``, from the plan ``cosim.recording``
    derives from :attr:`sources`); :meth:`RunLog.write_staged` writes them. ``tables`` are the topic's
    two staging tables (views of the plan's buffers; the second for the writer thread).
    """

    def __init__(self, channel: int, lay: cdr.CdrLayout, sources: dict[str, np.ndarray], component: str, kind: str):
        if lay.size % 8 or any(np.dtype(f.dtype).itemsize != 8 for f in lay.fields):
            raise ValueError("staged CDR topics hold 8-byte fields only (float64, int64)")
        if not (lay.fields and lay.fields[0].name == "t" and lay.fields[0].offset == 0):
            raise ValueError("a staged CDR topic starts with its time field 't'")
        self.channel = channel
        self.layout = lay
        self.component = component
        self.kind = kind  # "signals", "detail" or "vehicles": the cadence (RunLog.staged_topics)
        self.width = lay.size // 8
        self.sequence = 0
        self.tables: list[np.ndarray] = []
        #: per field after ``t``, in layout order: the source as a flat view (int64 fields as their bits)
        self.sources: list[np.ndarray] = []
        for f in lay.fields[1:]:
            flat = np.asarray(sources[f.name]).reshape(-1)
            if not np.shares_memory(flat, sources[f.name]):
                raise ValueError(f"log source '{f.name}' is not a view of its array (not contiguous)")
            self.sources.append(flat)


def write_block(writer: FastMcapWriter, channel: int, stage: np.ndarray, m: int, sequence: int) -> None:
    """Write the first ``m`` rows of a staging table as one block; log times are the ``t`` fields in whole ns.

    ``np.rint`` rounds half to even exactly as ``round`` does, so the times are ``foxglove.log_time_ns(t)``.
    """
    if not m:
        return
    times = np.rint(stage[:m, 0] * 1e9).astype(np.int64)
    payloads = stage[:m].view(np.uint8)  # the words' bytes, after the CDR header
    writer.add_message_block(channel, times, payloads, sequence, prefix=cdr.ENCAPSULATION)


class RunLog:
    """Writes one run's MCAP file. Always call :meth:`finish` or :meth:`discard` (the runner does, on every
    exit path).

    The file is written as ``<path>.<pid>.partial`` beside ``path`` (:class:`quadfleet.files.AtomicOutput`)
    and moved over ``path`` by :meth:`finish`, so an earlier file at ``path`` survives every failure
    before that and a reader never sees a mix of two runs. A process killed with SIGKILL leaves the
    partial file (readable up to its last complete chunk). An OS error while writing (no space, the
    file-size limit) makes :meth:`finish` cut the file back to its last complete record and end it
    there with status ``output_error`` (:meth:`_finish_after_error`). Bad destinations and OS errors
    at opening raise :class:`~quadfleet.errors.OutputError` before anything is written.
    """

    def __init__(self, path: str | Path, scenario_toml: str, software: dict[str, str]):
        self.path = Path(path)
        self._fh = AtomicOutput(check_destination(self.path), str(path), "--output")
        try:
            self.writer = FastMcapWriter(self._fh, chunk_size=CHUNK_BYTES, compression_level=ZSTD_LEVEL)
            self.writer.start(profile="", library="quadfleet")
            self.writer.add_metadata("scenario", {"toml": scenario_toml})
            self.writer.add_metadata("software", dict(software))
            self._fh.flush()  # a destination that cannot take even this fails here, before the run
        except BaseException:
            self._fh.discard()
            raise
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._signal_msgs: dict[str, StagedTopic] = {}
        self._vehicle_msgs: dict[str, list[StagedTopic]] = {}
        self._detail_msgs: dict[str, StagedTopic] = {}
        self._staged: list[StagedTopic] = []
        #: the staged topics' row counts (owned by the step loop's staging plan, ``cosim.recording``)
        self.staging_counts: np.ndarray | None = None
        self._ops: queue.Queue | None = None  # the writer thread's work (start_writer_thread)
        self._op_error: BaseException | None = None
        self._op_error_raised = False
        self.table_set = 0  # which of each topic's two staging tables is filling (writer thread)
        self._tables_free = [threading.Event(), threading.Event()]
        for ev in self._tables_free:
            ev.set()
        self._seq = 0
        self._event_ch = self._channel("/events", foxglove.EVENT_SCHEMA)
        self._scene_ch: int | None = None
        self._tf_ch: int | None = None
        self.finished = False
        #: (status, reason) the file was finished with (None until then, or if it could not be finished)
        self.ended: tuple[str, str] | None = None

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
        sources = {v.name: comp.outputs[v.name] for v in chosen}
        self._signal_msgs[comp.name] = self._stage_topic(ch, lay, sources, comp.name, "signals")
        if detail:
            dlay, dname, dtext = signals_layout(comp, everything, "Detail")
            dch = self._cdr_channel(f"/detail/{comp.name}", dname, dtext)
            every_output = {v.name: comp.outputs[v.name] for v in everything}
            self._detail_msgs[comp.name] = self._stage_topic(dch, dlay, every_output, comp.name, "detail")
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
                entries.append(self._stage_topic(vch, vlay, rows, comp.name, "vehicles"))
            self._vehicle_msgs[comp.name] = entries

    def _stage_topic(
        self, ch: int, lay: cdr.CdrLayout, sources: dict[str, np.ndarray], component: str, kind: str
    ) -> StagedTopic:
        topic = StagedTopic(ch, lay, sources, component, kind)
        self._staged.append(topic)
        return topic

    def write_staged(self, counts: np.ndarray) -> int:
        """Write the first ``counts[i]`` rows of every staged topic ``i``'s current table and reset the
        counts; return the table set to stage into next (the other one while the writer thread runs).

        With the writer thread the tables go to it and staging goes on in the other tables, once the
        thread has written their previous contents.
        """
        cur = self.table_set
        jobs = []
        for i, topic in enumerate(self._staged):
            m = int(counts[i])
            jobs.append((topic.channel, topic.tables[cur], m, topic.sequence))
            topic.sequence += m
        counts[:] = 0
        if self._ops is None:
            self._write_blocks(jobs, cur)
            return cur
        self._tables_free[cur].clear()
        self._submit(lambda: self._write_blocks(jobs, cur))
        self.table_set = 1 - cur
        self._tables_free[self.table_set].wait()  # their previous contents are in the file
        return self.table_set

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
    def _write_remaining(self) -> None:
        """The rows staged since the last write (the end of the run)."""
        if self.staging_counts is not None:
            self.write_staged(self.staging_counts)

    def staged_topics(self) -> list[StagedTopic]:
        """Every per-step topic, in registration order (the order of the counts of :meth:`write_staged`).

        A topic's ``kind`` says its cadence: ``signals`` every ``log.every`` points, ``detail`` and
        ``vehicles`` every ``log.vehicle_every`` points."""
        return list(self._staged)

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
    def flush(self) -> None:
        """Hand what is buffered to the file (OutputError if it cannot take it)."""
        if self._ops is None:
            self._fh.flush()

    @property
    def partial_path(self) -> Path:
        """Where the file is while it is written (and stays if it cannot be finished)."""
        return self._fh.temp

    def finish(self, status: str, reason: str, t_end: float, extra: dict[str, str] | None = None) -> tuple[str, str]:
        """Write the final ``run`` metadata and the MCAP footer, then move the file to :attr:`path`.

        Returns the (status, reason) the log was finished with: an OS error on the way (now, or earlier
        in the run) turns them into ``output_error`` and the reason (:meth:`_finish_after_error`). Raises
        :class:`OutputError` if even that end cannot be written (the partial file stays where it is,
        named in the message) or the finished file cannot be moved into place. Safe to call once.
        """
        if self.finished:
            if self.ended is None:
                raise OutputError(str(self.path), "the log could not be finished")
            return self.ended
        meta = {"status": status, "reason": reason, "t_end": repr(float(t_end))}
        meta.update(extra or {})
        try:
            try:
                if self._ops is not None and self._op_error is None:
                    self._write_remaining()
                    self._submit(lambda: self._finish_file(meta))
                elif self._op_error is None:
                    self._write_remaining()
                    self._finish_file(meta)
                self._stop_writer_thread()
                if not isinstance(self._op_error, OutputError):
                    self._raise_writer_error()
            except OutputError:
                pass  # recorded by the file: finished below as far as it was written
            if self._fh.failed:
                self._stop_writer_thread()
                meta = self._finish_after_error(meta)
        except BaseException:
            self._stop_writer_thread()
            self._fh.keep_partial()
            self.finished = True
            raise
        self.finished = True
        self.ended = (meta["status"], meta["reason"])
        self._fh.commit()
        return self.ended

    def _finish_after_error(self, meta: dict[str, str]) -> dict[str, str]:
        """End a file whose writing failed: cut it back to the last complete record that is on disk and
        write the ``run`` metadata (status ``output_error``, the OS error as the reason), Data End and a
        Footer there (``writer.error_tail``). If that does not fit (no space left even for it), cut one
        more unit back and try again. Returns the metadata written; raises the file's OutputError if
        nothing could be written (the file then ends at its last complete record, without footer).
        """
        error = self._fh.error
        assert error is not None
        if meta.get("status") != "output_error":
            why = f"the log could not be written: {error.reason}"
            meta = {**meta, "status": "output_error", "reason": why}
        tail = error_tail("run", meta)
        on_disk = [b for b in self.writer.boundaries if b <= self._fh.written]
        for cut in reversed(on_disk[-ERROR_TAIL_ATTEMPTS:]):
            try:
                self._fh.write_at(cut, tail)
            except OSError:
                continue
            self._fh.error = None  # the file is whole again: ends at the run record
            return meta
        if self.writer.chunks_written == 0:  # nothing of the run reached the file: no partial log to keep
            self._fh.discard()
            raise error
        try:
            self._fh.truncate(on_disk[-1] if on_disk else 0)
        except OSError:
            pass
        raise error

    def discard(self) -> None:
        """Close and delete the file without finishing it (bad input, or stopped before the first step):
        an earlier file at :attr:`path` is untouched."""
        if self.finished:
            return
        self._op_error = self._op_error or RuntimeError("discarded")  # the writer thread writes nothing more
        self._op_error_raised = True
        self._stop_writer_thread()
        self._fh.discard()
        self.finished = True

    def _finish_file(self, meta: dict[str, str]) -> None:
        self.writer.add_metadata("run", meta)
        self.writer.finish()

    def _raise_writer_error(self) -> None:
        if self._op_error is not None and not self._op_error_raised:
            self._op_error_raised = True
            raise self._op_error
