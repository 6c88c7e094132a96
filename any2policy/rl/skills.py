"""Unsupervised skill discovery on the shared trainer: CSF and the DIAYN-style ``I(s'; z)`` baseline.

One update (:meth:`SkillAgent.update`), in CSF's order φ -> ψ -> π -> α (losses in ``objectives/csf.py``):

    φ   L_φ = −mean(Δᵀz − ξ lse_j Δᵀz_j)          256 fresh negative skills per update
    r   Δ from the *updated* φ (no gradient); the scalar reward is Δᵀz
    ψ   L_ψ = Σ_k MSE(ψ_k(s, a, z), Δ + γ ψ̄_{k*}(s', a', z))
    π   L_π = mean(α log π(a|s, z) − min_k ψ_k(s, a, z)ᵀz)
    α   L_α = −mean(α (log π + H̄)),  H̄ = −|A|/2
    ψ̄ ← Polyak(ψ, 5e-3)

Data: the collector draws one skill per episode (episodes of 200 steps) and updates once per 32
transitions — CSF's 8 trajectories × 200 steps per 50 gradient steps. During training and at the
end, 48 fixed evaluation skills are rolled out deterministically and scored with
``any2policy.rl.identifiability`` (R², coverage, CDR², oracle return); the final numbers and plots
land in the run directory (``identifiability.json``, ``phi_trajectories.png``,
``identifiability_curves.png``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from any2policy.common.errors import ConfigError
from any2policy.common.io import atomic_write_json
from any2policy.common.log import get_logger
from any2policy.common.nn import soft_update
from any2policy.objectives import csf
from any2policy.rl import identifiability as ident
from any2policy.rl.collector import CollectorConfig, OnlineCollector, sample_skills
from any2policy.rl.envs import Env, EnvConfig, make_rl_env
from any2policy.rl.nets import TanhGaussianActor, TwinQ, mlp
from any2policy.rl.online import check_not_finished
from any2policy.rl.replay import ReplayBuffer, ReplayConfig
from any2policy.train.config import OptimConfig, TrainConfig
from any2policy.train.trainer import Trainer, seed_everything

log = get_logger(__name__)


@dataclass
class SkillAgentConfig:
    method: str = "csf"  # csf (Δ = φ(s') − φ(s)) | diayn (DIAYN-style I(s'; z): Δ = φ(s'))
    skill_dim: int = 2  # d: 2 for Ant / HalfCheetah, 4 Quadruped, 8 Humanoid
    hidden: int = 1024  # width of φ, ψ and π (2 hidden layers)
    lr: float = 1e-4  # Adam learning rate everywhere
    gamma: float = 0.99  # discount of the successor features
    tau: float = 5e-3  # Polyak rate of ψ̄
    xi: float = 5.0  # ξ, weight of the negative term of L_φ
    n_negatives: int = 256  # fresh negative skills per update
    init_alpha: float = 0.01  # α0
    target_entropy_scale: float = 0.5  # H̄ = −scale·|A|

    @property
    def parametrisation(self) -> str:
        return {"csf": "difference", "diayn": "state"}[self.method]


class SkillAgent(nn.Module):
    """φ, twin ψ, π(a|s, z), α. ``act(obs [B, O], z [B, d]) -> a [B, A]``; ``phi(obs) -> [B, d]``."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: SkillAgentConfig):
        super().__init__()
        if cfg.method not in ("csf", "diayn"):
            raise ConfigError(f"--method: {cfg.method!r} is not one of csf, diayn")
        self.cfg = cfg
        d = cfg.skill_dim
        self.phi = mlp(obs_dim, cfg.hidden, d)
        self.actor = TanhGaussianActor(obs_dim + d, action_dim, cfg.hidden)
        self.psi = TwinQ(obs_dim + d, action_dim, cfg.hidden, out=d)
        self.psi_target = copy.deepcopy(self.psi).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha)))
        self.target_entropy = -cfg.target_entropy_scale * action_dim

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        adam = lambda params: torch.optim.Adam(params, lr=self.cfg.lr, foreach=False)
        return {"phi": adam(self.phi.parameters()), "psi": adam(self.psi.parameters()),
                "actor": adam(self.actor.parameters()), "alpha": adam([self.log_alpha])}

    @torch.no_grad()
    def act(self, obs: torch.Tensor, z: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        a, _, mean = self.actor(torch.cat([obs, z], dim=-1), deterministic=deterministic)  # no RNG draw when deterministic
        return mean if deterministic else a

    def delta(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return csf.feature_delta(self.phi(obs), self.phi(next_obs), self.cfg.parametrisation)

    def update(self, batch: dict[str, dict[str, torch.Tensor]], ctx) -> dict[str, float]:
        b, cfg = batch["transitions"], self.cfg
        s, a, s_next, z = b["obs"], b["action"], b["next_obs"], b["z"]
        # φ
        negatives = torch.randn(cfg.n_negatives, cfg.skill_dim, device=s.device)
        negatives = negatives / negatives.norm(dim=1, keepdim=True)
        loss_phi, metrics = csf.representation_loss(self.delta(s, s_next), z, negatives, cfg.xi)
        ctx.optimize(loss_phi, "phi")
        # ψ, on the reward vector Δ of the updated φ
        with torch.no_grad():
            delta = self.delta(s, s_next)
            sz_next = torch.cat([s_next, z], dim=-1)
            a_next, _, _ = self.actor(sz_next)
            # the replay's γ·d: γ where an episode goes on (every CSF environment of the paper), 0 after
            # a terminal state (Hopper, Walker2d, Humanoid fall over)
            y = csf.successor_feature_target(delta, self.psi_target(sz_next, a_next), z, b["discount"])
        sz = torch.cat([s, z], dim=-1)
        loss_psi = csf.successor_feature_loss(self.psi(sz, a), y)
        ctx.optimize(loss_psi, "psi")
        # π
        a_pi, logp, _ = self.actor(sz)
        loss_pi = csf.actor_loss(logp, self.psi(sz, a_pi), z, self.log_alpha.exp())
        ctx.optimize(loss_pi, "actor")
        # α
        loss_alpha = -(self.log_alpha.exp() * (logp.detach() + self.target_entropy)).mean()
        ctx.optimize(loss_alpha, "alpha")
        soft_update(self.psi_target, self.psi, cfg.tau)
        metrics.update({"loss/psi": float(loss_psi.detach()), "loss/actor": float(loss_pi.detach()),
                        "reward": float(csf.intrinsic_reward(delta, z).mean()),
                        "entropy": float(-logp.detach().mean()), "alpha": float(self.log_alpha.detach().exp())})
        return metrics


@dataclass
class SkillsConfig:
    env: EnvConfig = field(default_factory=lambda: EnvConfig(name="gym:Ant-v5", full_state=True,
                                                             max_episode_steps=200))  # environment
    agent: SkillAgentConfig = field(default_factory=SkillAgentConfig)  # CSF / DIAYN-style agent
    steps: int = 300_000  # total environment steps
    seed: int = 0  # seeds torch, numpy, episodes, skills
    batch_size: int = 256  # transitions per update
    update_every: int = 32  # environment steps per gradient update
    seed_steps: int = 10_000  # random-action warm-up
    replay_capacity: int = 1_000_000  # transitions kept
    eval_every: int = 50_000  # steps between identifiability evaluations (0 = only at the end)
    eval_skills: int = 48  # evaluation skills (fixed, seed 12345)
    diff_horizon: int = 1  # k of the Δφ probe (φ(o_{t+k}) − φ(o_t))
    log_every: int = 2_000  # steps between metric rows
    ckpt_every: int = 50_000  # steps between checkpoints
    device: str = "auto"  # auto | cpu | cuda


class IdentifiabilityEval:
    """Trainer callback: roll out the evaluation skills, log R² / coverage / oracle return."""

    def __init__(self, cfg: SkillsConfig, agent: SkillAgent):
        self.cfg, self.agent = cfg, agent
        self.skills = sample_skills(np.random.default_rng(12345), cfg.eval_skills, cfg.agent.skill_dim)
        self._env: Env | None = None
        self.last: dict[str, Any] = {}

    def evaluate(self) -> dict[str, Any]:
        if self._env is None:
            self._env = make_rl_env(self.cfg.env)
        device = next(self.agent.parameters()).device

        def policy(o: np.ndarray, z: np.ndarray) -> np.ndarray:
            o_t, z_t = torch.as_tensor(o, device=device)[None], torch.as_tensor(z, device=device)[None]
            return self.agent.act(o_t, z_t, deterministic=True)[0].cpu().numpy()

        roll = ident.rollout_skills(self._env, policy, self.skills)
        with torch.no_grad():
            obs = torch.as_tensor(roll["obs"], device=device)
            feats = self.agent.phi(obs.reshape(-1, obs.shape[-1])).reshape(*obs.shape[:2], -1).cpu().numpy()
        metrics = ident.identifiability(feats.astype(np.float64), roll["states"], roll["rewards"],
                                        self._env.coverage_dims, horizon=self.cfg.diff_horizon)
        self.last = {"metrics": metrics, "features": feats, "rollouts": roll}
        return metrics

    def after_step(self, trainer: Trainer, step: int, metrics: dict) -> dict[str, float]:
        every = self.cfg.eval_every
        if (every and step % every == 0) or step == trainer.cfg.steps:
            m = self.evaluate()
            log.info("step %d: R² φ %.3f, R² Δφ %.3f, coverage %.0f, oracle return %.1f", step, m["r2_phi"],
                     m["r2_delta"], m["coverage"], m["oracle_return"])
            return {f"ident/{k}": v for k, v in m.items()}
        return {}

    def on_end(self, trainer: Trainer) -> None:
        if not trainer.dist.main or not self.last:
            return
        run = trainer.run_dir
        atomic_write_json(run / "identifiability.json", {"step": trainer.state.step, **self.last["metrics"]})
        ident.plot_phi_trajectories(self.last["features"], self.skills, run / "phi_trajectories.png",
                                    f"{self.cfg.agent.method} on {self.cfg.env.name}, step {trainer.state.step}")


class _CurvesAtEnd:
    """Draws the R²/coverage curves from the trainer's metric rows once the run ends."""

    def on_end(self, trainer: Trainer) -> None:
        if trainer.dist.main:
            ident.plot_identifiability_curves(trainer.logger.rows(), trainer.run_dir / "identifiability_curves.png")


def train_skills(cfg: SkillsConfig, out: str | Path, *, resume: bool = False) -> tuple[Trainer, IdentifiabilityEval]:
    """Train (or resume) a CSF / DIAYN-style run into ``out`` on the shared trainer."""
    if resume:
        check_not_finished(out, cfg.steps)
    every = cfg.update_every
    tcfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, seed=cfg.seed,
                       log_every=math.ceil(cfg.log_every / every) * every, ckpt_every=cfg.ckpt_every, keep_last=2,
                       device=cfg.device, optim=OptimConfig(name="adam", lr=cfg.agent.lr, weight_decay=0.0,
                                                            schedule="constant", warmup_frac=0.0, grad_clip=0.0))
    if cfg.eval_every:  # evaluations land on metric rows, or they would not be logged
        cfg.eval_every = math.ceil(cfg.eval_every / tcfg.log_every) * tcfg.log_every
    seed_everything(cfg.seed)
    env = make_rl_env(cfg.env)
    if len(env.obs_shape) != 1:
        raise ConfigError(f"env {cfg.env.name!r}: skill discovery runs on state observations")
    agent = SkillAgent(env.obs_shape[0], env.action_dim, cfg.agent)
    replay = ReplayBuffer(env.obs_shape, np.float32, env.action_dim,
                          ReplayConfig(min(cfg.replay_capacity, cfg.steps + cfg.steps // env.max_episode_steps + 2), 1,
                                       cfg.agent.gamma),
                          extras={"z": ((cfg.agent.skill_dim,), np.float32)})

    def policy(obs: np.ndarray, z: np.ndarray, step: int) -> np.ndarray:
        device = next(agent.parameters()).device
        return agent.act(torch.as_tensor(obs, device=device)[None], torch.as_tensor(z, device=device)[None])[0].cpu().numpy()

    collector = OnlineCollector(env, replay, policy,
                                CollectorConfig(seed_steps=cfg.seed_steps, update_every=every,
                                                batch_size=cfg.batch_size, skill_dim=cfg.agent.skill_dim),
                                seed=cfg.seed)
    evaluator = IdentifiabilityEval(cfg, agent)
    card = {"title": f"{cfg.agent.method.upper()} skills on {cfg.env.name}",
            "summary": f"Unsupervised skill discovery with `any2policy skills` ({cfg.steps} env steps, seed {cfg.seed}, "
                       f"skill dim {cfg.agent.skill_dim}).",
            "architecture": f"φ, twin successor features ψ (out dim {cfg.agent.skill_dim}) and a skill-conditioned "
                            f"tanh-Gaussian policy, MLPs 2×{cfg.agent.hidden}.",
            "encoders": "none", "dataset": f"online interaction with {cfg.env.name}", "num_samples": cfg.steps,
            "instructions": "skill z on the unit sphere", "observations": "state",
            "usage": "Pick a skill z (or z = (φ(g) − φ(s)) / ‖·‖ to reach a goal g) and run the policy.",
            "limitations": "Identifiability numbers in identifiability.json come from 48 skills of one seed."}
    trainer = Trainer(out, tcfg, modules={"agent": agent},
                      update=lambda batch, ctx: {} if batch is None else agent.update(batch, ctx),
                      data=collector, optimizers=agent.optimizers(), run_config=cfg, card=card,
                      callbacks=[evaluator, _CurvesAtEnd()], resume=resume)
    trainer.fit()
    env.close()
    return trainer, evaluator
