"""`auto_recipe` classifies topics by type into the recipe format, and its YAML is the same recipe."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from _synth_recordings import DEPTH_MM, JOINTS, RGB, T0, K, write_folder

from any2policy.data.autorecipe import auto_recipe, auto_recipe_yaml, depth_feature_name, feature_name
from any2policy.data.writers.ros2_mcap import Ros2McapWriter


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """1 s of a small rig: scene RGB 33 Hz + depth 17 Hz + CameraInfo, wrist JPEG 30 Hz, joint states
    100 Hz, a 20 Hz command, an instruction, audio, and a topic nobody maps."""
    p = tmp_path_factory.mktemp("rig") / "rig_01.mcap"
    with Ros2McapWriter(p) as w:
        w.string("/instruction", T0, "open the drawer")
        w.audio_info("/instruction_audio/info", T0, 16000)
        w.audio("/instruction_audio/audio", T0, np.zeros(1600, np.int16))
        for i in range(100):
            t = T0 + i * 10_000_000
            w.joint_state("/joint_states", t, JOINTS, [0.0, 0.1, 0.2])
            if i % 5 == 0:
                w.float_array("/cmd", t, [0.1, 0.2, 0.3, 1.0])
            if i % 3 == 0:
                w.image("/camera/scene/image_raw", t, RGB)
                w.compressed_image("/camera/gripper/image_raw/compressed", t, RGB)
            if i % 6 == 0:
                w.image("/camera/scene/depth/image_raw", t, DEPTH_MM)
                w.camera_info("/camera/scene/depth/camera_info", t, K, 8, 6)
                w.pose("/tool_pose_debug_cmd", t, [0, 0, 0], [0, 0, 0, 1])
            if i % 50 == 0:
                w.write("/diagnostics", t, w.typestore.types["std_msgs/msg/Bool"](data=True))
    return p


def test_classifies_a_rig(rig):
    r = auto_recipe(rig)
    s = r["streams"]
    assert r["name"] == "rig_01" and r["fps"] == 17  # the slowest camera: depth, 17 frames in 0.96 s
    assert s["/camera/scene/image_raw"]["feature"] == "observation.images.scene"
    assert s["/camera/gripper/image_raw/compressed"]["feature"] == "observation.images.gripper"
    depth = s["/camera/scene/depth/image_raw"]
    assert depth["feature"] == "observation.images.scene_depth" and depth["sync"] == "nearest"
    assert depth["camera_info"] == "/camera/scene/depth/camera_info"
    assert s["/joint_states"] == {"feature": "observation.state", "sync": "interpolate"}
    assert s["/cmd"]["feature"] == "action" and s["/cmd"]["sync"] == "hold"
    assert s["/tool_pose_debug_cmd"]["feature"] == "action"  # a pose named like a command
    assert s["/instruction"]["feature"] == "instruction.text"
    assert s["/instruction_audio/audio"] == {"feature": "instruction.audio"}
    assert "/diagnostics" not in s and "/instruction_audio/info" not in s
    assert "action" not in r  # there is a command stream
    pc = r["pointcloud"]
    assert pc["from"] == "observation.images.scene_depth" and pc["rgb_from"] == "observation.images.scene"


def test_yaml_is_the_same_recipe_and_validates(rig):
    from any2policy.data.recipe import Recipe

    text = auto_recipe_yaml(rig)
    assert yaml.safe_load(text) == auto_recipe(rig)
    assert "#   /diagnostics (std_msgs/msg/Bool): logging / diagnostics / parameters, not robot state" in text
    assert "# depth (16UC1) 8x6 @ 16.7 Hz, intrinsics from /camera/scene/depth/camera_info" in text
    recipe = Recipe.from_dict(yaml.safe_load(text), source="auto")
    assert "observation.images.scene_depth" in recipe.features()


def test_real_recordings(real_data):
    kuka = auto_recipe(real_data / "kuka_lwr_joint_states_ros1/kuka_lwr.bag")
    assert kuka["fps"] == 30 and kuka["action"] == {"from": "observation.state", "shift": 1}
    assert kuka["streams"] == {"/joint_states": {"feature": "observation.state", "sync": "interpolate"}}
    ouster = auto_recipe(real_data / "ouster_os1_mcap/ouster_os1_64.mcap")
    assert ouster["fps"] == 10 and ouster["pointcloud"]["from"] == "/os1_cloud_node/points"
    assert ouster["time_base"] == "log"  # replayed: header stamps are ~55 days before the log times
    assert kuka["time_base"] == "header"
    assert {v["feature"] for v in ouster["streams"].values()} == {
        "observation.images.img_node_range", "observation.images.img_node_noise",
        "observation.images.img_node_intensity", "observation.state"}
    # sensor_msgs/Imu has no mapping of its own: its numeric fields are the state (covariances left out),
    # and the next IMU reading is no position target, so there is no derived action
    assert ouster["streams"]["/os1_cloud_node/imu"] == {"feature": "observation.state", "sync": "interpolate"}
    assert "action" not in ouster
    talker = auto_recipe(real_data / "rosbag2_talker/mcap")
    assert talker["streams"] == {"/topic": {"feature": "instruction.text", "sync": "hold", "required": False}}
    for p in ("kuka_lwr_joint_states_ros1/kuka_lwr.bag", "ouster_os1_mcap/ouster_os1_64.mcap", "rosbag2_talker/sqlite3"):
        assert yaml.safe_load(auto_recipe_yaml(real_data / p)) == auto_recipe(real_data / p)


def test_folder_recipe(tmp_path):
    write_folder(tmp_path / "ep", video=False)
    r = auto_recipe(tmp_path / "ep")
    s = r["streams"]
    assert s["cam_front"]["feature"] == "observation.images.front"
    assert s["depth_front"] == {"feature": "observation.images.front_depth", "sync": "nearest", "tolerance_s": 0.025,
                                "camera_info": "depth_front/camera_info"}
    assert s["state"]["feature"] == "observation.state" and s["action"]["feature"] == "action"
    assert s["instruction"]["feature"] == "instruction.text" and s["audio"]["feature"] == "instruction.audio"
    assert r["fps"] == 20 and r["pointcloud"]["rgb_from"] == "observation.images.front"


@pytest.mark.parametrize("topic,name", [("/camera/scene/image_raw", "scene"), ("/img_node/range_image", "img_node_range"),
                                        ("/camera/color/image_raw/compressed", "color"), ("cam_front", "front"),
                                        ("/wrist_cam/image_rect_color", "wrist_cam")])
def test_feature_name(topic, name):
    assert feature_name(topic) == name


@pytest.mark.parametrize("topic,name", [("/camera/scene/depth", "scene_depth"), ("/camera/depth/image_raw", "camera_depth"),
                                        ("depth_front", "front_depth"), ("/realsense/aligned_depth_to_color/image_raw",
                                                                         "realsense_depth")])
def test_depth_feature_name(topic, name):
    assert depth_feature_name(topic) == name


def _malformed_cameras(path, joints: bool):
    """30 frames of a 640x480 rgb8 Image with 30 bytes of data, a 10-byte 'JPEG', a Twist command and,
    optionally, joint states."""
    with Ros2McapWriter(path) as w:
        Image = w.typestore.types["sensor_msgs/msg/Image"]
        Compressed = w.typestore.types["sensor_msgs/msg/CompressedImage"]
        for i in range(30):
            t = T0 + i * 33_000_000
            w.write("/camera/image_raw", t, Image(header=w.header(t), height=480, width=640, encoding="rgb8",
                                                  is_bigendian=0, step=1920, data=np.zeros(30, np.uint8)))
            w.write("/wrist/image/compressed", t, Compressed(header=w.header(t), format="jpeg",
                                                             data=np.frombuffer(b"\xff\xd8\xff\xe0" + bytes(6), np.uint8)))
            w.twist("/cmd_vel", t, [0.1, 0, 0], [0, 0, 0.1])
            if joints:
                w.joint_state("/joint_states", t, JOINTS, [0.1 * i, 0.0, 0.0])
    return path


IMAGE_ERROR = "/camera/image_raw @ 1700000000.000000000 s: Image data is 30 bytes but height x step = 480 x 1920 = 921600"
JPEG_ERROR = "/wrist/image/compressed @ 1700000000.000000000 s: could not decode a 'jpeg' CompressedImage of 10 bytes"


def test_undecodable_cameras_are_left_out_loudly(tmp_path, caplog):
    """A malformed Image and a 10-byte JPEG: the auto recipe leaves them out and says so -- on stderr, in
    the YAML and in the recipe's warnings -- with the decoder's error (topic, time, sizes)."""
    from any2policy.data.recipe import Recipe

    p = _malformed_cameras(tmp_path / "cams.mcap", joints=True)
    with caplog.at_level("WARNING"):
        recipe = Recipe.from_auto(p)
    assert recipe.features() == ["action", "observation.state"]
    for err in (IMAGE_ERROR, JPEG_ERROR):
        assert any(f"{p}: {err}" in w for w in recipe.warnings), recipe.warnings
        assert f"{p}: {err}" in caplog.text
    text = auto_recipe_yaml(p)
    assert f"# WARNING: auto recipe leaves /camera/image_raw (sensor_msgs/msg/Image) out: {p}: {IMAGE_ERROR}" in text
    assert f"#   /wrist/image/compressed (sensor_msgs/msg/CompressedImage): left out, its first message cannot be " \
           f"decoded: {p}: {JPEG_ERROR}" in text


def test_no_observation_left_is_the_decoders_error(tmp_path, capsys):
    """Only the undecodable cameras observe: the auto recipe's error is the one an explicit recipe gives
    (file, topic, time, sizes), not "no per-frame stream" or "empty episode"."""
    from any2policy.cli import main
    from any2policy.common.errors import DataError
    from any2policy.data.recipe import Recipe

    p = _malformed_cameras(tmp_path / "cams.mcap", joints=False)
    with pytest.raises(DataError) as e:
        Recipe.from_auto(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: {IMAGE_ERROR}") and "no other observation topic is left" in msg
    assert JPEG_ERROR in msg and "\n" not in msg
    rc = main(["convert", str(p), "--out", str(tmp_path / "auto"), "--no-mcap"])
    err = capsys.readouterr().err
    assert rc == 2 and f"{p}: {IMAGE_ERROR}" in err and "empty episode" not in err and "per-frame" not in err
    # the explicit recipe's error for the same camera: the same words
    explicit = tmp_path / "recipe.yaml"
    explicit.write_text(yaml.safe_dump({"name": "cams", "fps": 30, "streams": {
        "/camera/image_raw": {"feature": "observation.images.cam"}, "/cmd_vel": {"feature": "action"}}}))
    rc = main(["convert", str(p), "--out", str(tmp_path / "explicit"), "--no-mcap", "--recipe", str(explicit)])
    assert f"{p}: {IMAGE_ERROR}" in capsys.readouterr().out
