"""The log reader against the real writer (RunLog), the mcap library's own reader, and damaged files."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest
from helpers.synthetic import Topic, write_log
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from quadfleet.analysis.runseries import align
from quadfleet.runlog import foxglove
from quadfleet.runlog.reader import LogFormatError, read_log
from quadfleet.runlog.scanner import index_spans

SCENARIO = {"name": "reader-test", "method": "ftc", "duration": 1.0, "formation": {"offsets": [[0.0, 0.0, 0.0]]}}


def _random_run(path, n_t=1500, n=4, seed=0):
    rng = np.random.default_rng(seed)
    t = np.round(np.arange(n_t) * 1e-3, 9)
    pos = rng.normal(scale=50.0, size=(n_t, n, 3))
    pos[7, 2, 1] = np.nan  # orjson writes NaN as null
    quat = rng.normal(size=(n_t, n, 4))
    gain = rng.uniform(0.0, 20.0, size=(n_t, n))
    branch = rng.integers(0, 3, size=(n_t, n))
    lead = rng.normal(size=(n_t, 3))
    write_log(
        path,
        SCENARIO,
        {
            "outer": Topic(t, {"thrust": gain, "branch": branch, "n_gain": gain * 2.0}),
            "plant": Topic(t, {"position": pos, "quaternion": quat}),
            "leader": Topic(t, {"leader_position": lead}),
        },
        events=[(0.0, "started", "x"), (t[-1], "finished", "y")],
    )
    return {"t": t, "position": pos, "quaternion": quat, "thrust": gain, "branch": branch, "leader": lead}


WANT = {
    "/signals/plant": ["position", "quaternion"],
    "/signals/outer": ["thrust", "branch"],
    "/signals/leader": ["leader_position"],
}


def test_round_trip_through_the_real_writer(tmp_path):
    path = tmp_path / "run.mcap"
    ref = _random_run(path)
    log = read_log(path, WANT)
    assert log.complete and log.warnings == []
    plant = log.series["/signals/plant"]
    assert np.allclose(plant.t, ref["t"], rtol=0, atol=1e-12)
    assert np.array_equal(plant["position"], ref["position"], equal_nan=True)  # exact float round trip
    assert np.isnan(plant["position"][7, 2, 1])
    assert np.array_equal(plant["quaternion"], ref["quaternion"])
    outer = log.series["/signals/outer"]
    assert np.array_equal(outer["thrust"], ref["thrust"]) and np.array_equal(outer["branch"], ref["branch"])
    assert "n_gain" not in outer  # only what was asked for is decoded
    assert np.array_equal(log.series["/signals/leader"]["leader_position"], ref["leader"])
    assert [foxglove.event_fields(e)[1] for e in log.messages["/events"]] == ["started", "finished"]
    assert log.scenario["name"] == "reader-test" and log.run["status"] == "completed"
    assert set(log.topics) >= {"/signals/plant", "/signals/outer", "/signals/leader", "/events"}
    with pytest.raises(LogFormatError, match="/signals/inner"):
        log.require("/signals/inner", "torque")
    with pytest.raises(LogFormatError, match="velocity"):
        log.require("/signals/plant", "velocity")


def test_agrees_with_the_mcap_library_reader(tmp_path):
    path = tmp_path / "run.mcap"
    _random_run(path, n_t=3000, n=6, seed=3)
    """Our CDR decoding vs the reference mcap reader with the independent ROS 2 CDR decoder (mcap-ros2-support)."""
    from mcap_ros2.decoder import DecoderFactory

    ours = read_log(path, {"/signals/plant": ["position"]}).series["/signals/plant"]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs = [(m.log_time, d) for _, _, m, d in reader.iter_decoded_messages(topics=["/signals/plant"])]
    assert len(msgs) == len(ours) == 3000
    assert np.array_equal(ours.t_ns, [lt for lt, _ in msgs])
    assert np.allclose(ours.t, [m.t for _, m in msgs], rtol=0, atol=1e-12)  # log time = the t field
    lib = np.array([m.position for _, m in msgs], dtype=float).reshape(-1, 6, 3)  # row-major (N, 3)
    assert np.array_equal(ours["position"], lib, equal_nan=True)


def _write_raw(
    path,
    messages,
    compression=CompressionType.ZSTD,
    chunk_size=4096,
    index=IndexType.ALL,
    chunking=True,
    late_topic=None,
):
    """messages: list of (topic, log_time_ns, payload bytes); topics registered in order of appearance."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=compression, index_types=index, use_chunking=chunking)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        w.add_metadata("scenario", {"toml": 'name = "raw"\n'})
        channels = {}
        for k, (topic, lt, data) in enumerate(messages):
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "json", sid)
            w.add_message(channels[topic], log_time=lt, data=data, publish_time=lt, sequence=k)
        w.finish()


def _message(t, position, style):
    if style == "compact":
        return orjson.dumps({"t": t, "position": position})
    if style == "spaced":  # another writer: spaces, indentation, other key order
        return json.dumps({"position": position, "extra": "a]]b", "t": t}, indent=1).encode()
    return json.dumps({"t": t, "position": position}).encode()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("index", [IndexType.ALL, IndexType.NONE])
def test_any_json_layout_compression_and_index(tmp_path, compression, index):
    rng = np.random.default_rng(4)
    pos = rng.normal(size=(300, 2, 3))
    styles = ["compact", "spaced", "plain"]
    msgs = [("/signals/plant", k * 1000, _message(k * 1e-6, pos[k].tolist(), styles[k % 3])) for k in range(300)]
    path = tmp_path / "raw.mcap"
    _write_raw(path, msgs, compression=compression, index=index)
    s = read_log(path, {"/signals/plant": ["position", "nonexistent"]}).series["/signals/plant"]
    assert np.array_equal(s["position"], pos) and "nonexistent" not in s
    assert np.array_equal(s.t_ns, np.arange(300) * 1000)


def test_unchunked_out_of_order_and_late_channels(tmp_path):
    pos = np.arange(60, dtype=float).reshape(10, 2, 3)
    order = [3, 1, 2, 0, 4, 9, 8, 5, 6, 7]
    msgs = [("/signals/plant", k * 10, _message(k * 1e-8, pos[k].tolist(), "compact")) for k in order]
    msgs.insert(6, ("/signals/leader", 5, orjson.dumps({"t": 5e-9, "leader_position": [1.0, 2.0, 3.0]})))
    for chunking in (True, False):
        path = tmp_path / f"raw{chunking}.mcap"
        _write_raw(path, msgs, chunking=chunking, chunk_size=200)  # the leader channel appears in a later chunk
        log = read_log(path, {"/signals/plant": ["position"], "/signals/leader": ["leader_position"]})
        s = log.series["/signals/plant"]
        assert np.array_equal(s.t_ns, np.arange(10) * 10)  # sorted by time
        assert np.array_equal(s["position"], pos)
        assert np.array_equal(log.series["/signals/leader"]["leader_position"], [[1.0, 2.0, 3.0]])


@pytest.mark.parametrize("threads", [0, 1])  # decompressed in the caller or a thread
def test_truncated_log_is_read_up_to_the_cut(tmp_path, threads):
    path = tmp_path / "run.mcap"
    ref = _random_run(path, n_t=20000, n=6)
    full = path.read_bytes()
    for frac in (0.3, 0.77):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(full[: int(len(full) * frac)])
        log = read_log(cut, WANT, threads=threads)
        assert not log.complete
        assert log.warnings and "truncated" in log.warnings[0]
        assert log.run is None and log.scenario["name"] == "reader-test"  # scenario metadata is at the start
        s = log.series["/signals/plant"]
        k = len(s)
        assert 0 < k < 20000
        assert np.allclose(s.t, ref["t"][:k], rtol=0, atol=1e-12)
        assert np.array_equal(s["position"], ref["position"][:k], equal_nan=True)


@pytest.mark.parametrize("threads", [0, 1])  # decompressed in the caller or a thread
def test_damaged_chunk_stops_the_scan_there(tmp_path, threads):
    path = tmp_path / "run.mcap"
    ref = _random_run(path, n_t=20000, n=6)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(range(64))  # garbage inside a compressed chunk
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad, WANT, threads=threads)
    assert not log.complete
    assert any("stopped reading" in w for w in log.warnings)
    s = log.series["/signals/plant"]
    assert 0 < len(s) < 20000
    assert np.array_equal(s["position"], ref["position"][: len(s)], equal_nan=True)


def test_not_mcap_empty_and_missing_files(tmp_path):
    txt = tmp_path / "notes.mcap"
    txt.write_text("this is not a log\n")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        read_log(txt, WANT)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        read_log(empty, WANT)
    with pytest.raises(LogFormatError, match="no such file"):
        read_log(tmp_path / "missing.mcap", WANT)


def test_index_spans_rejects_an_index_that_does_not_tile_the_chunk():
    def rec(cid, lt, payload):
        body = cid.to_bytes(2, "little") + (0).to_bytes(4, "little") + lt.to_bytes(8, "little") * 2 + payload
        return b"\x05" + len(body).to_bytes(8, "little") + body

    r1, r2 = rec(1, 10, b'{"t":1}'), rec(2, 20, b'{"t":2}')
    data = r1 + r2
    idx = [(1, np.array([[10, 0]], dtype=np.uint64)), (2, np.array([[20, len(r1)]], dtype=np.uint64))]
    spans = index_spans(data, idx)
    assert spans.spans(1) == ([31], [len(r1)], [10]) and spans.spans(2) == ([len(r1) + 31], [len(data)], [20])
    assert spans.spans(7) is None
    assert index_spans(data, idx[:1]) is None  # channel 2's record is not indexed: walk instead
    wrong = [(1, np.array([[10, 0]], dtype=np.uint64)), (3, np.array([[20, len(r1)]], dtype=np.uint64))]
    assert index_spans(data, wrong) is None  # the index names another channel
    assert index_spans(b"\x04" + data, idx) is None  # offsets do not point at message records


def test_align_exact_interpolated_and_outside():
    src = np.array([0, 10, 20, 30], dtype=np.int64)
    val = np.array([[0.0], [1.0], [2.0], [3.0]])
    assert np.array_equal(align(src, val, src), val)
    out = align(src, val, np.array([-5, 10, 15, 30, 35], dtype=np.int64))
    assert np.isnan(out[0, 0]) and out[1, 0] == 1.0 and out[2, 0] == pytest.approx(1.5) and out[3, 0] == 3.0
    assert np.isnan(out[4, 0])


def test_non_numeric_field_is_a_format_error(tmp_path):
    msgs = [("/signals/plant", k, orjson.dumps({"t": k * 1e-9, "position": "north"})) for k in range(3)]
    path = tmp_path / "text.mcap"
    _write_raw(path, msgs)
    with pytest.raises(LogFormatError, match="not a numeric array"):
        read_log(path, {"/signals/plant": ["position"]})


@pytest.mark.parametrize("threads", [0, 1])  # decompressed in the caller or a thread
def test_crc_mismatch_in_an_uncompressed_chunk(tmp_path, threads):
    pos = np.arange(3000, dtype=float).reshape(500, 2, 3) + 0.25
    msgs = [("/signals/plant", k, _message(k * 1e-9, pos[k].tolist(), "compact")) for k in range(500)]
    path = tmp_path / "plain.mcap"
    _write_raw(path, msgs, compression=CompressionType.NONE, chunk_size=8192)
    assert read_log(path, {"/signals/plant": ["position"]}).warnings == []
    data = bytearray(path.read_bytes())
    k = data.index(b"1500.25")  # a digit in a message of a middle chunk
    data[k] = ord("7")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad, {"/signals/plant": ["position"]}, threads=threads)
    assert any("CRC" in w for w in log.warnings)
    s = log.series["/signals/plant"]
    assert 0 < len(s) < 250 and np.array_equal(s["position"], pos[: len(s)])


def test_damaged_value_in_a_file_without_crcs_ends_the_topic_there(tmp_path):
    pos = np.arange(3000, dtype=float).reshape(500, 2, 3) + 0.25
    msgs = [("/signals/plant", k, _message(k * 1e-9, pos[k].tolist(), "compact")) for k in range(500)]
    msgs[300] = ("/signals/plant", 300, msgs[300][2].replace(b"1800.25", b'"oops"'))
    msgs[320] = ("/signals/plant", 320, orjson.dumps({"t": 3.2e-7, "position": [1.0, 2.0]}))
    path = tmp_path / "nocrc.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=8192, compression=CompressionType.NONE, enable_crcs=False)
        w.start()
        ch = w.register_channel("/signals/plant", "json", w.register_schema("x", "jsonschema", b"{}"))
        for _, lt, data in msgs:
            w.add_message(ch, log_time=lt, data=data, publish_time=lt)
        w.finish()
    log = read_log(path, {"/signals/plant": ["position"]})
    s = log.series["/signals/plant"]
    assert len(s) == 300 and np.array_equal(s["position"], pos[:300])
    assert any("non-numeric 'position'" in w for w in log.warnings)
