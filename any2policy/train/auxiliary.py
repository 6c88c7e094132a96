"""TSAR as an auxiliary loss of behaviour cloning (`any2policy train --aux tsar`, docs/rl.md).

TSAR needs a state encoder ``f_s: frame -> h``. In BC it is the part of Any2Policy the paper trains
on top of the frozen encoders: each observation modality's learnable projection
(``policy.tokenizers[m].proj``, shared, not copied), applied to one frame's cached tokens and averaged
over the real tokens; the modalities' vectors are concatenated (so no modality can cancel another):

    h = [mean_n (W_m x_{m,n} + b_m)  for m in the policy's observations]      [N, M·d]
      = [W_m mean_n x_{m,n} + b_m ...]    (computed this way: the projection is affine)

The TSAR loss thus pulls on exactly the weights that turn frozen tokens into the policy's tokens,
with sequences of dataset frames (and the task success as a sparse reward) as the signal. The EMA
target of TSAR is a deep copy of this module: its own projections, no gradient.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from any2policy.objectives.tsar import TSARObjective
from any2policy.policy.modeling_any2policy import Any2Policy, masked_mean
from any2policy.train.config import AuxConfig

# the frame key each observation projection reads; video's projection sees the current frame's image tokens
FRAME_KEY = {"image": "obs.image", "video": "obs.image", "pointcloud": "obs.pointcloud", "state": "obs.state"}


class ProjectedFrames(nn.Module):
    """``frames -> h [N, M·d]``: the policy's observation projections, pooled per frame.

    ``frames``: ``obs.image [N, 81, D_img]``, ``obs.pointcloud [N, 256, D_pc]`` + ``obs.pointcloud_mask
    [N, 256]``, ``obs.state [N, S]`` (the keys the policy's modalities need).
    """

    def __init__(self, policy: Any2Policy):
        super().__init__()
        self.modalities = tuple(policy.cfg.observations)
        self.proj = nn.ModuleDict({m: policy.tokenizers[m].proj for m in self.modalities})
        # The policy's own input normalisation (state and frozen-token statistics, read live from its
        # buffers): trained on raw tokens, the shared projections would learn inputs the policy never gives.
        self._normalize = policy.normalize_input
        self.out_dim = len(self.modalities) * policy.cfg.d_model

    def forward(self, frames: Mapping[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        for m in self.modalities:
            x = self._normalize(m, frames[FRAME_KEY[m]])  # [N, S] / [N, 81, D_img] / [N, 256, D_pc]
            if m == "pointcloud":
                x = masked_mean(x, frames["obs.pointcloud_mask"].bool())  # [N, D_pc] over real groups
            elif m != "state":
                x = x.mean(1)  # [N, D_img]
            # The projection is affine, so projecting the mean token IS the mean of the projected tokens
            # (same value, same gradient) at 1/81 (image) or 1/256 (point cloud) of the multiply-adds.
            parts.append(self.proj[m](x))  # [N, d]
        return torch.cat(parts, dim=-1)


def build_tsar(cfg: AuxConfig, policy: Any2Policy) -> TSARObjective:
    """The TSAR objective around the policy's projections (call after `policy.set_stats`)."""
    encoder = ProjectedFrames(policy)
    return TSARObjective(cfg.tsar, encoder, encoder.out_dim, policy.cfg.action_dim)


def unique_parameters(*modules: nn.Module) -> list[nn.Parameter]:
    """Trainable parameters of several modules that share some (the projections), each once, in order."""
    seen, out = set(), []
    for m in modules:
        for p in m.parameters():  # the EMA target has requires_grad False
            if id(p) not in seen and p.requires_grad:
                seen.add(id(p))
                out.append(p)
    return out
