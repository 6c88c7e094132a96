"""TSAR: Transformer-based State-Action-Reward prediction (Liu, Zhu, Zhao, Acta Automatica Sinica 2025).

Only the abstract and the tables of the paper are public and there is no public code, so every choice
below is either a number from the paper's Table 2 (marked [T2]) or ours, taken from the closest public
designs MLR (masked latent reconstruction) and TACO (temporal action-driven contrast) and marked as such.

    tokens   x = [h_1, e_1, ρ_1, h_2, e_2, ρ_2, ..., h_K, e_K, ρ_K]     K = 16 [T2], 3K = 48 tokens
             h_t = f_s(s_t) state features, e_t = f_a(a_t) action features, ρ_t = W_r r_t reward embedding,
             plus a learned token-type embedding and a learned time-step embedding (ours, as MLR)
    mask     50 % of the K state tokens [T2] (at least one) replaced by one learned mask token
    predict  a 2-layer [T2] transformer encoder (pre-LN, 2 heads, width 64 — ours) reads the masked
             sequence; a linear head maps its output at each masked state slot to ĥ_t
    L_state  InfoNCE (ours: CURL/TACO bilinear form)  −log softmax_j(ĥ_iᵀ W h̄_j)_{j=i} over every
             masked slot i of the batch; h̄ = f̄_s(s) comes from an EMA copy of f_s with decay
             τ = 0.95 [T2] (no gradient), and the other masked slots of the batch are the negatives.
             The paper maximises the mutual information between predicted and target features;
             InfoNCE is the standard lower bound of it.
    L_action inverse dynamics (ours): â_t = g_a(h_t, h_{t+1}), MSE to a_t — ties h to what the agent
             controls
    L_reward n-step reward prediction (TACO's head): r̂ = g_r(h_t, e_t, ..., e_{t+n−1}) regresses
             Σ_{i<n} r_{t+i}; n = 1, 2 for Hopper Hop / Reacher Hard [T2] — it is what makes the
             action features e carry reward-relevant information
    loss     λ1 L_state + λ2 L_action + λ3 L_reward, λ = 1/1/1 [T2]

In RL (``rl/sac.py``) the critic is ``Q(f_s(s), f_a(a))`` and the actor is ``π(f_s(s))`` — the state
and action representations feed policy optimisation explicitly, as the abstract states — and f_s,
f_a are trained by the critic loss and by this objective. In behaviour cloning the same objective is
an auxiliary loss: give it the policy's own state encoder and dataset windows with the task success
as a sparse reward (see ``docs/rl.md``).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from any2policy.common.nn import soft_update

# One frame tensor `[B, T, *O]`, or several (one per observation modality) that the state encoder reads together.
Observation = torch.Tensor | Mapping[str, torch.Tensor]


@dataclass
class TSARConfig:
    seq_len: int = 16  # K, (state, action, reward) steps per sequence [T2]
    mask_ratio: float = 0.5  # fraction of state tokens replaced by the mask token [T2]
    n_layers: int = 2  # transformer layers [T2]
    n_heads: int = 2  # attention heads (ours)
    d_model: int = 64  # transformer width (ours)
    action_feature_dim: int = 32  # width of the action representation e = f_a(a) (ours)
    reward_steps: int = 1  # n of the n-step reward head: 2 for hopper / reacher, else 1 [T2]
    ema_decay: float = 0.95  # τ of the EMA target state encoder [T2]
    lambda_state: float = 1.0  # λ1 [T2]
    lambda_action: float = 1.0  # λ2 [T2]
    lambda_reward: float = 1.0  # λ3 [T2]
    batch_size: int = 256  # sequences per update [T2]
    lr: float = 3e-4  # Adam learning rate of the objective's own optimiser (ours)


class ActionEncoder(nn.Module):
    """TACO's per-step action encoder ``a [.., A] -> e [.., D_a]`` (Linear -> Tanh -> Linear)."""

    def __init__(self, action_dim: int, out_dim: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(action_dim, hidden), nn.Tanh(), nn.Linear(hidden, out_dim))
        self.out_dim = out_dim

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        return self.net(a)


class TSARObjective(nn.Module):
    """The TSAR loss around a state encoder ``f_s: obs [B, *O] -> h [B, D]`` (shared with the agent).

    ``loss(batch) -> (loss, metrics)`` with ``batch`` = ``obs [B, K+1, *O]`` (K works too: the last
    inverse-dynamics pair is then dropped; a dict of such tensors is handed to the encoder as one dict
    per frame), ``action [B, K, A]``, ``reward [B, K]``. Call
    :meth:`update_target` after each optimiser step (EMA of f_s).
    """

    def __init__(self, cfg: TSARConfig, state_encoder: nn.Module, feature_dim: int, action_dim: int,
                 action_encoder: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        self.state_encoder = state_encoder
        self.target_encoder = copy.deepcopy(state_encoder).requires_grad_(False)
        self.action_encoder = action_encoder or ActionEncoder(action_dim, cfg.action_feature_dim)
        da, d = self.action_encoder.out_dim, cfg.d_model
        self.in_state, self.in_action, self.in_reward = nn.Linear(feature_dim, d), nn.Linear(da, d), nn.Linear(1, d)
        self.mask_token = nn.Parameter(torch.zeros(d))
        self.type_embed = nn.Parameter(torch.zeros(3, d))  # state / action / reward
        self.time_embed = nn.Parameter(torch.zeros(cfg.seq_len, d))
        nn.init.trunc_normal_(self.mask_token, std=0.02)
        nn.init.trunc_normal_(self.type_embed, std=0.02)
        nn.init.trunc_normal_(self.time_embed, std=0.02)
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, 4 * d, dropout=0.0, batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.predict_state = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, feature_dim))
        self.W = nn.Parameter(torch.eye(feature_dim))  # bilinear InfoNCE critic (CURL)
        self.predict_action = nn.Sequential(nn.Linear(2 * feature_dim, 256), nn.ReLU(), nn.Linear(256, action_dim))
        n = cfg.reward_steps
        self.predict_reward = nn.Sequential(nn.Linear(feature_dim + n * da, 256), nn.ReLU(), nn.Linear(256, 1))

    def encode_states(self, obs: Observation, encoder: nn.Module) -> torch.Tensor:
        """``[B, T, *O] -> [B, T, D]`` by folding time into the batch (each tensor, for a dict of them)."""
        if isinstance(obs, Mapping):  # e.g. BC's per-modality cached tokens, {key: [B, T, ...]}
            b, t = next(iter(obs.values())).shape[:2]
            return encoder({k: v.reshape(b * t, *v.shape[2:]) for k, v in obs.items()}).reshape(b, t, -1)
        b, t = obs.shape[:2]
        return encoder(obs.reshape(b * t, *obs.shape[2:])).reshape(b, t, -1)

    def random_mask(self, b: int, device: torch.device) -> torch.Tensor:
        """``[B, K]`` bool, exactly round(ratio·K) (>= 1) masked state slots per sequence."""
        k = self.cfg.seq_len
        n = max(1, round(self.cfg.mask_ratio * k))
        ranks = torch.rand(b, k, device=device).argsort(dim=1)
        return ranks < n

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.cfg
        obs, action, reward = batch["obs"], batch["action"], batch["reward"]
        b, k = action.shape[:2]
        assert k == cfg.seq_len, f"sequences of {cfg.seq_len} steps expected, got {k}"
        h_all = self.encode_states(obs, self.state_encoder)  # [B, T, D], T = K or K+1
        h = h_all[:, :k]
        with torch.no_grad():
            first_k = {n: v[:, :k] for n, v in obs.items()} if isinstance(obs, Mapping) else obs[:, :k]
            h_bar = self.encode_states(first_k, self.target_encoder)  # [B, K, D]
        e = self.action_encoder(action)  # [B, K, Da]

        # -- state prediction from the masked sequence ------------------------------------------------
        mask = self.random_mask(b, h.device)  # [B, K]
        s_tok = torch.where(mask[..., None], self.mask_token.expand(b, k, -1), self.in_state(h))
        a_tok, r_tok = self.in_action(e), self.in_reward(reward[..., None])
        x = torch.stack([s_tok, a_tok, r_tok], dim=2) + self.type_embed  # [B, K, 3, d]
        x = (x + self.time_embed[:k, None, :]).reshape(b, 3 * k, -1)  # interleaved [B, 3K, d]
        y = self.transformer(x).reshape(b, k, 3, -1)[:, :, 0]  # outputs at the state slots [B, K, d]
        h_hat = self.predict_state(y[mask])  # [M, D] masked slots of the whole batch
        logits = h_hat @ self.W @ h_bar[mask].T  # [M, M]
        logits = logits - logits.max(dim=1, keepdim=True).values.detach()
        labels = torch.arange(logits.shape[0], device=logits.device)
        loss_state = F.cross_entropy(logits, labels)

        # -- action prediction (inverse dynamics on the learned features) ------------------------------
        pairs = min(h_all.shape[1] - 1, k)
        a_hat = self.predict_action(torch.cat([h_all[:, :pairs], h_all[:, 1:pairs + 1]], dim=-1))
        loss_action = F.mse_loss(a_hat, action[:, :pairs])

        # -- n-step reward prediction from the state and the next n action features -------------------
        n = cfg.reward_steps
        starts = k - n + 1
        e_seq = torch.cat([e[:, i:i + starts] for i in range(n)], dim=-1)  # [B, K-n+1, n·Da]
        r_target = sum(reward[:, i:i + starts] for i in range(n))  # [B, K-n+1]
        r_hat = self.predict_reward(torch.cat([h[:, :starts], e_seq], dim=-1)).squeeze(-1)
        loss_reward = F.mse_loss(r_hat, r_target)

        loss = cfg.lambda_state * loss_state + cfg.lambda_action * loss_action + cfg.lambda_reward * loss_reward
        with torch.no_grad():
            acc = (logits.argmax(1) == labels).float().mean()
        return loss, {"tsar/loss": float(loss.detach()), "tsar/state_nce": float(loss_state.detach()), "tsar/nce_acc": float(acc),
                      "tsar/action_mse": float(loss_action.detach()), "tsar/reward_mse": float(loss_reward.detach())}

    @torch.no_grad()
    def update_target(self) -> None:
        """``f̄_s ← τ f̄_s + (1 − τ) f_s`` with τ = ema_decay."""
        soft_update(self.target_encoder, self.state_encoder, 1.0 - self.cfg.ema_decay)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Everything but the EMA target (it gets no gradient)."""
        target = {id(p) for p in self.target_encoder.parameters()}
        return [p for p in self.parameters() if id(p) not in target]
