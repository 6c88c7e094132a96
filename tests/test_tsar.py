"""TSAR's loss falls on a toy sequence task and its masking follows the paper's ratio."""

from __future__ import annotations

import torch

from any2policy.objectives.tsar import TSARConfig, TSARObjective
from any2policy.rl.sac import StateEncoder


def _toy_sequences(g: torch.Generator, b: int, k: int, s_dim: int = 4, a_dim: int = 2):
    """Linear dynamics s' = s + 0.3·[a, a], reward = a[0] + s[0]/2; observed through a fixed linear map."""
    mix = torch.randn(s_dim, s_dim, generator=torch.Generator().manual_seed(123))
    s = 0.5 * torch.randn(b, s_dim, generator=g)
    a = torch.rand(b, k, a_dim, generator=g) * 2 - 1
    states = [s]
    for t in range(k):
        s = s + 0.3 * torch.cat([a[:, t], a[:, t]], dim=-1)
        states.append(s)
    states = torch.stack(states, 1)  # [B, K+1, S]
    return {"obs": states @ mix, "action": a, "reward": a[..., 0] + 0.5 * states[:, :k, 0]}


def test_tsar_loss_falls_on_a_toy_sequence_task():
    torch.manual_seed(0)
    cfg = TSARConfig(seq_len=8, d_model=32, action_feature_dim=16, reward_steps=2)
    enc = StateEncoder(4, 16, hidden=64)
    tsar = TSARObjective(cfg, enc, 16, 2)
    opt = torch.optim.Adam(tsar.trainable_parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    history = []
    for _ in range(200):
        loss, m = tsar.loss(_toy_sequences(g, 32, cfg.seq_len))
        opt.zero_grad()
        loss.backward()
        opt.step()
        tsar.update_target()
        history.append(m)
    first = {k: sum(h[k] for h in history[:10]) / 10 for k in history[0]}
    last = {k: sum(h[k] for h in history[-10:]) / 10 for k in history[0]}
    assert last["tsar/loss"] < 0.6 * first["tsar/loss"], (first, last)
    assert last["tsar/action_mse"] < 0.5 * first["tsar/action_mse"]
    assert last["tsar/reward_mse"] < 0.5 * first["tsar/reward_mse"]
    assert last["tsar/nce_acc"] > 2 * first["tsar/nce_acc"]  # masked states are told apart from batch negatives


def test_mask_ratio_and_one_masked_slot_minimum():
    tsar = TSARObjective(TSARConfig(seq_len=16), StateEncoder(3, 8, 16), 8, 2)
    m = tsar.random_mask(64, torch.device("cpu"))
    assert m.shape == (64, 16) and (m.sum(1) == 8).all() and len({tuple(r.tolist()) for r in m}) > 50
    tiny = TSARObjective(TSARConfig(seq_len=1, mask_ratio=0.1), StateEncoder(3, 8, 16), 8, 2)
    assert tiny.random_mask(4, torch.device("cpu")).all()
