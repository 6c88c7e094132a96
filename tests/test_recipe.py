"""Recipe parsing: the contract's example parses; every mistake names the file and the key."""

from __future__ import annotations

import pytest

from any2policy.common.errors import ConfigError
from any2policy.data.recipe import Recipe

CONTRACT_EXAMPLE = """
name: metaworld-any
fps: 20
robot_type: sawyer
time_base: header
max_stamp_skew_s: 0.5
episodes: {split: file}
timestamps: repair
streams:
  /camera/scene/image_raw:  {feature: observation.images.scene, sync: nearest, tolerance_s: 0.05, required: true}
  /camera/scene/depth:      {feature: observation.images.scene_depth, sync: nearest, tolerance_s: 0.05,
                             camera_info: /camera/scene/camera_info}
  /camera/gripper/image_raw: {feature: observation.images.gripper, sync: nearest, tolerance_s: 0.05}
  /joint_states:            {feature: observation.state, sync: interpolate, field: position, joints: [j1, j2]}
  /ee_pose:                 {feature: observation.state, sync: interpolate}
  /cmd:                     {feature: action, sync: hold, max_age_s: 0.2}
  /instruction:             {feature: instruction.text, sync: hold}
  /instruction_audio:       {feature: instruction.audio}
pointcloud:
  from: observation.images.scene_depth
  rgb_from: observation.images.scene
  num_points: 1024
  crop: {min: [-1, -1, -1], max: [1, 1, 1]}
  frame: camera
  voxel_size: 0.005
instructions: tasks.yaml
"""


def test_contract_example_parses(tmp_path):
    p = tmp_path / "recipe.yaml"
    p.write_text(CONTRACT_EXAMPLE)
    r = Recipe.load(p)
    assert r.repo_id == "local/metaworld-any" and r.fps == 20 and r.robot_type == "sawyer"
    assert r.features() == ["observation.images.scene", "observation.images.scene_depth",
                            "observation.images.gripper", "observation.state", "action", "instruction.text"]
    assert [s.topic for s in r.streams_for("observation.state")] == ["/joint_states", "/ee_pose"]
    assert r.streams_for("observation.state")[0].joints == ["j1", "j2"]
    assert r.streams_for("action")[0].max_age_s == 0.2
    assert r.instructions == tmp_path / "tasks.yaml"
    assert r.pointcloud.crop_min == [-1, -1, -1] and r.pointcloud.num_points == 1024
    assert "/camera/scene/camera_info" in r.topics()
    assert r.streams_for("instruction.text")[0].required is False  # text defaults to optional


@pytest.mark.parametrize("patch, message", [
    ({"fps": -1}, "r.yaml: fps: -1 should be a positive number"),
    ({"fps": None}, "r.yaml: fps: missing"),
    ({"time_base": "gps"}, "r.yaml: time_base: 'gps' is not one of header, log"),
    ({"episodes": {"split": "daily"}}, "r.yaml: episodes.split: 'daily': expected file"),
    ({"bogus": 1}, "r.yaml: bogus: unknown key"),
    ({"streams": {"/a": {"feature": "observation.text"}}}, "r.yaml: streams./a.feature: text features must not"),
    ({"streams": {"/a": {"feature": "state"}}}, "r.yaml: streams./a.feature: 'state' is not observation.*"),
    ({"streams": {"/a": {"feature": "observation.state", "sync": "closest"}}},
     "r.yaml: streams./a.sync: 'closest' is not one of nearest, interpolate, hold"),
    ({"streams": {"/a": {"feature": "observation.images.x"}, "/b": {"feature": "observation.images.x"}}},
     "r.yaml: streams./b.feature: observation.images.x is already fed by /a"),
    ({"action": {"from": "observation.nothing"}}, "r.yaml: action.from: 'observation.nothing' is not a feature"),
    ({"action": {"from": "observation.state", "shift": 0}}, "r.yaml: action.shift: 0 must be an integer >= 1"),
    ({"pointcloud": {"from": "observation.images.cam_depth"}},
     "r.yaml: streams./d.camera_info: a depth stream used for point clouds needs its CameraInfo topic"),
    ({"pointcloud": {"from": "/pc", "frame": "world"}}, "r.yaml: pointcloud.extrinsics: frame: world needs"),
    ({"video_causal": "yes"}, "r.yaml: video_causal: 'yes' should be a bool"),
    ({"fps": 29.97}, "r.yaml: fps: 29.97 is not a whole number: LeRobot stores an integer fps"),
    ({"streams": {"/c": {"feature": "observation.images.cam", "sync": "interpolate"}}},
     "r.yaml: streams./c.sync: interpolate blends vectors (state, action, poses); observation.images.cam takes"),
    ({"streams": {"/t": {"feature": "instruction.text", "sync": "interpolate"}}},
     "r.yaml: streams./t.sync: interpolate blends vectors"),
])
def test_errors_name_file_and_key(tmp_path, patch, message):
    import yaml

    base = {"name": "x", "fps": 10, "streams": {"/s": {"feature": "observation.state", "sync": "interpolate"},
                                                "/d": {"feature": "observation.images.cam_depth"}}}
    for k, v in patch.items():
        if v is None:
            base.pop(k)
        else:
            base[k] = v
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump(base))
    with pytest.raises(ConfigError) as e:
        Recipe.load(p)
    assert str(e.value).startswith(str(tmp_path / message.split(": ", 1)[0])) and message.split(": ", 1)[1] in str(e.value)


def test_pointcloud_topic_becomes_a_stream():
    r = Recipe.from_dict({"name": "x", "fps": 10, "streams": {"/s": {"feature": "observation.state"}},
                          "pointcloud": {"from": "/lidar/points", "num_points": 256}})
    s, = r.streams_for("observation.pointcloud")
    assert s.topic == "/lidar/points" and s.sync == "nearest"


def test_fingerprint_changes_with_content_not_source():
    a = Recipe.from_dict({"name": "x", "fps": 10, "streams": {"/s": {"feature": "observation.state"}}}, source="a")
    b = Recipe.from_dict({"name": "x", "fps": 10, "streams": {"/s": {"feature": "observation.state"}}}, source="b")
    c = Recipe.from_dict({"name": "x", "fps": 15, "streams": {"/s": {"feature": "observation.state"}}})
    assert a.fingerprint() == b.fingerprint() != c.fingerprint()


def test_not_yaml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="recipe file not found"):
        Recipe.load(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("name: [unclosed")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        Recipe.load(tmp_path / "bad.yaml")


def test_auto_recipe_of_a_real_recording(real_data):
    r = Recipe.from_auto(real_data / "kuka_lwr_joint_states_ros1" / "kuka_lwr.bag")
    assert r.features() == ["observation.state"] and r.action.source == "observation.state"


def test_fingerprint_follows_the_task_card_content(tmp_path):
    """Shards bake the card's first paraphrase in as the task text: editing tasks.yaml in place must
    make `convert --resume` convert again, not reuse shards with the old texts."""
    card = tmp_path / "tasks.yaml"
    card.write_text("tasks:\n  open: {text: [open the drawer]}\n")
    spec = {"name": "x", "fps": 10, "streams": {"/s": {"feature": "observation.state"}}, "instructions": str(card)}
    before = Recipe.from_dict(spec).fingerprint()
    card.write_text("tasks:\n  open: {text: [pull the drawer open]}\n")
    assert Recipe.from_dict(spec).fingerprint() != before


def test_a_shard_converted_without_mcap_is_not_reused_for_a_run_that_wants_it(tmp_path):
    import json

    from any2policy.data.convert import _reusable, recording_stamp

    rec = tmp_path / "a.mcap"
    rec.write_bytes(b"x")
    recipe = Recipe.from_dict({"name": "x", "fps": 10, "streams": {"/s": {"feature": "observation.state"}}})
    shard = tmp_path / "shard"
    shard.mkdir()
    (shard / "shard.json").write_text(json.dumps({"recipe": recipe.fingerprint(), "recording": recording_stamp(rec),
                                                  "episodes": [{"frames": 3}]}))
    assert _reusable(shard, recipe, rec, write_mcap=False) is not None
    assert _reusable(shard, recipe, rec, write_mcap=True) is None
    (shard / "mcap").mkdir()
    (shard / "mcap" / "seg_0000.mcap").write_bytes(b"m")
    assert _reusable(shard, recipe, rec, write_mcap=True) is not None
