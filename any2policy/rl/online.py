"""Online RL runs on the shared trainer: SAC (+ TSAR) from states, DrQ-v2 from pixels.

``train_rl(cfg, out, resume)`` wires an environment runner, a replay buffer and an agent into
:class:`any2policy.train.trainer.Trainer` (one trainer step = one agent step, see ``collector.py``),
so an RL run has the same run directory as a BC run: ``config.yaml``, ``metrics.csv``, ``tb/``,
``curves.png``, ``checkpoints/`` (weights, optimisers, RNGs, replay, simulator state) and a
``README.md`` model card. ``metrics.csv`` columns: ``train/return`` (mean return of the episodes
finished since the previous row), ``eval/return`` (deterministic policy, fixed seeds), the losses.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from any2policy.common.errors import ConfigError
from any2policy.common.log import get_logger
from any2policy.objectives.tsar import TSARConfig
from any2policy.rl.collector import CollectorConfig, OnlineCollector
from any2policy.rl.drqv2 import DrQV2Agent, DrQV2Config
from any2policy.rl.envs import Env, EnvConfig, make_rl_env
from any2policy.rl.nets import rl_optim
from any2policy.rl.replay import ReplayBuffer, ReplayConfig
from any2policy.rl.sac import SACAgent, SACConfig
from any2policy.train.checkpoint import CheckpointDir
from any2policy.train.config import TrainConfig
from any2policy.train.trainer import Trainer, seed_everything

log = get_logger(__name__)


@dataclass
class RLConfig:
    env: EnvConfig = field(default_factory=EnvConfig)  # environment runner
    agent: str = "sac"  # sac (states) | drqv2 (pixels)
    aux: str = "none"  # none | tsar (auxiliary representation objective, SAC only)
    steps: int = 100_000  # total agent steps (env steps / action_repeat)
    seed: int = 0  # seeds torch, numpy, the episodes and the replay sampling
    eval_every: int = 10_000  # agent steps between deterministic evaluations (0 = never)
    eval_episodes: int = 5  # episodes per evaluation (seeds 10⁹ + i, the same every time)
    log_every: int = 1000  # agent steps between metric rows
    ckpt_every: int = 10_000  # agent steps between checkpoints (replay and simulator state included)
    keep_last: int = 2  # checkpoints kept on disk
    device: str = "auto"  # auto | cpu | cuda
    optim: str = "adam"  # adam | adgd | sgd: every loss's optimiser, at the agent's lr (rl/nets.py: rl_optim)
    sac: SACConfig = field(default_factory=SACConfig)  # SAC hyper-parameters
    drqv2: DrQV2Config = field(default_factory=DrQV2Config)  # DrQ-v2 hyper-parameters
    tsar: TSARConfig = field(default_factory=TSARConfig)  # TSAR hyper-parameters (used with aux=tsar)
    replay: ReplayConfig = field(default_factory=ReplayConfig)  # replay capacity and n-step
    collector: CollectorConfig = field(default_factory=CollectorConfig)  # warm-up and update cadence

    def __post_init__(self) -> None:
        if self.agent not in ("sac", "drqv2"):
            raise ConfigError(f"--agent: {self.agent!r} is not one of sac, drqv2")
        if self.aux not in ("none", "tsar"):
            raise ConfigError(f"--aux: {self.aux!r} is not one of none, tsar")
        if self.aux == "tsar" and self.agent != "sac":
            raise ConfigError("--aux tsar is implemented for --agent sac (state observations)")
        rl_optim(self.optim, 1.0)  # an unknown --optim is a ConfigError naming the choices
        if (self.agent == "drqv2") != self.env.pixels:
            raise ConfigError(f"--agent {self.agent} needs {'pixel' if self.agent == 'drqv2' else 'state'} "
                              f"observations (env {self.env.name!r}, pixels={self.env.pixels})")


def rl_preset(agent: str, env: str, **overrides: Any) -> RLConfig:
    """The published defaults per agent: DrQ-v2 (pixels, n-step 3, update every 2, 4000 seed frames)
    or SAC (states, 1-step, update every step, 5000 seed steps); TSAR adds K = 16 windows."""
    aux = overrides.pop("aux", "none")
    pixels = agent == "drqv2"
    env_cfg = EnvConfig(name=env, pixels=pixels)
    if agent == "drqv2":
        replay = ReplayConfig(n_step=3, gamma=0.99)
        collector = CollectorConfig(seed_steps=2000, update_every=2, batch_size=256)
    else:
        replay = ReplayConfig(n_step=1, gamma=0.99)
        collector = CollectorConfig(seed_steps=5000, update_every=1, batch_size=256)
    tsar = TSARConfig(reward_steps=2 if env.split(":")[-1].split("-")[0] in ("hopper", "reacher") else 1)
    if aux == "tsar":
        collector.seq_len, collector.seq_batch_size = tsar.seq_len, tsar.batch_size
    cfg = RLConfig(env=env_cfg, agent=agent, aux=aux, replay=replay, collector=collector, tsar=tsar)
    for k, v in overrides.items():
        setattr(cfg, k, v)
    cfg.__post_init__()
    return cfg


def build_agent(cfg: RLConfig, env: Env) -> torch.nn.Module:
    if cfg.agent == "drqv2":
        return DrQV2Agent(env.obs_shape, env.action_dim, cfg.drqv2)
    return SACAgent(int(np.prod(env.obs_shape)), env.action_dim, cfg.sac, cfg.tsar if cfg.aux == "tsar" else None)


def make_policy(agent: torch.nn.Module, device: torch.device, deterministic: bool = False) -> Callable:
    """numpy obs -> numpy action with the agent's current weights (``policy(obs, z, step)``)."""

    def policy(obs: np.ndarray, z: np.ndarray | None, step: int) -> np.ndarray:
        o = torch.as_tensor(obs, device=device)[None]
        kwargs = {"step": step} if isinstance(agent, DrQV2Agent) else {}
        return agent.act(o, deterministic=deterministic, **kwargs)[0].cpu().numpy()

    return policy


def mean_return(env: Env, policy: Callable, episodes: int, seed0: int = 10**9) -> float:
    """Mean undiscounted return of ``episodes`` deterministic episodes on fixed seeds."""
    total = 0.0
    for i in range(episodes):
        obs, done, ret = env.reset(seed0 + i), False, 0.0
        while not done:
            obs, r, term, trunc = env.step(policy(obs, None, 0))
            ret += r
            done = term or trunc
        total += ret
    return total / max(1, episodes)


class EpisodeStats:
    """Trainer callback: training returns at each metric row, deterministic evaluation every N steps."""

    def __init__(self, collector: OnlineCollector, eval_env: Callable[[], Env], policy: Callable,
                 eval_every: int, eval_episodes: int):
        self.collector, self.make_eval_env, self.policy = collector, eval_env, policy
        self.eval_every, self.eval_episodes = eval_every, eval_episodes
        self._eval_env: Env | None = None

    def after_step(self, trainer: Trainer, step: int, metrics: dict) -> dict[str, float]:
        out: dict[str, float] = {}
        if step % trainer.cfg.log_every == 0 or step == trainer.cfg.steps:
            done = self.collector.drain_episodes()
            if done:
                out["train/return"] = float(np.mean([r for _, r, _ in done]))
                out["train/episode_len"] = float(np.mean([n for _, _, n in done]))
            out["env_steps"] = float(step * self.collector.env.cfg.action_repeat)
        if self.eval_every and (step % self.eval_every == 0 or step == trainer.cfg.steps):
            if self._eval_env is None:
                self._eval_env = self.make_eval_env()
            out["eval/return"] = mean_return(self._eval_env, self.policy, self.eval_episodes)
            log.info("step %d: eval return %.1f", step, out["eval/return"])
        return out


def make_update(agent: torch.nn.Module) -> Callable:
    """The trainer's update: the agent's own (critic -> [tsar] -> actor -> alpha -> targets), or
    nothing on steps without a batch (warm-up, between updates)."""

    def update(batch, ctx) -> dict[str, float]:
        return {} if batch is None else agent.update(batch, ctx)

    return update


def train_config(cfg: RLConfig) -> TrainConfig:
    """The trainer's loop settings; `optim` is what the agent builds each loss's optimiser from (constant lr,
    no clipping: rl_optim), and what the card shows."""
    every = cfg.collector.update_every
    log_every = math.ceil(cfg.log_every / every) * every  # every row then falls on an update
    return TrainConfig(steps=cfg.steps, batch_size=cfg.collector.batch_size, seed=cfg.seed, log_every=log_every,
                       ckpt_every=cfg.ckpt_every, keep_last=cfg.keep_last, device=cfg.device,
                       optim=rl_optim(cfg.optim, cfg.drqv2.lr if cfg.agent == "drqv2" else cfg.sac.lr))


def check_not_finished(out: str | Path, steps: int) -> None:
    """A resumed run that already reached ``steps`` is a one-line user error, not a silent no-op."""
    latest = CheckpointDir(out).latest()
    done = int(latest.stem.split("_")[1]) if latest is not None else 0
    if done >= steps:
        raise ConfigError(f"{out}: already trained to step {done}; pass a larger --steps than {steps} to continue")


def train_rl(cfg: RLConfig, out: str | Path, *, resume: bool = False, card: dict | None = None) -> Trainer:
    """Train (or resume) one online RL run into ``out``; returns the finished trainer."""
    if resume:
        check_not_finished(out, cfg.steps)
    tcfg = train_config(cfg)
    if cfg.eval_every:  # evaluations land on metric rows, or they would not be logged
        cfg.eval_every = math.ceil(cfg.eval_every / tcfg.log_every) * tcfg.log_every
    seed_everything(cfg.seed)
    env = make_rl_env(cfg.env)
    agent = build_agent(cfg, env)
    capacity = min(cfg.replay.capacity, cfg.steps + cfg.steps // max(1, env.max_episode_steps) + 2)
    replay = ReplayBuffer(env.obs_shape, np.uint8 if cfg.env.pixels else np.float32, env.action_dim,
                          ReplayConfig(capacity, cfg.replay.n_step, cfg.replay.gamma))
    policy = _policy_on_agent_device(agent)
    collector = OnlineCollector(env, replay, policy, cfg.collector, seed=cfg.seed)
    stats = EpisodeStats(collector, lambda: make_rl_env(cfg.env), _policy_on_agent_device(agent, deterministic=True),
                         cfg.eval_every, cfg.eval_episodes)
    card_fields = {
        "title": f"{cfg.agent.upper()}{' + TSAR' if cfg.aux == 'tsar' else ''} on {cfg.env.name}",
        "summary": f"Online RL agent trained with `any2policy rl` for {cfg.steps} agent steps "
                   f"(action repeat {cfg.env.action_repeat}), seed {cfg.seed}.",
        "architecture": _describe(agent), "encoders": "none (all networks trained from scratch)",
        "dataset": f"online interaction with {cfg.env.name}", "num_samples": cfg.steps,
        "instructions": "n/a", "observations": f"pixels {cfg.env.image_size}x{cfg.env.image_size}, {cfg.env.frame_stack} stacked frames"
        if cfg.env.pixels else "state",
        "usage": "`any2policy rl ... --resume` continues the run; weights are in `checkpoints/`.",
        "limitations": "Evaluated only in simulation; returns are from few seeds (see metrics.csv).",
        **(card or {})}
    trainer = Trainer(out, tcfg, modules={"agent": agent}, update=make_update(agent), data=collector,
                      optimizers=agent.optimizers(tcfg.optim), run_config=cfg, card=card_fields, callbacks=[stats],
                      resume=resume)
    trainer.fit()
    env.close()
    return trainer


def _policy_on_agent_device(agent: torch.nn.Module, deterministic: bool = False) -> Callable:
    def policy(obs, z, step):
        device = next(agent.parameters()).device
        return make_policy(agent, device, deterministic)(obs, z, step)

    return policy


def _describe(agent: torch.nn.Module) -> str:
    n = sum(p.numel() for p in agent.parameters() if p.requires_grad)
    parts = ", ".join(f"`{name}` ({sum(p.numel() for p in m.parameters()):,} params)" for name, m in agent.named_children())
    return f"{type(agent).__name__} with {n:,} trainable parameters: {parts}."
