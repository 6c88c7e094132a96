"""Feature cache: cached tokens equal on-the-fly encoding of lerobot's own frames, no silent reuse with
other encoders or a changed dataset, resume after a kill, and the §5 training samples with their masks."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _synth_encoders import EPISODES, TEXTS, make_dataset

from any2policy.encoders import CachedBCDataset, OnlineEncoder, SampleConfig, create_encoders, ensure_cache
from any2policy.encoders.cache import POINTCLOUD, CacheIndex, StaleCache, build_cache
from any2policy.encoders.dataset_io import iter_camera_frames, load_meta, read_columns

pytestmark = pytest.mark.xdist_group("encoders_cache")
CAM = "observation.images.scene"


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    """The tiny dataset, pristine (tests that modify it work on copies)."""
    return make_dataset(tmp_path_factory.mktemp("synth") / "ds")


@pytest.fixture(scope="module")
def built(synth):
    return ensure_cache(synth, "builtin")


@pytest.fixture(scope="module")
def enc():
    return create_encoders("builtin")


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("cache"), copy_function=shutil.copy2)
    return dst


def test_cached_tokens_equal_on_the_fly_encoding_of_lerobot_frames(synth, built, enc):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/synth", root=synth, video_backend="pyav")
    for g in (0, 8, len(ds) - 1):  # first frame, one inside episode 1 (a seek), the last frame
        item = ds[g]
        ep, t = int(item["episode_index"]), int(item["frame_index"])
        frame = (item[CAM].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        assert torch.allclose(torch.from_numpy(built.obs(CAM, ep)[t]), enc.encode_image(frame[None])[0], atol=1e-5)
        tok, mask = enc.encode_pointcloud(item[POINTCLOUD].numpy()[None], item["observation.pointcloud_mask"].numpy()[None])
        assert torch.allclose(torch.from_numpy(built.obs(POINTCLOUD, ep)[t]), tok[0], atol=1e-5)
        assert torch.equal(torch.from_numpy(built.obs_mask(ep)[t]), mask[0])


def test_instruction_tokens_equal_on_the_fly(synth, built, enc):
    from any2policy.encoders.assets import read_audio, read_image
    from any2policy.encoders.dataset_io import read_video_file

    assert np.allclose(built.ins(0, "text"), enc.encode_text(TEXTS[0]).numpy(), atol=1e-6)
    items = built.items(0, "audio")
    assert [i["split"] for i in items] == ["train", "test"]
    wav = read_audio(synth / items[1]["path"])
    assert np.allclose(built.ins(0, "audio")[1], enc.encode_audio([wav])[0].numpy(), atol=1e-5)
    goal = built.items(1, "image_goal")[0]
    assert np.allclose(built.ins(1, "image_goal")[0], enc.encode_image(read_image(synth / goal["path"]))[0].numpy(), atol=1e-5)
    demo = built.items(0, "video_demo")[1]
    frames = read_video_file(synth / demo["path"])
    assert demo["length"] == len(frames) == EPISODES[2][1]
    got = built.ins(0, "video_demo")[demo["offset"]:demo["offset"] + demo["length"]]
    assert np.allclose(got, enc.encode_image(frames).numpy(), atol=1e-5)


def test_cache_is_keyed_by_encoders_and_never_reused_with_others(synth, built):
    assert built.encoder_digest == create_encoders("builtin").digest()
    assert ensure_cache(synth, "builtin").path == built.path  # found again, not rebuilt
    other_cfg = {"image": {"seed": 5}}
    other = create_encoders(other_cfg)
    with pytest.raises(StaleCache, match="built with encoders"):
        built.check(encoders_digest=other.digest())
    other_cache = ensure_cache(synth, other_cfg)
    assert other_cache.path != built.path and other_cache.encoder_digest == other.digest()
    assert not np.allclose(other_cache.obs(CAM, 0), built.obs(CAM, 0))
    # the evaluator rebuilds exactly the cache's encoders from the manifest
    assert create_encoders(built.encoder_config).digest() == built.encoder_digest
    shutil.rmtree(other_cache.path)


def test_stale_dataset_is_refused_and_rebuilt(synth, built, tmp_path):
    ds = _copy(synth, tmp_path / "ds")
    shutil.copytree(built.path, ds / "cache" / built.path.name)
    old = CacheIndex(ds / "cache" / built.path.name)
    CachedBCDataset(ds, old)  # a byte-identical copy is the same dataset
    episodes = ds / "meta" / "any2policy" / "episodes.json"
    data = json.loads(episodes.read_text())
    data["0"]["success"] = False
    episodes.write_text(json.dumps(data))
    with pytest.raises(StaleCache, match="dataset changed"):
        CachedBCDataset(ds, old)
    fresh = ensure_cache(ds, "builtin")
    assert fresh.path != old.path and fresh.check(ds)


def test_mismatched_shard_is_refused(synth, built, tmp_path):
    ds = _copy(synth, tmp_path / "ds")
    cache_path = ds / "cache" / built.path.name
    shutil.copytree(built.path, cache_path)
    shard = cache_path / "obs" / CAM / "episode_000001.npy"
    np.save(shard, np.zeros((3, 81, 128), np.float32))  # a shard from some other build
    with pytest.raises(StaleCache, match="episode_000001.npy"):
        CacheIndex(cache_path).obs(CAM, 1)
    (cache_path / "index.json").unlink()  # and an unfinished build refuses to resume over it
    with pytest.raises(StaleCache, match="mixes builds"):
        build_cache(ds, "builtin")


def test_resume_after_kill(synth, built, tmp_path):
    ds = _copy(synth, tmp_path / "ds")
    env = {**os.environ, "ANY2POLICY_NO_PROGRESS": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "any2policy.cli", "cache", str(ds), "--batch-size", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    deadline = time.time() + 120
    while time.time() < deadline and not list((ds / "cache").glob("*/obs/*/*.npy")):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)  # mid-build: after the first shard
    proc.wait()
    cache_path = ds / "cache" / built.path.name
    assert (cache_path / "manifest.json").is_file()
    done_before = {p: p.stat().st_mtime_ns for p in cache_path.glob("obs/*/*.npy")}
    assert done_before, "the build was killed before writing any shard"
    # a shard being written when the kill came stays a hidden .tmp: never mistaken for a shard
    (cache_path / "obs" / CAM / ".episode_000002.npy.x.tmp").write_bytes(b"half")
    if (cache_path / "index.json").exists():  # the build finished first: drop the marker and one shard
        (cache_path / "index.json").unlink()
        victim = max(done_before)
        victim.unlink()
        done_before.pop(victim)
    resumed = build_cache(ds, "builtin")
    assert resumed.path == cache_path and (cache_path / "index.json").is_file()
    assert all(p.stat().st_mtime_ns == m for p, m in done_before.items())  # finished shards were kept
    assert not list(cache_path.rglob(".*.tmp"))
    for ep in range(len(EPISODES)):
        assert np.array_equal(resumed.obs(CAM, ep), built.obs(CAM, ep))
        assert np.array_equal(resumed.obs(POINTCLOUD, ep), built.obs(POINTCLOUD, ep))
    for task in TEXTS:
        assert np.array_equal(resumed.ins(task, "video_demo"), built.ins(task, "video_demo"))


def test_cli_with_two_workers_equals_in_process_build(synth, built, tmp_path, capsys):
    from any2policy.cli import main

    ds = _copy(synth, tmp_path / "ds")
    assert main(["cache", str(ds), "--workers", "2", "--dtype", "float16"]) == 0
    c = CacheIndex(Path(capsys.readouterr().out.strip().splitlines()[-1]))
    assert c.manifest["dtype"] == "float16" and c.path.name != built.path.name
    assert 0 < c.size_bytes < built.size_bytes
    for ep in range(len(EPISODES)):
        assert c.obs(CAM, ep).dtype == np.float16
        assert np.allclose(c.obs(CAM, ep), built.obs(CAM, ep), rtol=2e-3, atol=2e-3)
    s = CachedBCDataset(ds, c)[0]
    assert s["obs.image"].dtype == torch.float32  # the policy always sees float32


# -- training samples ----------------------------------------------------------------------------------
def test_sample_shapes_and_masks(synth, built):
    d = built.dims
    ds = CachedBCDataset(synth, built, SampleConfig(video_frames=3, chunk_size=4, demo_frames=6))
    train_eps = [i for i, e in enumerate(EPISODES) if e[2] == "train"]
    assert len(ds) == sum(EPISODES[i][1] for i in train_eps)
    s = ds[0]
    expect = {"obs.image": (81, d["image"]), "obs.video": (3, 81, d["image"]), "obs.video_mask": (3,),
              "obs.pointcloud": (256, d["pointcloud"]), "obs.pointcloud_mask": (256,), "obs.state": (4,),
              "ins.text": (1, d["text"]), "ins.audio": (1, d["audio"]), "ins.image_goal": (81, d["image"]),
              "ins.video_demo": (6, 81, d["image"]), "ins.video_demo_mask": (6,), "prev_action": (3,),
              "prev_action_valid": (), "action": (4, 3), "action_is_pad": (4,), "task_index": (),
              "episode_index": (), "frame_index": ()}
    for k, shape in expect.items():
        assert tuple(s[k].shape) == shape, k
    assert s["obs.video_mask"].tolist() == [False, False, True]  # episode start: no past frames
    assert (s["obs.video"][:2] == 0).all() and torch.equal(s["obs.video"][2], s["obs.image"])
    assert not s["prev_action_valid"] and (s["prev_action"] == 0).all()
    assert s["obs.pointcloud_mask"].sum() == min(64, 256) and s["ins.video_demo_mask"].all()  # demo has 7 >= 6 frames
    # last frame of episode 0 (length 7): 3 of the 4 chunk actions lie past the end
    last = ds[EPISODES[0][1] - 1]
    assert last["action_is_pad"].tolist() == [False, True, True, True]
    assert torch.equal(last["action"][0], torch.tensor([0.0, 6.0, 6.0])) and torch.equal(last["action"][1], last["action"][0])
    mid = ds[4]
    assert mid["prev_action_valid"] and torch.equal(mid["prev_action"], torch.tensor([0.0, 3.0, 3.0]))
    assert mid["obs.video_mask"].all()
    assert torch.equal(mid["obs.video"][0], torch.from_numpy(built.obs(CAM, 0)[2]))
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=5, shuffle=False)))
    assert batch["obs.video"].shape == (5, 3, 81, d["image"]) and batch["action"].shape == (5, 4, 3)


def test_samples_view_the_memory_map_without_copies(synth, built):
    ds = CachedBCDataset(synth, built)
    s = ds[3]
    shard = built.obs(CAM, 0)
    base = shard.ctypes.data
    ptr = s["obs.image"].data_ptr()
    assert base <= ptr < base + shard.nbytes  # a view into the mmap, not a copy


def test_split_filtering_and_held_out_instructions(synth, built, enc):
    test = CachedBCDataset(synth, built, SampleConfig(split="test", instruction_split="test"))
    assert {int(test[i]["episode_index"]) for i in range(len(test))} == {2}
    held_out_text = enc.encode_text([TEXTS[0][-1]])[0]  # text_splits mark the last paraphrase as test
    assert all(torch.allclose(test[i]["ins.text"], held_out_text, atol=1e-6) for i in range(len(test)))
    train = CachedBCDataset(synth, built, SampleConfig(split="train"))
    train_texts = enc.encode_text(TEXTS[0][:-1])
    for i in range(len(train)):
        if int(train[i]["task_index"]) == 0:
            assert min((train[i]["ins.text"] - t).abs().max() for t in train_texts) < 1e-6


def test_instruction_draws_are_seeded(synth, built):
    a = CachedBCDataset(synth, built, SampleConfig(seed=1))
    b = CachedBCDataset(synth, built, SampleConfig(seed=1))
    draws = lambda ds: [ds[i]["ins.text"].sum().item() for i in range(len(ds))]
    assert draws(a) == draws(b)
    first = draws(a)
    seen = {round(x, 5) for x in first}
    for epoch in range(1, 4):
        a.set_epoch(epoch)
        seen |= {round(x, 5) for x in draws(a)}
    assert len(seen) >= 3  # both train paraphrases of task 0 and the one of task 1 get drawn


def test_online_encoder_matches_cached_samples(synth, built, enc):
    cfg = SampleConfig(video_frames=3, demo_frames=4)
    ds = CachedBCDataset(synth, built, cfg)
    meta = load_meta(synth)
    frames = list(iter_camera_frames(meta, CAM, 0))
    cols = read_columns(meta, 0, [POINTCLOUD, "observation.pointcloud_mask", "observation.state"])
    online = OnlineEncoder(enc, cfg)
    online.reset()
    for t, frame in enumerate(frames[:4]):
        obs = online.encode_observation({"image": frame, "pointcloud": cols[POINTCLOUD][t],
                                         "pointcloud_mask": cols["observation.pointcloud_mask"][t],
                                         "state": cols["observation.state"][t]})
    s = ds[3]
    assert torch.equal(obs["obs.video_mask"][0], s["obs.video_mask"])
    assert torch.allclose(obs["obs.video"][0], s["obs.video"], atol=1e-5)
    assert torch.allclose(obs["obs.pointcloud"][0], s["obs.pointcloud"], atol=1e-5)
    assert torch.equal(obs["obs.state"][0], s["obs.state"])
    demo = built.items(0, "video_demo")[0]
    from any2policy.encoders.dataset_io import read_video_file

    ins = online.encode_instruction({"text": TEXTS[0][0], "video_demo": read_video_file(synth / demo["path"])})
    cached = CachedBCDataset(synth, built, SampleConfig(demo_frames=4))._instruction(0, "video_demo", np.random.default_rng(0))
    assert ins["ins.video_demo"].shape == (1, 4, 81, built.dims["image"]) and ins["ins.text_present"].all()
    assert torch.allclose(ins["ins.video_demo"][0], cached["ins.video_demo"], atol=1e-5)


def test_real_so101_frames_line_up_with_lerobot(real_data):
    """The cache's frame reader on the real AV1 dataset (episode 2: a keyframe seek into a shared mp4)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = real_data / "so101_lerobot_v30"
    meta = load_meta(root)
    cam = meta.camera_keys[0]
    ours = list(iter_camera_frames(meta, cam, 2))
    assert len(ours) == meta.episode(2)["length"] and ours[0].shape == (360, 640, 3)
    ds = LeRobotDataset("local/so101", root=root, episodes=[2], video_backend="pyav")
    for t in (0, len(ours) // 2, len(ours) - 1):
        ref = (ds[t][cam].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        assert np.abs(ref.astype(int) - ours[t].astype(int)).max() <= 1


def test_plain_dataset_then_the_converters_sidecar(tmp_path, enc):
    """A plain LeRobot dataset (no sidecar, no point cloud) caches lerobot's task texts; then the
    instruction assets exactly as `any2policy.data.instructions` writes them (espeak speech, goal PNGs
    and demo mp4s from the finished dataset) go through the cache and the held-out split."""
    from any2policy.data.instructions import InstructionAssets, build_instruction_assets, parse_tasks

    ds = make_dataset(tmp_path / "ds", with_pointcloud=False, with_sidecar=False)
    plain = ensure_cache(ds, "builtin")
    assert not plain.has_pointcloud and plain.items(1, "audio") == []
    everything = CachedBCDataset(ds, plain, SampleConfig(split=None))
    s = everything[len(everything) - 1]
    assert "obs.pointcloud" not in s and "ins.audio" not in s
    assert torch.allclose(s["ins.text"], enc.encode_text([EPISODES[2][0]])[0], atol=1e-6)

    spec = parse_tasks({"voices": ["en-us"], "tasks": {"drawer": {
        "texts": ["open the drawer", "pull the drawer open"], "goal_images": {"episodes": [0, 1]},
        "demo_videos": {"episodes": [0, 1], "max_frames": 4},
        "held_out": {"texts": [1], "goal_images": [1], "demo_videos": [1]}}}})
    rows = [{"episode_index": e, "task_index": 0 if task == "open the drawer" else 1, "task": task,
             "task_name": "drawer" if task == "open the drawer" else None, "split": split}
            for e, (task, _, split) in enumerate(EPISODES)]
    build_instruction_assets(ds, spec, rows)
    c = ensure_cache(ds, "builtin")
    assert c.path != plain.path  # new assets: a new fingerprint
    assert [i["split"] for i in c.items(0, "text")] == ["train", "test"]
    assert [i["split"] for i in c.items(0, "video_demo")] == ["train", "test"]
    assert c.items(1, "image_goal") == [] and len(c.items(1, "audio")) == 1  # no tasks.yaml entry: text + speech
    ref = InstructionAssets(ds).for_task(0, split="test")
    assert np.allclose(c.ins(0, "audio")[[i for i, a in enumerate(c.items(0, "audio")) if a["split"] == "test"]],
                       enc.encode_audio(ref["audio"]).numpy(), atol=1e-5)
    s = CachedBCDataset(ds, c, SampleConfig(split=None, instruction_split="test"))[0]
    assert s["ins.image_goal_present"] and torch.allclose(s["ins.image_goal"], enc.encode_image(ref["goal_images"][0])[0], atol=1e-5)
    last = CachedBCDataset(ds, c, SampleConfig(split=None))[len(CachedBCDataset(ds, c, SampleConfig(split=None))) - 1]
    assert int(last["task_index"]) == 0 and last["ins.video_demo_present"]
    press = CachedBCDataset(ds, c, SampleConfig(split=None))[EPISODES[0][1]]  # task 1 has no goal images
    assert int(press["task_index"]) == 1 and not press["ins.image_goal_present"] and (press["ins.image_goal"] == 0).all()


def test_skip_failed_leaves_the_failed_episodes_out(synth, tmp_path):
    root = _copy(synth, tmp_path / "ds")
    side = root / "meta" / "any2policy"
    eps = json.loads((side / "episodes.json").read_text())
    eps["1"]["success"] = False
    (side / "episodes.json").write_text(json.dumps(eps))
    cache = ensure_cache(root, "builtin")
    # skip_failed leaves the failed episode out of the samples; without it every train episode stays
    assert CachedBCDataset(root, cache, SampleConfig(skip_failed=True)).episodes == [0]
    assert CachedBCDataset(root, cache, SampleConfig()).episodes == [0, 1]


def test_a_task_whose_assets_are_all_held_out_trains_without_that_modality(synth, tmp_path):
    """Every goal image of task 0 tagged test: training never sees them (they were all used, with a
    warning, and the evaluation's 'unseen' goal images had been trained on); evaluation still has them."""
    root = _copy(synth, tmp_path / "ds")
    side = root / "meta" / "any2policy"
    ins = json.loads((side / "instructions.json").read_text())
    for g in ins["0"]["goal_images"]:
        g["split"] = "test"
    (side / "instructions.json").write_text(json.dumps(ins))
    cache = ensure_cache(root, "builtin")
    train = CachedBCDataset(root, cache, SampleConfig(split="train"))
    task0 = [train[i] for i in range(len(train)) if int(train[i]["task_index"]) == 0]
    assert task0 and not any(bool(s["ins.image_goal_present"]) for s in task0)
    test = CachedBCDataset(root, cache, SampleConfig(split="test", instruction_split="test"))
    assert all(bool(test[i]["ins.image_goal_present"]) for i in range(len(test)))
    # instructions are looked up for every task of the dataset, not only the split's (task 1 has no test
    # episode): a relabelled sample asking for such a sibling still gets its instruction
    assert {int(test[i]["task_index"]) for i in range(len(test))} == {0} and test._choices[(1, "text")]
