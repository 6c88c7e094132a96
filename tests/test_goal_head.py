"""The auxiliary goal head (`any2policy train --goal-weight λ`): its label read from episodes.json
metadata, where its gradient goes, and a CLI run on the tiny real LeRobot v3 dataset of the encoder tests."""

from __future__ import annotations

import collections
import csv
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train_cli import run_in_process  # the train CLI in this process, as the other train tests run it

from any2policy.common.errors import ConfigError
from any2policy.encoders.dataset import episode_vector

pytestmark = pytest.mark.xdist_group("goal_head")
torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
# the asked target of each tiny episode, stored as the simulated suite's recorder stores it: a JSON string
GOALS = {0: [0.1, 0.8, 0.15], 1: [-0.2, 0.6, 0.05], 2: [0.0, 0.7, 0.3]}
TINY = ("policy: {d_model: 32, n_head: 2, n_layer: 1, tokenlearner_hidden: 16, dropout: 0.0, video_frames: 2,\n"
        "         modality_sampling: none}\n"
        "train: {optim: {name: adam, lr: 0.001, schedule: constant, warmup_frac: 0.0}}\n")


def with_goals(row: dict, goal) -> dict:
    positions = json.dumps({"object": [0, 0, 0], "goal": goal, "target_blue": goal})
    return {**row, "metadata": {"episode": {"init_positions": positions, "task": row.get("task", "")}}}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    sys.path.insert(0, str(ROOT / "tests"))
    from _synth_encoders import make_dataset

    root = make_dataset(tmp_path_factory.mktemp("ds") / "tiny")
    episodes = root / "meta" / "any2policy" / "episodes.json"
    rows = json.loads(episodes.read_text())
    episodes.write_text(json.dumps({k: with_goals(r, GOALS[int(k)]) for k, r in rows.items()}, indent=2))
    return root


def test_episode_vector_walks_json_strings_and_names_what_is_missing():
    row = with_goals({"task": "t", "extra": {"xy": [1, 2]}}, [0.5, 0.25, 0.125])
    np.testing.assert_array_equal(episode_vector(row, "init_positions.goal"), np.float32([0.5, 0.25, 0.125]))
    np.testing.assert_array_equal(episode_vector(row, "init_positions.object"), np.zeros(3, np.float32))
    np.testing.assert_array_equal(episode_vector(row, "extra.xy"), np.float32([1, 2]))  # the row's own fields
    with pytest.raises(KeyError, match="no init_positions.nope"):
        episode_vector(row, "init_positions.nope")
    with pytest.raises(KeyError, match="not a finite vector"):
        episode_vector(row, "task")  # a string that is no vector
    with pytest.raises(KeyError, match="not a finite vector"):
        episode_vector({"g": [1.0, float("nan")]}, "g")


def test_dataset_emits_each_episodes_goal_and_refuses_an_episode_without_one(dataset, tmp_path):
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache

    cache = ensure_cache(dataset, {"name": "builtin", "backend": "builtin"})
    cfg = dict(observations=("image", "state"), instructions=("text",), split=None)
    ds = CachedBCDataset(dataset, cache, SampleConfig(**cfg, goal_key="init_positions.goal"))
    for i in range(len(ds)):
        s = ds[i]
        np.testing.assert_allclose(s["goal"].numpy(), GOALS[int(s["episode_index"])], rtol=1e-6)
    assert "goal" not in CachedBCDataset(dataset, cache, SampleConfig(**cfg))[0]  # no key asked: no label

    episodes = dataset / "meta" / "any2policy" / "episodes.json"
    saved = episodes.read_text()
    rows = json.loads(saved)
    rows["1"]["metadata"]["episode"]["init_positions"] = json.dumps({"object": [0, 0, 0]})
    episodes.write_text(json.dumps(rows))
    try:  # (episodes.json is part of the dataset's fingerprint: the cache is rebuilt for the edit)
        with pytest.raises(ConfigError, match=r"episodes\.json: episode 1: goal_key 'init_positions.goal'"):
            CachedBCDataset(dataset, ensure_cache(dataset, {"name": "builtin", "backend": "builtin"}),
                            SampleConfig(**cfg, goal_key="init_positions.goal"))
    finally:
        episodes.write_text(saved)


def tiny_policy(goal_dim: int, **kw):
    from any2policy.policy import Any2PolicyConfig
    from any2policy.policy.modeling_any2policy import Any2Policy

    torch.manual_seed(0)
    return Any2Policy(Any2PolicyConfig(observations=("image", "state"), instructions=("text",),
                                       feature_dims={"image": 8, "text": 6}, state_dim=4, action_dim=3, d_model=16,
                                       n_head=2, n_layer=1, tokenlearner_hidden=8, dropout=0.0, goal_dim=goal_dim,
                                       **kw))


def tiny_batch(B: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {"obs.image": torch.randn(B, 81, 8, generator=g), "obs.state": torch.randn(B, 4, generator=g),
            "ins.text": torch.randn(B, 1, 6, generator=g), "action": torch.randn(B, 3, generator=g),
            "goal": torch.randn(B, 3, generator=g)}


def test_goal_loss_trains_the_alignment_and_never_the_action_head():
    from any2policy.objectives.bc import bc_loss

    policy = tiny_policy(goal_dim=3)
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.full((3,), 0.5), goal_std=torch.full((3,), 2.0))
    batch = tiny_batch()
    loss, metrics = bc_loss(policy, batch, goal_weight=0.5)
    _, goal = policy.forward_with_goal(batch)
    goal_mse = ((goal - (batch["goal"] - 0.5) / 2.0) ** 2).mean()  # labels normalised with the goal stats
    torch.testing.assert_close(metrics["goal_mse"], goal_mse.detach())
    torch.testing.assert_close(loss, metrics["loss"] + 0.5 * metrics["goal_mse"])
    # the goal term alone reaches the queries, the instruction and image projections, not the action head
    policy.zero_grad()
    goal_mse.backward()
    for name, p in (("queries", policy.alignment.queries), ("text", policy.tokenizers["text"].proj.weight),
                    ("image", policy.tokenizers["image"].proj.weight)):
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None or not p.grad.any() for p in policy.head.parameters())
    # the actions are the plain forward's; a policy without the head has neither its weights nor buffers
    torch.testing.assert_close(policy(batch), policy.forward_with_goal(batch)[0])
    plain = tiny_policy(goal_dim=0)
    assert plain.forward_with_goal(batch)[1] is None
    assert not any(k.startswith(("goal_head", "goal_")) for k in plain.state_dict())
    with pytest.raises(ValueError, match="goal head"):
        bc_loss(plain, batch, goal_weight=0.5)


def test_goal_frames_keeps_the_goal_term_to_the_opening_frames():
    from any2policy.objectives.bc import bc_loss
    from any2policy.train.bc import BCRunConfig
    from any2policy.train.config import config_hash

    policy = tiny_policy(goal_dim=3)
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.zeros(3), goal_std=torch.ones(3))
    batch = {**tiny_batch(), "frame_index": torch.tensor([0, 1, 2, 7, 30])}
    _, goal = policy.forward_with_goal(batch)
    per_sample = ((goal - batch["goal"]) ** 2).mean(-1).detach()
    _, metrics = bc_loss(policy, batch, goal_weight=1.0, goal_frames=3)
    torch.testing.assert_close(metrics["goal_mse"], per_sample[:3].mean())  # frames 0, 1, 2 only
    _, every = bc_loss(policy, batch, goal_weight=1.0, goal_frames=0)
    torch.testing.assert_close(every["goal_mse"], per_sample.mean())
    late = {**batch, "frame_index": torch.full((5,), 50)}
    loss, none = bc_loss(policy, late, goal_weight=1.0, goal_frames=3)  # no opening frame in the batch
    assert float(none["goal_mse"]) == 0.0 and torch.isclose(loss, none["loss"])
    # 0 (the default) leaves the hash of goal-head runs made before the option existed
    with_head = BCRunConfig(dataset="d", aux={"goal_weight": 0.5})
    assert config_hash(with_head) == config_hash(BCRunConfig(dataset="d", aux={"goal_weight": 0.5, "goal_frames": 0}))
    assert config_hash(with_head) != config_hash(BCRunConfig(dataset="d", aux={"goal_weight": 0.5, "goal_frames": 5}))
    with pytest.raises(ConfigError, match="goal_frames"):
        BCRunConfig(dataset="d", aux={"goal_frames": -1})


def rows(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_cli_trains_the_goal_head_exports_it_and_keeps_the_off_hash(dataset, tmp_path):
    from any2policy.policy.modeling_any2policy import Any2Policy
    from any2policy.train.bc import BCRunConfig
    from any2policy.train.config import config_hash

    (tmp_path / "tiny.yaml").write_text(TINY)
    out = tmp_path / "run"
    argv = ["--dataset", str(dataset), "--out", str(out), "--config", str(tmp_path / "tiny.yaml"), "--steps", "40",
            "--batch-size", "4", "--log-every", "1", "--ckpt-every", "20", "--threads", "1",
            "--observations", "image,state", "--instructions", "text", "--goal-weight", "0.5"]
    assert run_in_process(argv) == 40
    log = rows(out)
    assert all(math.isclose(float(r["loss_total"]), float(r["loss"]) + 0.5 * float(r["goal_mse"]), rel_tol=1e-4)
               for r in log)
    first, last = (np.mean([float(r["goal_mse"]) for r in part]) for part in (log[:5], log[-5:]))
    assert last < 0.5 * first  # two training episodes, two goals: the head fits them
    policy, _ = Any2Policy.from_pretrained(out / "pretrained_model")
    assert policy.cfg.goal_dim == 3 and policy.goal_head is not None
    train_goals = np.stack([GOALS[0], GOALS[1]])  # the training split's episodes
    np.testing.assert_allclose(policy.goal_mean.numpy(), train_goals.mean(0), rtol=1e-5, atol=1e-6)
    assert "goal head: + 0.5" in (out / "README.md").read_text()
    assert "goal_weight: 0.5" in (out / "config.yaml").read_text()
    # a resume extends the same run (the weight came back from RUN/config.yaml)
    assert run_in_process([*argv[:argv.index("--goal-weight")], "--steps", "45", "--resume"]) == 45
    assert "goal_mse" in rows(out)[-1]
    # off, the goal fields leave the config hash of runs from before the head existed
    off = BCRunConfig(dataset="d")
    assert config_hash(off) == config_hash(BCRunConfig(dataset="d", aux={"goal_key": "other.key"}))
    assert config_hash(BCRunConfig(dataset="d", aux={"goal_weight": 0.5})) != config_hash(off)


def test_attention_goal_pool_starts_as_the_mean_and_learns_to_weight_the_slots():
    """`goal_pool: attention`: a zero-initialised query weighs every memory slot equally (the mean head's
    input), and its gradient is non-zero, so training can pick the slots that carry the goal."""
    from any2policy.objectives.bc import bc_loss

    torch.manual_seed(0)
    mean_head, attn_head = tiny_policy(goal_dim=3), tiny_policy(goal_dim=3, goal_pool="attention")
    attn_head.load_state_dict({**mean_head.state_dict(), "goal_query": attn_head.goal_query.detach()})
    batch = tiny_batch()
    torch.testing.assert_close(attn_head.forward_with_goal(batch)[1], mean_head.forward_with_goal(batch)[1])
    loss, _ = bc_loss(attn_head, batch, goal_weight=1.0)
    loss.backward()
    assert attn_head.goal_query.grad.abs().sum() > 0
    assert "goal_query" not in mean_head.state_dict()
    with pytest.raises(ConfigError, match="goal_pool"):
        tiny_policy(goal_dim=3, goal_pool="max")


def test_the_default_goal_pool_keeps_the_config_hash():
    from any2policy.policy import Any2PolicyConfig
    from any2policy.train.config import config_hash

    base = {"policy": {k: v for k, v in vars(Any2PolicyConfig()).items()}}
    without = {"policy": {k: v for k, v in base["policy"].items() if k != "goal_pool"}}
    assert config_hash(base) == config_hash(without)
    assert config_hash({"policy": {**base["policy"], "goal_pool": "attention"}}) != config_hash(without)


@pytest.fixture(scope="module")
def family_dataset(dataset, tmp_path_factory):
    """The tiny dataset as a two-goal family: task0 -> reach-blue, task1 -> reach-green; episodes 0 and 1
    record both targets (`init_positions.target_<name>`), episode 2 (test) only its own goal."""
    import shutil

    root = tmp_path_factory.mktemp("family") / "tiny"
    shutil.copytree(dataset, root, ignore=shutil.ignore_patterns("cache"))
    side = root / "meta" / "any2policy"
    tasks = json.loads((side / "instructions.json").read_text())
    tasks["0"]["name"], tasks["1"]["name"] = "reach-blue", "reach-green"
    (side / "instructions.json").write_text(json.dumps(tasks, indent=2))
    rows = json.loads((side / "episodes.json").read_text())
    for k, (blue, green) in {"0": ([0.1, 0.8, 0.15], [0.3, 0.6, 0.15]), "1": ([-0.2, 0.6, 0.15], [0.2, 0.7, 0.15])}.items():
        goal = blue if k == "0" else green
        rows[k]["metadata"]["episode"]["init_positions"] = json.dumps(
            {"goal": goal, "target_blue": blue, "target_green": green, "target_red": [9, 9, 9],  # no reach-red task
             "object": [0.0, 0.6, 0.02] if k == "0" else [0.05, 0.65, 0.02]})
    (side / "episodes.json").write_text(json.dumps(rows, indent=2))
    return root


def test_goal_relabel_asks_a_sibling_goal_of_the_same_scene(family_dataset):
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache

    cache = ensure_cache(family_dataset, {"name": "builtin", "backend": "builtin"})
    cfg = dict(observations=("image", "state"), instructions=("text",), goal_key="init_positions.goal")
    ds = CachedBCDataset(family_dataset, cache, SampleConfig(**cfg, goal_relabel=0.5))
    targets = {0: {"own": [0.1, 0.8, 0.15], "sibling": [0.3, 0.6, 0.15]},
               1: {"own": [0.2, 0.7, 0.15], "sibling": [-0.2, 0.6, 0.15]}}
    texts = {t: cache.ins(t, "text")[:, 0] if cache.ins(t, "text").ndim == 3 else cache.ins(t, "text") for t in (0, 1)}
    seen = collections.Counter()
    for i in range(len(ds)):
        s = ds[i]
        ep, task, relabelled = int(s["episode_index"]), int(s["task_index"]), bool(s["goal_relabelled"])
        seen[relabelled] += 1
        assert task == ep  # the frame's own task whatever it was asked (episode 0: task 0, episode 1: task 1)
        asked = 1 - task if relabelled else task  # the sibling's instruction, or its own
        np.testing.assert_allclose(s["goal"].numpy(), targets[ep]["sibling" if relabelled else "own"], rtol=1e-6)
        text = s["ins.text"].reshape(1, -1).numpy()
        assert np.isclose(texts[asked].reshape(len(texts[asked]), -1), text).all(1).any()
        own = ds.actions[ep][int(s["frame_index"])]
        np.testing.assert_array_equal(s["action"].numpy(), own)  # the action stays the frame's own
    assert seen[True] > 0 and seen[False] > 0
    # off: never relabelled, no flag; an episode without recorded candidates: never relabelled
    assert "goal_relabelled" not in CachedBCDataset(family_dataset, cache, SampleConfig(**cfg))[0]
    test = CachedBCDataset(family_dataset, cache, SampleConfig(**cfg, goal_relabel=0.9, split="test"))
    assert not test.siblings and not any(bool(test[i]["goal_relabelled"]) for i in range(len(test)))
    with pytest.raises(ConfigError, match="goal_relabel"):
        SampleConfig(observations=("image",), goal_relabel=0.5)  # no goal key to relabel


def test_relabelled_samples_train_the_goal_head_and_not_the_actions():
    from any2policy.objectives.bc import bc_loss
    from any2policy.train.bc import BCRunConfig
    from any2policy.train.config import config_hash

    policy = tiny_policy(goal_dim=3)
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.zeros(3), goal_std=torch.ones(3))
    flags = torch.tensor([True, False, True, False, False])
    batch = {**tiny_batch(), "goal_relabelled": flags}
    pred, goal = policy.forward_with_goal(batch)
    _, metrics = bc_loss(policy, batch, goal_weight=1.0)
    bc_kept = ((pred[:, 0] - batch["action"]) ** 2).mean(-1)[~flags].mean()
    torch.testing.assert_close(metrics["loss"], bc_kept.detach())  # BC over the unflagged samples only
    l1_kept = (pred[:, 0] - batch["action"]).abs().mean(-1)[~flags].mean()  # ... and its logged L1 too
    torch.testing.assert_close(metrics["l1_next_action"], l1_kept.detach())
    torch.testing.assert_close(metrics["goal_mse"], ((goal - batch["goal"]) ** 2).mean().detach())  # goal: all
    base = BCRunConfig(dataset="d", aux={"goal_weight": 0.5})
    assert config_hash(base) == config_hash(BCRunConfig(dataset="d", aux={"goal_weight": 0.5, "goal_relabel": 0.0}))
    assert config_hash(base) != config_hash(BCRunConfig(dataset="d", aux={"goal_weight": 0.5, "goal_relabel": 0.5}))
    with pytest.raises(ConfigError, match="goal_relabel"):
        BCRunConfig(dataset="d", aux={"goal_relabel": 0.5})  # no goal head to relabel for


def test_goal_token_feeds_the_detached_goal_to_the_actions():
    """`goal_token`: the goal head's prediction moves the actions, but BC's gradient never reaches the
    head or what only it reads; without a goal head it is refused."""
    from any2policy.objectives.bc import bc_loss

    policy = tiny_policy(goal_dim=3, goal_token=True)
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.zeros(3), goal_std=torch.ones(3))
    batch = tiny_batch()
    before = policy(batch)
    with torch.no_grad():  # another goal estimate, everything else the same: other actions
        policy.goal_head.proj.bias += 1.0
    assert not torch.allclose(policy(batch), before)
    loss, _ = bc_loss(policy, batch)  # BC alone
    policy.zero_grad()
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in policy.goal_head.parameters())
    assert policy.goal_in.fc.weight.grad.abs().sum() > 0  # the token's own MLP learns to read it
    with pytest.raises(ConfigError, match="goal_token"):
        tiny_policy(goal_dim=0, goal_token=True)


def test_goal_token_teacher_feeds_the_recorded_goal_in_training_only():
    """`goal_token_teacher: 1`: in training the token reads the batch's recorded goal (normalised), so the
    head's estimate does not move the actions and the recorded goal does; in eval mode it reads the head.
    Out of [0, 1], or without the token, it is refused."""
    policy = tiny_policy(goal_dim=3, goal_token=True, goal_token_teacher=1.0)
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.full((3,), 0.5), goal_std=torch.full((3,), 2.0))
    batch = tiny_batch()
    policy.train()
    taught = policy(batch)
    with torch.no_grad():
        policy.goal_head.proj.bias += 1.0  # another head estimate: no effect while teacher-forced
    torch.testing.assert_close(policy(batch), taught)
    assert not torch.allclose(policy({**batch, "goal": batch["goal"] + 1.0}), taught)  # the label does
    # what the token read is exactly the normalised label
    label = (batch["goal"] - 0.5) / 2.0
    torch.testing.assert_close(policy._goal_token_input(torch.zeros(5, 3), batch), label)
    policy.eval()
    head = policy.goal(batch)
    torch.testing.assert_close(policy._goal_token_input(head, batch), head)
    before = policy(batch)
    with torch.no_grad():
        policy.goal_head.proj.bias += 1.0
    assert not torch.allclose(policy(batch), before)  # at inference the head's estimate drives the token
    # half-forced: some samples read the label, the others the head
    half = tiny_policy(goal_dim=3, goal_token=True, goal_token_teacher=0.5).train()
    half.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.zeros(3), goal_std=torch.ones(3))
    big = tiny_batch(B=400)
    torch.manual_seed(3)
    read = half._goal_token_input(torch.zeros(400, 3), big)
    forced = (read == big["goal"]).all(-1).float().mean().item()
    assert 0.4 < forced < 0.6 and ((read == 0).all(-1) | (read == big["goal"]).all(-1)).all()
    for bad in ({"goal_token": True, "goal_token_teacher": 1.5}, {"goal_token": False, "goal_token_teacher": 0.5}):
        with pytest.raises(ConfigError, match="goal_token_teacher"):
            tiny_policy(goal_dim=3, **bad)


def test_goal_context_appends_the_scenes_own_vectors_and_is_never_relabelled(family_dataset):
    """`goal_context=("init_positions.object",)`: goal = [asked target, where the object started]; a
    relabelled sample swaps the target and keeps its own scene's object. Without a goal key: refused."""
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache
    from any2policy.train.config import AuxConfig, config_hash

    cache = ensure_cache(family_dataset, {"name": "builtin", "backend": "builtin"})
    ds = CachedBCDataset(family_dataset, cache, SampleConfig(
        observations=("image", "state"), instructions=("text",), goal_key="init_positions.goal",
        goal_context=("init_positions.object",), goal_relabel=0.5))
    objects = {0: [0.0, 0.6, 0.02], 1: [0.05, 0.65, 0.02]}
    targets = {0: ([0.1, 0.8, 0.15], [0.3, 0.6, 0.15]), 1: ([0.2, 0.7, 0.15], [-0.2, 0.6, 0.15])}
    seen = set()
    for i in range(len(ds)):
        s = ds[i]
        ep, relabelled = int(s["episode_index"]), bool(s["goal_relabelled"])
        seen.add(relabelled)
        np.testing.assert_allclose(s["goal"].numpy(), targets[ep][int(relabelled)] + objects[ep], rtol=1e-6)
    assert seen == {False, True} and ds.goals[0].shape == (6,)  # the stats cover both parts
    with pytest.raises(ConfigError, match="goal_context"):
        SampleConfig(observations=("image",), goal_context=("init_positions.object",))
    # off keeps the config hash of runs made before the option
    on = {"aux": {**dataclasses.asdict(AuxConfig(goal_weight=1.0)), "goal_context": ["init_positions.object"]}}
    off = {"aux": dataclasses.asdict(AuxConfig(goal_weight=1.0))}
    legacy = {"aux": {k: v for k, v in off["aux"].items() if k != "goal_context"}}
    assert config_hash(off) == config_hash(legacy) != config_hash(on)
