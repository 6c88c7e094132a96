"""`inspect_text` lists every stream of every recording format, from the index where there is one."""

from __future__ import annotations

import re

import pytest
from _synth_recordings import write_folder, write_json_mcap, write_ros1_bag

from any2policy.data.inspect import inspect_text

pytestmark = pytest.mark.xdist_group("real_recordings")


def _row(text: str, topic: str) -> list[list[str]]:
    return [line.split() for line in text.splitlines() if line.split()[:1] == [topic]]


def test_inspect_ouster_lists_both_rosout_channels(real_data):
    text = inspect_text(real_data / "ouster_os1_mcap/ouster_os1_64.mcap")
    assert "MCAP, profile ros1" in text and "273 messages, 11 streams" in text
    assert "span      0.183 s" in text
    rosout = _row(text, "/rosout")
    assert [r[3] for r in rosout] == ["10", "2"] and all(r[1] == "rosgraph_msgs/Log" for r in rosout)
    (pk,) = _row(text, "/os1_node/lidar_packets")
    assert pk[1:4] == ["ouster_ros/PacketMsg", "ros1", "206"]
    (pts,) = _row(text, "/os1_cloud_node/points")
    assert pts[1:4] == ["sensor_msgs/PointCloud2", "ros1", "2"] and abs(float(pts[4]) - 10.14) < 0.01
    assert "metadata  (none)" in text


def test_inspect_kuka_and_talkers(real_data):
    text = inspect_text(real_data / "kuka_lwr_joint_states_ros1/kuka_lwr.bag")
    (js,) = _row(text, "/joint_states")
    assert "ROS 1 bag" in text and js[2:5] == ["ros1", "4101", "100.00"] and js[6] == "41.001"
    for p in ("rosbag2_talker/sqlite3", "rosbag2_talker/mcap", "rosbag2_talker/mcap/talker.mcap"):
        text = inspect_text(real_data / p)
        (topic,) = _row(text, "/topic")
        assert topic[1:4] == ["std_msgs/msg/String", "cdr", "10"], p
        (params,) = _row(text, "/parameter_events")
        assert params[3:] == ["0", "-", "-", "-"], p
        assert re.search(r"span +4\.531 s +from 2020-04-02T22:23:55\.112Z", text), p


def test_inspect_synthetic_folder_json_and_damaged(tmp_path):
    write_folder(tmp_path / "ep", video=False)
    text = inspect_text(tmp_path / "ep")
    assert "episode folder" in text and re.search(r"metadata  episode: .*task=pick", text) and "seed=3" in text
    (cam,) = _row(text, "cam_front")
    assert cam[1:5] == ["sensor_msgs/msg/Image", "folder", "4", "20.00"]
    p = tmp_path / "j.mcap"
    write_json_mcap(p)
    text = inspect_text(p)
    (pk,) = _row(text, "/packets")
    assert pk[2] == "flatbuffer" and "no decoder for this encoding" in " ".join(pk)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes()[:-100])
    text = inspect_text(cut)
    assert "damaged" in text and _row(text, "/cam")[0][3] == "1"


def test_inspect_salvaged_ros1_bag(tmp_path):
    p = tmp_path / "run.bag"
    write_ros1_bag(p, "bz2", n=200, chunk_bytes=2048)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    text = inspect_text(cut)
    assert "ROS 1 bag" in text and "damaged   at byte " in text and "rosbags cannot open it" in text
    (js,) = _row(text, "/joint_states")
    assert 0 < int(js[3]) < 200
