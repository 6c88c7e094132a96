"""`any2policy train --aux tsar` on the tiny real LeRobot v3 dataset of the encoder tests and its cache:
the window sampler, the sparse success reward, where TSAR's gradient goes, the CLI run and its resume."""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from any2policy.cli import build_command_parser
from any2policy.common.errors import ConfigError

pytestmark = pytest.mark.xdist_group("train_aux_tsar")
torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
K = 4  # the tiny training episodes have 7 and 6 frames: windows of K+1 = 5 frames fit both
FAILED = 1  # episode 1 is marked unsuccessful below
# Constant LR without warm-up: a run stopped at step 20 and extended to 30 follows the same schedule as
# one run of 30 steps, so the extension must equal it exactly.
TINY = ("policy: {d_model: 32, n_head: 2, n_layer: 1, tokenlearner_hidden: 16, dropout: 0.0, video_frames: 2,\n"
        "         modality_sampling: none}\n"
        "train: {optim: {name: adam, lr: 0.001, schedule: constant, warmup_frac: 0.0}}\n"
        "aux: {batch_size: 6, tsar: {d_model: 32, action_feature_dim: 8}}\n")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    sys.path.insert(0, str(ROOT / "tests"))
    from _synth_encoders import make_dataset

    root = make_dataset(tmp_path_factory.mktemp("ds") / "tiny")
    episodes = root / "meta" / "any2policy" / "episodes.json"
    rows = json.loads(episodes.read_text())
    rows[str(FAILED)]["success"] = False
    for r in rows.values():  # the converter's rows are keyed by episode index and do not repeat it
        del r["episode_index"]
    episodes.write_text(json.dumps(rows, indent=2))
    return root


@pytest.fixture(scope="module")
def cached(dataset):
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache

    cache = ensure_cache(dataset, {"name": "builtin", "backend": "builtin"})
    return CachedBCDataset(dataset, cache, SampleConfig(observations=("image", "video", "pointcloud", "state"),
                                                        instructions=(), video_frames=2))


def test_windows_are_consecutive_frames_of_one_training_episode(cached):
    from any2policy.train.sequences import SequenceSampler
    from any2policy.train.trainer import Dist

    s = SequenceSampler(cached, K, 32, seed=3)
    assert sorted(map(tuple, s.windows.tolist())) == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)]  # test episode 2: none
    b = s.sample(7)
    assert b["obs.image"].shape[:2] == (32, K + 1) and b["action"].shape == (32, K, 3) and b["reward"].shape == (32, K)
    for i in range(32):
        ep, frames = int(b["episode_index"][i]), b["frame_index"][i].numpy()
        assert ep in cached.episodes and (np.diff(frames) == 1).all() and frames[-1] < cached.lengths[ep]
        np.testing.assert_array_equal(b["obs.image"][i].numpy(), cached.cache.obs(cached.camera, ep)[frames])
        np.testing.assert_array_equal(b["obs.pointcloud_mask"][i].numpy(), cached.cache.obs_mask(ep)[frames])
        np.testing.assert_array_equal(b["obs.state"][i].numpy(), cached.states[ep][frames])
        np.testing.assert_array_equal(b["action"][i].numpy(), cached.actions[ep][frames[:-1]])
    assert len({int(e) for e in b["episode_index"]}) == 2  # both training episodes are drawn
    # the batch of a step depends only on (seed, step) -- resume-safe -- and W processes split it exactly
    again = s.sample(7)
    assert all(torch.equal(b[k], again[k]) for k in b)
    halves = [SequenceSampler(cached, K, 32, seed=3, dist_=Dist(r, 2)).sample(7) for r in (0, 1)]
    assert torch.equal(torch.cat([h["frame_index"] for h in halves]), b["frame_index"])
    assert not torch.equal(s.sample(8)["frame_index"], b["frame_index"])


def test_reward_only_on_the_last_frame_of_successful_episodes(cached):
    from any2policy.train.sequences import SequenceSampler, episode_success

    assert episode_success(cached.root) == {0: True, 1: False, 2: True}
    s = SequenceSampler(cached, K, 1)
    for ep, t0 in s.windows.tolist():
        reward = s.window(ep, t0)["reward"].tolist()
        reaches_end = t0 + K == cached.lengths[ep] - 1
        assert reward == ([0.0] * (K - 1) + [1.0] if reaches_end and ep != FAILED else [0.0] * K), (ep, t0)
    assert sum(s.window(ep, t0)["reward"].sum() for ep, t0 in s.windows.tolist()) == 1  # episode 0's end only
    with pytest.raises(ConfigError, match="seq_len 7"):
        SequenceSampler(cached, 7, 1)  # no training episode has 8 frames


def test_tsar_gradient_reaches_the_projections_and_not_the_ema_target(cached):
    from any2policy.policy import Any2PolicyConfig
    from any2policy.policy.modeling_any2policy import Any2Policy
    from any2policy.train.auxiliary import build_tsar, unique_parameters
    from any2policy.train.config import AuxConfig
    from any2policy.train.sequences import SequenceSampler

    torch.manual_seed(0)
    policy = Any2Policy(Any2PolicyConfig(observations=("image", "video", "pointcloud", "state"), instructions=(),
                                         feature_dims=dict(cached.cache.dims), state_dim=4, action_dim=3,
                                         video_frames=2, d_model=32, n_head=2, n_layer=1, tokenlearner_hidden=16))
    tsar = build_tsar(AuxConfig(name="tsar", tsar={"seq_len": K, "d_model": 32}), policy)
    seq = SequenceSampler(cached, K, 8).sample(0)
    obs = {k: v for k, v in seq.items() if k.startswith("obs.")}
    loss, metrics = tsar.loss({"obs": obs, "action": seq["action"], "reward": seq["reward"]})
    assert {"tsar/loss", "tsar/state_nce", "tsar/nce_acc", "tsar/action_mse", "tsar/reward_mse"} <= set(metrics)
    loss.backward()
    for m in ("image", "video", "pointcloud", "state"):
        proj = policy.tokenizers[m].proj
        assert proj.weight.grad is not None and proj.weight.grad.abs().sum() > 0, m
        assert tsar.state_encoder.proj[m] is proj  # shared with the policy, not a copy
    assert all(p.grad is None for p in tsar.target_encoder.parameters())
    assert tsar.mask_token.grad is not None and tsar.mask_token.grad.abs().sum() > 0
    assert all(p.grad is None for p in policy.blocks.parameters())  # TSAR reaches only the projections
    # one optimiser over policy + TSAR holds each shared projection once and never the EMA target
    params = unique_parameters(policy, tsar)
    ids = [id(p) for p in params]
    assert len(ids) == len(set(ids)) and not {id(p) for p in tsar.target_encoder.parameters()} & set(ids)
    # the EMA target follows the online projections: τ = 0.95
    target = tsar.target_encoder.proj["image"].weight
    with torch.no_grad():
        policy.tokenizers["image"].proj.weight.add_(1.0)
    before = target.clone()
    tsar.update_target()
    torch.testing.assert_close(target, before + 0.05)


def run_in_process(argv: list[str]) -> int:
    from any2policy.train.bc import train_bc
    from any2policy.train.commands import build_config

    parser, _ = build_command_parser("train")
    args = parser.parse_args(argv)
    return train_bc(build_config(args), args.out, resume=args.resume).step


def train_args(dataset: Path, out: Path, cfg: Path, steps: int, *extra: str) -> list[str]:
    return ["--dataset", str(dataset), "--out", str(out), "--config", str(cfg), "--steps", str(steps),
            "--batch-size", "4", "--log-every", "1", "--ckpt-every", "10", "--threads", "1",
            "--observations", "image,video,pointcloud,state", "--aux", "tsar", "--aux-seq-len", str(K), *extra]


def rows(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv") as f:
        return list(csv.DictReader(f))


def curve(run: Path, *columns: str) -> list[tuple[float, ...]]:
    return [tuple(float(r[c]) for c in columns) for r in rows(run)]


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    (tmp / "tiny.yaml").write_text(TINY)
    out = tmp / "run"
    assert run_in_process(train_args(dataset, out, tmp / "tiny.yaml", 30, "--aux-weight", "0.5")) == 30
    return out


def test_cli_run_logs_tsar_metrics_and_checkpoints_its_state(reference):
    from any2policy.train.checkpoint import read_checkpoint

    log = rows(reference)
    assert [int(r["step"]) for r in log] == list(range(1, 31))
    for name in ("tsar/loss", "tsar/state_nce", "tsar/nce_acc", "tsar/action_mse", "tsar/reward_mse", "loss_total"):
        assert all(math.isfinite(float(r[name])) for r in log), name
    assert all(math.isclose(float(r["loss_total"]), float(r["loss"]) + 0.5 * float(r["tsar/loss"]), rel_tol=1e-4)
               for r in log)
    assert list((reference / "tb").iterdir())
    tensors, _ = read_checkpoint(reference / "checkpoints" / "step_00000030.safetensors")
    earlier, _ = read_checkpoint(reference / "checkpoints" / "step_00000010.safetensors")
    assert "module/tsar/mask_token" in tensors and "module/tsar/target_encoder.proj.image.weight" in tensors
    # the EMA target moves with training but lags the online projection
    target = "module/tsar/target_encoder.proj.image.weight"
    assert not torch.equal(tensors[target], earlier[target])
    assert not torch.equal(tensors["module/policy/tokenizers.image.proj.weight"], tensors[target])
    card = (reference / "README.md").read_text()
    assert "Auxiliary objective: TSAR" in card and "L_BC + 0.5 · L_TSAR" in card and "K = 4" in card
    assert "name: tsar" in (reference / "config.yaml").read_text()


def test_resume_continues_exactly(dataset, reference, tmp_path):
    (tmp_path / "tiny.yaml").write_text(TINY)
    out = tmp_path / "run"
    assert run_in_process(train_args(dataset, out, tmp_path / "tiny.yaml", 20, "--aux-weight", "0.5")) == 20
    assert run_in_process(train_args(dataset, out, tmp_path / "tiny.yaml", 30, "--resume")) == 30
    columns = ("step", "loss", "tsar/loss", "tsar/state_nce", "tsar/action_mse", "tsar/reward_mse", "grad_norm")
    assert curve(out, *columns) == curve(reference, *columns)  # the weight came back from RUN/config.yaml


def test_zero_weight_leaves_behaviour_cloning_unchanged(dataset, tmp_path):
    """λ = 0: the TSAR sampler, mask draws and heads run, yet every BC loss equals a plain BC run's, bit for
    bit. (Without clipping: a global clip norm over the longer parameter list sums in another order.)"""
    (tmp_path / "tiny.yaml").write_text(TINY.replace("warmup_frac: 0.0}", "warmup_frac: 0.0, grad_clip: 0.0}"))
    runs = {}
    for name, flags in (("plain", ("--aux", "none")), ("zero", ("--aux-weight", "0")), ("half", ("--aux-weight", "0.5"))):
        run_in_process(train_args(dataset, tmp_path / name, tmp_path / "tiny.yaml", 10, *flags))
        runs[name] = tmp_path / name
    assert "tsar/loss" not in rows(runs["plain"])[0] and "tsar/loss" in rows(runs["zero"])[0]
    assert curve(runs["zero"], "step", "loss") == curve(runs["plain"], "step", "loss")
    assert curve(runs["half"], "loss")[1:] != curve(runs["plain"], "loss")[1:]  # while λ = 0.5 changes the policy


def test_aux_off_keeps_the_config_hash_of_runs_from_before_aux():
    from any2policy.train.bc import BCRunConfig
    from any2policy.train.config import config_hash, to_dict

    cfg = BCRunConfig(dataset="d", aux={"goal_weight": 0.0, "goal_relabel": 0.0})  # no auxiliary term at all
    before_aux = {k: v for k, v in to_dict(cfg).items() if k != "aux"}  # what such a run hashed
    assert config_hash(cfg) == config_hash(before_aux)
    assert config_hash(BCRunConfig(dataset="d", aux={"name": "tsar", "goal_weight": 0.0, "goal_relabel": 0.0})) != \
        config_hash(cfg)
    assert config_hash(BCRunConfig(dataset="d", aux={"name": "tsar", "weight": 0.2})) != \
        config_hash(BCRunConfig(dataset="d", aux={"name": "tsar"}))


def test_frame_vector_is_the_mean_of_the_projected_tokens(cached):
    from any2policy.policy import Any2PolicyConfig
    from any2policy.policy.modeling_any2policy import Any2Policy, masked_mean
    from any2policy.train.auxiliary import ProjectedFrames
    from any2policy.train.sequences import SequenceSampler

    torch.manual_seed(0)
    policy = Any2Policy(Any2PolicyConfig(observations=("image", "pointcloud", "state"), instructions=(),
                                         feature_dims=dict(cached.cache.dims), state_dim=4, action_dim=3, d_model=16,
                                         n_head=2, n_layer=1, tokenlearner_hidden=8))
    policy.set_stats(torch.zeros(3), torch.ones(3), torch.full((4,), 0.5), torch.full((4,), 2.0))
    d_img, d_pc = cached.cache.dims["image"], cached.cache.dims["pointcloud"]
    # the frozen tokens are standardised as the policy does before its projections (TSAR once fed them raw)
    policy.set_feature_stats({"image": (torch.rand(81, d_img) + 3.0, torch.rand(81, d_img) + 0.5),
                              "pointcloud": (torch.rand(d_pc) - 2.0, torch.rand(d_pc) + 0.5)})
    seq = SequenceSampler(cached, K, 2).sample(0)
    frames = {k: v[:, 0] for k, v in seq.items() if k.startswith("obs.")}  # the first frame of each window
    h = ProjectedFrames(policy)(frames)
    t = policy.tokenizers
    img = (frames["obs.image"] - policy.feat_image_mean) / policy.feat_image_std
    pc = (frames["obs.pointcloud"] - policy.feat_pointcloud_mean) / policy.feat_pointcloud_std
    expected = torch.cat([t["image"].proj(img).mean(1),
                          masked_mean(t["pointcloud"].proj(pc), frames["obs.pointcloud_mask"]),
                          t["state"].proj((frames["obs.state"] - 0.5) / 2.0)], dim=-1)
    assert h.shape == (2, 3 * 16) and not frames["obs.pointcloud_mask"].all()  # some groups are padding
    torch.testing.assert_close(h, expected, rtol=1e-5, atol=1e-6)
