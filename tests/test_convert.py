"""End to end: synthesised rig recordings -> `any2policy convert` -> a LeRobot v3 dataset that loads.

One module-scoped conversion feeds most checks; workers / resume-after-SIGKILL / Ray compare
against it. Recordings are tiny (1 s, 32x24 px) so lerobot's encoders dominate, not the data.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from _synth_convert import assert_same_dataset, dataset_contents, rig_recipe, write_rig_mcap

from any2policy.data.convert import ConvertOptions, convert, stable_id
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")

RECIPE = rig_recipe(pointcloud={"from": "observation.images.scene_depth", "rgb_from": "observation.images.scene",
                                "num_points": 64, "voxel_size": 0.0})


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("recs")
    write_rig_mcap(d / "a.mcap", seconds=1.0, seed=0, metadata={"task": "pick", "seed": 3, "split": "train"})
    write_rig_mcap(d / "b.mcap", seconds=1.2, seed=1, text="put it in the box", metadata={"seed": 4, "split": "val"})
    write_rig_mcap(d / "c.mcap", seconds=0.8, seed=2)
    return d


def _opts(inputs, out, **kw) -> ConvertOptions:
    kw.setdefault("write_mcap", False)
    kw.setdefault("write_assets", False)
    return ConvertOptions(inputs=list(inputs), out=out, recipe=Recipe.from_dict(RECIPE), **kw)


@pytest.fixture(scope="module")
def converted(recordings, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "ds"
    summary = convert(_opts([recordings], out, write_mcap=True, write_assets=True))
    return out, summary, dataset_contents(out, "local/rig")


def test_summary_counts(converted):
    out, summary, _ = converted
    assert summary.exit_code == 0 and summary.episodes == 3
    assert summary.frames == 10 + 12 + 8
    assert "converted 3/3 recordings -> 3 episodes, 30 frames" in summary.text()
    assert not (out / ".staging").exists()


def test_loads_in_lerobot_with_every_feature(converted):
    from lerobot.datasets import LeRobotDataset

    out, _, _ = converted
    ds = LeRobotDataset("local/rig", root=out)
    assert ds.meta.total_episodes == 3 and len(ds) == 30 and ds.fps == 10
    f = ds.meta.features
    assert f["observation.images.scene"]["dtype"] == "video"
    assert f["observation.images.scene_depth"]["info"]["is_depth_map"] is True
    assert f["observation.pointcloud"]["shape"] == [64, 6] or tuple(f["observation.pointcloud"]["shape"]) == (64, 6)
    assert f["instruction.text"]["dtype"] == "string"
    assert f["observation.state"]["names"] == ["j0", "j1", "j2"]
    x = ds[12]
    assert tuple(x["observation.images.scene"].shape) == (3, 24, 32)
    depth_mm = x["observation.images.scene_depth"].numpy()
    assert np.median(depth_mm) == pytest.approx(800, abs=2)   # lossless-ish 12-bit log quantisation
    pts, mask = x["observation.pointcloud"].numpy(), x["observation.pointcloud_mask"].numpy()
    assert pts.shape == (64, 6) and mask.all()
    assert np.allclose(pts[mask, 2].max(), 0.8, atol=0.01) and np.allclose(pts[mask, 2].min(), 0.5, atol=0.01)
    assert x["instruction.text"] == "put it in the box" == x["task"]


def test_images_and_state_match_the_recording(converted):
    """Frame k of episode 0 is the camera frame nearest to t0 + k/fps, state interpolated at that time."""
    from _synth_convert import T0_S, S, scene_rgb

    out, _, contents = converted
    side = json.loads((out / "meta/any2policy/episodes.json").read_text())
    t0 = side["0"]["t0_ns"]
    items = [it for it in contents["items"] if int(it["episode_index"]) == 0]
    for k, it in enumerate(items):
        t = (t0 + k * S // 10) / S
        cam_k = round((t - T0_S) * 30)
        img = (it["observation.images.scene"].transpose(1, 2, 0) * 255)
        err = np.abs(img - scene_rgb(cam_k).astype(float)).mean()
        assert err < 12, (k, err)  # AV1 crf 30 on a 32x24 frame: close, not exact
        np.testing.assert_allclose(it["observation.state"], np.sin(np.arange(3) + t), atol=2e-3)


def test_sidecar(converted):
    out, _, _ = converted
    side = out / "meta/any2policy"
    eps = json.loads((side / "episodes.json").read_text())
    assert [eps[str(i)]["source"].rsplit("/", 1)[-1] for i in range(3)] == ["a.mcap", "b.mcap", "c.mcap"]
    assert eps["0"]["seed"] == 3 and eps["1"]["split"] == "val" and eps["0"]["task_name"] == "pick"
    assert eps["0"]["audio"]["instruction.audio"]["sample_rate"] == 16000
    assert (out / eps["0"]["audio"]["instruction.audio"]["file"]).is_file()
    cams = json.loads((side / "camera_info.json").read_text())
    assert cams["observation.images.scene_depth"]["K"][0][0] == 40.0
    sync = json.loads((side / "sync.json").read_text())
    d = sync["0"]["topics"]["/joint_states"]
    assert d["rate_hz"] == pytest.approx(100, rel=0.02) and d["interpolated"] + d["exact"] == 10
    c = sync["0"]["topics"]["/cmd"]
    assert c["held"] + c["exact"] == 10 and c["abs_dt_s"]["max"] < 1 / 30  # the latest command, never older


def test_episode_mcap_instruction_assets_and_card(converted):
    from any2policy.data.writers.mcap_episode import read_episode_mcap

    out, _, _ = converted
    eps = json.loads((out / "meta/any2policy/episodes.json").read_text())
    for i in range(3):
        assert eps[str(i)]["mcap"] == f"mcap/episode_{i:06d}.mcap"
    messages, _ = read_episode_mcap(out / "mcap/episode_000001.mcap")
    counts = {topic: len(v) for topic, v in messages.items()}
    assert max(counts.values()) == 12  # episode 1 has 12 frames
    index = json.loads((out / "meta/any2policy/instructions.json").read_text())
    assert {e["task"] for e in index.values()} == {"pick up the red cube", "put it in the box"}
    assert all(e["audio"] for e in index.values())
    card = (out / "README.md").read_text()
    assert card.startswith("---") and "LeRobot" in card
    # named after the recipe and loaded from OUT, not from the staging folder it was written in
    assert "\n# rig\n" in card and 'LeRobotDataset("local/rig"' in card and str(out) in card and ".staging" not in card


def test_workers_2_equals_workers_1(recordings, converted, tmp_path):
    out2 = tmp_path / "w2"
    s = convert(_opts([recordings], out2, workers=2))
    assert s.exit_code == 0
    assert_same_dataset(converted[2], dataset_contents(out2, "local/rig"))


@pytest.mark.parametrize("kill_after", [1, 3])
def test_resume_after_sigkill_equals_clean_run(recordings, converted, tmp_path, kill_after):
    out = tmp_path / "killed"
    names = [stable_id(recordings / n) for n in ("a.mcap", "b.mcap", "c.mcap")]
    pid = os.fork()
    if pid == 0:  # the child converts; the parent kills it once `kill_after` shards are committed
        try:
            convert(_opts([recordings], out))
        finally:
            os._exit(0)
    deadline = time.time() + 120
    while time.time() < deadline:
        if sum((out / ".staging" / n / "shard.json").is_file() for n in names) >= kill_after or \
                (out / "meta" / "info.json").is_file():
            break
        time.sleep(0.01)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    s = convert(_opts([recordings], out, resume=True))
    assert s.exit_code == 0 and s.episodes == 3
    assert_same_dataset(converted[2], dataset_contents(out, "local/rig"))


def test_merge_group_size_is_flat_for_few_shards_and_about_sqrt_n_for_many():
    from any2policy.data.writers.lerobot import merge_group_size

    assert [merge_group_size(n) for n in (2, 15)] == [0, 0]
    assert [merge_group_size(n) for n in (16, 17, 180, 1000)] == [4, 5, 14, 32]


@pytest.mark.parametrize("workers", [1, 2])
def test_grouped_merge_equals_flat_merge(recordings, converted, tmp_path, monkeypatch, workers):
    """Shards merged two at a time (serially or in parallel), then the groups merged: the same dataset
    and stats as one flat merge."""
    from any2policy.data.writers import lerobot as writer

    monkeypatch.setattr(writer, "merge_group_size", lambda n: 2)  # 3 shards -> groups [a, b], [c]
    out = tmp_path / "grouped"
    s = convert(_opts([recordings], out, workers=workers))
    assert s.exit_code == 0 and s.episodes == 3
    assert_same_dataset(converted[2], dataset_contents(out, "local/rig"))
    flat, grouped = (json.loads((p / "meta" / "stats.json").read_text()) for p in (converted[0], out))
    assert flat.keys() == grouped.keys()
    for feat in flat:
        for stat in flat[feat]:
            np.testing.assert_allclose(grouped[feat][stat], flat[feat][stat], rtol=1e-6, atol=1e-9,
                                       err_msg=f"{feat}/{stat}")
    assert not list(tmp_path.rglob(".*.groups"))  # the scratch groups are gone


def test_convert_keeps_hf_datasets_progress_bars_off_the_terminal(recordings, tmp_path, capfd):
    """lerobot's per-episode ``Dataset.map`` bars ("Map: 100%") must not flood a conversion's output,
    in the shard writers nor in the merge (depth stored as images: lerobot embeds them with a map)."""
    from datasets.utils import logging as hf_logging

    assert convert(_opts([recordings], tmp_path / "quiet", depth_codec="image")).exit_code == 0
    err = capfd.readouterr().err
    assert "Map:" not in err and "Generating train split" not in err
    assert hf_logging.is_progress_bar_enabled()  # the caller's setting is given back
