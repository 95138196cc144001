"""Read a quadfleet run log (MCAP, docs/architecture.md "Log layout") into numpy time series.

Only the topics and fields a caller asks for are decoded. The ``/signals`` and ``/vehicles`` topics are
fixed-layout CDR messages (``cosim/cdr.py``): the layout comes from the channel's ``ros2msg`` schema, and
each chunk's messages of a topic are gathered and viewed as one structured array (no per-message
Python). A message of the wrong size or encapsulation ends the topic there, with a warning.

Logs from writers that used JSON messages (quadfleet before the CDR change, or any JSON writer) are read
too: each wanted field's text is cut out of the message (``"name":`` up to the closing bracket of its
nesting depth, learnt from the first message) and the texts of all messages are parsed in one orjson
call per field. A message that does not have the expected layout is parsed in full instead, so any
valid JSON writer is read correctly, only slower. ``null`` (orjson's NaN/inf) becomes NaN.

Times come from the records' log times (ns), which the writer sets to the log's time base (the
``time_base`` metadata, ``start_time_ns``; 0 in logs written before it) plus the message's ``t`` field:
the time the values refer to (plant, leader: end of the step; controllers: the sample time t_k). The
series hold the simulation times (the base subtracted).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import tomllib

from quadfleet.errors import QuadfleetError
from quadfleet.runlog import cdr
from quadfleet.runlog.scanner import DECOMPRESS_THREADS, ChannelInfo, DamagedRecord, McapScanner, NotMcapError

SIGNALS_PLANT = "/signals/plant"
SIGNALS_LEADER = "/signals/leader"
SIGNALS_OUTER = "/signals/outer"
SIGNALS_INNER = "/signals/inner"
EVENTS = "/events"


class LogFormatError(QuadfleetError):
    """The file is not a readable quadfleet log (not MCAP, or a needed topic or record is missing)."""


@dataclass
class Series:
    """One topic's decoded fields: ``t`` (T,) in s and ``fields[name]`` (T, *shape)."""

    topic: str
    t_ns: np.ndarray
    fields: dict[str, np.ndarray]

    @property
    def t(self) -> np.ndarray:
        return self.t_ns / 1e9

    def __len__(self) -> int:
        return len(self.t_ns)

    def __contains__(self, name: str) -> bool:
        return name in self.fields

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]


@dataclass
class LogData:
    """Everything :func:`read_log` decoded from one file."""

    path: Path
    metadata: dict[str, dict[str, str]]
    scenario: dict[str, Any] | None
    series: dict[str, Series]
    messages: dict[str, list[dict]]
    topics: dict[str, ChannelInfo]
    complete: bool
    warnings: list[str] = field(default_factory=list)
    #: messages per streamed topic (:func:`stream_log`; empty for :func:`read_log`, see ``series``)
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def run(self) -> dict[str, str] | None:
        """The ``run`` metadata (status, reason, t_end); ``None`` if the writer never finished the log."""
        return self.metadata.get("run")

    def require(self, topic: str, *names: str) -> Series:
        """The series of ``topic`` with the given fields, or :class:`LogFormatError` naming what is missing.

        Without a message of ``topic`` the error says why: the log is incomplete (cut or damaged: its
        channels are declared at the start, so a file cut before the first complete chunk names the topic
        but holds none of its messages), the topic is declared but empty, or the log does not have it.
        """
        if topic not in self.series or len(self.series[topic]) == 0:
            if not self.complete:
                where = f": {_cut_detail(self.warnings)}" if self.warnings else ""
                raise LogFormatError(
                    f"{self.path}: the log was cut or damaged (incomplete{where}) before any '{topic}' message "
                    "could be read; nothing to analyse"
                )
            if topic in self.topics:
                run = self.run or {}
                if run.get("status", "completed") != "completed":
                    raise LogFormatError(
                        f"{self.path}: the run stopped before any '{topic}' message was written "
                        f"({run.get('status')}: {run.get('reason', '')}); nothing to analyse"
                    )
                raise LogFormatError(f"{self.path}: the topic '{topic}' is in the log but has no messages")
            have = ", ".join(sorted(t for t in self.topics if t.startswith("/signals/"))) or "none"
            raise LogFormatError(f"{self.path}: no '{topic}' messages (signal topics in the log: {have})")
        s = self.series[topic]
        missing = [n for n in names if n not in s.fields]
        if missing:
            raise LogFormatError(f"{self.path}: topic '{topic}' has no field(s) {', '.join(missing)}")
        return s


def _cut_detail(warnings: list[str]) -> str:
    """The reader's first warning (where the file stops) without its "analysing what was read" tail."""
    text = warnings[0]
    for tail in (": analysing what was read", ", analysing what was read", "; stopped reading there"):
        text = text.removesuffix(tail)
    return text


# --- per-channel sinks ----------------------------------------------------------------------------------


#: parse the collected field texts every this many messages (keeps the temporaries small and reused)
FLUSH_EVERY = 512


class _FieldExtractor:
    """Cuts the wanted fields' JSON text out of one topic's messages and parses it in blocks."""

    def __init__(self, topic: str, names: Iterable[str]):
        self.topic = topic
        self.wanted = list(dict.fromkeys(names))
        self.times: list[int] = []
        self.shapes: dict[str, tuple[int, ...]] | None = None
        # per field: (name, key bytes, len(key), end marker, len(marker))
        self.plan: list[tuple[str, bytes, int, bytes, int]] = []
        self.pending: dict[str, list[bytes]] = {}
        self.blocks: dict[str, list[np.ndarray]] = {}
        self.n_pending = 0

    def _learn(self, msg: dict) -> None:
        """Shapes and end markers from the first message; fields it lacks are not extracted."""
        self.shapes = {}
        for name in self.wanted:
            if name not in msg:
                continue
            try:
                shape = np.shape(np.array(msg[name], dtype=float))
            except (TypeError, ValueError):
                raise LogFormatError(f"'{self.topic}' field '{name}' is not a numeric array") from None
            self.shapes[name] = shape
            self.pending[name] = []
            self.blocks[name] = []
            key = orjson.dumps(name) + b":"
            marker = b"]" * len(shape)
            self.plan.append((name, key, len(key), marker, len(marker)))

    def _decode(self, data: bytes, start: int, end: int) -> dict[str, bytes]:
        """Slow path: parse one whole message and re-serialise the wanted fields."""
        try:
            msg = orjson.loads(data[start:end])
        except orjson.JSONDecodeError as exc:
            raise DamagedRecord(f"a '{self.topic}' message is not valid JSON ({exc})") from None
        if not isinstance(msg, dict):
            raise DamagedRecord(f"a '{self.topic}' message is not a JSON object")
        if self.shapes is None:
            self._learn(msg)
        out = {}
        for name in self.pending:
            if name not in msg:
                raise DamagedRecord(f"a '{self.topic}' message lacks the field '{name}'")
            out[name] = orjson.dumps(msg[name])
        return out

    def __call__(self, data: bytes, start: int, end: int, log_time: int) -> None:
        self.extend(data, [start], [end], [log_time])

    def extend(self, data: bytes, starts: list[int], ends: list[int], log_times: list[int]) -> None:
        """Cut the wanted fields out of the messages ``data[starts[k]:ends[k]]`` (field by field).

        A message whose layout the fast path does not recognise is parsed in full; one that is not
        valid JSON raises :class:`DamagedRecord` after the messages before it were kept.
        """
        if not starts:
            return
        if self.shapes is None:  # the first message: learn the layout from it
            first = self._decode(data, starts[0], ends[0])
            self._commit({k: [v] for k, v in first.items()}, log_times[:1])
            starts, ends, log_times = starts[1:], ends[1:], log_times[1:]
            if not starts:
                return
        find = data.find
        bad: set[int] = set()
        cut: dict[str, list[bytes]] = {}
        # list comprehensions (one C-level find per field and message) rather than a loop with branches:
        # this is the hot path of ``quadfleet analyze`` (about 750,000 fields in a 75 s run)
        for name, key, klen, marker, mlen in self.plan:
            ii = [find(key, s, e) + klen for s, e in zip(starts, ends)]  # value starts; klen - 1 = not found
            if mlen:
                jj = [find(marker, i, e) + mlen for i, e in zip(ii, ends)]  # value ends; mlen - 1 = not found
                try:
                    heads = bytes([data[i] for i in ii])
                except IndexError:  # a key at the very end of the data: only in damaged files
                    heads = b""
                if min(ii) < klen or min(jj) < mlen or heads.count(91) != len(ii):  # 91 = "["
                    bad.update(
                        k
                        for k, (i, j, e) in enumerate(zip(ii, jj, ends))
                        if i < klen or j < mlen or i >= e or data[i] != 91
                    )
            else:  # a scalar ends at "," or at the closing brace
                jj = [find(b",", i, e) for i, e in zip(ii, ends)]
                jj = [j if j >= 0 else e - 1 for j, e in zip(jj, ends)]
                if min(ii) < klen:
                    bad.update(k for k, i in enumerate(ii) if i < klen)
            cut[name] = [data[i:j] for i, j in zip(ii, jj)]
        good = len(starts)
        error: DamagedRecord | None = None
        for k in sorted(bad):
            try:
                values = self._decode(data, starts[k], ends[k])
            except DamagedRecord as exc:
                good, error = k, exc
                break
            for name, text in values.items():
                cut[name][k] = text
        self._commit({name: texts[:good] for name, texts in cut.items()}, log_times[:good])
        if error is not None:
            raise error

    def _commit(self, texts: dict[str, list[bytes]], log_times: list[int]) -> None:
        for name, t in texts.items():
            self.pending[name].extend(t)
        self.times.extend(log_times)
        self.n_pending += len(log_times)
        if self.n_pending >= FLUSH_EVERY:
            self._flush()

    def _flush(self) -> None:
        """Parse the pending texts into array blocks. A value that is not numeric, or changes shape (a
        damaged message in a file without CRCs), ends the topic before that message (DamagedRecord)."""
        parsed: dict[str, np.ndarray] = {}
        first_bad: _BadValue | None = None
        for name, texts in self.pending.items():
            try:
                parsed[name] = _parse_pieces(self.topic, name, texts, self.shapes[name])
            except _BadValue as exc:
                if first_bad is None or exc.index < first_bad.index:
                    first_bad = exc
        if first_bad is not None:
            k = first_bad.index
            parsed = {
                name: _parse_pieces(self.topic, name, texts[:k], self.shapes[name])
                for name, texts in self.pending.items()
            }
            del self.times[len(self.times) - (self.n_pending - k) :]
        for name, block in parsed.items():
            self.blocks[name].append(block)
            self.pending[name] = []
        self.n_pending = 0
        if first_bad is not None:
            raise DamagedRecord(first_bad.reason)

    def series(self) -> Series:
        """The decoded series; ``self.warning`` says why it ends early if its last block was damaged."""
        self.warning: str | None = None
        if self.shapes is not None:
            try:
                self._flush()
            except DamagedRecord as exc:
                self.warning = f"{exc}; the topic ends there"
        t_ns = np.array(self.times, dtype=np.int64)
        fields = {name: np.concatenate(blocks) for name, blocks in self.blocks.items()}
        if len(t_ns) > 1 and np.any(np.diff(t_ns) < 0):  # messages written out of time order
            order = np.argsort(t_ns, kind="stable")
            t_ns = t_ns[order]
            fields = {k: v[order] for k, v in fields.items()}
        return Series(self.topic, t_ns, fields)


class _BadValue(Exception):
    """Message ``index`` of a block has a value that is not numeric or not of the field's shape."""

    def __init__(self, index: int, reason: str):
        super().__init__(reason)
        self.index = index
        self.reason = reason


def _parse_pieces(topic: str, name: str, pieces: list[bytes], shape: tuple[int, ...]) -> np.ndarray:
    """The JSON texts of one field in every message -> array (T, *shape), one orjson call."""
    n = len(pieces)
    size = int(np.prod(shape)) if shape else 1
    if n == 0:
        return np.zeros((0,) + shape)
    blob = b",".join(pieces)
    if shape:
        blob = blob.translate(None, b"[]")
    try:
        flat = np.array(orjson.loads(b"[" + blob + b"]"), dtype=float)
    except (orjson.JSONDecodeError, TypeError, ValueError):
        flat = None
    if flat is None or flat.ndim != 1 or flat.size != n * size:
        # slower check that names the offending message (ragged arrays, strings, ...)
        rows = []
        for k, p in enumerate(pieces):
            try:
                row = np.array(orjson.loads(p), dtype=float)
            except (orjson.JSONDecodeError, TypeError, ValueError):
                raise _BadValue(k, f"a '{topic}' message has a non-numeric '{name}'") from None
            if row.shape != shape:
                raise _BadValue(k, f"a '{topic}' message has '{name}' of shape {row.shape}, not {shape}")
            rows.append(row)
        return np.array(rows, dtype=float)
    return flat.reshape((n,) + shape)


class _CdrStream:
    """Decodes the wanted fields of one CDR topic, per chunk (one gather and one structured view), and
    hands each block to ``consumer(t_ns (M,), {name: (M, *shape)})`` as it is read."""

    def __init__(self, topic: str, names: Iterable[str], lay: cdr.CdrLayout, consumer=None):
        self.topic = topic
        self.layout = lay
        have = {f.name for f in lay.fields}
        self.wanted = [n for n in dict.fromkeys(names) if n in have]  # fields it lacks are not extracted
        self.size = cdr.HEADER + lay.size
        self.consumer = consumer
        self.count = 0
        self.warning: str | None = None

    def __call__(self, data: bytes, start: int, end: int, log_time: int) -> None:
        self.extend(data, [start], [end], [log_time])

    def extend(self, data: bytes, starts: list[int], ends: list[int], log_times: list[int]) -> None:
        """Decode the messages ``data[starts[k]:ends[k]]``; a malformed one raises :class:`DamagedRecord`
        after the messages before it were handed on."""
        if not starts:
            return
        s = np.asarray(starts, dtype=np.int64)
        e = np.asarray(ends, dtype=np.int64)
        good = len(s)
        reason = None
        wrong = np.flatnonzero(e - s != self.size)
        if len(wrong):
            good = int(wrong[0])
            reason = f"a '{self.topic}' message has {int(e[good] - s[good])} bytes, its schema needs {self.size}"
        raw = np.frombuffer(data, dtype=np.uint8)
        head = raw[s[:good]] if good else raw[:0]
        enc = raw[s[:good] + 1] if good else raw[:0]
        bad = np.flatnonzero((head != 0) | (enc != 1))
        if len(bad):
            good = int(bad[0])
            reason = f"a '{self.topic}' message is not little-endian CDR"
        if good:
            values = cdr.decode_fields(self.layout, data, s[:good], self.wanted)
            self.count += good
            self.take(np.asarray(log_times[:good], dtype=np.int64), values)
        if reason is not None:
            raise DamagedRecord(reason)

    def take(self, t_ns: np.ndarray, values: dict[str, np.ndarray]) -> None:
        self.consumer(t_ns, values)


class _CdrExtractor(_CdrStream):
    """:class:`_CdrStream` that keeps every block and joins them into a :class:`Series`."""

    def __init__(self, topic: str, names: Iterable[str], lay: cdr.CdrLayout):
        super().__init__(topic, names, lay)
        self.times: list[np.ndarray] = []
        self.blocks: dict[str, list[np.ndarray]] = {n: [] for n in self.wanted}

    def take(self, t_ns: np.ndarray, values: dict[str, np.ndarray]) -> None:
        for name in self.wanted:
            self.blocks[name].append(values[name])
        self.times.append(t_ns)

    def series(self) -> Series:
        t_ns = np.concatenate(self.times) if self.times else np.zeros(0, dtype=np.int64)
        fields = {}
        for name in self.wanted:
            f = self.layout.field(name)
            blocks = self.blocks[name]
            arr = np.concatenate(blocks) if blocks else np.zeros((0,) + f.shape, dtype=f.dtype)
            fields[name] = arr.astype(float) if f.dtype != "float64" else arr
        if len(t_ns) > 1 and np.any(np.diff(t_ns) < 0):  # messages written out of time order
            order = np.argsort(t_ns, kind="stable")
            t_ns = t_ns[order]
            fields = {k: v[order] for k, v in fields.items()}
        return Series(self.topic, t_ns, fields)


class _MessageCollector:
    """Keeps whole decoded messages (small topics such as ``/events``)."""

    def __init__(self, topic: str):
        self.topic = topic
        self.messages: list[dict] = []

    def __call__(self, data: bytes, start: int, end: int, log_time: int) -> None:
        try:
            msg = orjson.loads(data[start:end])
        except orjson.JSONDecodeError as exc:
            raise DamagedRecord(f"a '{self.topic}' message is not valid JSON ({exc})") from None
        self.messages.append(msg)

    def extend(self, data: bytes, starts: list[int], ends: list[int], log_times: list[int]) -> None:
        for s, e, t in zip(starts, ends, log_times):
            self(data, s, e, t)


def time_base_ns(metadata: Mapping[str, Mapping[str, str]]) -> int:
    """The log time of simulation time 0 (ns): the ``time_base`` metadata's ``start_time_ns``, else 0."""
    try:
        return int(metadata.get("time_base", {}).get("start_time_ns", 0))
    except (TypeError, ValueError):
        return 0


# --- the entry point ------------------------------------------------------------------------------------


def read_log(
    path: str | Path,
    fields: Mapping[str, Iterable[str]],
    collect: Iterable[str] = (EVENTS,),
    threads: int = DECOMPRESS_THREADS,
) -> LogData:
    """Decode ``fields[topic]`` of every topic asked for and the whole messages of ``collect``.

    ``threads``: decompression threads (:class:`~quadfleet.runlog.scanner.McapScanner`; 0: none).

    Raises :class:`LogFormatError` if the file is missing or not MCAP. A truncated or damaged file is
    read up to the first unreadable record; :attr:`LogData.warnings` says where it stopped.
    Topics a log does not have are simply absent from :attr:`LogData.series` (see :meth:`LogData.require`).
    """
    path = _input_file(path)
    extractors: dict[str, _FieldExtractor | _CdrExtractor] = {}
    collectors: dict[str, _MessageCollector] = {}
    collect = set(collect)
    schema_warnings: list[str] = []

    def select(ch: ChannelInfo):
        if ch.message_encoding == "cdr" and ch.schema_encoding == "ros2msg":
            if ch.topic in fields and ch.topic not in extractors:
                try:
                    lay = cdr.parse_ros2msg(ch.schema_data.decode("utf-8", "replace"))
                except cdr.CdrSchemaError as exc:
                    schema_warnings.append(f"topic '{ch.topic}': schema not readable ({exc}); skipped")
                    return None
                extractors[ch.topic] = _CdrExtractor(ch.topic, fields[ch.topic], lay)
                return extractors[ch.topic]
            return None
        if ch.message_encoding != "json":
            return None
        if ch.topic in fields and ch.topic not in extractors:
            extractors[ch.topic] = _FieldExtractor(ch.topic, fields[ch.topic])
            return extractors[ch.topic]
        if ch.topic in collect and ch.topic not in collectors:
            collectors[ch.topic] = _MessageCollector(ch.topic)
            return collectors[ch.topic]
        return None

    try:
        res = McapScanner(path, select, threads).scan()
    except NotMcapError as exc:
        raise LogFormatError(str(exc)) from None
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read ({exc})") from None
    warnings = list(res.warnings) + schema_warnings
    scenario = _scenario(res.metadata, warnings)
    series = {topic: ex.series() for topic, ex in extractors.items()}
    base = time_base_ns(res.metadata)
    if base:
        for s in series.values():
            s.t_ns -= base
    warnings += [ex.warning for ex in extractors.values() if ex.warning]
    return LogData(
        path=path,
        metadata=res.metadata,
        scenario=scenario,
        series=series,
        messages={topic: c.messages for topic, c in collectors.items()},
        topics={ch.topic: ch for ch in res.channels.values()},
        complete=res.complete,
        warnings=warnings,
    )


class NotStreamable(LogFormatError):
    """The log cannot be read in one streaming pass (a JSON topic, messages out of time order, metadata
    after the data): the caller reads it whole instead (:func:`read_log`)."""


def stream_log(
    path: str | Path,
    streams: Mapping[str, tuple[Iterable[str], Any]],
    collect: Iterable[str] = (EVENTS,),
    threads: int = DECOMPRESS_THREADS,
    on_scan: Any = None,
) -> LogData:
    """One pass over a log handing each block of ``streams[topic] = (fields, consumer)`` to its consumer
    (``consumer(t_ns, {field: array})``, blocks in file order) instead of keeping the series.

    ``on_scan(result)`` is called with the scanner's live :class:`ScanResult` before the pass (a
    consumer may read the metadata met so far). The consumers get simulation times, as the series of
    :func:`read_log` hold them: the time base (``time_base`` metadata, written before the data) is
    subtracted. The returned :class:`LogData` has no ``series``; its ``counts`` give the messages each
    streamed topic had. Raises :class:`NotStreamable` if a streamed topic is not CDR or the time base
    comes after the data, and :class:`LogFormatError` as :func:`read_log` does.
    """
    path = _input_file(path)
    sinks: dict[str, _CdrStream] = {}
    collectors: dict[str, _MessageCollector] = {}
    collect = set(collect)
    schema_warnings: list[str] = []
    based: list[int] = []  # the time base the first streamed block met (the metadata read before it)

    def simulation_times(consumer):
        def take(t_ns: np.ndarray, values: dict[str, np.ndarray]) -> None:
            if not based:
                based.append(time_base_ns(scanner.result.metadata))
            consumer(t_ns - based[0] if based[0] else t_ns, values)

        return take

    def select(ch: ChannelInfo):
        if ch.topic in streams and ch.topic not in sinks:
            if ch.message_encoding != "cdr" or ch.schema_encoding != "ros2msg":
                raise NotStreamable(f"{path}: topic '{ch.topic}' is {ch.message_encoding}, not CDR")
            try:
                lay = cdr.parse_ros2msg(ch.schema_data.decode("utf-8", "replace"))
            except cdr.CdrSchemaError as exc:
                schema_warnings.append(f"topic '{ch.topic}': schema not readable ({exc}); skipped")
                return None
            names, consumer = streams[ch.topic]
            sinks[ch.topic] = _CdrStream(ch.topic, names, lay, simulation_times(consumer))
            return sinks[ch.topic]
        if ch.message_encoding == "json" and ch.topic in collect and ch.topic not in collectors:
            collectors[ch.topic] = _MessageCollector(ch.topic)
            return collectors[ch.topic]
        return None

    scanner = McapScanner(path, select, threads)
    if on_scan is not None:
        on_scan(scanner.result)
    try:
        res = scanner.scan()
    except NotMcapError as exc:
        raise LogFormatError(str(exc)) from None
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read ({exc})") from None
    if based and based[0] != time_base_ns(res.metadata):
        raise NotStreamable(f"{path}: the time base metadata comes after the data")
    warnings = list(res.warnings) + schema_warnings
    scenario = _scenario(res.metadata, warnings)
    log = LogData(
        path=path,
        metadata=res.metadata,
        scenario=scenario,
        series={},
        messages={topic: c.messages for topic, c in collectors.items()},
        topics={ch.topic: ch for ch in res.channels.values()},
        complete=res.complete,
        warnings=warnings,
    )
    log.counts = {topic: sink.count for topic, sink in sinks.items()}
    return log


def _input_file(path: str | Path) -> Path:
    """``path`` if it is a readable regular file, else :class:`LogFormatError` saying what it is."""
    path = Path(path)
    if not path.exists():
        raise LogFormatError(f"{path}: no such file")
    if path.is_dir():
        raise LogFormatError(f"{path}: is a folder, expected a log file")
    if not path.is_file():
        raise LogFormatError(f"{path}: is not a regular file (a FIFO or a device?), expected a log file")
    return path


def _scenario(metadata: dict[str, dict[str, str]], warnings: list[str]) -> dict[str, Any] | None:
    """The ``scenario`` metadata's TOML as a dict (None, with a warning, if it is not valid TOML)."""
    toml_text = metadata.get("scenario", {}).get("toml")
    if toml_text is None:
        return None
    try:
        return tomllib.loads(toml_text)
    except tomllib.TOMLDecodeError as exc:
        warnings.append(f"the scenario metadata is not valid TOML ({exc})")
        return None
