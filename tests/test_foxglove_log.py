"""A compact log as Foxglove reads it: every message decodes with Foxglove's MCAP and ROS 2 libraries, the
frames put the NED data under a z-up root, the time base is the documented one, and every message path of
the shipped layout (foxglove/quadfleet.json) names a logged field."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader

from quadfleet.cosim.runner import run_scenario
from quadfleet.runlog import foxglove
from quadfleet.scenarios.loader import load_scenario

LAYOUT = Path(__file__).resolve().parents[1] / "foxglove" / "quadfleet.json"


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    out = tmp_path_factory.mktemp("fox") / "run.mcap"
    res = run_scenario(load_scenario("paper-sim1", ["duration=0.2"]), out, handle_signals=False)
    assert res.status == "completed"
    return out


class JsonDecoders(DecoderFactory):
    """The JSON messages (scene, transforms, events) as a JSON reader sees them."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def test_every_message_decodes_with_the_foxglove_libraries(log):
    decoders = pytest.importorskip("mcap_ros2.decoder")
    counts: dict[str, int] = {}
    with open(log, "rb") as f:
        reader = make_reader(f, decoder_factories=[decoders.DecoderFactory(), JsonDecoders()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.message_encoding == "json":
                assert isinstance(decoded, dict)
            else:
                base = foxglove.parse_start_time(foxglove.DEFAULT_START_TIME)
                assert round(decoded.t * 1e9) + base == message.log_time  # CDR t + the time base
    assert counts["/signals/plant"] == 201 and counts["/scene/static"] == 1 and counts["/tf"] == 5


def test_frames_time_base_and_events(log):
    with open(log, "rb") as f:
        reader = make_reader(f)
        msgs = {}
        for schema, channel, message in reader.iter_messages(topics=["/tf", "/events", "/scene"]):
            msgs.setdefault(channel.topic, []).append((schema.name, json.loads(message.data), message.log_time))
    name, tf, at = msgs["/tf"][0]
    assert name == "foxglove.FrameTransforms" and at == 1_704_067_200_000_000_000  # 2024-01-01T00:00:00Z
    root = tf["transforms"][0]
    assert (root["parent_frame_id"], root["child_frame_id"]) == ("world", "ned")
    assert root["rotation"] == foxglove.NED_IN_WORLD
    assert {t["parent_frame_id"] for t in tf["transforms"][1:]} == {"ned"}
    assert {e["frame_id"] for e in msgs["/scene"][0][1]["entities"]} == {"ned"}
    assert all("obstacle" not in e["id"] for _n, m, _t in msgs["/scene"] for e in m["entities"])  # sent once, apart
    names = [(n, m["name"], m["level"]) for n, m, _t in msgs["/events"]]
    assert names == [("foxglove.Log", "started", 2), ("foxglove.Log", "finished", 2)]


def test_the_layouts_message_paths_are_logged(log):
    layout = json.loads(LAYOUT.read_text())
    with open(log, "rb") as f:
        summary = make_reader(f).get_summary()
    fields = {}
    for ch in summary.channels.values():
        text = summary.schemas[ch.schema_id].data.decode()
        found = re.finditer(r"^\S+?(?:\[(\d+)\])? (\w+)", text, re.M)
        fields[ch.topic] = {m.group(2): int(m.group(1) or 1) for m in found}
    paths = [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]
    assert paths
    for path in paths:
        topic, field, index = re.fullmatch(r"(/[\w/]+)\.(\w+)\[(\d+)\]", path).groups()
        assert field in fields[topic] and int(index) < fields[topic][field], path
    for cfg in layout["configById"].values():
        for topic in cfg.get("topics", {}):
            assert topic in fields, topic
