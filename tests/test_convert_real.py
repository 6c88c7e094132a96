"""The real public recordings in ../shared/data/real convert with their auto recipes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from any2policy.data.convert import ConvertOptions, convert
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")


def _convert(path, out, fps=None):
    recipe = Recipe.from_auto(path)
    if fps is not None:  # fewer frames keep the test fast; the alignment is the same
        recipe.fps = fps
    return convert(ConvertOptions(inputs=[path], out=out, recipe=recipe, write_mcap=False, write_assets=False))


def test_kuka_bag_state_only_with_derived_actions(real_data, tmp_path):
    from lerobot.datasets import LeRobotDataset

    s = _convert(real_data / "kuka_lwr_joint_states_ros1" / "kuka_lwr.bag", tmp_path / "kuka", fps=10)
    assert s.exit_code == 0 and s.episodes == 1, s.text()
    ds = LeRobotDataset("local/kuka_lwr", root=tmp_path / "kuka")
    f = ds.meta.features
    assert f["observation.state"]["shape"] in ([7], (7,)) and f["action"]["names"] == f["observation.state"]["names"]
    assert 10 * 40 <= len(ds) <= 10 * 41  # 41 s of 100 Hz joint states on a 10 fps grid, last frame dropped
    st = np.stack([ds[i]["observation.state"].numpy() for i in (10, 11)])
    np.testing.assert_allclose(ds[10]["action"].numpy(), st[1], atol=1e-6)  # action = next state
    sync = json.loads((tmp_path / "kuka/meta/any2policy/sync.json").read_text())["0"]["topics"]["/joint_states"]
    assert sync["rate_hz"] == pytest.approx(100, rel=0.05)


def test_ouster_mcap_point_cloud_and_images(real_data, tmp_path):
    from lerobot.datasets import LeRobotDataset

    s = _convert(real_data / "ouster_os1_mcap" / "ouster_os1_64.mcap", tmp_path / "ouster")
    assert s.exit_code == 0 and s.episodes == 1, s.text()
    assert any("state only" in w or "no `action`" in w for r in s.results for w in r.warnings)
    ds = LeRobotDataset("local/ouster_os1_64", root=tmp_path / "ouster")
    # sensor_msgs/Imu has no mapping of its own: its numeric fields are the state, named by field path
    names = ds.meta.features["observation.state"]["names"]
    assert names[:4] == ["orientation.x", "orientation.y", "orientation.z", "orientation.w"] and len(names) == 10
    acc = ds[0]["observation.state"].numpy()[7:10]
    assert 8.5 < float(np.linalg.norm(acc)) < 11  # gravity: an IMU's reading, not garbage
    x = ds[0]
    assert tuple(x["observation.images.img_node_range"].shape) == (3, 64, 2048)
    pts, mask = x["observation.pointcloud"].numpy(), x["observation.pointcloud_mask"].numpy()
    assert pts.shape == (1024, 3) and mask.all()  # a lidar scan has no colour: no constant rgb columns
    assert ds.meta.features["observation.pointcloud"]["names"] == ["points", "xyz"]
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert 0.5 < np.median(r) < 100  # a real lidar scan: metres, not millimetres or garbage


def test_talker_bags_have_no_observation_stream(real_data, tmp_path):
    for storage in ("mcap", "sqlite3"):
        s = _convert(real_data / "rosbag2_talker" / storage, tmp_path / storage)
        assert s.exit_code == 1 and s.episodes == 0
        err, = [r.error for r in s.skipped]
        assert err.startswith(str(real_data / "rosbag2_talker" / storage)) and "no observation stream" in err


def test_inspect_and_recipe_commands(real_data, tmp_path, capsys):
    from any2policy.cli import main

    bag = real_data / "kuka_lwr_joint_states_ros1" / "kuka_lwr.bag"
    assert main(["inspect", str(bag)]) == 0
    assert "/joint_states" in capsys.readouterr().out
    assert main(["recipe", str(bag), "-o", str(tmp_path / "recipe.yaml")]) == 0
    r = Recipe.load(tmp_path / "recipe.yaml")  # what `recipe` writes, `convert --recipe` reads
    assert r.features() == ["observation.state"] and r.action is not None
