"""Episode MCAP with Foxglove schemas: decodes back (mcap reader + protobuf decoder) with the right
topics, counts, shapes, values and timestamps; JPEG and H.264 images; zstd chunks + index; atomic."""

from __future__ import annotations

import numpy as np
import pytest
from _synth_modalities import frame_pixels, read_ouster

from any2policy.common.errors import ConfigError, DataError
from any2policy.data import tts
from any2policy.data.episode import AlignedEpisode, SpillArray
from any2policy.data.messages import AudioMsg, CameraInfoMsg
from any2policy.data.pointcloud import PointCloudConfig, depth_to_points, process_points
from any2policy.data.writers.mcap_episode import McapEpisodeConfig, read_episode_mcap, write_episode_mcap

T, H, W, FPS, T0 = 12, 32, 48, 20.0, 1_700_000_000_123_456_789
K = np.array([[50.0, 0, 24], [0, 50.0, 16], [0, 0, 1]])


def make_episode(tmp_path=None) -> AlignedEpisode:
    rng = np.random.default_rng(0)
    rgb = np.stack([frame_pixels(1, k) for k in range(T)])
    depth = (0.6 + 0.01 * np.arange(T)[:, None, None] + rng.normal(0, 0.001, (T, H, W))).astype(np.float32)
    depth[:, :4, :4] = 0  # no return
    cfg = PointCloudConfig(num_points=256, voxel_size=0.0)
    clouds = [depth_to_points(depth[k], K, rgb[k], cfg) for k in range(T)]
    cfg_small = PointCloudConfig(num_points=2048, voxel_size=0.0)  # more than valid pixels -> padding
    clouds[3] = depth_to_points(depth[3], K, rgb[3], cfg_small)
    clouds[3] = (clouds[3][0][:256].copy(), clouds[3][1][:256].copy())
    clouds[3][1][200:] = False
    clouds[3][0][200:] = 0
    state = np.stack([np.sin(np.arange(T) / 3), np.cos(np.arange(T) / 3)], 1).astype(np.float32)
    action = np.roll(state, -1, axis=0)
    frames = {"observation.images.scene": rgb, "observation.images.scene_depth": depth,
              "observation.pointcloud": np.stack([c[0] for c in clouds]),
              "observation.pointcloud_mask": np.stack([c[1] for c in clouds]),
              "observation.state": state, "action": action}
    if tmp_path is not None:  # the aligner's on-disk frames
        spill = SpillArray(tmp_path / "scene.raw", (H, W, 3), np.uint8)
        for img in rgb:
            spill.append(img)
        frames["observation.images.scene"] = spill
    speech = tts.speak("open the drawer")
    return AlignedEpisode(
        source=tmp_path / "run.mcap" if tmp_path else __import__("pathlib").Path("run.mcap"), index_in_source=0,
        fps=FPS, t0_ns=T0, frames=frames,
        texts={"instruction.text": ["open the drawer"] * 5 + ["now close it"] * (T - 5)},
        task="open the drawer", task_name="drawer-open", feature_names={"observation.state": ["j1", "j2"],
                                                                        "action": ["j1", "j2"]},
        camera_info={"observation.images.scene": CameraInfoMsg(W, H, K, np.zeros(5), "plumb_bob", "scene_cam"),
                     "observation.images.scene_depth": CameraInfoMsg(W, H, K, np.zeros(5), "plumb_bob", "scene_cam")},
        audio={"instruction.audio": AudioMsg(speech[:, None], 16000, stamp_ns=T0 + 50_000_000)},
        metadata={"seed": 7, "success": True, "transforms": [
            {"parent": "world", "child": "scene_cam", "translation": [0, 0, 1], "rotation_xyzw": [1, 0, 0, 0]}]})


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap")
    ep = make_episode()
    path = tmp / "episode_000000.mcap"
    counts = write_episode_mcap(path, ep)
    topics, meta = read_episode_mcap(path)
    return ep, path, counts, topics, meta


def times():
    return [T0 + round(k * 1e9 / FPS) for k in range(T)]


def test_topics_counts_and_timestamps(written):
    _, _, counts, topics, meta = written
    per_frame = ["/observation/images/scene", "/observation/images/scene_depth", "/observation/pointcloud",
                 "/observation/images/scene/calibration", "/observation/images/scene_depth/calibration",
                 "/observation/state", "/action", "/joint_states"]
    for topic in per_frame:
        assert [t for t, _ in topics[topic]] == times(), topic
        assert counts[topic] == T
    assert len(topics["/instruction/text"]) == 2 and len(topics["/tf"]) == 1
    assert counts == {t: len(v) for t, v in topics.items()}
    assert meta["task"] == "open the drawer" and meta["task_name"] == "drawer-open"
    assert meta["num_frames"] == str(T) and meta["metadata.seed"] == "7"
    # protobuf timestamps agree with the log times
    msg = topics["/observation/images/scene"][3][1]
    assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == times()[3]


def test_jpeg_images_decode_to_the_frames(written):
    import cv2

    ep, _, _, topics, _ = written
    for k, (_, msg) in enumerate(topics["/observation/images/scene"]):
        assert msg.format == "jpeg" and msg.frame_id == "scene_cam"
        img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert img.shape == (H, W, 3)
        assert np.abs(img.astype(int) - ep.frames["observation.images.scene"][k]).mean() < 3


def test_depth_is_16uc1_millimetres(written):
    ep, _, _, topics, _ = written
    _, msg = topics["/observation/images/scene_depth"][5]
    assert (msg.encoding, msg.width, msg.height, msg.step) == ("16UC1", W, H, 2 * W)
    mm = np.frombuffer(msg.data, "<u2").reshape(H, W)
    np.testing.assert_allclose(mm / 1000.0, ep.frames["observation.images.scene_depth"][5], atol=0.0005)
    assert (mm[:4, :4] == 0).all()


def test_pointcloud_packs_only_real_points(written):
    ep, _, _, topics, _ = written
    for k in (0, 3):
        _, msg = topics["/observation/pointcloud"][k]
        assert msg.point_stride == 16 and [f.name for f in msg.fields] == ["x", "y", "z", "red", "green", "blue", "alpha"]
        rec = np.frombuffer(msg.data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                                             ("b", "u1"), ("a", "u1")])
        mask = ep.frames["observation.pointcloud_mask"][k]
        pts = ep.frames["observation.pointcloud"][k][mask]
        assert len(rec) == mask.sum() == (200 if k == 3 else 256)
        np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1), pts[:, :3])
        np.testing.assert_array_equal(rec["r"], np.round(pts[:, 3] * 255).astype(np.uint8))
        assert msg.frame_id == "scene_cam"


def test_calibration_state_action_text_audio_tf(written):
    ep, _, _, topics, _ = written
    cal = topics["/observation/images/scene/calibration"][0][1]
    assert (cal.width, cal.height) == (W, H)
    np.testing.assert_allclose(np.array(cal.K).reshape(3, 3), K)
    np.testing.assert_allclose(np.array(cal.P).reshape(3, 4)[:, :3], K)
    state = [m for _, m in topics["/observation/state"]]
    assert state[4]["names"] == ["j1", "j2"] and state[4]["frame_index"] == 4
    np.testing.assert_allclose([s["values"] for s in state], ep.frames["observation.state"], rtol=1e-6)
    np.testing.assert_allclose([m["values"] for _, m in topics["/action"]], ep.frames["action"], rtol=1e-6)
    js = topics["/joint_states"][2][1]
    assert [j.name for j in js.joints] == ["j1", "j2"]
    np.testing.assert_allclose([j.position for j in js.joints], ep.frames["observation.state"][2], rtol=1e-6)
    texts = [(t, m["text"], m["frame_index"]) for t, m in topics["/instruction/text"]]
    assert texts == [(times()[0], "open the drawer", 0), (times()[5], "now close it", 5)]
    audio = [m for _, m in topics["/instruction/audio"]]
    assert all(a.format == "pcm-s16" and a.sample_rate == 16000 and a.number_of_channels == 1 for a in audio)
    pcm = np.frombuffer(b"".join(a.data for a in audio), "<i2")
    np.testing.assert_array_equal(pcm, ep.audio["instruction.audio"].samples[:, 0])
    starts = [t for t, _ in topics["/instruction/audio"]]
    assert starts[0] == T0 + 50_000_000 and starts[1] - starts[0] == 100_000_000  # 0.1 s chunks
    tf = topics["/tf"][0][1]
    assert (tf.parent_frame_id, tf.child_frame_id, tf.translation.z, tf.rotation.x) == ("world", "scene_cam", 1, 1)


def test_file_is_zstd_chunked_and_indexed(written):
    from mcap.reader import make_reader

    _, path, _, _, _ = written
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert summary.statistics.message_count == sum(len(v) for v in read_episode_mcap(path)[0].values())
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert schemas["foxglove.CompressedImage"] == "protobuf" and schemas["foxglove.PointCloud"] == "protobuf"
    assert schemas["any2policy.Vector"] == "jsonschema" and "foxglove.RawAudio" in schemas
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temp file left


def test_h264_compressed_video_from_spilled_frames_decodes_frame_exact_count(tmp_path):
    import av

    ep = make_episode(tmp_path)
    path = tmp_path / "h264.mcap"
    write_episode_mcap(path, ep, McapEpisodeConfig(image_format="h264", keyframe_interval_s=0.25))
    topics, _ = read_episode_mcap(path)
    msgs = [m for _, m in topics["/observation/images/scene"]]
    assert len(msgs) == T and all(m.format == "h264" for m in msgs)
    nal_types = [{b & 0x1F for b in _nal_headers(m.data)} for m in msgs]
    assert all(7 in nal_types[k] for k in range(0, T, 5))  # SPS on every keyframe (g = 0.25 s * 20 fps)
    decoder = av.CodecContext.create("h264", "r")
    decoded = []
    for m in msgs:  # one message = one frame, no B-frames: each decodes at once
        out = decoder.decode(av.Packet(m.data))
        assert len(out) == 1
        decoded.append(out[0].to_ndarray(format="rgb24"))
    assert np.abs(np.stack(decoded).astype(int) - ep.frames["observation.images.scene"][:]).mean() < 4


def test_lz4_chunks_decode_to_the_same_messages(written, tmp_path):
    from mcap.reader import make_reader

    ep, _, counts, topics, _ = written
    path = tmp_path / "lz4.mcap"
    assert write_episode_mcap(path, ep, McapEpisodeConfig(compression="lz4")) == counts
    with open(path, "rb") as f:
        assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {"lz4"}
    again, _ = read_episode_mcap(path)
    assert [m["values"] for _, m in again["/action"]] == [m["values"] for _, m in topics["/action"]]
    assert again["/observation/images/scene_depth"][2][1].data == topics["/observation/images/scene_depth"][2][1].data


def _nal_headers(data: bytes) -> list[int]:
    """Bytes following each Annex-B start code (00 00 01)."""
    out, i = [], data.find(b"\x00\x00\x01")
    while i >= 0:
        out.append(data[i + 3])
        i = data.find(b"\x00\x00\x01", i + 3)
    return out


def test_real_ouster_scan_as_an_episode(tmp_path, real_data):
    rec = read_ouster(real_data)
    cfg = PointCloudConfig(num_points=1024, voxel_size=0.05)
    clouds = [process_points(xyz[np.isfinite(xyz).all(1) & (np.abs(xyz).sum(1) > 0)], None, cfg)
              for _, xyz in rec["clouds"]]
    n = min(len(clouds), len(rec["range"]))
    ep = AlignedEpisode(source=real_data / "ouster_os1_mcap/ouster_os1_64.mcap", index_in_source=0, fps=10.0,
                        t0_ns=rec["clouds"][0][0],
                        frames={"observation.images.range": np.stack([img for _, img in rec["range"][:n]]),
                                "observation.pointcloud": np.stack([c[0] for c in clouds[:n]]),
                                "observation.pointcloud_mask": np.stack([c[1] for c in clouds[:n]])},
                        metadata={"transforms": rec["tf"]})
    path = tmp_path / "ouster.mcap"
    counts = write_episode_mcap(path, ep, McapEpisodeConfig(pointcloud_frame="os1_lidar"))
    topics, _ = read_episode_mcap(path)
    assert counts["/observation/images/range"] == n == counts["/observation/pointcloud"]
    assert [(m.parent_frame_id, m.child_frame_id) for _, m in topics["/tf"]] == \
        [("os1_sensor", "os1_imu"), ("os1_sensor", "os1_lidar")]
    cloud = topics["/observation/pointcloud"][0][1]
    # a lidar scan has no colour: x, y, z only (12-byte points), not black rgba padding
    assert cloud.frame_id == "os1_lidar" and cloud.point_stride == 12 and len(cloud.data) == 12 * 1024
    assert [f.name for f in cloud.fields] == ["x", "y", "z"]
    import cv2

    img = cv2.imdecode(np.frombuffer(topics["/observation/images/range"][0][1].data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (64, 2048, 3)  # mono8 range image shown as grey RGB


def test_errors_and_a_failed_write_keeps_the_old_file(tmp_path):
    with pytest.raises(ConfigError, match="image_format"):
        McapEpisodeConfig(image_format="png")
    with pytest.raises(ConfigError, match="compression"):
        McapEpisodeConfig(compression="gzip")
    ep = make_episode()
    path = tmp_path / "e.mcap"
    write_episode_mcap(path, ep)
    before = path.read_bytes()
    ep.texts["instruction.text"] = ep.texts["instruction.text"][:3]
    with pytest.raises(DataError, match="instruction.text has 3 entries"):
        write_episode_mcap(path, ep)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.mcap"]
    empty = AlignedEpisode(source=tmp_path / "x", index_in_source=0, fps=10, t0_ns=0, frames={})
    with pytest.raises(DataError, match="no frames"):
        write_episode_mcap(tmp_path / "empty.mcap", empty)


def test_the_cloud_is_labelled_with_the_depth_camera_it_was_made_from(tmp_path):
    """With two depth cameras and clouds from the second, the cloud was labelled with the first one's
    frame (Foxglove drew it from the wrong camera)."""
    import dataclasses

    ep = make_episode()
    ep.frames["observation.images.wrist_depth"] = ep.frames["observation.images.scene_depth"].copy()
    ep.frames = {"observation.images.a_depth": ep.frames.pop("observation.images.wrist_depth"), **ep.frames}
    ep.camera_info = {**ep.camera_info, "observation.images.a_depth": dataclasses.replace(
        ep.camera_info["observation.images.scene_depth"], frame_id="a_cam")}
    path = tmp_path / "two.mcap"
    write_episode_mcap(path, ep, McapEpisodeConfig(pointcloud_depth="observation.images.scene_depth"))
    topics, _ = read_episode_mcap(path)
    assert topics["/observation/pointcloud"][0][1].frame_id == "scene_cam"
    write_episode_mcap(path, ep, McapEpisodeConfig())  # no source named: the first depth camera, as before
    topics, _ = read_episode_mcap(path)
    assert topics["/observation/pointcloud"][0][1].frame_id == "a_cam"
