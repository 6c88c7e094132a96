"""Small torch helpers used by more than one stage (the TSAR objective's EMA target and the RL agents')."""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging ``θ̄ ← (1 − τ) θ̄ + τ θ``."""
    for tp, sp in zip(target.parameters(), source.parameters()):
        tp.data.lerp_(sp.data, tau)
