"""The CDR message layer of the log (cosim/cdr.py) and the block writer (FastMcapWriter.add_message_block)."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from quadfleet.runlog import cdr
from quadfleet.runlog.writer import FastMcapWriter

FIELDS = [
    ("t", "float64", ()),
    ("flag", "bool", ()),
    ("count", "int64", (3,)),
    ("ok", "bool", (2,)),
    ("x", "float64", (2, 3)),
]


def test_layout_aligns_each_field_to_its_element_size():
    lay = cdr.layout(FIELDS)
    # t at 0 (8 bytes), flag at 8 (1), count aligned to 16 (24 bytes), ok at 40 (2), x aligned to 48 (48 bytes)
    assert [(f.name, f.offset) for f in lay.fields] == [("t", 0), ("flag", 8), ("count", 16), ("ok", 40), ("x", 48)]
    assert lay.size == 96


def test_schema_text_round_trips_with_shapes_and_comments():
    lay = cdr.layout(FIELDS)
    text = cdr.ros2msg_text(lay, {"x": "[m] two rows\nof positions", "t": "[s] time"})
    assert "float64[6] x  # shape [2, 3]; [m] two rows of positions" in text.splitlines()
    assert text.splitlines()[0] == "float64 t  # [s] time"
    assert cdr.parse_ros2msg("# a header comment\n" + text) == lay


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("string name\n", "type 'string'"),
        ("float64[] x\n", "cannot read"),
        ("float64 X\n", "cannot read"),
        ("MSG: a/B\n", "nested"),
    ],
)
def test_unsupported_schemas_are_rejected_with_the_reason(text, match):
    with pytest.raises(cdr.CdrSchemaError, match=match):
        cdr.parse_ros2msg(text)


def test_bad_field_definitions_are_rejected():
    with pytest.raises(cdr.CdrSchemaError, match="dtype 'float32'"):
        cdr.layout([("a", "float32", ())])
    with pytest.raises(cdr.CdrSchemaError, match="unique"):
        cdr.layout([("a", "float64", ()), ("a", "float64", ())])


def _values(rng):
    return {
        "t": 0.25,
        "flag": True,
        "count": np.array([1, -2, 3]),
        "ok": np.array([False, True]),
        "x": rng.normal(size=(2, 3)),
    }


def test_encoded_bytes_are_the_hand_built_cdr_payload():
    lay = cdr.layout(FIELDS)
    v = _values(np.random.default_rng(1))
    want = (
        b"\x00\x01\x00\x00"
        + struct.pack("<d", 0.25)
        + b"\x01"
        + bytes(7)
        + struct.pack("<3q", 1, -2, 3)
        + b"\x00\x01"
        + bytes(6)
        + struct.pack("<6d", *v["x"].ravel())
    )
    assert cdr.CdrEncoder(lay).encode(v) == want
    back = cdr.decode(lay, want)
    assert back["t"] == 0.25 and bool(back["flag"]) and back["count"].tolist() == [1, -2, 3]
    assert np.array_equal(back["x"], v["x"]) and back["ok"].tolist() == [False, True]


def test_the_ros2_decoder_reads_our_messages():
    """An independent CDR implementation (mcap-ros2-support, as ROS 2 tools and Foxglove decode) agrees."""
    lay = cdr.layout(FIELDS)
    v = _values(np.random.default_rng(2))
    buf = io.BytesIO()
    w = FastMcapWriter(buf)
    w.start()
    sid = w.register_schema("test/msg/Mixed", "ros2msg", cdr.ros2msg_text(lay, {"x": "[m] positions"}).encode())
    ch = w.register_channel("/mixed", "cdr", sid)
    w.add_message(ch, log_time=5, data=cdr.CdrEncoder(lay).encode(v), publish_time=5)
    w.finish()
    buf.seek(0)
    ((_s, _c, _m, msg),) = list(make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert msg.t == 0.25 and msg.flag is True and list(msg.count) == [1, -2, 3] and list(msg.ok) == [False, True]
    assert np.array_equal(np.array(msg.x), v["x"].ravel())


def test_decode_fields_gathers_rows_and_checks_headers():
    lay = cdr.layout([("t", "float64", ()), ("p", "float64", (2,))])
    enc = cdr.CdrEncoder(lay)
    blob = b"junk"
    starts = []
    for k in range(5):
        starts.append(len(blob))
        blob += enc.encode({"t": k, "p": [k, -k]}) + b"x" * k  # other records between the payloads
    rec = cdr.decode_fields(lay, blob, np.array(starts), ["t", "p"])
    assert rec["t"].tolist() == [0, 1, 2, 3, 4] and rec["p"][:, 1].tolist() == [0, -1, -2, -3, -4]
    bad = bytearray(blob)
    bad[starts[3] + 1] = 0  # big-endian encapsulation
    with pytest.raises(ValueError, match="message 3"):
        cdr.decode_fields(lay, bytes(bad), np.array(starts), ["t"])
    with pytest.raises(ValueError, match="bytes"):
        cdr.decode(lay, blob[starts[0] : starts[0] + 10])


def test_message_block_writes_the_bytes_of_single_messages():
    """add_message_block == the same messages through add_message (records, indexes, statistics, chunks),
    also with a common prefix and the rest of each payload a strided view (how the log writes CDR)."""
    rng = np.random.default_rng(3)
    payloads = rng.integers(0, 256, size=(700, 40), dtype=np.uint8)
    payloads[:, :4] = [0, 1, 0, 0]  # the CDR encapsulation header, common to all messages
    times = np.arange(700, dtype=np.int64) * 1_000_000
    files = []
    for blockwise in (False, True, "prefix"):
        buf = io.BytesIO()
        w = FastMcapWriter(buf, chunk_size=8192)
        w.start()
        sid = w.register_schema("s", "ros2msg", b"uint8[40] data\n")
        a = w.register_channel("/a", "cdr", sid)
        b = w.register_channel("/b", "cdr", sid)
        for lo in range(0, 700, 100):
            if blockwise == "prefix":
                w.add_message_block(
                    a, times[lo : lo + 100], payloads[lo : lo + 100, 4:], lo, prefix=b"\x00\x01\x00\x00"
                )
            elif blockwise:
                w.add_message_block(a, times[lo : lo + 100], payloads[lo : lo + 100], lo)
            else:
                for k in range(lo, lo + 100):
                    w.add_message(
                        a, log_time=int(times[k]), data=payloads[k].tobytes(), publish_time=int(times[k]), sequence=k
                    )
            w.add_message(b, log_time=int(times[lo]), data=b"z", publish_time=int(times[lo]), sequence=lo)
        w.finish()
        files.append(buf.getvalue())
    assert files[0] == files[2]
    assert files[0] == files[1]
    reader = make_reader(io.BytesIO(files[1]), validate_crcs=True)
    got = [(m.sequence, m.data) for _s, c, m in reader.iter_messages(topics=["/a"])]
    assert got == [(k, payloads[k].tobytes()) for k in range(700)]


def test_decode_fields_reads_only_the_named_fields_from_strided_and_gathered_runs():
    lay = cdr.layout([("t", "float64", ()), ("p", "float64", (2, 3)), ("b", "int64", ())])
    enc = cdr.CdrEncoder(lay)
    n = cdr.HEADER + lay.size
    blob, starts = b"", []
    for k in range(7):  # a run at stride n + 31 (records), then irregular gaps
        starts.append(len(blob))
        blob += enc.encode({"t": k, "p": np.full((2, 3), -k), "b": 10 * k}) + b"r" * (31 if k < 4 else k)
    got = cdr.decode_fields(lay, blob, np.array(starts), ["b", "p"])
    assert got["b"].tolist() == [10 * k for k in range(7)] and got["b"].dtype == np.int64
    assert got["p"].shape == (7, 2, 3) and got["p"][:, 1, 2].tolist() == [-k for k in range(7)]
    assert set(got) == {"b", "p"}
    one_by_one = [cdr.decode(lay, blob[s0 : s0 + n])["p"] for s0 in starts]
    assert np.array_equal(np.array(one_by_one), got["p"])
    with pytest.raises(ValueError, match="beyond"):
        cdr.decode_fields(lay, blob[: starts[-1] + n - 1], np.array(starts), ["t"])
