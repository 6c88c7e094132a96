"""Optimiser and learning-rate schedule builders shared by behaviour cloning and online RL."""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import nn

from any2policy.train.adgd import AdGD
from any2policy.train.config import OptimConfig


def param_groups(modules: nn.Module | Iterable[nn.Parameter], weight_decay: float) -> list[dict]:
    """Decay only >= 2-D weights (matrices, embeddings); biases, norms and 1-D tokens are not shrunk
    towards zero, as in nanoGPT's `configure_optimizers` — decaying a LayerNorm gain only hurts."""
    params = modules.parameters() if isinstance(modules, nn.Module) else modules
    params = [p for p in params if p.requires_grad]
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def build_optimizer(modules: nn.Module | Iterable[nn.Parameter], cfg: OptimConfig) -> torch.optim.Optimizer:
    """AdamW (decoupled decay), Adam (L2 decay, the paper's simulation recipe), AdGD (adaptive GD whose
    step is capped by the scheduled lr, L2 decay; train/adgd.py) or SGD (plain GD, L2 decay)."""
    groups = param_groups(modules, cfg.weight_decay)
    if cfg.name == "adgd":
        return AdGD(groups, lr=cfg.lr, lr0=cfg.adgd_lr0, floor=cfg.adgd_floor, same_batch=cfg.adgd_same_batch)
    if cfg.name == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=0.0, foreach=False)
    cls = torch.optim.AdamW if cfg.name == "adamw" else torch.optim.Adam
    # foreach=False: the same kernels on every machine, so resumed runs reproduce bit for bit.
    return cls(groups, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, foreach=False)


def lr_factor(step: int, total_steps: int, cfg: OptimConfig) -> float:
    """Multiplier of the peak lr at `step` (0-based): linear warm-up, then linear / cosine / constant."""
    warmup = round(cfg.warmup_frac * total_steps)
    if step < warmup:
        return (step + 1) / warmup
    if cfg.schedule == "constant":
        return 1.0
    progress = min(1.0, (step - warmup) / max(1, total_steps - warmup))
    end = cfg.final_lr_frac
    if cfg.schedule == "linear":
        return end + (1.0 - end) * (1.0 - progress)
    return end + (1.0 - end) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimConfig,
                    total_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """A LambdaLR stepped once per optimiser step; its state is just `last_epoch` (checkpointable)."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, total_steps, cfg))
