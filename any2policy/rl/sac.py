"""Soft Actor-Critic for state observations (Haarnoja et al. 2018), optionally with TSAR.

One update, top to bottom (:meth:`SACAgent.update`), CleanRL-style:

    critic  y = r + γ^n d · (min_k Q̄_k(h', ā') − α log π(ā'|h')),  ā' ~ π(·|h')
            L_Q = Σ_k MSE(Q_k(h, e(a)), y)                  (trains Q and the encoders f_s, f_a)
    tsar    L_TSAR on K-step windows                          (trains f_s, f_a and the TSAR heads)
    actor   L_π = mean(α log π(ã|h) − min_k Q_k(h, e(ã))),  ã ~ π(·|sg(h))
    alpha   L_α = −mean(α (log π(ã|h) + H̄)),  H̄ = −|A|
    target  Q̄ ← (1 − τ) Q̄ + τ Q;  f̄_s ← EMA (TSAR)

Without TSAR the encoders are identities (h = s, e(a) = a): textbook SAC. With ``--aux tsar`` the
state representation h = f_s(s) and the action representation e = f_a(a) feed both the actor and the
critic, which is TSAR's "state and action representations fed explicitly into policy optimisation".
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from any2policy.common.nn import soft_update
from any2policy.objectives.tsar import ActionEncoder, TSARConfig, TSARObjective
from any2policy.rl.nets import TanhGaussianActor, TwinQ, mlp, rl_optim
from any2policy.train.config import OptimConfig
from any2policy.train.optim import build_optimizer


@dataclass
class SACConfig:
    hidden: int = 256  # width of the actor / critic MLPs (2 hidden layers)
    lr: float = 3e-4  # Adam learning rate of actor, critic and temperature
    gamma: float = 0.99  # discount
    tau: float = 0.005  # Polyak rate of the target critic
    init_alpha: float = 0.1  # initial entropy temperature α
    batch_size: int = 256  # transitions per update
    feature_dim: int = 50  # width of the TSAR state representation h = f_s(s) (MLR / DrQ-v2 use 50)


class StateEncoder(nn.Module):
    """``f_s: s [B, S] -> h [B, D]``: MLP with a LayerNorm + tanh output (DrQ-v2's trunk), for TSAR."""

    def __init__(self, obs_dim: int, feature_dim: int, hidden: int = 256):
        super().__init__()
        self.net = mlp(obs_dim, hidden, feature_dim, depth=1, out_ln=True)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net(s)


class SACAgent(nn.Module):
    """SAC with optional TSAR representations. ``act(obs [B, S]) -> a [B, A]`` in [-1, 1]."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: SACConfig, tsar: TSARConfig | None = None):
        super().__init__()
        self.cfg, self.action_dim = cfg, action_dim
        if tsar is None:
            self.encoder, self.action_encoder = nn.Identity(), nn.Identity()
            h_dim, e_dim = obs_dim, action_dim
            self.tsar = None
        else:
            self.encoder = StateEncoder(obs_dim, cfg.feature_dim, cfg.hidden)
            self.action_encoder = ActionEncoder(action_dim, tsar.action_feature_dim)
            h_dim, e_dim = cfg.feature_dim, tsar.action_feature_dim
            self.tsar = TSARObjective(tsar, self.encoder, cfg.feature_dim, action_dim, self.action_encoder)
        self.actor = TanhGaussianActor(h_dim, action_dim, cfg.hidden)
        self.critic = TwinQ(h_dim, e_dim, cfg.hidden)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha)))
        self.target_entropy = -float(action_dim)

    def optimizers(self, optim: OptimConfig | None = None) -> dict[str, torch.optim.Optimizer]:
        """One optimiser per loss, stepped in the update's order: `optim` (`any2policy rl --optim`; default
        Adam at `cfg.lr`, no decay) built by the trainer's `build_optimizer` (foreach=False: exact resumes)."""
        optim = optim or rl_optim("adam", self.cfg.lr)
        make = lambda params, lr=optim.lr: build_optimizer(list(params), dataclasses.replace(optim, lr=lr))
        critic = list(self.critic.parameters()) + list(self.encoder.parameters()) + list(self.action_encoder.parameters())
        opts = {"critic": make(critic), "actor": make(self.actor.parameters()), "alpha": make([self.log_alpha])}
        if self.tsar is not None:
            opts["tsar"] = make(self.tsar.trainable_parameters(), self.tsar.cfg.lr)
        return opts

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        # deterministic draws no noise: evaluating must not advance the RNG that training (and resume) replays
        a, _, mean = self.actor(self.encoder(obs), deterministic=deterministic)
        return mean if deterministic else a

    # -- the losses, one function each ---------------------------------------------------------------
    def critic_loss(self, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            h_next = self.encoder(b["next_obs"])
            a_next, logp_next, _ = self.actor(h_next)
            q_next = self.critic_target(h_next, self.action_encoder(a_next)).min(0).values.squeeze(-1)
            y = b["reward"] + b["discount"] * (q_next - alpha * logp_next)  # discount = γ^n · Π d
        q = self.critic(self.encoder(b["obs"]), self.action_encoder(b["action"])).squeeze(-1)  # [2, B]
        loss = F.mse_loss(q[0], y) + F.mse_loss(q[1], y)
        return loss, {"loss/critic": float(loss.detach()), "q": float(q.detach().mean())}

    def actor_loss(self, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
        h = self.encoder(b["obs"]).detach()  # the actor does not shape the representation
        a, logp, _ = self.actor(h)
        q = self.critic(h, self.action_encoder(a)).min(0).values.squeeze(-1)
        loss = (self.log_alpha.exp().detach() * logp - q).mean()
        return loss, logp.detach(), {"loss/actor": float(loss.detach()), "entropy": float(-logp.detach().mean())}

    def alpha_loss(self, logp: torch.Tensor) -> torch.Tensor:
        return -(self.log_alpha.exp() * (logp + self.target_entropy)).mean()

    # -- one update: critic -> tsar -> actor -> alpha -> targets -----------------------------------
    def update(self, batch: dict[str, dict[str, torch.Tensor]], ctx) -> dict[str, float]:
        b = batch["transitions"]
        loss_q, metrics = self.critic_loss(b)
        ctx.optimize(loss_q, "critic")
        if self.tsar is not None:
            loss_tsar, m = self.tsar.loss(batch["sequences"])
            ctx.optimize(loss_tsar, "tsar")
            metrics.update(m)
        loss_pi, logp, m = self.actor_loss(b)
        ctx.optimize(loss_pi, "actor")
        metrics.update(m)
        loss_alpha = self.alpha_loss(logp)
        ctx.optimize(loss_alpha, "alpha")
        soft_update(self.critic_target, self.critic, self.cfg.tau)
        if self.tsar is not None:
            self.tsar.update_target()
        metrics["alpha"] = float(self.log_alpha.detach().exp())
        return metrics
