"""A converted dataset says what keeps it from training (issue 26, item 5): no action, episodes of
<= 1 frame, dimensions that never change -- whose std is floored in meta/stats.json so that mean/std
normalisation cannot blow up."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from _synth_recordings import TURTLE_NAMES, write_turtlesim_bag

from any2policy.data.convert import ConvertOptions, convert
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")

FAST = {"write_mcap": False, "write_assets": False}
LEROBOT_EPS = 1e-8  # lerobot's NormalizerProcessorStep: (x - mean) / (std + eps)


def _column(root, key) -> np.ndarray:
    df = pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet")))
    return np.stack(df[key].to_numpy()).astype(np.float64)


def test_zero_spread_dimensions_are_named_and_cannot_blow_up_normalisation(tmp_path):
    bag = tmp_path / "turtle.bag"
    write_turtlesim_bag(bag, seconds=1.0)  # constant velocities; a constant Twist command
    s = convert(ConvertOptions(inputs=[bag], out=tmp_path / "ds", **FAST))
    assert s.exit_code == 0, s.text()
    text = s.text()
    assert "warning: observation.state: 2 dimension(s) never change (linear_velocity, angular_velocity): their " \
           "std in meta/stats.json is set to 1" in text
    assert "warning: action: 6 dimension(s) never change (vx, vy, vz, wx, wy, wz)" in text
    # what the action is, where a reader of the dataset looks (issue 26, item 6)
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"]["action"]["info"] == {"kind": "command", "source": ["/turtle1/cmd_vel"],
                                                  "meaning": "the command recorded on /turtle1/cmd_vel, as sent"}
    stats = json.loads((tmp_path / "ds/meta/stats.json").read_text())
    state = _column(tmp_path / "ds", "observation.state")
    std = np.asarray(stats["observation.state"]["std"])
    # the moving ones keep lerobot's own std (its float32 sums are good to ~1e-3)
    np.testing.assert_allclose(std[:3], state[:, :3].std(0), rtol=1e-2)
    np.testing.assert_array_equal(std[3:], [1.0, 1.0])
    assert stats["observation.state"]["min"][3] == pytest.approx(0.5) and stats["observation.state"]["mean"][4] == \
        pytest.approx(0.1)  # the rest of the entry is as computed
    # lerobot's mean/std normalisation of a value 1 cm off the recorded constant: bounded, not ~1e6
    mean = np.asarray(stats["action"]["mean"])
    z = (mean + 0.01 - mean) / (np.asarray(stats["action"]["std"]) + LEROBOT_EPS)
    assert np.isfinite(z).all() and np.abs(z).max() < 1
    z = (state - np.asarray(stats["observation.state"]["mean"])) / (std + LEROBOT_EPS)
    assert np.isfinite(z).all() and np.abs(z).max() < 10


def test_no_action_and_one_frame_episodes_are_warned_about(tmp_path):
    bag = tmp_path / "short.bag"
    write_turtlesim_bag(bag, seconds=0.04)  # three poses within 32 ms: one frame at 30 fps
    recipe = Recipe.from_dict({"name": "turtle", "fps": 30, "streams": {
        "/turtle1/pose": {"feature": "observation.state", "sync": "interpolate"}}})
    s = convert(ConvertOptions(inputs=[bag], out=tmp_path / "ds", recipe=recipe, **FAST))
    assert s.exit_code == 0 and s.frames == 1, s.text()
    assert "the dataset has no `action` feature" in s.text()
    assert f"warning: episode 0 ({bag}, episode 0 of it) has 1 frame(s): nothing to learn a transition from" in s.text()
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"]["observation.state"]["names"] == TURTLE_NAMES


def test_constant_point_cloud_channels_are_named_as_padding(tmp_path):
    # a dataset made elsewhere: an [N, 6] cloud whose colour columns are zero in every point
    from any2policy.data.health import check_training_ready

    meta = tmp_path / "meta"
    meta.mkdir()
    feats = {"action": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
             "observation.pointcloud": {"dtype": "float32", "shape": [64, 6], "names": ["points", "xyzrgb"]}}
    (meta / "info.json").write_text(json.dumps({"features": feats}))
    cloud = {"mean": [0.1, 0.2, 0.9, 0, 0, 0], "std": [0.3, 0.3, 0.1, 0, 0, 0], "min": [-1, -1, 0.5, 0, 0, 0],
             "max": [1, 1, 1.5, 0, 0, 0]}
    act = {"mean": [0, 0], "std": [1, 1], "min": [-1, -1], "max": [1, 1]}
    (meta / "stats.json").write_text(json.dumps({"observation.pointcloud": cloud, "action": act}))
    warnings = check_training_ready(tmp_path)
    assert warnings == [("observation.pointcloud: 3 channel(s) are constant over every point (r, g, b): their std "
                         "in meta/stats.json is set to 1 so mean/std normalisation cannot blow up")]
    assert json.loads((meta / "stats.json").read_text())["observation.pointcloud"]["std"] == [0.3, 0.3, 0.1, 1, 1, 1]


def test_an_action_taken_from_the_next_state_says_so_in_info_json_and_the_card(tmp_path):
    from any2policy.data.writers.card import render_dataset_card

    bag = tmp_path / "turtle.bag"
    write_turtlesim_bag(bag, seconds=1.0)
    recipe = Recipe.from_dict({"name": "turtle", "fps": 10, "action": {"from": "observation.state", "shift": 2},
                               "streams": {"/turtle1/pose": {"feature": "observation.state", "sync": "interpolate"}}})
    s = convert(ConvertOptions(inputs=[bag], out=tmp_path / "ds", recipe=recipe, **FAST))
    assert s.exit_code == 0, s.text()
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())["features"]["action"]["info"]
    assert info["kind"] == "future_state" and info["source"] == "observation.state" and info["shift"] == 2
    assert info["meaning"].startswith("observation.state 2 frame(s) later (a target to move to, not a command")
    row = next(ln for ln in render_dataset_card(tmp_path / "ds").splitlines() if ln.startswith("| `action` |"))
    assert "future_state: observation.state 2 frame(s) later" in row
    said = Recipe.from_dict({"name": "t", "fps": 10, "action_meaning": "pose 2 frames on (m, rad)",
                             "action": {"from": "observation.state"},
                             "streams": {"/turtle1/pose": {"feature": "observation.state"}}})
    assert said.action_info()["meaning"] == "pose 2 frames on (m, rad)"
