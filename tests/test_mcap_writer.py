"""The fast MCAP writer produces files the reference mcap reader accepts, with valid CRCs and indexes."""

from __future__ import annotations

import io

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from quadfleet.runlog.writer import FastMcapWriter


def _write(chunk_size: int) -> bytes:
    buf = io.BytesIO()
    w = FastMcapWriter(buf, chunk_size=chunk_size)
    w.start(library="test")
    s1 = w.register_schema("a.A", "jsonschema", b'{"type": "object"}')
    s2 = w.register_schema("b.B", "jsonschema", b"{}")
    c1 = w.register_channel("/a", "json", s1)
    c2 = w.register_channel("/b", "json", s2, {"k": "v"})
    w.add_metadata("scenario", {"toml": "x = 1"})
    for i in range(1000):
        w.add_message(c1, log_time=i * 1000, data=b'{"i": %d}' % i, publish_time=i * 1000, sequence=i)
        if i % 3 == 0:
            w.add_message(c2, log_time=i * 1000 + 1, data=b'{"j": %d}' % i, publish_time=i * 1000 + 1, sequence=i)
    w.add_metadata("run", {"status": "completed"})
    w.finish()
    return buf.getvalue()


@pytest.mark.parametrize("chunk_size", [256, 1 << 20])
def test_reference_reader_reads_everything(chunk_size):
    data = _write(chunk_size)
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary.statistics.message_count == 1000 + 334
    assert summary.statistics.channel_message_counts == {1: 1000, 2: 334}
    assert summary.statistics.message_start_time == 0 and summary.statistics.message_end_time == 999001
    assert {c.topic for c in summary.channels.values()} == {"/a", "/b"}
    assert summary.channels[2].metadata == {"k": "v"}
    assert (chunk_size == 256) == (len(summary.chunk_indexes) > 1)
    msgs = [(ch.topic, m.log_time, m.data, m.sequence) for _s, ch, m in reader.iter_messages()]
    assert len(msgs) == 1334
    assert msgs[0] == ("/a", 0, b'{"i": 0}', 0)
    assert [m for m in msgs if m[0] == "/b"][-1] == ("/b", 999001, b'{"j": 999}', 999)
    # time-filtered read goes through the chunk and message indexes
    window = [m for _s, _c, m in reader.iter_messages(topics=["/a"], starting_at=500_000, ending_before=501_000)]
    assert [m.log_time for m in window] == [500_000]
    meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta == {"scenario": {"toml": "x = 1"}, "run": {"status": "completed"}}


def test_crcs_validate_in_stream_reader():
    data = _write(512)
    records = list(StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=False, validate_crcs=True).records)
    kinds = {type(r).__name__ for r in records}
    assert {
        "Header",
        "Schema",
        "Channel",
        "Message",
        "MessageIndex",
        "Metadata",
        "DataEnd",
        "Statistics",
        "ChunkIndex",
        "MetadataIndex",
        "SummaryOffset",
        "Footer",
    } <= kinds
    footer = records[-1]
    assert footer.summary_crc != 0


def test_truncated_file_is_readable_up_to_last_chunk():
    data = _write(256)
    cut = data[: len(data) // 2]
    got = []
    try:
        for r in StreamReader(io.BytesIO(cut), skip_magic=False, emit_chunks=False).records:
            if type(r).__name__ == "Message":
                got.append(r.log_time)
    except Exception:  # noqa: BLE001 - the truncated tail is expected to fail to parse
        pass
    assert len(got) > 100
    assert got == sorted(got)


def test_checksum_is_the_zlib_crc32_on_every_buffer_type():
    """The fast CRC must be zlib's polynomial (MCAP readers check it), chained and on any buffer."""
    import zlib

    import numpy as np

    from quadfleet.checksum import crc32

    rng = np.random.default_rng(3)
    for n in (0, 1, 7, 64, 1000, 1 << 20):
        data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        assert crc32(data) == zlib.crc32(data)
        assert crc32(bytearray(data)) == zlib.crc32(data)
        assert crc32(memoryview(data)[1:]) == zlib.crc32(data[1:])
        half = n // 2
        assert crc32(data[half:], crc32(data[:half])) == zlib.crc32(data)
    assert crc32(b"123456789") == 0xCBF43926  # the CRC-32/ISO-HDLC check value
