"""Behaviour cloning: MSE between predicted and demonstrated actions, per-dimension normalised.

    L_BC = mean_{b, h, j} [ (pi(o_b, s_b)_{h,j} - (a_{b,h,j} - mu_j) / sigma_j)^2 ]   over real (unpadded) h

mu, sigma are the dataset's action statistics (meta/stats.json), stored in the policy as buffers, so
every action dimension weighs the same whatever its units (metres, radians, gripper 0..1).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from any2policy.objectives.tsar import TSARObjective
from any2policy.policy.modeling_any2policy import Any2Policy


def bc_loss(policy: Any2Policy, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """`batch["action"]` `[B, A]` or `[B, H, A]` (+ `action_is_pad [B, H]`) -> (loss, metrics)."""
    pred = policy(batch)  # [B, H, A], normalised
    target = batch["action"]
    if target.dim() == 2:
        target = target[:, None]
    target = policy.normalize_action(target)
    if target.shape != pred.shape:
        raise ValueError(f"action target {tuple(target.shape)} does not match the prediction {tuple(pred.shape)} "
                         f"(policy.chunk_size = {policy.cfg.chunk_size})")
    err = (pred - target).pow(2).mean(-1)  # [B, H]
    real = ~batch["action_is_pad"].bool() if "action_is_pad" in batch else torch.ones_like(err, dtype=torch.bool)
    real = real.reshape(err.shape)
    loss = (err * real).sum() / real.sum().clamp_min(1)
    with torch.no_grad():
        first = (pred[:, 0] - target[:, 0]).abs().mean()  # L1 of the action executed next, normalised units
    return loss, {"loss": loss.detach(), "l1_next_action": first}


def bc_update(policy: Any2Policy, tsar: TSARObjective | None = None, tsar_weight: float = 0.0, key: str = "tsar"):
    """The trainer's update function for BC: one loss, one optimiser.

    With ``tsar``, ``batch[key]`` holds K+1-frame windows (``train.sequences``) and the step minimises
    ``L_BC + tsar_weight · L_TSAR`` (actions normalised like BC's targets), then moves TSAR's EMA
    target. ``loss`` stays the BC term, so BC and BC + TSAR curves compare directly.
    """

    def update(batch, ctx):
        loss, metrics = bc_loss(policy, batch)
        if tsar is None:
            ctx.optimize(loss)
            return metrics
        seq = dict(batch[key])
        seq["action"] = policy.normalize_action(seq["action"])
        obs = {k: v for k, v in seq.items() if k.startswith("obs.")}
        loss_tsar, tsar_metrics = tsar.loss({"obs": obs, "action": seq["action"], "reward": seq["reward"]})
        total = loss + tsar_weight * loss_tsar
        if ctx.optimize(total):
            tsar.update_target()
        return {**metrics, **tsar_metrics, "loss_total": total.detach()}

    return update
