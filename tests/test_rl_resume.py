"""RL smoke runs on the shared trainer (states + TSAR, pixels): they complete, write the run folder,
and a run stopped at step k and resumed from its checkpoint continues exactly like an uninterrupted one."""

from __future__ import annotations

import csv

import pytest
import torch

from any2policy.common.errors import ConfigError
from any2policy.rl.online import rl_preset, train_rl


def _state_cfg(steps: int):
    cfg = rl_preset("sac", "dmc:cheetah-run", aux="tsar", steps=steps, eval_every=80, eval_episodes=1, log_every=20,
                    ckpt_every=50, device="cpu")
    cfg.env.max_episode_steps = 60  # several episodes, one of them cut by the stop/resume
    cfg.collector.seed_steps, cfg.collector.batch_size, cfg.collector.seq_batch_size = 40, 16, 4
    cfg.sac.hidden, cfg.sac.feature_dim = 32, 16
    cfg.tsar.d_model, cfg.tsar.action_feature_dim = 16, 8
    return cfg


def _state_adgd_cfg(steps: int):
    cfg = _state_cfg(steps)
    cfg.aux, cfg.optim = "none", "adgd"  # adaptive GD's previous iterate and gradient are checkpointed too
    return cfg


def _pixel_cfg(steps: int):
    cfg = rl_preset("drqv2", "dmc:cheetah-run", steps=steps, eval_every=0, log_every=10, ckpt_every=30, device="cpu")
    cfg.env.max_episode_steps = 25
    cfg.collector.seed_steps, cfg.collector.batch_size = 16, 4
    cfg.drqv2.hidden, cfg.drqv2.feature_dim = 16, 8
    return cfg


def _rows(run) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def _compare_after(a: list[dict], b: list[dict], k: int, keys: list[str]) -> None:
    after_a = [r for r in a if int(r["step"]) > k]
    after_b = [r for r in b if int(r["step"]) > k]
    assert [r["step"] for r in after_a] == [r["step"] for r in after_b] and after_a
    for ra, rb in zip(after_a, after_b):
        for key in keys:
            assert ra.get(key) == rb.get(key), (ra["step"], key, ra.get(key), rb.get(key))


@pytest.mark.parametrize("make_cfg,total,stop,keys", [
    (_state_cfg, 160, 100, ["loss/critic", "loss/actor", "alpha", "tsar/loss", "train/return", "eval/return"]),
    (_pixel_cfg, 60, 30, ["loss/critic", "loss/actor", "q", "std"]),
    (_state_adgd_cfg, 120, 70, ["loss/critic", "loss/actor", "alpha", "train/return"]),
], ids=["sac_tsar_states", "drqv2_pixels", "sac_adgd_states"])
@pytest.mark.xdist_group("rl_resume")
def test_stop_and_resume_equals_uninterrupted(tmp_path, make_cfg, total, stop, keys):
    torch.set_num_threads(1)
    full = train_rl(make_cfg(total), tmp_path / "full")
    assert full.state.step == total
    train_rl(make_cfg(stop), tmp_path / "split")  # stops at k with a checkpoint (mid-episode)
    resumed = train_rl(make_cfg(total), tmp_path / "split", resume=True)
    assert resumed.state.step == total
    a, b = _rows(tmp_path / "full"), _rows(tmp_path / "split")
    assert any(r.get("loss/critic") for r in a)
    _compare_after(a, b, stop, keys)
    for name in ("config.yaml", "curves.png", "README.md"):
        assert (tmp_path / "split" / name).is_file()
    assert (tmp_path / "split" / "checkpoints" / f"step_{total:08d}.safetensors").is_file()


def test_resume_with_another_config_is_a_clear_error(tmp_path):
    torch.set_num_threads(1)
    cfg = _state_cfg(45)
    cfg.eval_every, cfg.ckpt_every = 0, 45
    train_rl(cfg, tmp_path / "run")
    other = _state_cfg(60)
    other.sac.lr = 1e-3
    with pytest.raises(ConfigError, match="different config"):
        train_rl(other, tmp_path / "run", resume=True)


def test_bad_agent_combinations_are_config_errors():
    with pytest.raises(ConfigError, match="sac"):
        rl_preset("drqv2", "dmc:cheetah-run", aux="tsar")
    with pytest.raises(ConfigError, match="--agent"):
        rl_preset("ppo", "dmc:cheetah-run")


def test_rl_optimisers_are_the_trainers_and_adam_is_plain_adam():
    """--optim picks each loss's optimiser through the trainer's build_optimizer: the default is exactly
    torch.optim.Adam at the agent's lr (same state after a step), adgd the adaptive GD; others are refused."""
    from any2policy.rl.nets import rl_optim
    from any2policy.train.adgd import AdGD
    from any2policy.train.optim import build_optimizer

    torch.manual_seed(0)
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    b.load_state_dict(a.state_dict())
    ours, plain = build_optimizer(list(a.parameters()), rl_optim("adam", 3e-4)), torch.optim.Adam(b.parameters(), lr=3e-4)
    x = torch.randn(8, 3)
    for net, opt in ((a, ours), (b, plain)):
        for _ in range(3):
            opt.zero_grad()
            net(x).pow(2).sum().backward()
            opt.step()
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    sac = rl_preset("sac", "dmc:cheetah-run", optim="adgd")
    assert sac.optim == "adgd" and isinstance(build_optimizer(list(a.parameters()), rl_optim("adgd", 1e-3)), AdGD)
    with pytest.raises(ConfigError, match="--optim: 'adamw' is not one of adam, adgd, sgd"):
        rl_preset("sac", "dmc:cheetah-run", optim="adamw")
