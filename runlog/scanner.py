"""A fast sequential MCAP scanner that hands selected channels' raw messages to per-channel callbacks.

Why not ``mcap.reader``: its readers build a Python ``Message`` object for every record of every chunk
and parse the message indexes entry by entry. A 75 s run at 1 kHz holds about 400,000 messages (the
four ``/signals`` topics, the ``/vehicles`` topics, the scene), which takes several seconds that way;
``quadfleet analyze`` has 2 s for the whole analysis. This scanner walks the records itself (MCAP
specification, https://mcap.dev/spec), touches only the messages of the channels a caller asked for
and decompresses the chunks in worker threads (zstandard and zlib release the GIL), so decompression
overlaps the Python-level work. Where a chunk's Message Index records (written after every chunk by the
``mcap`` writer) account for every byte of the chunk, the messages are located from the index with
numpy instead of walking the records one by one; otherwise (or if the index does not match the chunk)
the chunk is walked.

One code path serves complete and damaged files alike: the data section is read front to back, lazily
(a window of :data:`LOOKAHEAD` chunks), and the scan stops at the first record that cannot be read (a
truncated record, a file that ends without its footer, an opcode or length the data section cannot
hold, as in a file padded with zeros after a crash, a chunk that does not decompress or fails its CRC).
Everything read before that point is kept and the reason, with its byte offset, is reported in
:attr:`ScanResult.warnings`; time and memory stay bounded whatever follows. The summary section is
never needed: every schema, channel and metadata record also appears in the data section.
"""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Protocol

import numpy as np

from quadfleet.checksum import crc32

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_ATTACHMENT = 0x09
OP_METADATA = 0x0C
OP_DATA_END = 0x0F
#: the opcodes a data section may hold (the summary-section records and opcode 0 cannot appear there)
DATA_SECTION_OPS = frozenset(
    (OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_METADATA)
    + (OP_DATA_END, OP_FOOTER)
)
#: opcodes from here on are private records (the specification: readers skip them)
PRIVATE_OPS = 0x80
#: the smallest content length of each record (its fixed fields and empty strings, maps and arrays)
MIN_CONTENT = {
    OP_HEADER: 8,
    OP_FOOTER: 20,
    OP_SCHEMA: 14,
    OP_CHANNEL: 16,
    OP_MESSAGE: 22,
    OP_CHUNK: 40,
    OP_MESSAGE_INDEX: 6,
    OP_ATTACHMENT: 36,
    OP_METADATA: 8,
    OP_DATA_END: 4,
}
#: Message Index records kept per chunk (one per channel; channel ids are 16-bit)
MAX_INDEX_RECORDS = 1 << 16
#: the largest uncompressed chunk the scanner decompresses (a damaged header could claim anything)
MAX_CHUNK_BYTES = 1 << 31

#: bytes before a message's payload inside its record: opcode 1, length 8, channel 2, sequence 4,
#: log time 8, publish time 8
MESSAGE_PAYLOAD_OFFSET = 31

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<H4xQ")  # channel id, (sequence), log time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length

#: how many chunks the worker thread may decompress ahead of the consumer (bounds the memory in flight)
LOOKAHEAD = 6
#: worker threads that decompress chunks (zstandard, lz4 and zlib release the GIL); one keeps ahead of the
#: Python-level work on two cores, more only compete with it
DECOMPRESS_THREADS = 1


class NotMcapError(ValueError):
    """The file does not start with the MCAP magic bytes."""


class DamagedRecord(ValueError):
    """A record (or a message payload) that cannot be read; the scan stops before it."""


@dataclass(frozen=True)
class ChannelInfo:
    """A channel record joined with its schema record."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


class MessageSink(Protocol):
    """Receives one channel's messages; ``data[start:end]`` is a message payload, times in ns."""

    def __call__(self, data: bytes, start: int, end: int, log_time: int) -> None: ...

    def extend(self, data: bytes, starts: list[int], ends: list[int], log_times: list[int]) -> None: ...


@dataclass
class ScanResult:
    """What one pass over the file found."""

    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    #: the data section was read to its end (DataEnd or Footer reached) without a damaged record
    complete: bool = False
    warnings: list[str] = field(default_factory=list)
    file_size: int = 0


# --- small record parsers (MCAP spec: strings are uint32-prefixed UTF-8, maps uint32 byte-length) ------


def _string(buf: bytes | memoryview, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise DamagedRecord("string runs past the end of its record")
    return bytes(buf[pos : pos + n]).decode("utf-8"), pos + n


def _bytes32(buf: bytes | memoryview, pos: int) -> tuple[bytes, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise DamagedRecord("byte array runs past the end of its record")
    return bytes(buf[pos : pos + n]), pos + n


def _string_map(buf: bytes | memoryview, pos: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    if end > len(buf):
        raise DamagedRecord("map runs past the end of its record")
    out: dict[str, str] = {}
    while pos < end:
        key, pos = _string(buf, pos)
        value, pos = _string(buf, pos)
        out[key] = value
    return out, end


def parse_schema(content: bytes | memoryview) -> tuple[int, str, str, bytes]:
    """Schema record content -> (id, name, encoding, data)."""
    (sid,) = _U16.unpack_from(content, 0)
    name, pos = _string(content, 2)
    encoding, pos = _string(content, pos)
    data, _ = _bytes32(content, pos)
    return sid, name, encoding, data


def parse_channel(content: bytes | memoryview) -> tuple[int, int, str, str]:
    """Channel record content -> (id, schema id, topic, message encoding)."""
    cid, sid = struct.unpack_from("<HH", content, 0)
    topic, pos = _string(content, 4)
    encoding, pos = _string(content, pos)
    _string_map(content, pos)  # channel metadata: validated, not used
    return cid, sid, topic, encoding


def parse_metadata(content: bytes | memoryview) -> tuple[str, dict[str, str]]:
    """Metadata record content -> (name, key/value map)."""
    name, pos = _string(content, 0)
    values, _ = _string_map(content, pos)
    return name, values


def _decompress(compression: str, payload: memoryview, size: int, crc: int) -> bytes:
    """A chunk's records; raises DamagedRecord if they do not decompress or fail their CRC (0 = none).

    The CRC is always checked: zstd does not detect every corruption of a frame by itself. It runs in
    the decompression thread (if any), beside the Python-level work of the main thread.
    """
    try:
        if compression == "zstd":
            import zstandard

            declared = zstandard.frame_content_size(payload)  # -1: not in the frame header
            if declared > size:  # decompressed at once into that much memory: refused before
                raise DamagedRecord(f"chunk's frame claims {declared} bytes, its header says {size}")
            data = zstandard.ZstdDecompressor().decompress(payload, max_output_size=size)
        elif compression == "lz4":
            import lz4.frame

            # at most one byte more than the header says: a longer stream is damaged (below)
            data = lz4.frame.LZ4FrameDecompressor().decompress(bytes(payload), max_length=size + 1)
        elif compression == "":
            data = bytes(payload)
        else:
            raise DamagedRecord(f"unsupported chunk compression '{compression}'")
    except DamagedRecord:
        raise
    except Exception as exc:  # zstandard.ZstdError, RuntimeError from lz4, MemoryError on garbage sizes
        raise DamagedRecord(f"chunk does not decompress ({exc})") from None
    if len(data) != size:
        raise DamagedRecord(f"chunk decompresses to {len(data)} bytes, its header says {size}")
    if crc and crc32(data) != crc:
        raise DamagedRecord("chunk fails its CRC check")
    return data


def parse_message_index(buf: bytes | memoryview, start: int, end: int) -> tuple[int, np.ndarray]:
    """Message Index record content -> (channel id, entries (M, 2) uint64: log time, record offset)."""
    (cid,) = _U16.unpack_from(buf, start)
    (nbytes,) = _U32.unpack_from(buf, start + 2)
    if start + 6 + nbytes > end or nbytes % 16:
        raise DamagedRecord("message index entries run past the end of their record")
    entries = np.frombuffer(buf, dtype="<u8", count=nbytes // 8, offset=start + 6).reshape(-1, 2).copy()
    return cid, entries


@dataclass(frozen=True)
class IndexedChunk:
    """Where a chunk's messages are, per channel, from its Message Index records (see :func:`index_spans`).

    ``starts``/``ends``/``times`` hold every indexed message (payload start and end offsets in the
    decompressed chunk, log time in ns), channel after channel: ``cids[k]``'s messages are
    ``bounds[k]:bounds[k + 1]``, in the index's (log-time) order.
    """

    cids: tuple[int, ...]
    bounds: tuple[int, ...]
    starts: np.ndarray
    ends: np.ndarray
    times: np.ndarray

    def spans(self, cid: int) -> tuple[list[int], list[int], list[int]] | None:
        """(payload starts, payload ends, log times) of channel ``cid``'s messages, or None."""
        try:
            k = self.cids.index(cid)
        except ValueError:
            return None
        a, b = self.bounds[k], self.bounds[k + 1]
        return self.starts[a:b].tolist(), self.ends[a:b].tolist(), self.times[a:b].tolist()


def index_spans(data: bytes, indexes: list[tuple[int, np.ndarray]]) -> IndexedChunk | None:
    """Locate a chunk's messages from its Message Index records, checked against the chunk itself.

    Returns ``None`` (walk the chunk instead) unless every indexed offset holds a message record of the
    indexed channel and the indexed records tile the chunk exactly: then the chunk holds no other
    records (no schema or channel records that a walk would have to register). A handful of numpy
    calls per chunk.
    """
    size = len(data)
    indexes = [(cid, e) for cid, e in indexes if len(e)]
    empty = np.zeros(0, dtype=np.int64)
    if not indexes:
        return IndexedChunk((), (0,), empty, empty, empty) if size == 0 else None
    cids = tuple(cid for cid, _ in indexes)
    if len(set(cids)) != len(cids):
        return None
    counts = [len(e) for _, e in indexes]
    entries = np.concatenate([e for _, e in indexes])
    if np.any(entries[:, 1] > size - MESSAGE_PAYLOAD_OFFSET):
        return None
    offs = entries[:, 1].astype(np.int64)
    u8 = np.frombuffer(data, dtype=np.uint8)
    head = u8[offs[:, None] + np.arange(MESSAGE_PAYLOAD_OFFSET)]  # (M, 31): the record headers
    if np.any(head[:, 0] != OP_MESSAGE):
        return None
    fields = np.ascontiguousarray(head[:, 1:31])
    lengths = fields[:, 0:8].copy().view("<u8").ravel()
    channel = fields[:, 8:10].copy().view("<u2").ravel()
    times = fields[:, 14:22].copy().view("<u8").ravel().astype(np.int64)
    if np.any(channel != np.repeat(np.array(cids), counts)) or np.any(lengths > size):
        return None
    ends = offs + 9 + lengths.astype(np.int64)
    order = np.argsort(offs, kind="stable")
    so, se = offs[order], ends[order]
    if so[0] != 0 or se[-1] != size or np.any(so[1:] != se[:-1]):
        return None
    bounds = (0, *np.cumsum(counts).tolist())
    return IndexedChunk(cids, bounds, offs + MESSAGE_PAYLOAD_OFFSET, ends, times)


class _InlineExecutor:
    """The ``submit`` of an executor that runs each job at once, in the caller's thread: for processes
    whose cores are already busy (Monte Carlo workers), where a decompression thread only competes."""

    def __enter__(self) -> _InlineExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def submit(self, fn: Callable, *args: object) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except Exception as exc:  # handed to the consumer, like a pool's future (Ctrl-C propagates at once)
            fut.set_exception(exc)
        return fut


class McapScanner:
    """One front-to-back pass over an MCAP file.

    ``select(channel)`` is called once per channel as its record is met and returns the sink for that
    channel's messages, or ``None`` to skip them. Sinks may raise :class:`DamagedRecord` for a payload
    they cannot read: the scan then stops there, like for a damaged record. ``threads``: how many
    threads decompress chunks ahead of the consumer; 0 decompresses each chunk in the calling thread.
    """

    def __init__(
        self,
        path: str | Path,
        select: Callable[[ChannelInfo], MessageSink | None],
        threads: int = DECOMPRESS_THREADS,
    ):
        self.path = Path(path)
        self.select = select
        self.threads = threads
        self.result = ScanResult()
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._sinks: dict[int, MessageSink] = {}

    # --- records that may appear at top level and inside chunks ------------------------------------
    def _on_schema(self, content: bytes | memoryview) -> None:
        sid, name, encoding, data = parse_schema(content)
        self._schemas[sid] = (name, encoding, data)

    def _on_channel(self, content: bytes | memoryview) -> None:
        cid, sid, topic, encoding = parse_channel(content)
        if cid in self.result.channels:
            return
        name, s_enc, s_data = self._schemas.get(sid, ("", "", b""))
        info = ChannelInfo(cid, topic, encoding, name, s_enc, s_data)
        self.result.channels[cid] = info
        sink = self.select(info)
        if sink is not None:
            self._sinks[cid] = sink

    def _walk(self, data: bytes, where: str) -> None:
        """The records of one decompressed chunk (the hot loop: one iteration per record)."""
        q = 0
        end = len(data)
        sinks = self._sinks
        u64 = _U64.unpack_from
        head = _MSG_HEAD.unpack_from
        while q < end:
            if q + 9 > end:
                raise DamagedRecord(f"record header cut off in {where}")
            op = data[q]
            (n,) = u64(data, q + 1)
            e = q + 9 + n
            if e > end:
                raise DamagedRecord(f"record runs past the end of {where}")
            if op == OP_MESSAGE:
                cid, log_time = head(data, q + 9)
                sink = sinks.get(cid)
                if sink is not None:
                    sink(data, q + MESSAGE_PAYLOAD_OFFSET, e, log_time)
            elif op == OP_CHANNEL:
                self._on_channel(data[q + 9 : e])
            elif op == OP_SCHEMA:
                self._on_schema(data[q + 9 : e])
            q = e

    # --- the pass ---------------------------------------------------------------------------------
    def _records(self, fh: BinaryIO, size: int) -> Iterator[tuple[int, int, bytes]]:
        """(opcode, byte offset, content) of each top-level record of the data section, read lazily.

        Stops, with a warning saying where, at the first record that cannot be one of the data section:
        a header cut off, an opcode the data section cannot hold (a zero byte: a file cut and padded with
        zeros), a length below the record's minimum or past the end of the file. Each record is read
        from the file when it is reached (no mapping of the whole file: a log larger than the address
        space a process may use is read like any other), so a damaged tail costs time and memory bounded
        by the bytes before it.
        """
        pos = len(MAGIC)
        fh.seek(pos)
        res = self.result
        while True:
            head = fh.read(9) if pos + 9 <= size else b""
            if len(head) < 9:
                res.warnings.append(
                    f"the log ends after {pos} of {size} bytes without its footer (truncated?): analysing what was read"
                )
                return
            op = head[0]
            (n,) = _U64.unpack_from(head, 1)
            if op not in DATA_SECTION_OPS and op < PRIVATE_OPS:
                res.warnings.append(
                    f"no valid record at byte {pos} (opcode 0x{op:02x}; {size - pos} bytes not read: damaged or "
                    "padded after a crash?): analysing what was read"
                )
                return
            if n < MIN_CONTENT.get(op, 0):
                res.warnings.append(
                    f"record at byte {pos} is too short for its opcode 0x{op:02x} ({n} bytes; {size - pos} bytes not "
                    "read: damaged?): analysing what was read"
                )
                return
            end = pos + 9 + n
            if end > size:
                res.warnings.append(
                    f"record at byte {pos} runs past the end of the file ({size} bytes; truncated?): "
                    "analysing what was read"
                )
                return
            if op in (OP_DATA_END, OP_FOOTER):
                res.complete = True
                return
            content = fh.read(n)
            if len(content) < n:  # the file shrank while it was read
                res.warnings.append(f"record at byte {pos} is cut off (the file ended while it was read)")
                return
            yield op, pos, content
            pos = end

    def _units(self, records: Iterator[tuple[int, int, bytes]]) -> Iterator[tuple[int, int, bytes, list]]:
        """The records grouped for processing: a chunk with the Message Index records that follow it
        (at most :data:`MAX_INDEX_RECORDS`), every other record on its own (with an empty list)."""
        unit: tuple[int, int, bytes, list] | None = None
        for op, pos, content in records:
            if op == OP_MESSAGE_INDEX and unit is not None and unit[0] == OP_CHUNK:
                if len(unit[3]) < MAX_INDEX_RECORDS:
                    unit[3].append(content)
                continue
            if unit is not None:
                yield unit
            unit = (op, pos, content, [])
        if unit is not None:
            yield unit

    def scan(self) -> ScanResult:
        """Read the file; raise :class:`NotMcapError` if it is not MCAP, else return what was read."""
        res = self.result
        with open(self.path, "rb") as fh:
            size = fh.seek(0, 2)
            res.file_size = size
            fh.seek(0)
            if size < len(MAGIC) or fh.read(len(MAGIC)) != MAGIC:
                raise NotMcapError(f"{self.path} is not an MCAP file (it does not start with the MCAP magic)")
            self._scan_records(fh, size)
        return res

    def _scan_records(self, fh: BinaryIO, size: int) -> None:
        res = self.result

        def chunk_job(content: bytes, index_records: list[bytes]) -> tuple[bytes, IndexedChunk | None]:
            _, _, usize, crc, clen = _CHUNK_HEAD.unpack_from(content, 0)
            pos = _CHUNK_HEAD.size
            end = len(content)
            if pos + clen + 8 > end:
                raise DamagedRecord("chunk header runs past the end of the chunk")
            compression = content[pos : pos + clen].decode("ascii", "replace")
            pos += clen
            (dlen,) = _U64.unpack_from(content, pos)
            pos += 8
            if pos + dlen > end:
                raise DamagedRecord("chunk records run past the end of the chunk")
            if usize > MAX_CHUNK_BYTES:
                raise DamagedRecord(f"chunk claims {usize} bytes uncompressed (more than {MAX_CHUNK_BYTES})")
            data = _decompress(compression, memoryview(content)[pos : pos + dlen], usize, crc)
            try:
                indexes = [parse_message_index(ic, 0, len(ic)) for ic in index_records]
            except (DamagedRecord, struct.error, ValueError):
                return data, None
            return data, index_spans(data, indexes)

        # units in file order; a chunk's decompression is submitted when it enters the window, so up to
        # LOOKAHEAD chunks are decompressed ahead of the one being consumed
        window: deque = deque()
        units = self._units(self._records(fh, size))
        with ThreadPoolExecutor(max_workers=self.threads) if self.threads > 0 else _InlineExecutor() as pool:

            def refill() -> None:
                while sum(1 for u in window if u[0] == OP_CHUNK) < LOOKAHEAD:
                    nxt = next(units, None)
                    if nxt is None:
                        return
                    op, pos, content, index_records = nxt
                    fut = pool.submit(chunk_job, content, index_records) if op == OP_CHUNK else None
                    window.append((op, pos, None if op == OP_CHUNK else content, fut))
                    if op != OP_CHUNK and len(window) > 4 * LOOKAHEAD:  # many small records: consume them
                        return

            where = "the start of the data section"
            try:
                refill()
                while window:
                    op, pos, content, fut = window.popleft()
                    where = f"the record at byte {pos}"
                    if op == OP_CHUNK:
                        refill()
                        data, indexed = fut.result()
                        if indexed is None:
                            self._walk(data, f"the chunk at byte {pos}")
                        else:
                            for cid, sink in self._sinks.items():
                                spans = indexed.spans(cid)
                                if spans is not None:
                                    sink.extend(data, *spans)
                        del data, indexed
                    else:
                        if op == OP_MESSAGE:  # unchunked files
                            cid, log_time = _MSG_HEAD.unpack_from(content, 0)
                            sink = self._sinks.get(cid)
                            if sink is not None:
                                sink(content, MESSAGE_PAYLOAD_OFFSET - 9, len(content), log_time)
                        elif op == OP_CHANNEL:
                            self._on_channel(content)
                        elif op == OP_SCHEMA:
                            self._on_schema(content)
                        elif op == OP_METADATA:
                            name, values = parse_metadata(content)
                            res.metadata[name] = values
                        refill()
            except (DamagedRecord, struct.error, UnicodeDecodeError) as exc:
                res.complete = False
                res.warnings.append(f"{where}: {exc}; stopped reading there, analysing what was read")
            finally:
                for _, _, _, fut in window:
                    if fut is not None:
                        fut.cancel()
