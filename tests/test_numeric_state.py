"""Messages of types the converter has no mapping for become named numeric vectors (issue 26, item 3):
turtlesim/Pose in a ROS 1 bag, a custom ROS 2 message, a protobuf and a JSON schema; in the auto
recipe (state) and in an explicit recipe (any vector feature, entries picked with `fields:`)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from _synth_recordings import (
    ARM_NAMES,
    T0,
    TURTLE_NAMES,
    arm_state,
    turtle_pose,
    write_custom_ros2_mcap,
    write_numeric_json_mcap,
    write_numeric_protobuf_mcap,
    write_turtlesim_bag,
)

from any2policy.common.errors import ConfigError, DataError
from any2policy.data.autorecipe import auto_recipe, auto_recipe_yaml
from any2policy.data.messages import UnknownMsg, VectorMsg
from any2policy.data.readers import open_recording
from any2policy.data.readers.normalize import numeric_fields
from any2policy.data.recipe import Recipe
from any2policy.data.sync import align_recording


def test_numeric_fields_flatten_nested_structs_and_leave_out_what_is_no_state():
    msg = {"header": {"stamp": {"sec": 3, "nanosec": 5}, "frame_id": "base"},
           "pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
           "pose_covariance": [0.0] * 36, "gains": [1, 2, 3], "enabled": True, "name": "arm",
           "image": b"\x00" * 10, "scan": list(range(100)), "t": {"sec": 1, "nanosec": 2},
           "arr": np.array([0.5, 0.25], np.float32), "raw": np.zeros(8, np.uint8)}
    names, values, stamp, skipped = numeric_fields(SimpleNamespace(**msg))
    assert names == ["pose.position.x", "pose.position.y", "pose.position.z", "pose.orientation.x",
                     "pose.orientation.y", "pose.orientation.z", "pose.orientation.w", "gains.0", "gains.1",
                     "gains.2", "enabled", "arr.0", "arr.1"]
    assert values == [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 3.0, 1.0, 0.5, 0.25]
    assert stamp == 3_000_000_005
    assert set(skipped) == {"header", "pose_covariance", "name", "image", "scan", "t", "raw"}


def test_turtlesim_pose_in_a_ros1_bag_is_state(tmp_path):
    """turtlesim/Pose (no header, a custom type whose definition only the bag carries) becomes
    observation.state named by its fields; the Twist is the action; /rosout is left out."""
    bag = tmp_path / "turtle.bag"
    write_turtlesim_bag(bag)
    rec = open_recording(bag)
    # every topic: the unknown type stays undecoded (nothing is decoded that no one asked for)
    first = next(m for topic, _, m in rec.messages() if topic == "/turtle1/pose")
    assert isinstance(first, UnknownMsg) and first.type_name == "turtlesim/msg/Pose"
    # asked for by name: its numeric fields
    (_, t, m), *_ = list(rec.messages(["/turtle1/pose"]))
    assert isinstance(m, VectorMsg) and m.kind == "numeric" and m.names == TURTLE_NAMES
    np.testing.assert_allclose(m.values, turtle_pose(0.0), rtol=1e-6)
    assert t == T0 and m.stamp_ns is None  # no header: the aligner uses the log time

    r = auto_recipe(bag)
    assert r["streams"]["/turtle1/pose"] == {"feature": "observation.state", "sync": "interpolate"}
    assert r["streams"]["/turtle1/cmd_vel"]["feature"] == "action"
    assert "/rosout" not in r["streams"] and "action" not in r
    text = auto_recipe_yaml(bag)
    assert "# numeric fields of turtlesim/msg/Pose @ 62.5 Hz: x, y, theta, linear_velocity, angular_velocity" in text
    assert "#   /rosout (rosgraph_msgs/msg/Log): logging / diagnostics / parameters, not robot state" in text

    recipe = Recipe.from_dict(r, source="auto")
    with open_recording(bag) as rec:
        (ep,) = align_recording(recipe, bag, rec.messages(recipe.topics()))
    state = np.asarray(ep.frames["observation.state"])
    assert ep.feature_names["observation.state"] == TURTLE_NAMES
    assert len(state) > 50
    grid_s = (ep.t0_ns - T0) / 1e9 + np.arange(len(state)) / recipe.fps
    np.testing.assert_allclose(state, np.stack([turtle_pose(s) for s in grid_s]), atol=1e-5)


def test_turtlesim_bag_converts_with_named_state(tmp_path):
    """Through `convert` with the auto recipe: a LeRobot dataset whose state is the turtle's pose,
    names in info.json, values those recorded."""
    from any2policy.data.convert import ConvertOptions, convert

    bag = tmp_path / "turtle.bag"
    write_turtlesim_bag(bag, seconds=1.0)
    s = convert(ConvertOptions(inputs=[bag], out=tmp_path / "ds", write_mcap=False, write_assets=False))
    assert s.exit_code == 0 and s.episodes == 1, s.text()
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"]["observation.state"]["names"] == TURTLE_NAMES
    assert info["features"]["action"]["names"] == ["vx", "vy", "vz", "wx", "wy", "wz"]
    import pandas as pd

    df = pd.concat(pd.read_parquet(p) for p in sorted((tmp_path / "ds/data").rglob("*.parquet")))
    state = np.stack(df["observation.state"].to_numpy())
    t0 = json.loads((tmp_path / "ds/meta/any2policy/episodes.json").read_text())["0"]["t0_ns"]
    grid_s = (t0 - T0) / 1e9 + np.arange(len(state)) / info["fps"]
    np.testing.assert_allclose(state, np.stack([turtle_pose(x) for x in grid_s]), atol=1e-5)


def test_custom_ros2_message_fields_and_header_stamp(tmp_path):
    p = tmp_path / "arm.mcap"
    truth = write_custom_ros2_mcap(p)
    got = list(open_recording(p).messages(["/arm/state"]))
    assert len(got) == 30
    for i, (_, t, m) in enumerate(got):
        assert m.kind == "numeric" and m.names == ARM_NAMES and m.frame_id == "base"
        np.testing.assert_allclose(m.values, arm_state(i))
        assert (t, m.stamp_ns) == (truth["times"][i], truth["stamps"][i])  # the header stamp, not the log time
    r = auto_recipe(p)
    assert r["streams"]["/arm/state"] == {"feature": "observation.state", "sync": "interpolate"}
    assert "(8 in all)" not in auto_recipe_yaml(p)  # 8 names fit the comment


def test_explicit_recipe_picks_fields_by_name_and_path(tmp_path):
    p = tmp_path / "arm.mcap"
    write_custom_ros2_mcap(p)
    recipe = Recipe.from_dict({"name": "arm", "fps": 10, "time_base": "log", "streams": {
        "/arm/state": {"feature": "observation.state", "sync": "interpolate", "fields": ["tip", "error_code"]},
        "/cmd_vel": {"feature": "action", "sync": "hold", "fields": ["vx"]}}})
    with open_recording(p) as rec:
        (ep,) = align_recording(recipe, p, rec.messages(recipe.topics()))
    assert ep.feature_names["observation.state"] == ["tip.x", "tip.y", "tip.z", "error_code"]
    assert ep.feature_names["action"] == ["vx"]
    st = np.asarray(ep.frames["observation.state"])
    assert st.shape[1] == 4 and np.allclose(st[:, 1], 0.2) and np.allclose(st[:, 3], 0.0)
    # a field the message does not have: one line naming file, topic, time and the fields it has
    bad = Recipe.from_dict({"name": "arm", "fps": 10, "time_base": "log", "streams": {
        "/arm/state": {"feature": "observation.state", "fields": ["tip.w"]}}})
    with open_recording(p) as rec, pytest.raises(DataError) as e:
        align_recording(bad, p, rec.messages(bad.topics()))
    assert str(e.value).startswith(f"{p}: /arm/state @ {T0 // 10**9}.000000000 s: field 'tip.w' is not in the message "
                                   "(its fields: tip.x, tip.y, tip.z, joint_temps.0")


def test_fields_only_on_vector_features():
    with pytest.raises(ConfigError, match=r"streams./cam.fields: picks entries of a vector"):
        Recipe.from_dict({"name": "x", "fps": 10, "streams": {"/cam": {"feature": "observation.images.cam",
                                                                      "fields": ["x"]}}})
    with pytest.raises(ConfigError, match=r"streams./s.fields: must be a non-empty list"):
        Recipe.from_dict({"name": "x", "fps": 10, "streams": {"/s": {"feature": "observation.state", "fields": "x"}}})


def test_protobuf_and_json_messages_of_unknown_schemas(tmp_path):
    pb = tmp_path / "gps.mcap"
    fixes = write_numeric_protobuf_mcap(pb)
    msgs = [m for _, _, m in open_recording(pb).messages(["/gps"])]
    assert msgs[0].names[:3] == ["latitude", "longitude", "altitude"] and "position_covariance_type" in msgs[0].names
    assert not any("covariance." in n or n == "frame_id" for n in msgs[0].names)
    np.testing.assert_allclose([m.values[:3] for m in msgs], fixes)
    assert msgs[3].stamp_ns == T0 + 300_000_000  # the protobuf Timestamp
    assert auto_recipe(pb)["streams"]["/gps"]["feature"] == "observation.state"

    js = tmp_path / "battery.mcap"
    truth = write_numeric_json_mcap(js)
    msgs = [m for _, _, m in open_recording(js).messages(["/battery"])]
    assert msgs[0].names == ["voltage", "cells.0", "cells.1", "cells.2", "cells.3", "ok", "pack.temperature",
                             "pack.current"]
    np.testing.assert_allclose(msgs[5].values, [truth[5]["voltage"], *truth[5]["cells"], 1.0,
                                                truth[5]["pack"]["temperature"], -1.5])
    assert msgs[5].stamp_ns == T0 + 500_000_000
    recipe = Recipe.from_auto(js)
    assert recipe.features() == ["observation.state"] and recipe.action is None


def test_real_ouster_imu_becomes_state(real_data):
    """sensor_msgs/Imu in the real Ouster MCAP (ros1 profile): orientation, angular velocity and linear
    acceleration, covariances left out; the values are an IMU's (unit quaternion, gravity)."""
    path = real_data / "ouster_os1_mcap/ouster_os1_64.mcap"
    msgs = [m for _, _, m in open_recording(path).messages(["/os1_cloud_node/imu"])]
    assert len(msgs) > 10
    names = msgs[0].names
    assert names == ["orientation.x", "orientation.y", "orientation.z", "orientation.w", "angular_velocity.x",
                     "angular_velocity.y", "angular_velocity.z", "linear_acceleration.x", "linear_acceleration.y",
                     "linear_acceleration.z"]
    acc = np.stack([m.values[7:10] for m in msgs])
    assert np.linalg.norm(acc, axis=1).mean() == pytest.approx(9.8, abs=1.0)
    text = auto_recipe_yaml(path)
    assert "#   /os1_node/lidar_packets (ouster_ros/PacketMsg): no numeric fields (left out: buf)" in text


def test_two_turtles_give_names_that_tell_them_apart(tmp_path):
    """Two turtles' Twist topics feed one action vector: its 12 names are prefixed by their topics where
    they clash (they were vx..wz twice), and so are the two poses' in the state."""
    from any2policy.data.convert import ConvertOptions, convert
    from any2policy.data.sync import unique_names

    bag = tmp_path / "turtles.bag"
    write_turtlesim_bag(bag, seconds=1.0, turtles=2)
    s = convert(ConvertOptions(inputs=[bag], out=tmp_path / "ds", write_mcap=False, write_assets=False))
    assert s.exit_code == 0 and s.episodes == 1, s.text()
    feats = json.loads((tmp_path / "ds/meta/info.json").read_text())["features"]
    twist = ["vx", "vy", "vz", "wx", "wy", "wz"]
    assert feats["action"]["names"] == [f"turtle{k}_cmd_vel.{n}" for k in (1, 2) for n in twist]
    assert feats["observation.state"]["names"] == [f"turtle{k}_pose.{n}" for k in (1, 2) for n in TURTLE_NAMES]
    import pandas as pd

    df = pd.concat(pd.read_parquet(p) for p in sorted((tmp_path / "ds/data").rglob("*.parquet")))
    action = np.stack(df["action"].to_numpy())
    np.testing.assert_allclose(action[0], [0.5, 0, 0, 0, 0, 0.1, 1.0, 0, 0, 0, 0, 0.2], atol=1e-6)  # turtle 2 = 2x
    # unclashing names stay as they are; a name repeated inside one topic is numbered
    assert unique_names([("/a", ["x", "y"]), ("/b", ["z"])]) == ["x", "y", "z"]
    assert unique_names([("/arm", ["j", "j", "k"])]) == ["arm.j_0", "arm.j_1", "k"]
