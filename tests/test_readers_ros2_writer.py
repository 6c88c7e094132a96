"""The ROS 2 MCAP writer produces files that the reference decoder (mcap_ros2) reads back exactly."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from any2policy.data.writers.ros2_mcap import Ros2McapWriter


def _decoded(path):
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        header = r.get_header()
        summary = r.get_summary()
        msgs = [(c.topic, s.name, s.encoding, c.message_encoding, m.log_time, d)
                for s, c, m, d in r.iter_decoded_messages()]
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    return header, summary, msgs, meta


def test_writer_matches_ros2_bag_record_layout(tmp_path):
    p = tmp_path / "ep.mcap"
    rgb = np.random.default_rng(0).integers(0, 255, (4, 5, 3), dtype=np.uint8)
    with Ros2McapWriter(p) as w:
        w.metadata("episode", {"task": "reach", "seed": 3})
        w.image("/cam", 1_000, rgb, frame_id="cam")
        w.joint_state("/js", 2_000, ["a", "b"], [0.5, -0.5], header_stamp_ns=0)
        w.string("/instruction", 3_000, "open the drawer")
    header, summary, msgs, meta = _decoded(p)
    assert header.profile == "ros2"
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
    assert meta == {"episode": {"task": "reach", "seed": "3"}}
    (_, n0, _, _, lt0, img), (_, _, _, _, _, js), (_, _, _, _, _, s) = msgs
    assert (n0, lt0, img.encoding, img.step, img.frame_id if hasattr(img, "frame_id") else img.header.frame_id) == (
        "sensor_msgs/msg/Image", 1_000, "rgb8", 15, "cam")
    np.testing.assert_array_equal(np.frombuffer(img.data, np.uint8).reshape(4, 5, 3), rgb)
    assert img.header.stamp.nanosec == 1_000
    assert js.header.stamp.sec == 0 and js.header.stamp.nanosec == 0 and list(js.name) == ["a", "b"]
    assert s.data == "open the drawer"


def test_writer_leaves_nothing_on_error(tmp_path):
    p = tmp_path / "ep.mcap"
    with pytest.raises(RuntimeError), Ros2McapWriter(p) as w:
        w.string("/s", 1, "x")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
