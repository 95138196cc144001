"""A small, fast MCAP writer (chunked, zstd, fully indexed, CRCs), for the run log's hot path.

The reference ``mcap.writer.Writer`` spends about 28 µs per message in Python bookkeeping (a record
builder that seeks and packs field by field); a run logs four to five messages per communication step,
so that alone would cost ~10 s for Simulation I. This writer packs each message record with one
``struct`` call into a bytearray (about 1.5 µs) and writes the same file structure the specification
defines (https://mcap.dev/spec): magic, header, schemas and channels, chunks with message indexes,
metadata, data end, summary (schemas, channels, statistics, chunk and metadata indexes), summary
offsets, footer. Output is deterministic (no wall-clock fields). The tests read its files back with the
reference ``mcap`` reader, with CRC validation, and compare against the reference writer.

When the stream fails (an OS error: no space, file-size limit), the file ends at the last complete
record that reached it. :attr:`FastMcapWriter.boundaries` lists the offsets where a complete unit ends
(header, schema, channel, a chunk with its message indexes, metadata) and :func:`error_tail` gives the
bytes that finish a file cut back to one of them: the ``run`` metadata, Data End and a Footer without a
summary section (valid MCAP; readers then read the data section front to back).
"""

from __future__ import annotations

import struct
from typing import BinaryIO

import numpy as np
import zstandard

from quadfleet.checksum import crc32

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0D, 0x0E, 0x0F

_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log_time, publish_time
#: the same header as fields of a structured view (packed, little-endian) for blocks of messages
_HEAD_NAMES = ["op", "len", "ch", "seq", "lt", "pt"]
_HEAD_FORMATS = ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"]
_HEAD_OFFSETS = [0, 1, 9, 11, 15, 23]


def _string(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _map_str(d: dict[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def error_tail(metadata_name: str, metadata: dict[str, str]) -> bytes:
    """The end of a file cut back after a write error: one Metadata record, Data End and a Footer, no summary.

    The CRCs are 0 ("not computed", as the specification allows): the bytes before the cut are intact,
    but the running data-section CRC also covered the bytes that were cut off.
    """
    return (
        _record(OP_METADATA, _string(metadata_name) + _map_str(metadata))
        + _record(OP_DATA_END, struct.pack("<I", 0))
        + _record(OP_FOOTER, struct.pack("<QQI", 0, 0, 0))
        + MAGIC
    )


class FastMcapWriter:
    """Write an MCAP file: ``register_schema``, ``register_channel``, ``add_message``, ``add_metadata``,
    ``finish``. Schemas and channels are written before the first chunk and repeated in the summary.
    """

    def __init__(self, stream: BinaryIO, chunk_size: int = 1024 * 1024, compression_level: int = 1):
        self._out = stream
        self._pos = 0
        self._crc = 0
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=compression_level)
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        # the open chunk's records, built in place: ``_buf[:_fill]`` (grown when a message does not fit)
        self._buf = np.empty(chunk_size + (1 << 16), dtype=np.uint8)
        self._fill = 0
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_start = 0
        self._chunk_end = 0
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._channel_counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        self._metadata_count = 0
        self._chunk_count = 0
        self._finished = False
        #: file offsets where a complete unit of records ends (a place to cut the file back to after an
        #: error): after the header, each schema, channel and metadata record, each chunk with its indexes
        self.boundaries: list[int] = []
        #: added to every log and publish time given (ns): the log's time base (``RunLog.set_start_time``);
        #: callers pass times from 0, the file holds them from the base
        self.time_offset = 0

    @property
    def chunks_written(self) -> int:
        """Chunk records written to the stream so far."""
        return self._chunk_count

    def _write(self, data: bytes) -> None:
        self._out.write(data)
        self._crc = crc32(data, self._crc)
        self._pos += len(data)

    def start(self, profile: str = "", library: str = "quadfleet") -> None:
        self._write(MAGIC)
        self._write(_record(OP_HEADER, _string(profile) + _string(library)))
        self.boundaries.append(self._pos)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = _record(
            OP_SCHEMA, struct.pack("<H", sid) + _string(name) + _string(encoding) + struct.pack("<I", len(data)) + data
        )
        self._schemas.append(rec)
        self._write(rec)
        self.boundaries.append(self._pos)
        return sid

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] | None = None
    ) -> int:
        cid = len(self._channels) + 1
        rec = _record(
            OP_CHANNEL,
            struct.pack("<HH", cid, schema_id) + _string(topic) + _string(message_encoding) + _map_str(metadata or {}),
        )
        self._channels.append(rec)
        self._channel_counts[cid] = 0
        self._write(rec)
        self.boundaries.append(self._pos)
        return cid

    def _chunk_index_of(self, channel_id: int, t_first: int, t_last: int) -> list:
        """Before messages of ``channel_id`` with log times in [t_first, t_last] join the current chunk:
        widen the chunk's time range and return the channel's message index list in this chunk."""
        if not self._fill:
            self._chunk_start, self._chunk_end = t_first, t_last
        self._chunk_start = min(self._chunk_start, t_first)
        self._chunk_end = max(self._chunk_end, t_last)
        idx = self._chunk_index.get(channel_id)
        if idx is None:
            idx = self._chunk_index[channel_id] = []
        return idx

    def _added(self, channel_id: int, m: int, t_first: int, t_last: int) -> None:
        """After ``m`` messages joined the chunk: the statistics, and the chunk written when it is full."""
        self._channel_counts[channel_id] += m
        self._message_count += m
        if self._start_time is None or t_first < self._start_time:
            self._start_time = t_first
        if t_last > self._end_time:
            self._end_time = t_last
        if self._fill >= self._chunk_size:
            self._flush_chunk()

    def _reserve(self, n: int) -> np.ndarray:
        """The next ``n`` bytes of the open chunk, as a view to fill in (the chunk grows by them)."""
        start, end = self._fill, self._fill + n
        if end > len(self._buf):  # a message larger than the room left: a larger buffer (kept), the records too
            grown = np.empty(max(end, 2 * len(self._buf)), dtype=np.uint8)
            grown[:start] = self._buf[:start]
            self._buf = grown
        self._fill = end
        return self._buf[start:end]

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        log_time += self.time_offset
        publish_time += self.time_offset
        self._chunk_index_of(channel_id, log_time, log_time).append((log_time, self._fill))
        out = self._reserve(31 + len(data))
        _MSG_HEAD.pack_into(out, 0, OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
        out[31:] = np.frombuffer(data, dtype=np.uint8)
        self._added(channel_id, 1, log_time, log_time)

    def add_message_block(
        self, channel_id: int, log_times: np.ndarray, payloads: np.ndarray, first_sequence: int, prefix: bytes = b""
    ) -> None:
        """Append ``len(log_times)`` messages of one channel with equal-size payloads in one go.

        ``log_times`` (M,) int64 ns in non-decreasing order (publish time = log time); ``payloads`` (M, L) uint8
        (any strides), each message's data ``prefix + payloads[k]``; sequences ``first_sequence,
        first_sequence + 1, ...``. The records are built in place in the chunk's buffer, as one
        (M, 31 + len(prefix) + L) uint8 view: the headers through a structured view of its first 31
        columns, the data by one strided copy (no other copy before zstd reads the chunk). The file bytes
        equal those of M :meth:`add_message` calls (tested). This is the log's hot path: well under 1 µs
        per message.
        """
        m = len(log_times)
        if m == 0:
            return
        size = len(prefix) + payloads.shape[1]
        record = 31 + size
        room = -(-(self._chunk_size - self._fill) // record)  # messages until the chunk is full
        if 0 < room < m:  # split where single messages would start a new chunk: the same bytes
            self.add_message_block(channel_id, log_times[:room], payloads[:room], first_sequence, prefix)
            self.add_message_block(channel_id, log_times[room:], payloads[room:], first_sequence + room, prefix)
            return
        times = np.asarray(log_times, dtype=np.int64)
        if self.time_offset:
            times = times + self.time_offset
        t_first, t_last = int(times[0]), int(times[-1])
        index = self._chunk_index_of(channel_id, t_first, t_last)  # before the records join the chunk
        offset0 = self._fill
        raw = self._reserve(m * record).reshape(m, record)
        head = raw.view(np.dtype({"names": _HEAD_NAMES, "formats": _HEAD_FORMATS, "offsets": _HEAD_OFFSETS,
                                  "itemsize": record})).reshape(m)  # fmt: skip
        head["op"] = OP_MESSAGE
        head["len"] = 22 + size
        head["ch"] = channel_id
        head["seq"] = np.arange(first_sequence, first_sequence + m, dtype=np.uint32)
        head["lt"] = times
        head["pt"] = times
        if prefix:
            raw[:, 31 : 31 + len(prefix)] = np.frombuffer(prefix, dtype=np.uint8)
        raw[:, 31 + len(prefix) :] = payloads
        offsets = offset0 + np.arange(m, dtype=np.int64) * record
        index.append(np.stack([times, offsets], axis=1).astype("<u8"))
        self._added(channel_id, m, t_first, t_last)

    def _flush_chunk(self) -> None:
        """Close the current chunk and write it."""
        if not self._fill:
            return
        job = (memoryview(self._buf[: self._fill]), self._chunk_index, self._chunk_start, self._chunk_end)
        self._chunk_index = {}
        self._fill = 0  # the chunk leaves the writer even if writing it fails (its records and index alike)
        self._write_chunk(*job)  # synchronous: done with the buffer's bytes before a record reuses them

    def _write_chunk(self, raw: memoryview, chunk_index: dict, chunk_start: int, chunk_end: int) -> None:
        """Compress and write one chunk, its message indexes, and remember its chunk index record."""
        comp = self._zstd.compress(raw)
        head = (
            struct.pack("<QQQI", chunk_start, chunk_end, len(raw), crc32(raw))
            + _string("zstd")
            + struct.pack("<Q", len(comp))
        )
        chunk_offset = self._pos
        record_length = 9 + len(head) + len(comp)
        # the record head and the compressed records written one after the other (the bytes of
        # _record(OP_CHUNK, head + comp) without copying the megabyte twice while holding the GIL)
        self._write(struct.pack("<BQ", OP_CHUNK, len(head) + len(comp)) + head)
        self._write(comp)
        index_offsets: dict[int, int] = {}
        index_start = self._pos
        for cid in sorted(chunk_index):
            entries = chunk_index[cid]  # (log_time, offset) tuples and (M, 2) blocks of them
            arr = b"".join(e.tobytes() if isinstance(e, np.ndarray) else struct.pack("<QQ", *e) for e in entries)
            index_offsets[cid] = self._pos
            self._write(_record(OP_MESSAGE_INDEX, struct.pack("<HI", cid, len(arr)) + arr))
        index_length = self._pos - index_start
        offsets = b"".join(struct.pack("<HQ", cid, off) for cid, off in index_offsets.items())
        self._chunk_indexes.append(
            _record(
                OP_CHUNK_INDEX,
                struct.pack("<QQQQ", chunk_start, chunk_end, chunk_offset, record_length)
                + struct.pack("<I", len(offsets))
                + offsets
                + struct.pack("<Q", index_length)
                + _string("zstd")
                + struct.pack("<QQ", len(comp), len(raw)),
            )
        )
        self._chunk_count += 1
        self.boundaries.append(self._pos)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._flush_chunk()
        offset = self._pos
        rec = _record(OP_METADATA, _string(name) + _map_str(data))
        self._write(rec)
        self.boundaries.append(self._pos)
        self._metadata_count += 1
        self._metadata_indexes.append(_record(OP_METADATA_INDEX, struct.pack("<QQ", offset, len(rec)) + _string(name)))

    def flush(self) -> None:
        """Write the pending chunk so that a reader of the unfinished file sees everything so far."""
        self._flush_chunk()
        self._out.flush()

    def finish(self) -> None:
        if self._finished:
            return
        self._flush_chunk()
        self._write(_record(OP_DATA_END, struct.pack("<I", self._crc)))
        summary_start = self._pos
        summary_parts: list[tuple[int, bytes]] = []
        groups = [(OP_SCHEMA, self._schemas), (OP_CHANNEL, self._channels)]
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in self._channel_counts.items())
        stats = _record(
            OP_STATISTICS,
            struct.pack(
                "<QHIIIIQQ",
                self._message_count,
                len(self._schemas),
                len(self._channels),
                0,
                self._metadata_count,
                self._chunk_count,
                self._start_time or 0,
                self._end_time,
            )
            + struct.pack("<I", len(counts))
            + counts,
        )
        groups += [
            (OP_STATISTICS, [stats]),
            (OP_CHUNK_INDEX, self._chunk_indexes),
            (OP_METADATA_INDEX, self._metadata_indexes),
        ]
        summary = bytearray()
        for opcode, records in groups:
            if not records:
                continue
            start = summary_start + len(summary)
            blob = b"".join(records)
            summary += blob
            summary_parts.append((opcode, struct.pack("<BQQ", opcode, start, len(blob))))
        offsets_start = summary_start + len(summary)
        for _opcode, body in summary_parts:
            summary += _record(OP_SUMMARY_OFFSET, body)
        footer_head = struct.pack("<BQ", OP_FOOTER, 20) + struct.pack(
            "<QQ", summary_start if summary else 0, offsets_start if summary_parts else 0
        )
        crc = crc32(bytes(summary) + footer_head)
        self._write(bytes(summary))
        self._write(footer_head + struct.pack("<I", crc))
        self._write(MAGIC)
        self._out.flush()
        self._finished = True
