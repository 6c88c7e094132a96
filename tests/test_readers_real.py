"""Every public recording in ../shared/data/real opens, lists what its README says, and decodes."""

from __future__ import annotations

import numpy as np
import pytest

from any2policy.data.messages import ImageMsg, JointStateMsg, PointCloudMsg, TextMsg, TransformMsg, UnknownMsg
from any2policy.data.readers import open_recording
from any2policy.data.readers.registry import discover_recordings

pytestmark = pytest.mark.xdist_group("real_recordings")


def test_ouster_mcap_streams_from_summary(real_data):
    with open_recording(real_data / "ouster_os1_mcap/ouster_os1_64.mcap") as rec:
        streams = rec.streams()
        assert sum(s.count for s in streams) == 273
        # Two channels publish /rosout (player and recorder): both listed.
        assert [s.count for s in streams if s.name == "/rosout"] == [10, 2]
        types = {s.name: s.type_name for s in streams}
        assert types["/os1_cloud_node/points"] == "sensor_msgs/PointCloud2"
        assert types["/os1_node/lidar_packets"] == "ouster_ros/PacketMsg"
        assert {s.encoding for s in streams} == {"ros1"}
        span = max(s.end_ns for s in streams) - min(s.start_ns for s in streams)
        assert 0.17e9 < span < 0.19e9


def test_ouster_pointcloud_and_mono_images(real_data):
    with open_recording(real_data / "ouster_os1_mcap/ouster_os1_64.mcap") as rec:
        got = list(rec.messages(["/os1_cloud_node/points", "/img_node/range_image", "/os1_node/imu_packets"]))
    times = [t for _, t, _ in got]
    assert times == sorted(times)
    clouds = [m for s, _, m in got if s == "/os1_cloud_node/points"]
    images = [m for s, _, m in got if s == "/img_node/range_image"]
    assert len(clouds) == 2 and len(images) == 2
    assert all(isinstance(m, UnknownMsg) and m.type_name == "ouster_ros/PacketMsg"
               for s, _, m in got if s == "/os1_node/imu_packets")
    pc = clouds[0]
    assert isinstance(pc, PointCloudMsg) and pc.frame_id == "os1_lidar"
    assert pc.xyz.dtype == np.float32 and pc.xyz.shape[1] == 3
    assert 0 < len(pc.xyz) <= 2048 * 64 and np.isfinite(pc.xyz).all()
    assert set(pc.fields) == {"intensity", "t", "reflectivity", "ring", "noise", "range"}
    assert pc.fields["ring"].max() <= 63
    # A lidar sees metres, not kilometres or zeros only.
    r = np.linalg.norm(pc.xyz, axis=1)
    assert 0.5 < np.median(r[r > 0]) < 100
    img = images[0]
    assert isinstance(img, ImageMsg) and img.pixels.shape == (64, 2048) and img.pixels.dtype == np.uint8
    assert img.encoding == "mono8" and img.stamp_ns == pc.stamp_ns


def test_ouster_tf_static(real_data):
    with open_recording(real_data / "ouster_os1_mcap/ouster_os1_64.mcap") as rec:
        tfs = [m for _, _, m in rec.messages(["/tf_static"])]
    assert all(isinstance(m, TransformMsg) for m in tfs) and {m.child for m in tfs} >= {"os1_imu"}
    assert all(abs(np.linalg.norm(m.rotation_xyzw) - 1) < 1e-6 for m in tfs)


def test_kuka_ros1_joint_states(real_data):
    with open_recording(real_data / "kuka_lwr_joint_states_ros1/kuka_lwr.bag") as rec:
        (s,) = rec.streams()
        assert (s.name, s.type_name, s.encoding, s.count) == ("/joint_states", "sensor_msgs/msg/JointState", "ros1", 4101)
        assert 99 < s.rate_hz < 101
        msgs = list(rec.messages())
    assert len(msgs) == 4101
    t = np.array([x[1] for x in msgs])
    assert (np.diff(t) >= 0).all()
    js = msgs[0][2]
    assert isinstance(js, JointStateMsg) and len(js.name) == 7
    assert js.position.shape == js.velocity.shape == js.effort.shape == (7,)
    assert js.stamp_ns is not None and abs(js.stamp_ns - msgs[0][1]) < 0.1e9
    pos = np.stack([m.position for _, _, m in msgs])
    assert np.ptp(pos, axis=0).max() > 0.01  # the arm moves


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_rosbag2_talker_both_storages(real_data, storage):
    with open_recording(real_data / "rosbag2_talker" / storage) as rec:
        streams = {s.name: s for s in rec.streams()}
        assert streams["/topic"].type_name == "std_msgs/msg/String" and streams["/topic"].count == 10
        assert streams["/parameter_events"].count == 0
        texts = [m.text for _, _, m in rec.messages(["/topic"])]
    assert texts == [f"Hello, world! {i}" for i in range(10)]


def test_bare_talker_mcap_matches_folder(real_data):
    with open_recording(real_data / "rosbag2_talker/mcap/talker.mcap") as rec:
        got = [(t, m.text) for _, t, m in rec.messages(["/topic"]) if isinstance(m, TextMsg)]
    with open_recording(real_data / "rosbag2_talker/sqlite3") as rec:
        want = [(t, m.text) for _, t, m in rec.messages(["/topic"])]
    assert got == want


def test_discover_finds_every_recording(real_data):
    found = {p.relative_to(real_data).as_posix() for p in discover_recordings(real_data)}
    assert found == {"ouster_os1_mcap/ouster_os1_64.mcap", "kuka_lwr_joint_states_ros1/kuka_lwr.bag",
                     "rosbag2_talker/mcap", "rosbag2_talker/sqlite3"}


def test_not_a_recording_is_one_line_error(real_data):
    from any2policy.common.errors import DataError

    with pytest.raises(DataError, match="not a recording"):
        open_recording(real_data / "README.md")
    with pytest.raises(DataError, match="no such"):
        open_recording(real_data / "nope.mcap")
    with (open_recording(real_data / "kuka_lwr_joint_states_ros1/kuka_lwr.bag") as rec,
          pytest.raises(DataError, match="no such topic.*/cmd")):
        next(rec.messages(["/cmd"]))
