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
        with pytest.raises(ConfigError, match=r"episodes\.json: episode 1: goal 'init_positions.goal'"):
            CachedBCDataset(dataset, ensure_cache(dataset, {"name": "builtin", "backend": "builtin"}),
                            SampleConfig(**cfg, goal_key="init_positions.goal"))
    finally:
        episodes.write_text(saved)


def tiny_policy(goal_dim: int, **kw):
    from any2policy.policy import Any2PolicyConfig
    from any2policy.policy.modeling_any2policy import Any2Policy

    torch.manual_seed(0)
    kw = {"chunk_size": 1, "goal_token": False, "goal_token_teacher": 0.0, **kw}  # single actions, no token unless asked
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
    """The memory-reading head (`goal_readout: memory`); the grid readout's gradient: the next test."""
    from any2policy.objectives.bc import bc_loss

    policy = tiny_policy(goal_dim=3, goal_readout="memory")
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
            "--observations", "image,state", "--instructions", "text", "--goal-weight", "0.5",
            "--goal-key", "init_positions.goal"]
    assert run_in_process(argv) == 40
    log = rows(out)
    assert all(math.isclose(float(r["loss_total"]), float(r["loss"]) + 0.5 * float(r["goal_mse"]), rel_tol=1e-4)
               for r in log)
    first, last = (np.mean([float(r["goal_mse"]) for r in part]) for part in (log[:5], log[-5:]))
    assert last < 0.5 * first  # two training episodes, two goals: the head fits them
    policy, _ = Any2Policy.from_pretrained(out / "pretrained_model")
    assert policy.cfg.goal_dim == 3 and policy.goal_readouts is not None
    train_goals = np.stack([GOALS[0], GOALS[1]])  # the training split's episodes
    np.testing.assert_allclose(policy.goal_mean.numpy(), train_goals.mean(0), rtol=1e-5, atol=1e-6)
    assert "goal head: + 0.5" in (out / "README.md").read_text()
    assert "goal_weight: 0.5" in (out / "config.yaml").read_text()
    # a resume extends the same run (the weight came back from RUN/config.yaml)
    assert run_in_process([*argv[:argv.index("--goal-weight")], "--steps", "45", "--resume"]) == 45
    assert "goal_mse" in rows(out)[-1]
    # off, the goal fields leave the config hash of runs from before the head existed
    off = BCRunConfig(dataset="d", aux={"goal_weight": 0.0, "goal_relabel": 0.0})
    assert config_hash(off) == config_hash(BCRunConfig(dataset="d", aux={"goal_weight": 0.0, "goal_relabel": 0.0,
                                                                            "goal_key": "other.key"}))
    assert config_hash(BCRunConfig(dataset="d", aux={"goal_weight": 0.5})) != config_hash(off)


def test_grid_readout_reads_the_cells_the_instruction_picks():
    """`goal_readout: grid` (the default): the goal head reads the image grid before the TokenLearner
    through a query built from the instruction, so (a) the goal moves with the instruction on the same
    frame, (b) its gradient reaches the image projection and the text projection, (c) a grid cell's
    content moves the goal while the readout attends there. `memory` reads the alignment memory instead."""
    policy = tiny_policy(goal_dim=3)
    assert policy.goal_readouts is not None
    with torch.no_grad():  # weights of a trained size: at the policy's init (std 0.02) every effect is ~1e-5
        for m in policy.modules():
            if isinstance(m, torch.nn.Linear):
                m.weight.normal_(0.0, 0.5)
    readout = policy.goal_readouts["image"]

    def moved(a, b):
        return float((a - b).detach().abs().max()) > 1e-3 * float(a.detach().abs().max())

    batch = tiny_batch()
    goal = policy.goal(batch)
    assert moved(goal, policy.goal({**batch, "ins.text": batch["ins.text"] + 3.0}))
    policy.zero_grad()
    policy.goal(batch).pow(2).mean().backward()  # a goal term alone
    for name, p in (("image", readout.proj.weight), ("text", policy.tokenizers["text"].proj.weight),
                    ("query", readout.query.fc.weight)):
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    # its own projection of the frozen tokens: the policy's image projection is BC's alone
    assert policy.tokenizers["image"].proj.weight.grad is None
    # the same cells in other places (the grid shifted by a row): the goal moves with where the content is
    cell = {**batch, "obs.image": batch["obs.image"].reshape(5, 9, 9, 8).roll(1, 1).reshape(5, 81, 8)}
    assert moved(policy.goal(cell), goal)
    memory = tiny_policy(goal_dim=3, goal_readout="memory")
    assert memory.goal_readouts is None and memory.goal(batch).shape == (5, 3)
    with pytest.raises(ConfigError, match="goal_readout"):
        tiny_policy(goal_dim=3, goal_readout="max")
    two = tiny_policy(goal_dim=6, goal_parts=2)
    assert two.goal(batch).shape == (5, 6) and two.goal_readouts["image"].n_parts == 2
    with pytest.raises(ConfigError, match="goal_parts"):
        tiny_policy(goal_dim=6, goal_parts=4)


def test_goal_token_reads_the_offset_from_the_robot_state():
    """`goal_state_index`: the goal token reads [goal, (goal - state[index]) / goal std], the offset a
    controller acts on (a hindsight goal is a hand position)."""
    policy = tiny_policy(goal_dim=3, goal_token=True, goal_state_index=(1, 2, 3)).eval()
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.full((3,), 0.5), goal_std=torch.full((3,), 2.0))
    batch = tiny_batch()
    goal = torch.randn(5, 3)
    read = policy._goal_token_input(goal, batch)
    world = goal * 2.0 + 0.5
    torch.testing.assert_close(read, torch.cat([goal, (world - batch["obs.state"][:, 1:4]) / 2.0], -1))
    assert policy.goal_in.fc.in_features == 6
    with pytest.raises(ConfigError, match="goal_state_index"):
        tiny_policy(goal_dim=3, goal_token=True, goal_state_index=(1, 2))
    with pytest.raises(ConfigError, match="goal_state_index"):
        tiny_policy(goal_dim=3, goal_token=True, goal_state_index=(1, 2, 9))  # state_dim 4


def test_hindsight_goals_come_from_the_robots_own_state_and_gripper(dataset):
    """`hindsight:final` is the state's named dims at the episode's last frame; `hindsight:grasp` at the
    first frame whose gripper command passes the midpoint of its range (the last frame if it never moves)."""
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache
    from any2policy.encoders.dataset import hindsight_frame

    assert hindsight_frame("hindsight:final", np.zeros(7)) == 6
    assert hindsight_frame("hindsight:grasp", np.array([0.0, 0.0, 0.1, 0.6, 0.6, 0.0])) == 3
    assert hindsight_frame("hindsight:grasp", np.full(5, 0.6)) == 4  # never acts: where it ended
    cache = ensure_cache(dataset, {"name": "builtin", "backend": "builtin"})
    cfg = dict(observations=("image", "state"), instructions=("text",), split=None, goal_state=("s0", "s2"),
               goal_gripper="a1")
    ds = CachedBCDataset(dataset, cache, SampleConfig(**cfg, goal_key="hindsight:final",
                                                      goal_context=("hindsight:grasp",)))
    assert ds.goal_state_index == (0, 2) and ds.goal_parts == 2
    for e in ds.episodes:
        states, grip = ds.states[e], ds.actions[e][:, 1]  # the synthetic action [ep, t, ...]: a1 = t
        t_grasp = int(np.argmax(grip > (grip.min() + grip.max()) / 2))
        np.testing.assert_allclose(ds.goals[e], np.concatenate([states[-1, [0, 2]], states[t_grasp, [0, 2]]]))
    alone = CachedBCDataset(dataset, cache, SampleConfig(**cfg, goal_key="hindsight:final"))  # no gripper read
    for e in alone.episodes:
        np.testing.assert_allclose(alone.goals[e], alone.states[e][-1, [0, 2]])
    with pytest.raises(ConfigError, match="goal_state"):
        CachedBCDataset(dataset, cache, SampleConfig(**{**cfg, "goal_state": ("x", "y")}, goal_key="hindsight:final"))
    with pytest.raises(ConfigError, match="hindsight:grasp"):
        CachedBCDataset(dataset, cache, SampleConfig(**{**cfg, "goal_gripper": "grip"}, goal_key="hindsight:grasp"))


@pytest.fixture(scope="module")
def family_dataset(dataset, tmp_path_factory):
    """The tiny dataset as a two-goal family: task0 -> reach-blue, task1 -> reach-green; episodes 0 and 1
    (train) are one scene (`scene_id`) demonstrated for both goals, episode 2 (test) a scene of its own."""
    import shutil

    root = tmp_path_factory.mktemp("family") / "tiny"
    shutil.copytree(dataset, root, ignore=shutil.ignore_patterns("cache"))
    side = root / "meta" / "any2policy"
    tasks = json.loads((side / "instructions.json").read_text())
    tasks["0"]["name"], tasks["1"]["name"] = "reach-blue", "reach-green"
    (side / "instructions.json").write_text(json.dumps(tasks, indent=2))
    rows = json.loads((side / "episodes.json").read_text())
    blue, green = [0.1, 0.8, 0.15], [0.2, 0.7, 0.15]
    for k in ("0", "1"):
        rows[k]["metadata"]["episode"]["init_positions"] = json.dumps(
            {"goal": blue if k == "0" else green, "target_blue": blue, "target_green": green,
             "object": [0.0, 0.6, 0.02]})
        rows[k]["scene_id"] = "reach:train:7"
    rows["2"]["scene_id"] = "reach:test:3"
    (side / "episodes.json").write_text(json.dumps(rows, indent=2))
    return root


def test_goal_relabel_asks_a_sibling_goal_of_the_same_scene(family_dataset):
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache

    cache = ensure_cache(family_dataset, {"name": "builtin", "backend": "builtin"})
    cfg = dict(observations=("image", "state"), instructions=("text",), goal_key="init_positions.goal")
    ds = CachedBCDataset(family_dataset, cache, SampleConfig(**cfg, goal_relabel=0.5))
    targets = {0: {"own": [0.1, 0.8, 0.15], "sibling": [0.2, 0.7, 0.15]},
               1: {"own": [0.2, 0.7, 0.15], "sibling": [0.1, 0.8, 0.15]}}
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
    # off: never relabelled, no flag; a scene with one episode (the test split's): never relabelled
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
    bc_kept = ((pred[:, 0] - batch["action"]) ** 2).mean(-1)[~flags].sum() / len(flags)
    torch.testing.assert_close(metrics["loss"], bc_kept.detach())  # BC over the unflagged samples only (batch mean)
    l1_kept = (pred[:, 0] - batch["action"]).abs().mean(-1)[~flags].mean()  # ... and its logged L1 too
    torch.testing.assert_close(metrics["l1_next_action"], l1_kept.detach())
    torch.testing.assert_close(metrics["goal_mse"], ((goal - batch["goal"]) ** 2).mean().detach())  # goal: all
    base = BCRunConfig(dataset="d", aux={"goal_weight": 0.5, "goal_relabel": 0.0})
    assert config_hash(base) != config_hash(BCRunConfig(dataset="d", aux={"goal_weight": 0.5, "goal_relabel": 0.5}))
    with pytest.raises(ConfigError, match="goal_relabel"):
        BCRunConfig(dataset="d", aux={"goal_weight": 0.0, "goal_relabel": 0.5})  # no goal head to relabel for


def test_goal_token_feeds_the_detached_goal_to_the_actions():
    """`goal_token`: the goal head's prediction moves the actions, but BC's gradient never reaches the
    head or what only it reads; without a goal head there is no token."""
    from any2policy.objectives.bc import bc_loss

    policy = tiny_policy(goal_dim=3, goal_token=True, goal_readout="memory")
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
    assert tiny_policy(goal_dim=0, goal_token=True).goal_in is None  # no head, no token to read it


def test_goal_controller_maps_state_and_goal_straight_to_the_actions():
    """`goal_controller`: an MLP on [normalised state, what the goal token reads] adds to the chunk; it
    learns from BC and its input moves with the goal, never the goal head through it."""
    from any2policy.objectives.bc import bc_loss

    policy = tiny_policy(goal_dim=3, goal_token=True, goal_readout="memory", goal_state_index=(1, 2, 3))
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.zeros(3), goal_std=torch.ones(3))
    assert policy.controller.fc.in_features == 4 + 6  # state + goal and goal - hand
    batch = tiny_batch()
    before = policy(batch)
    with torch.no_grad():  # the controller's output is part of the action
        policy.controller.proj.bias += 1.0
    torch.testing.assert_close(policy(batch), before + 1.0)
    loss, _ = bc_loss(policy, batch)
    policy.zero_grad()
    loss.backward()
    assert policy.controller.fc.weight.grad.abs().sum() > 0
    assert all(p.grad is None or not p.grad.any() for p in policy.goal_head.parameters())
    assert tiny_policy(goal_dim=3, goal_token=True, goal_controller=False).controller is None
    assert tiny_policy(goal_dim=0, goal_token=True).controller is None  # nothing to read without a goal head


def test_given_goal_replaces_the_heads_estimate_for_one_episode():
    """`Any2PolicyAgent.give_goal`: the goal token and controller read the given goal (dataset units) until
    the next `reset`; a goal of the wrong size is refused."""
    from any2policy.policy.control import GivenGoal

    policy = tiny_policy(goal_dim=3, goal_token=True, goal_readout="memory", goal_state_index=(1, 2, 3)).eval()
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.full((3,), 0.5), goal_std=torch.full((3,), 2.0))
    batch = tiny_batch()
    given = np.array([1.5, -0.5, 0.5], np.float32)
    read = []
    filt = GivenGoal(policy, given)
    out = policy.predict_action(batch, goal_filter=lambda g: read.append(g) or filt(g))
    torch.testing.assert_close(filt(torch.zeros(5, 3)), torch.tensor([[0.5, -0.5, 0.0]]).expand(5, 3))
    fixed = torch.tensor([[0.5, -0.5, 0.0]]).expand(5, 3)
    torch.testing.assert_close(out, policy.predict_action(batch, goal_filter=lambda g: fixed))
    assert not torch.allclose(out, policy.predict_action(batch))  # the estimate would have moved the actions
    with pytest.raises(ConfigError, match="goal_dim 3"):
        GivenGoal(policy, np.zeros(6))


def test_goal_filter_mean_feeds_the_running_mean_of_the_episodes_estimates():
    """`goal_filter: mean`: at step k the goal token reads the mean of the k estimates so far; `reset`
    starts a new episode; an unknown filter is refused by name."""
    from any2policy.policy.control import RunningMean

    f = RunningMean()
    a, b, c = torch.tensor([[1.0, 0.0]]), torch.tensor([[3.0, 2.0]]), torch.tensor([[5.0, -2.0]])
    torch.testing.assert_close(f(a), a)
    torch.testing.assert_close(f(b), torch.tensor([[2.0, 1.0]]))
    torch.testing.assert_close(f(c), torch.tensor([[3.0, 0.0]]))
    f.reset()
    torch.testing.assert_close(f(c), c)
    policy = tiny_policy(goal_dim=3, goal_token=True, goal_readout="memory").eval()
    policy.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.zeros(3), goal_std=torch.ones(3))
    batch = tiny_batch()
    seen = []
    fixed = torch.zeros(5, 3)
    out = policy.predict_action(batch, goal_filter=lambda g: seen.append(g) or fixed)
    assert len(seen) == 1 and seen[0].shape == (5, 3)  # the filter sees the head's estimate ...
    with torch.no_grad():
        policy.goal_head.proj.bias += 1.0  # ... and what the token reads is the filter's, not the estimate
    torch.testing.assert_close(policy.predict_action(batch, goal_filter=lambda g: fixed), out)
    with pytest.raises(ConfigError, match="goal_filter"):
        tiny_policy(goal_dim=3, goal_filter="median")


def test_goal_token_teacher_feeds_the_recorded_goal_in_training_only():
    """`goal_token_teacher: 1`: in training the token reads the batch's recorded goal (normalised), so the
    head's estimate does not move the actions and the recorded goal does; in eval mode it reads the head.
    Out of [0, 1], or without the token, it is refused."""
    policy = tiny_policy(goal_dim=3, goal_token=True, goal_token_teacher=1.0, goal_readout="memory")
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


def test_goal_context_appends_the_scenes_vectors_and_relabelling_takes_the_siblings_whole_goal(family_dataset):
    """`goal_context=("init_positions.object",)`: goal = [asked target, where the object started]; a
    relabelled sample takes its sibling's whole goal vector (one scene: the same object). Relabelling
    never leaves the scene: an episode whose scene id no other episode shares has no sibling."""
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache
    from any2policy.train.config import AuxConfig, config_hash

    cache = ensure_cache(family_dataset, {"name": "builtin", "backend": "builtin"})
    ds = CachedBCDataset(family_dataset, cache, SampleConfig(
        observations=("image", "state"), instructions=("text",), goal_key="init_positions.goal",
        goal_context=("init_positions.object",), goal_relabel=0.5))
    obj = [0.0, 0.6, 0.02]
    targets = {0: ([0.1, 0.8, 0.15], [0.2, 0.7, 0.15]), 1: ([0.2, 0.7, 0.15], [0.1, 0.8, 0.15])}
    seen = set()
    for i in range(len(ds)):
        s = ds[i]
        ep, relabelled = int(s["episode_index"]), bool(s["goal_relabelled"])
        seen.add(relabelled)
        np.testing.assert_allclose(s["goal"].numpy(), targets[ep][int(relabelled)] + obj, rtol=1e-6)
    assert seen == {False, True} and ds.goals[0].shape == (6,)  # the stats cover both parts
    assert ds.siblings.keys() == {0, 1} and [t for t, _ in ds.siblings[0]] == [1]
    with pytest.raises(ConfigError, match="goal_context"):
        SampleConfig(observations=("image",), goal_context=("init_positions.object",))
    # off keeps the config hash of runs made before the option
    on = {"aux": {**dataclasses.asdict(AuxConfig(goal_weight=1.0, goal_context=[])), "goal_context": ["init_positions.object"]}}
    off = {"aux": dataclasses.asdict(AuxConfig(goal_weight=1.0, goal_context=[]))}
    legacy = {"aux": {k: v for k, v in off["aux"].items() if k != "goal_context"}}
    assert config_hash(off) == config_hash(legacy) != config_hash(on)


def test_the_default_recipe_reads_no_simulator_field(family_dataset, tmp_path):
    """The default training (hindsight goal labels from the robot's state and gripper, sibling relabelling by
    scene_id) reads nothing a real rig does not log: with every simulator-only field (`init_positions`,
    targets, goal) stripped from episodes.json, it trains bit-identically."""
    import shutil

    from safetensors.torch import load_file

    from any2policy.train.config import AuxConfig

    aux = AuxConfig()
    assert aux.goal_weight > 0 and aux.goal_relabel > 0
    assert all(k.startswith("hindsight:") for k in (aux.goal_key, *aux.goal_context))
    runs = {}
    for name in ("recorded", "stripped"):
        root = tmp_path / name / "tiny"
        shutil.copytree(family_dataset, root, ignore=shutil.ignore_patterns("cache"))
        info_path = root / "meta" / "info.json"
        info = json.loads(info_path.read_text())  # the end effector's names as the suite's recipe writes them
        info["features"]["observation.state"]["names"] = ["x", "y", "z", "s3"]
        info["features"]["action"]["names"] = ["a0", "gripper", "a2"]
        info_path.write_text(json.dumps(info, indent=2))
        if name == "stripped":
            side = root / "meta" / "any2policy" / "episodes.json"
            rows = json.loads(side.read_text())
            for r in rows.values():
                r["metadata"]["episode"].pop("init_positions", None)
            side.write_text(json.dumps(rows, indent=2))
            assert "init_positions" not in side.read_text() and "target_" not in side.read_text()
        (tmp_path / "tiny.yaml").write_text(TINY)
        out = tmp_path / name / "run"
        argv = ["--dataset", str(root), "--out", str(out), "--config", str(tmp_path / "tiny.yaml"), "--steps", "6",
                "--batch-size", "4", "--threads", "1", "--observations", "image,state", "--instructions", "text"]
        assert run_in_process(argv) == 6
        runs[name] = load_file(str(out / "pretrained_model" / "model.safetensors"))
    assert runs["recorded"].keys() == runs["stripped"].keys() and any(k.startswith("goal_") for k in runs["recorded"])
    for k, v in runs["recorded"].items():
        assert torch.equal(v, runs["stripped"][k]), k
