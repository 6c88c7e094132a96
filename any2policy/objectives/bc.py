"""Behaviour cloning: MSE between predicted and demonstrated actions, per-dimension normalised.

    L_BC = mean_b mean_{h, j} [ (pi(o_b, s_b)_{h,j} - (a_{b,h,j} - mu_j) / sigma_j)^2 ]   over real (unpadded) h

mu, sigma are the dataset's action statistics (meta/stats.json), stored in the policy as buffers, so
every action dimension weighs the same whatever its units (metres, radians, gripper 0..1).

With a goal head (`policy.goal_dim`, train `aux.goal_weight` λ_g) and a `goal` label `[B, G]` per sample:

    L = L_BC + λ_g · mean_{b, j} [ (g(o_b, ins_b)_j - (goal_{b,j} - mu^g_j) / sigma^g_j)^2 ]

Samples flagged `goal_relabelled` (asked for a sibling goal; SampleConfig `goal_relabel`) count in the
goal term only: their demonstrated action went to the goal they were not asked for.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from any2policy.objectives.tsar import TSARObjective
from any2policy.policy.modeling_any2policy import Any2Policy


def bc_loss(policy: Any2Policy, batch: Mapping[str, torch.Tensor],
            goal_weight: float = 0.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """`batch["action"]` `[B, A]` or `[B, H, A]` (+ `action_is_pad [B, H]`, `goal [B, G]`) -> (loss, metrics).

    `metrics["loss"]` is always the BC term, so runs with and without the goal head compare directly."""
    pred, estimate = policy.forward_with_goal(batch, with_estimate=True)  # [B, H, A], GoalEstimate or None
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
    if "goal_relabelled" in batch:  # their action answers another instruction
        real = real & ~batch["goal_relabelled"].bool().reshape(-1, 1)
    loss = _chunk_mse(err, real)
    with torch.no_grad():
        # L1 of the action executed next, normalised units, over the samples the loss counts (not relabelled ones)
        w = real[:, 0].to(pred.dtype)
        first = ((pred[:, 0] - target[:, 0]).abs().mean(-1) * w).sum() / w.sum().clamp_min(1)
    metrics = {"loss": loss.detach(), "l1_next_action": first}
    if goal_weight > 0:
        if estimate is None or "goal" not in batch:
            raise ValueError("aux.goal_weight > 0 needs a policy with a goal head and `goal` labels in the batch")
        label = policy.normalize_goal(batch["goal"])
        if estimate.per_modality is not None:  # each observation modality's readout on its own estimate
            w = estimate.present.to(label.dtype)  # [B, M]
            err = (estimate.per_modality - label[:, None]).pow(2).mean(-1)  # [B, M]
            per_sample = (err * w).sum(1) / w.sum(1).clamp_min(1.0)  # [B]
        else:
            per_sample = (estimate.goal - label).pow(2).mean(-1)  # [B]
        goal_loss = per_sample.mean()
        loss = loss + goal_weight * goal_loss
        metrics["goal_mse"] = goal_loss.detach()
        metrics["loss_total"] = loss.detach()  # the total beside the BC term
    return loss, metrics


def _chunk_mse(err: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """Squared errors `[B, H]` over the real steps `[B, H]` -> each sample's mean over its real steps,
    averaged over the batch (a sample with none, e.g. relabelled, adds 0): the same normaliser in every
    data-parallel process, so torchrun's averaged gradient is the one-process one (a mean over all real
    steps weighs a process's padded chunks differently)."""
    per_sample = (err * real).sum(1) / real.sum(1).clamp_min(1)  # [B]
    return (per_sample * real.any(1)).sum() / err.shape[0]


def bc_update(policy: Any2Policy, tsar: TSARObjective | None = None, tsar_weight: float = 0.0, key: str = "tsar",
              goal_weight: float = 0.0):
    """The trainer's update function for BC: one loss, one optimiser (+ the goal head's term, `bc_loss`).

    With ``tsar``, ``batch[key]`` holds K+1-frame windows (``train.sequences``) and the step minimises
    ``L_BC + tsar_weight · L_TSAR`` (actions normalised like BC's targets), then moves TSAR's EMA
    target. ``loss`` stays the BC term, so BC and BC + TSAR curves compare directly.
    """

    def update(batch, ctx):
        loss, metrics = bc_loss(policy, batch, goal_weight)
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
        return {**metrics, **tsar_metrics, "loss_total": total.detach()}  # total incl. the goal term

    return update
