"""Synthesised recordings of every format and message type round-trip to the normalised values."""

from __future__ import annotations

import numpy as np
import pytest
from _synth_recordings import (
    AUDIO,
    DEPTH_MM,
    JOINTS,
    RGB,
    T0,
    K,
    Rosbag2Writer,
    smooth_rgb,
    write_folder,
    write_foxglove_protobuf,
    write_foxglove_video,
    write_json_mcap,
    write_ros1_bag,
    write_ros2_everything,
)

from any2policy.data.messages import (
    AudioInfoMsg,
    AudioMsg,
    CameraInfoMsg,
    DepthMsg,
    ImageMsg,
    JointStateMsg,
    PointCloudMsg,
    TextMsg,
    TransformMsg,
    UnknownMsg,
    VectorMsg,
)
from any2policy.data.readers import open_recording
from any2policy.data.writers.ros2_mcap import Ros2McapWriter


@pytest.fixture(scope="module")
def ros2_mcap(tmp_path_factory):
    p = tmp_path_factory.mktemp("ros2") / "all.mcap"
    with Ros2McapWriter(p) as w:
        truth = write_ros2_everything(w)
    return p, truth


def _by_topic(path, streams=None):
    with open_recording(path) as rec:
        out = {}
        for topic, t, msg in rec.messages(streams):
            out.setdefault(topic, []).append((t, msg))
    return out


def check_everything(got: dict, truth: dict) -> None:
    """The assertions shared by the MCAP and bag-folder round trips."""
    one = {k: v[0][1] for k, v in got.items()}
    for enc in ("rgb8", "bgr8", "rgba8", "bgra8", "png"):
        m = one[f"/cam/{enc}"]
        assert isinstance(m, ImageMsg) and m.pixels.dtype == np.uint8, enc
        np.testing.assert_array_equal(m.pixels, RGB, err_msg=enc)
    assert one["/cam/rgb8"].frame_id == "cam" and one["/cam/rgb8"].stamp_ns == got["/cam/rgb8"][0][0]
    np.testing.assert_array_equal(one["/cam/mono8"].pixels, RGB[..., 0])
    mono16 = one["/cam/mono16"]
    assert isinstance(mono16, ImageMsg) and mono16.pixels.dtype == np.uint16  # mono16 is not depth
    np.testing.assert_array_equal(mono16.pixels, truth["mono16"])
    for topic in ("/cam/depth16", "/cam/depth32", "/cam/compressed_depth"):
        d = one[topic]
        assert isinstance(d, DepthMsg) and d.depth_m.dtype == np.float32, topic
        np.testing.assert_allclose(d.depth_m, DEPTH_MM / 1000.0, atol=1e-6, err_msg=topic)
    jpeg = one["/cam/jpeg"]
    assert jpeg.pixels.shape == (32, 32, 3)
    assert np.abs(jpeg.pixels.astype(int) - smooth_rgb()).mean() < 3  # RGB, not BGR
    ci = one["/cam/camera_info"]
    assert isinstance(ci, CameraInfoMsg) and (ci.width, ci.height) == (8, 6) and ci.frame_id == "cam"
    np.testing.assert_allclose(ci.K, K)
    np.testing.assert_allclose(ci.D, [0.1, -0.2, 0, 0, 0.01])
    xyz, rgb, inten = truth["cloud"]
    pc = one["/points"]
    keep = ~np.isnan(xyz).any(1)
    assert isinstance(pc, PointCloudMsg) and pc.xyz.shape == (keep.sum(), 3) and pc.frame_id == "lidar"
    np.testing.assert_array_equal(pc.xyz, xyz[keep])
    np.testing.assert_array_equal(pc.rgb, rgb[keep])
    np.testing.assert_array_equal(pc.fields["intensity"], inten[keep])
    pxyz, pint = truth["padded"]
    pkeep = ~np.isnan(pxyz).any(1)
    for topic in ("/points_padded_le", "/points_padded_be"):
        p = one[topic]
        np.testing.assert_array_equal(p.xyz, pxyz[pkeep], err_msg=topic)
        np.testing.assert_allclose(p.fields["intensity"], pint[pkeep], rtol=1e-6)
        np.testing.assert_array_equal(p.fields["ring"], (np.arange(6) // 3)[pkeep])
    js = one["/joint_states"]
    assert isinstance(js, JointStateMsg) and js.name == JOINTS
    np.testing.assert_allclose(js.position, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(js.velocity, [1, 2, 3])
    assert js.effort.shape == (0,)
    pose = one["/ee_pose"]
    assert isinstance(pose, VectorMsg) and pose.kind == "pose" and pose.frame_id == "world"
    np.testing.assert_allclose(pose.values, [0.1, 0.2, 0.3, 0, 0, 0.70710678, 0.70710678])
    np.testing.assert_allclose(one["/ee_pose_bare"].values, [1, 2, 3, 0, 0, 0, 1])
    for topic in ("/cmd_vel", "/cmd_vel_stamped"):
        tw = one[topic]
        assert tw.kind == "twist" and len(tw.names) == 6
        np.testing.assert_allclose(tw.values, [0.5, 0, 0, 0, 0, 0.25])
    assert one["/cmd_vel"].stamp_ns is None and one["/cmd_vel_stamped"].frame_id == "base"
    cmd = one["/cmd"]
    assert cmd.names == ["dx", "dy", "dz", "grip"]
    np.testing.assert_allclose(cmd.values, [0.1, -0.2, 0.3, 1.0])
    np.testing.assert_allclose(one["/cmd32"].values, [0.5, 0.25])
    assert isinstance(one["/instruction"], TextMsg) and one["/instruction"].text == "open the drawer"
    tf = one["/tf"]
    assert isinstance(tf, TransformMsg) and (tf.parent, tf.child) == ("world", "cam")
    np.testing.assert_allclose(tf.translation, [1, 2, 3])
    info = one["/mic/audio_info"]
    assert isinstance(info, AudioInfoMsg) and (info.sample_rate, info.channels) == (16000, 1)
    au = one["/mic/audio"]
    assert isinstance(au, AudioMsg) and au.sample_rate == 16000 and au.samples.shape == (len(AUDIO), 1)
    np.testing.assert_array_equal(au.samples[:, 0], AUDIO)


def test_ros2_mcap_every_type_round_trips(ros2_mcap):
    path, truth = ros2_mcap
    got = _by_topic(path)
    check_everything(got, truth)
    with open_recording(path) as rec:
        ts = [t for _, t, _ in rec.messages()]
        assert ts == sorted(ts)
        assert {s.encoding for s in rec.streams()} == {"cdr"}
        assert all(s.extra["known_type"] for s in rec.streams())


def test_audio_topic_alone_takes_rate_from_its_audio_info(ros2_mcap):
    got = _by_topic(ros2_mcap[0], ["/mic/audio"])
    assert list(got) == ["/mic/audio"] and got["/mic/audio"][0][1].sample_rate == 16000


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bag_folder_round_trips(tmp_path, storage):
    bag = tmp_path / "bag"
    with Rosbag2Writer(bag, storage) as w:
        truth = write_ros2_everything(w)
    with open_recording(bag) as rec:
        assert type(rec).__name__ == "RosbagRecording"
        s = {x.name: x for x in rec.streams()}
        assert s["/joint_states"].count == 1 and s["/joint_states"].start_ns == T0 + 15_000_000
        assert rec.metadata() == {"custom_data": {"episode_task": "drawer-open"}}
    check_everything(_by_topic(bag), truth)


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_ros1_bag_round_trips(tmp_path, compression):
    p = tmp_path / "run.bag"
    truth = write_ros1_bag(p, compression)
    with open_recording(p) as rec:
        s = {x.name: x for x in rec.streams()}
        assert s["/joint_states"].count == 20 and s["/camera/image_raw"].count == 2
        assert abs(s["/joint_states"].rate_hz - 100) < 1e-6
        msgs = list(rec.messages())
    ts = [t for _, t, _ in msgs]
    assert ts == sorted(ts)
    pos = np.stack([m.position for topic, _, m in msgs if topic == "/joint_states"])
    np.testing.assert_allclose(pos, truth["positions"])
    img = next(m for topic, _, m in msgs if topic == "/camera/image_raw")
    np.testing.assert_array_equal(img.pixels, RGB)
    assert img.frame_id == "cam" and img.stamp_ns == T0
    info = next(m for topic, _, m in msgs if topic == "/camera/camera_info")
    np.testing.assert_allclose(info.K, K)  # ROS 1 spells it `K`
    assert next(m for topic, _, m in msgs if topic == "/instruction").text == "pick the cube"


def test_foxglove_protobuf_mcap(tmp_path):
    p = tmp_path / "fox.mcap"
    truth = write_foxglove_protobuf(p)
    got = _by_topic(p)
    raw = got["/cam/raw"][0][1]
    np.testing.assert_array_equal(raw.pixels, RGB)
    assert raw.stamp_ns == T0 and raw.frame_id == "cam"
    np.testing.assert_allclose(got["/cam/depth"][0][1].depth_m, DEPTH_MM / 1000, atol=1e-6)
    assert np.abs(got["/cam/jpeg"][0][1].pixels.astype(int) - smooth_rgb()).mean() < 3
    cal = got["/cam/calibration"][0][1]
    assert isinstance(cal, CameraInfoMsg) and cal.width == 8
    np.testing.assert_allclose(cal.K, K)
    pc = got["/points"][0][1]
    np.testing.assert_array_equal(pc.xyz, truth["xyz"])
    np.testing.assert_array_equal(pc.rgb, truth["rgba"][:, :3])
    au = got["/mic"][0][1]
    assert au.sample_rate == 16000 and (au.samples[:, 0] == AUDIO).all()
    tf = got["/tf"][0][1]
    assert (tf.parent, tf.child) == ("world", "cam") and tf.rotation_xyzw[3] == 1.0
    video = got["/cam/video"]
    assert len(video) == len(truth["video_frames"])  # one decoder per stream, every frame out, in order
    for (t, frame), want, i in zip(video, truth["video_frames"], range(len(video))):
        assert t == T0 + (i + 1) * 33_000_000 and frame.stamp_ns == t
        assert frame.pixels.shape == (32, 32, 3)
        errs = [np.abs(frame.pixels.astype(int) - w).mean() for w in truth["video_frames"]]
        assert int(np.argmin(errs)) == i and errs[i] < 6, (i, errs)
    with open_recording(p) as rec:
        assert {s.encoding for s in rec.streams()} == {"protobuf"}


@pytest.mark.parametrize("fmt", ["h265", "av1"])
def test_foxglove_compressed_video_codecs(tmp_path, fmt):
    p = tmp_path / f"{fmt}.mcap"
    frames = write_foxglove_video(p, fmt)
    messages = list(open_recording(p).messages())
    got = [m for _, _, m in messages]
    assert len(got) == len(frames) and all(m.encoding == fmt for m in got)
    # each frame at its own packet's log time (dav1d's frame threading had held them back 1-3 packets)
    assert [t for _, t, _ in messages] == [T0 + i * 33_000_000 for i in range(len(frames))]
    for i, m in enumerate(got):
        errs = [np.abs(m.pixels.astype(int) - f).mean() for f in frames]
        assert int(np.argmin(errs)) == i and errs[i] < 8, (i, errs)


def test_a_video_recorded_from_mid_stream_starts_at_its_first_keyframe(tmp_path, caplog):
    """A recording started while the encoder ran opens on P-frames whose keyframe it lacks: those are
    skipped with one warning (they rejected the whole recording), the rest decode at their own times."""
    from _synth_recordings import encode_video
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    frames, packets = encode_video("h264", 14, size=64)  # keyframes at 0 and 10 (g=10)
    p = tmp_path / "mid.mcap"
    with open(p, "wb") as f, Writer(f) as w:
        for i in range(3, 14):  # the first three packets, keyframe included, were never recorded
            t = T0 + i * 33_000_000
            w.write_message("/video", CompressedVideo(timestamp=Timestamp(seconds=t // 10**9, nanos=t % 10**9),
                                                      frame_id="cam", format="h264", data=packets[i]),
                            log_time=t, publish_time=t)
    got = list(open_recording(p).messages())
    assert [(t - T0) // 33_000_000 for _, t, _ in got] == [10, 11, 12, 13]
    for i, (_, _, m) in zip(range(10, 14), got):
        assert int(np.argmin([np.abs(m.pixels.astype(int) - f).mean() for f in frames])) == i
    assert sum("no keyframe yet" in r.message for r in caplog.records) == 1


def test_json_mcap_and_unknown_encoding(tmp_path):
    from any2policy.common.errors import DataError

    p = tmp_path / "j.mcap"
    write_json_mcap(p)
    with open_recording(p) as rec:
        s = {x.name: x for x in rec.streams()}
        assert s["/packets"].encoding == "flatbuffer" and not s["/packets"].extra["decodable"]
        got = {topic: m for topic, _, m in rec.messages()}
        np.testing.assert_array_equal(got["/cam"].pixels, RGB)  # bgr8 in JSON, base64 data
        assert got["/cam"].stamp_ns == T0 // 10**9 * 10**9 + 5
        assert got["/tf"].stamp_ns is None and list(got["/tf"].translation) == [1, 2, 3]
        assert isinstance(got["/packets"], UnknownMsg) and got["/packets"].type_name == "my.Packet"
        with pytest.raises(DataError) as e:
            next(rec.messages(["/cam", "/packets"]))
    assert "/packets" in str(e.value) and "j.mcap" in str(e.value) and "flatbuffer" in str(e.value)


def test_plain_folder(tmp_path):
    ep = tmp_path / "ep"
    truth = write_folder(ep)
    times = truth["times"]
    with open_recording(ep) as rec:
        assert type(rec).__name__ == "FolderRecording"
        s = {x.name: x for x in rec.streams()}
        assert set(s) == {"cam_front", "cam_wrist", "depth_front", "depth_front/camera_info", "state", "action",
                          "audio", "instruction"}
        assert s["cam_front"].count == 4 and abs(s["cam_front"].rate_hz - 20) < 1e-9
        assert s["audio"].count == 3 and s["audio"].type_name == "audio_common_msgs/msg/AudioData"
        assert rec.metadata() == {"episode": {"task": "pick", "seed": "3"}}
        msgs = list(rec.messages())
    ts = [t for _, t, _ in msgs]
    assert ts == sorted(ts) and ts[0] == T0
    by = {}
    for topic, t, m in msgs:
        by.setdefault(topic, []).append((t, m))
    np.testing.assert_array_equal(by["cam_front"][1][1].pixels, np.roll(RGB, 1, axis=1))
    np.testing.assert_allclose(by["depth_front"][2][1].depth_m, (DEPTH_MM + 2) / 1000, atol=1e-6)
    np.testing.assert_allclose(by["depth_front/camera_info"][0][1].K, K)
    wrist = by["cam_wrist"]
    assert [t for t, _ in wrist] == times and wrist[0][1].pixels.shape == (32, 32, 3)
    assert np.abs(wrist[3][1].pixels.astype(int) - np.roll(smooth_rgb(), 6, axis=0)).mean() < 4
    assert [m.position[0] for _, m in by["state"]] == pytest.approx([0, 0.1, 0.2, 0.3])
    act = by["action"]
    assert [t for t, _ in act] == times and act[0][1].names == ["dx", "dy", "grip"]  # sorted back
    assert [m.values[0] for _, m in act] == pytest.approx([0, 0.01, 0.02, 0.03])
    audio = np.concatenate([m.samples[:, 0] for _, m in by["audio"]])
    np.testing.assert_array_equal(audio, AUDIO.repeat(3))
    assert by["instruction"][0][1].text == "pick up the red cube"
