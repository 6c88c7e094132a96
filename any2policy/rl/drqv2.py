"""DrQ-v2 for pixels (Yarats et al. 2021): augmented DDPG with n-step returns and a std schedule.

One update (:meth:`DrQV2Agent.update`):

    aug     o, o' ← random shift (pad 4) of the stacked frames
    critic  y = r + γ^n d · min_k Q̄_k(h', ā'),  ā' = clip(μ(h') + clip(σ(t) ε, ±c)),  h = trunk(f(o))
            L_Q = Σ_k MSE(Q_k(h, a), y)               (trains Q and the conv encoder f)
    actor   L_π = −mean(min_k Q_k(sg(f(o)), ã)),  ã = μ + clip(σ(t) ε, ±c)
    target  Q̄ ← (1 − τ) Q̄ + τ Q

σ(t) is the exploration std, linear from ``std_start`` to ``std_end`` over ``std_steps`` agent
steps (DrQ-v2's ``linear(1.0, 0.1, 500000)`` for medium tasks: its schedule reads the agent step,
``global_step``, not frames).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from any2policy.common.nn import soft_update
from any2policy.rl.nets import PixelEncoder, RandomShiftsAug, mlp, orthogonal_init, rl_optim
from any2policy.train.config import OptimConfig
from any2policy.train.optim import build_optimizer


@dataclass
class DrQV2Config:
    feature_dim: int = 50  # trunk output width
    hidden: int = 1024  # actor / critic MLP width
    lr: float = 1e-4  # Adam learning rate (encoder, actor, critic)
    tau: float = 0.01  # Polyak rate of the target critic
    std_start: float = 1.0  # exploration std at step 0
    std_end: float = 0.1  # exploration std after std_steps
    std_steps: int = 500_000  # agent steps of the linear std schedule (DrQ-v2 medium; easy 100k, hard 2M)
    std_clip: float = 0.3  # clip of the target-policy / actor noise
    batch_size: int = 256  # transitions per update
    pad: int = 4  # random-shift padding in pixels


class Actor(nn.Module):
    """``h [B, R] -> μ [B, A]`` in [-1, 1] through a LayerNorm/tanh trunk."""

    def __init__(self, repr_dim: int, action_dim: int, feature_dim: int, hidden: int):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
        self.policy = mlp(feature_dim, hidden, action_dim)
        self.apply(orthogonal_init)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.policy(self.trunk(h)))


class Critic(nn.Module):
    """Twin ``Q_k(h, a)`` sharing one trunk; ``forward -> [2, B]``."""

    def __init__(self, repr_dim: int, action_dim: int, feature_dim: int, hidden: int):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
        self.q = nn.ModuleList([mlp(feature_dim + action_dim, hidden, 1) for _ in range(2)])
        self.apply(orthogonal_init)

    def forward(self, h: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.trunk(h), a], dim=-1)
        return torch.stack([q(x).squeeze(-1) for q in self.q])


class DrQV2Agent(nn.Module):
    """``act(obs [B, C·F, H, W] uint8) -> a [B, A]``; exploration noise from the std schedule."""

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, cfg: DrQV2Config):
        super().__init__()
        self.cfg = cfg
        self.encoder = PixelEncoder(obs_shape[0], obs_shape[-1])
        r = self.encoder.repr_dim
        self.actor = Actor(r, action_dim, cfg.feature_dim, cfg.hidden)
        self.critic = Critic(r, action_dim, cfg.feature_dim, cfg.hidden)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.aug = RandomShiftsAug(cfg.pad)

    def optimizers(self, optim: OptimConfig | None = None) -> dict[str, torch.optim.Optimizer]:
        """`optim` per loss (`any2policy rl --optim`; default Adam at `cfg.lr`, no decay, as DrQ-v2)."""
        optim = optim or rl_optim("adam", self.cfg.lr)
        make = lambda params: build_optimizer(list(params), optim)
        # Adam is per-parameter, so one optimiser over encoder + critic equals DrQ-v2's two at the same lr
        return {"critic": make(list(self.encoder.parameters()) + list(self.critic.parameters())),
                "actor": make(self.actor.parameters())}

    def std(self, step: int) -> float:
        frac = min(1.0, step / max(1, self.cfg.std_steps))
        return self.cfg.std_start + frac * (self.cfg.std_end - self.cfg.std_start)

    def _noisy(self, mu: torch.Tensor, std: float, clip: float | None) -> torch.Tensor:
        eps = torch.randn_like(mu) * std
        if clip is not None:
            eps = eps.clamp(-clip, clip)
        x = mu + eps
        # clamped in value, straight through in gradient (DrQ-v2's TruncatedNormal): a plain clamp gives
        # the actor no gradient on every sample past +-1, exactly where a saturating policy needs it
        bound = 1.0 - 1e-6
        return x - x.detach() + x.detach().clamp(-bound, bound)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False, step: int = 0) -> torch.Tensor:
        mu = self.actor(self.encoder(obs))
        return mu if deterministic else self._noisy(mu, self.std(step), None)

    def critic_loss(self, b: dict[str, torch.Tensor], std: float) -> tuple[torch.Tensor, torch.Tensor, dict]:
        h = self.encoder(self.aug(b["obs"]))
        with torch.no_grad():
            h_next = self.encoder(self.aug(b["next_obs"]))
            a_next = self._noisy(self.actor(h_next), std, self.cfg.std_clip)
            y = b["reward"] + b["discount"] * self.critic_target(h_next, a_next).min(0).values
        q = self.critic(h, b["action"])
        loss = F.mse_loss(q[0], y) + F.mse_loss(q[1], y)
        return loss, h, {"loss/critic": float(loss.detach()), "q": float(q.detach().mean())}

    def actor_loss(self, h: torch.Tensor, std: float) -> tuple[torch.Tensor, dict]:
        a = self._noisy(self.actor(h.detach()), std, self.cfg.std_clip)
        loss = -self.critic(h.detach(), a).min(0).values.mean()
        return loss, {"loss/actor": float(loss.detach())}

    def update(self, batch: dict[str, dict[str, torch.Tensor]], ctx) -> dict[str, float]:
        b, std = batch["transitions"], self.std(ctx.step)
        loss_q, h, metrics = self.critic_loss(b, std)
        ctx.optimize(loss_q, "critic")  # trains the encoder too
        loss_pi, m = self.actor_loss(h, std)
        ctx.optimize(loss_pi, "actor")
        soft_update(self.critic_target, self.critic, self.cfg.tau)
        metrics.update(m, std=std)
        return metrics
