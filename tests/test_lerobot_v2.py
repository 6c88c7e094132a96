"""LeRobot v2.0 / v2.1 datasets as inputs (issue 26, item 4), on datasets cut from the real SO-101 recording:
`inspect` checks every episode and reads the codec from either layout; `convert` upgrades the complete
episodes to v3 through lerobot's own converter, names the ones it leaves out, and adds the sidecar, the
instruction assets and the card; `recipe` says a dataset needs none."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from _synth_lerobot_v2 import CAMERA, SIZE, write_v2_dataset

from any2policy.common.errors import DataError
from any2policy.data.convert import ConvertOptions, convert
from any2policy.data.inspect import inspect_text
from any2policy.data.lerobot_v2 import check_v2

pytestmark = pytest.mark.xdist_group("lerobot_v2")
SOURCE_EPISODES = (4, 5, 3)  # so101 episodes in the cut, renumbered 0, 1, 2 (90, 162, 382 frames)


@pytest.fixture(scope="module")
def v2_sets(real_data, tmp_path_factory):
    src = real_data / "so101_lerobot_v30"
    base = tmp_path_factory.mktemp("v2")
    return {v: write_v2_dataset(src, base / v.replace(".", ""), v, SOURCE_EPISODES) for v in ("v2.1", "v2.0")}


def _copy(path, tmp_path):
    dst = tmp_path / path.name
    shutil.copytree(path, dst)
    return dst


def test_a_v21_dataset_with_a_missing_video_upgrades_without_that_episode(v2_sets, real_data, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = _copy(v2_sets["v2.1"], tmp_path)
    missing = src / f"videos/chunk-000/{CAMERA}/episode_000001.mp4"
    missing.unlink()
    s = convert(ConvertOptions(inputs=[src], out=tmp_path / "v3"))
    assert s.exit_code == 0 and s.episodes == 2 and s.frames == 90 + 382, s.text()
    assert (f"warning: {src}: left out episode 1: videos/chunk-000/{CAMERA}/episode_000001.mp4: no such file "
            f"(camera {CAMERA})") in s.text()
    ds = LeRobotDataset("local/v3", root=tmp_path / "v3")
    assert ds.meta.info["codebase_version"] == "v3.0" and ds.meta.total_episodes == 2 and len(ds) == 472
    # the kept episodes are the real recording's frames, in order, renumbered
    real = pd.read_parquet(real_data / "so101_lerobot_v30/data/chunk-000/file-000.parquet")
    want = np.concatenate([np.stack(real[real.episode_index == e]["observation.state"]) for e in (4, 3)])
    got = np.stack([ds[i]["observation.state"].numpy() for i in (0, 89, 90, 471)])
    np.testing.assert_allclose(got, want[[0, 89, 90, 471]], rtol=1e-6)
    assert [int(ds[i]["episode_index"]) for i in (89, 90)] == [0, 1]
    frame = ds[100]["observation.images.wrist"]
    assert tuple(frame.shape) == (3, *SIZE) and 0.05 < float(frame.mean()) < 0.95  # a decoded camera frame
    side = json.loads((tmp_path / "v3/meta/any2policy/episodes.json").read_text())
    assert [(r["index_in_source"], r["frames"], r["task"]) for r in side.values()] == \
        [(0, 90, "pick and place"), (2, 382, "pick and place")]
    assets = json.loads((tmp_path / "v3/meta/any2policy/instructions.json").read_text())
    assert assets  # text and speech for the task
    card = (tmp_path / "v3/README.md").read_text()
    assert card.splitlines()[card.splitlines().index("---", 1) + 2] == "# v3"
    assert "Upgraded by any2policy from the LeRobot v2.1 dataset" in card and "(2 of its 3 episodes)" in card
    assert f'root="{tmp_path / "v3"}"' in card or str(tmp_path / "v3") in card  # the load snippet names OUT
    stats = json.loads((tmp_path / "v3/meta/stats.json").read_text())
    assert stats["observation.images.wrist"]["mean"] and stats["index"]["max"] == [471]


def test_a_v20_dataset_gets_its_per_episode_stats_computed_and_upgrades(v2_sets, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = v2_sets["v2.0"]
    assert not (src / "meta/episodes_stats.jsonl").exists()
    s = convert(ConvertOptions(inputs=[src], out=tmp_path / "v3", write_assets=False))
    assert s.exit_code == 0 and s.episodes == 3 and s.frames == 634, s.text()
    ds = LeRobotDataset("local/v3", root=tmp_path / "v3")
    assert ds.meta.features[CAMERA]["info"]["video.codec"] == "h264"  # moved from v2.0's video_info
    st = ds.meta.stats[CAMERA]
    assert np.shape(st["mean"]) == (3, 1, 1) and 0 < float(np.min(st["mean"])) < float(np.max(st["max"])) <= 1
    state = ds.meta.stats["observation.state"]
    assert np.shape(state["mean"]) == (6,)


def test_a_v20_dataset_with_images_in_its_parquet_upgrades(real_data, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = write_v2_dataset(real_data / "so101_lerobot_v30", tmp_path / "v20img", "v2.0", (4, 5), images_in_parquet=True)
    s = convert(ConvertOptions(inputs=[src], out=tmp_path / "v3", write_assets=False))
    assert s.exit_code == 0 and s.episodes == 2 and s.frames == 90 + 162, s.text()
    ds = LeRobotDataset("local/v3", root=tmp_path / "v3")
    img = ds[95]["observation.images.wrist"]
    assert tuple(img.shape) == (3, *SIZE) and 0.05 < float(img.mean()) < 0.95
    assert np.shape(ds.meta.stats[CAMERA]["mean"]) == (3, 1, 1)


def test_inspect_names_missing_and_undecodable_videos_and_the_codec_of_either_layout(v2_sets, tmp_path):
    src = _copy(v2_sets["v2.0"], tmp_path)
    (src / f"videos/chunk-000/{CAMERA}/episode_000000.mp4").unlink()
    (src / f"videos/chunk-000/{CAMERA}/episode_000002.mp4").write_bytes(b"\x00" * 2048)
    text = inspect_text(src)
    assert "(LeRobot v2.0, robot so101_follower)" in text
    assert any(line.startswith(CAMERA) and "h264" in line for line in text.splitlines())  # v2.0: video_info
    assert "episodes  1 of 3 complete" in text
    assert f"problem   episode 0: videos/chunk-000/{CAMERA}/episode_000000.mp4: no such file" in text
    assert f"problem   episode 2: videos/chunk-000/{CAMERA}/episode_000002.mp4: cannot be decoded" in text
    assert "leaving the others out by name" in text
    assert "h264" in inspect_text(v2_sets["v2.1"]) and "episodes  3 of 3 complete" in inspect_text(v2_sets["v2.1"])


def test_a_broken_path_template_and_short_files_are_problems_not_crashes(v2_sets, tmp_path):
    src = _copy(v2_sets["v2.1"], tmp_path)
    info = json.loads((src / "meta/info.json").read_text())
    # the layout one community dataset has: chunk-{episode_index}, so every episode but 0 points nowhere
    info["video_path"] = "videos/chunk-{episode_index:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    (src / "meta/info.json").write_text(json.dumps(info))
    rows = [json.loads(x) for x in (src / "meta/episodes.jsonl").read_text().splitlines()]
    rows[0]["length"] += 50  # episodes.jsonl says more frames than the parquet and the video hold
    (src / "meta/episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    found = check_v2(src)
    assert [(p.episode, p.reason.split(" (")[0]) for p in found.problems] == [
        (0, "90 rows, but episodes.jsonl says 140 frames"), (0, "90 frames for an episode of 140"),
        (1, "no such file"), (2, "no such file")]
    with pytest.raises(DataError, match="no complete episode to upgrade"):
        convert(ConvertOptions(inputs=[src], out=tmp_path / "v3"))
    assert not (tmp_path / "v3").exists()  # nothing half-written
    info["video_path"] = "videos/{camera}/episode_{episode_index:06d}.mp4"
    (src / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match="path template names 'camera'"):
        check_v2(src)


def test_recipe_and_convert_of_a_dataset_say_what_to_do(v2_sets, real_data, tmp_path, capsys):
    from any2policy.cli import main

    assert main(["recipe", str(v2_sets["v2.1"])]) != 0
    assert "a LeRobot v2.1 dataset needs no recipe; `any2policy convert" in capsys.readouterr().err
    with pytest.raises(DataError, match="already a LeRobot v3.0 dataset: nothing to convert"):
        convert(ConvertOptions(inputs=[real_data / "so101_lerobot_v30"], out=tmp_path / "x"))
    odd = tmp_path / "odd"
    (odd / "meta").mkdir(parents=True)
    (odd / "meta/info.json").write_text("{}")
    with pytest.raises(DataError, match="codebase_version 'unknown'"):
        convert(ConvertOptions(inputs=[odd], out=tmp_path / "y"))
