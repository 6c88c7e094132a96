"""Networks shared by the RL agents: MLPs, a tanh-Gaussian actor, twin critics, the DrQ-v2 encoder.

Shapes: ``B`` batch, ``D`` state/feature width, ``A`` action width, ``C·F`` stacked channels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from any2policy.common.errors import ConfigError
from any2policy.train.config import OptimConfig

RL_OPTIMIZERS = ("adam", "adgd", "sgd")


def rl_optim(name: str, lr: float) -> OptimConfig:
    """The agents' optimiser settings: constant lr, no decay, no clipping (as the reference agents), so
    `adam` is exactly `torch.optim.Adam(lr=lr)`. `adgd` uses the published consecutive-gradient rule
    (same-batch differences need one fixed loss; an RL step has several, on a fresh replay batch)."""
    if name not in RL_OPTIMIZERS:
        raise ConfigError(f"--optim: {name!r} is not one of {', '.join(RL_OPTIMIZERS)}")
    return OptimConfig(name=name, lr=lr, weight_decay=0.0, schedule="constant", warmup_frac=0.0, grad_clip=0.0,
                       adgd_same_batch=False)


def mlp(inp: int, hidden: int, out: int, depth: int = 2, out_ln: bool = False) -> nn.Sequential:
    """``depth`` hidden ReLU layers of width ``hidden``; optional LayerNorm+tanh output (DrQ-v2 trunk)."""
    layers: list[nn.Module] = []
    d = inp
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    layers.append(nn.Linear(d, out))
    if out_ln:
        layers += [nn.LayerNorm(out), nn.Tanh()]
    return nn.Sequential(*layers)


def orthogonal_init(m: nn.Module) -> None:
    """DrQ-v2's init: orthogonal weights, zero biases (ReLU gain for convolutions)."""
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight.data)
        if m.bias is not None:
            m.bias.data.fill_(0.0)
    elif isinstance(m, nn.Conv2d):
        nn.init.orthogonal_(m.weight.data, nn.init.calculate_gain("relu"))
        if m.bias is not None:
            m.bias.data.fill_(0.0)


class TanhGaussianActor(nn.Module):
    """SAC policy ``a = tanh(μ + σ ε)`` with the log-density corrected for the squashing.

    ``forward(h [B, D]) -> (a [B, A], log_prob [B], mean_action [B, A])``.
    """

    LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0

    def __init__(self, inp: int, action_dim: int, hidden: int = 256, depth: int = 2):
        super().__init__()
        self.net = mlp(inp, hidden, 2 * action_dim, depth)

    def forward(self, h: torch.Tensor, deterministic: bool = False):
        mu, log_std = self.net(h).chunk(2, dim=-1)
        # tanh-rescaled log std (CleanRL / SpinningUp): bounded without hard clipping of gradients
        log_std = self.LOG_STD_MIN + 0.5 * (self.LOG_STD_MAX - self.LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        std = log_std.exp()
        u = mu if deterministic else mu + std * torch.randn_like(mu)
        a = torch.tanh(u)
        # log N(u; μ, σ) − Σ log(1 − tanh(u)²), the latter in the stable form 2(log2 − u − softplus(−2u))
        log_prob = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, log_prob, torch.tanh(mu)


class TwinQ(nn.Module):
    """Two independent critics ``Q_k(h, a)``; ``forward -> [2, B, out]`` (out = 1, or d for ψ)."""

    def __init__(self, inp: int, action_dim: int, hidden: int = 256, depth: int = 2, out: int = 1):
        super().__init__()
        self.q = nn.ModuleList([mlp(inp + action_dim, hidden, out, depth) for _ in range(2)])

    def forward(self, h: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([h, a], dim=-1)
        return torch.stack([q(x) for q in self.q])


class PixelEncoder(nn.Module):
    """DrQ-v2 conv encoder: 4 3×3 convs (32 ch, first stride 2). ``[B, C·F, 84, 84] uint8 -> [B, 39200]``."""

    def __init__(self, in_channels: int, image_size: int = 84):
        super().__init__()
        self.convnet = nn.Sequential(
            nn.Conv2d(in_channels, 32, 3, stride=2), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1), nn.ReLU())
        side = (image_size - 3) // 2 + 1 - 6
        self.repr_dim = 32 * side * side
        self.apply(orthogonal_init)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.convnet(obs.float() / 255.0 - 0.5).flatten(1)


class RandomShiftsAug(nn.Module):
    """DrQ's augmentation: replicate-pad by ``pad`` and crop back at a random offset per image, done
    with ``grid_sample`` so the whole batch shifts in one call. ``[B, C, H, W] -> [B, C, H, W]``."""

    def __init__(self, pad: int = 4):
        super().__init__()
        self.pad = pad

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        assert h == w, "square images"
        x = F.pad(x.float(), (self.pad,) * 4, mode="replicate")
        eps = 1.0 / (h + 2 * self.pad)
        arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * self.pad, device=x.device)[:h]
        arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
        base = torch.cat([arange, arange.transpose(1, 0)], dim=2).unsqueeze(0).repeat(n, 1, 1, 1)
        shift = torch.randint(0, 2 * self.pad + 1, size=(n, 1, 1, 2), device=x.device, dtype=x.dtype)
        grid = base + shift * 2.0 / (h + 2 * self.pad)
        return F.grid_sample(x, grid, padding_mode="zeros", align_corners=False)
