"""End to end: a recorded family episode converts with the real converter and the suite's recipe."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from any2policy.cli import main
from any2policy.envs.record import episode_seed
from any2policy.envs.suite import SimConfig, make_env
from any2policy.envs.tasks import SUITE_DIR

pytestmark = pytest.mark.xdist_group("sim")


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    rec, out = tmp_path_factory.mktemp("rec"), tmp_path_factory.mktemp("ds") / "dataset"
    assert main(["record-sim", "--tasks", "reach-green", "--episodes", "1", "--clean", "--out", str(rec), "-q"]) == 0
    assert main(["convert", str(rec), "--recipe", str(SUITE_DIR / "recipe.yaml"), "--out", str(out), "--no-mcap",
                 "-q"]) == 0
    return rec, out


def test_recorded_episode_becomes_a_multimodal_lerobot_dataset(converted):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, root = converted
    ds = LeRobotDataset("local/metaworld-any", root=root)
    feats = ds.meta.features
    assert feats["observation.images.scene"]["dtype"] == "video"
    assert feats["observation.images.scene_depth"]["shape"][-1] == 1
    assert tuple(feats["observation.state"]["shape"]) == (16,) and tuple(feats["action"]["shape"]) == (4,)
    assert tuple(feats["observation.pointcloud"]["shape"]) == (1024, 6)
    frame = ds[0]
    # point clouds lie inside the recipe's workspace crop (world frame)
    crop = yaml.safe_load((SUITE_DIR / "recipe.yaml").read_text())["pointcloud"]["crop"]
    pts, mask = frame["observation.pointcloud"].numpy(), frame["observation.pointcloud_mask"].numpy()
    assert mask.sum() > 500
    xyz = pts[mask, :3]
    assert np.all(xyz >= np.array(crop["min"]) - 1e-4) and np.all(xyz <= np.array(crop["max"]) + 1e-4)
    assert abs(np.quantile(xyz[:, 2], 0.2)) < 0.01  # most of the crop is table top, at z = 0
    # the dataset's first frame is the simulator's (upright) first frame, up to video compression
    env = make_env("reach-green", episode_seed(0, 0), SimConfig())
    sim_first = env.reset().images["scene"].astype(float)
    env.close()
    ds_first = frame["observation.images.scene"].permute(1, 2, 0).numpy() * 255.0
    assert np.abs(ds_first - sim_first).mean() < 6.0
    assert np.abs(ds_first[::-1] - sim_first).mean() > 3 * np.abs(ds_first - sim_first).mean()
    assert "green cylinder" in frame["instruction.text"]
    # instruction assets and episode metadata reach the dataset
    episodes = json.loads((root / "meta" / "any2policy" / "episodes.json").read_text())
    row = next(iter(episodes.values())) if isinstance(episodes, dict) else episodes[0]
    assert row["success"] is True and row["split"] == "train"
    assert (root / "meta" / "any2policy" / "instructions.json").exists()
    # the recipe it was converted with sits beside it, where evaluation reads the point-cloud settings
    from any2policy.data.recipe import Recipe
    from any2policy.eval.loading import dataset_recipe

    kept = dataset_recipe(root)
    assert kept.source == str(root / "meta" / "any2policy" / "recipe.yaml")
    assert kept.fingerprint() == Recipe.load(SUITE_DIR / "recipe.yaml").fingerprint()


def test_shared_scene_episodes_decode_to_the_same_first_frame(tmp_path):
    """Two goals of one family shown the same training scene (`--train-layouts family`, the default): identical first
    frames as rendered must stay identical in the dataset's video, whatever the arm did next. With
    lerobot's default AV1 settings they did not (docs/convert.md, "Causal video")."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rec, out = tmp_path / "rec", tmp_path / "dataset"
    assert main(["record-sim", "--tasks", "reach-green,reach-blue", "--episodes", "1", "--clean",
                 "--out", str(rec), "-q"]) == 0  # the default: one scene, demonstrated for each goal
    assert main(["convert", str(rec), "--recipe", str(SUITE_DIR / "recipe.yaml"), "--out", str(out), "--no-mcap",
                 "-q"]) == 0
    ds = LeRobotDataset("local/metaworld-any", root=out)
    info = json.loads((out / "meta" / "info.json").read_text())["features"]["observation.images.scene"]["info"]
    assert "pred-struct=1" in info["video.extra_options"]["svtav1-params"]
    starts = [int(ds.meta.episodes[e]["dataset_from_index"]) for e in range(2)]
    first = [ds[s]["observation.images.scene"] for s in starts]
    second = [ds[s + 1]["observation.images.scene"] for s in starts]
    assert ds[starts[0]]["instruction.text"] != ds[starts[1]]["instruction.text"]  # two goals asked
    assert not np.allclose(second[0].numpy(), second[1].numpy(), atol=0.05)  # the arms part at once
    np.testing.assert_array_equal(first[0].numpy(), first[1].numpy())
    # the recording names the scene both started from, and the converter keeps it per episode
    episodes = json.loads((out / "meta" / "any2policy" / "episodes.json").read_text())
    scenes = {r["task_name"]: r["scene_id"] for r in episodes.values()}
    assert scenes["reach-green"] == scenes["reach-blue"] == f"reach-colors:train:{episode_seed(0, 0)}"
