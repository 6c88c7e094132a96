"""The Any2Policy model (Any2Policy, Sec. 3.1-3.2), written to be read beside the paper.

    frozen tokens ──proj──> TokenLearner ──> observation fusion (1 block) ──┐
      (contract §5)        (8 / 8 / 16)      [null, sep_m, tokens_m, ...]    ├─> embodied alignment ─> policy ─> actions
    instruction tokens ──proj──> TokenLearner (goal / demo) ────────────────┘   (16 queries)          (L blocks)

Shapes: B batch, t video frames, d `d_model`, No / Ns observation / instruction tokens, H action chunk.
Every modality owns fixed token slots (so a missing one never shifts the others' positions) and a
per-sample presence flag; attention masks are built from those flags. One learned *null* token is
always present in the observation and in the instruction set, so no softmax ever sees only masked keys
(an instruction-blind or all-dropped sample still attends somewhere, and learns what "nothing" means).

Input batch keys (contract §5): `obs.image [B, 81, D_img]`, `obs.video [B, t, 81, D_img]` +
`obs.video_mask [B, t]`, `obs.pointcloud [B, 256, D_pc]` + `obs.pointcloud_mask [B, 256]`,
`obs.state [B, S]`, `ins.text [B, 1, D_txt]`, `ins.audio [B, 1, D_aud]`, `ins.image_goal [B, 81, D_img]`,
`ins.video_demo [B, t_d, 81, D_img]` + `ins.video_demo_mask [B, t_d]`, `prev_action [B, A]`,
`prev_action_valid [B]`. A modality absent from the batch is simply not there; an optional
`<key>_present [B]` bool (e.g. `ins.audio_present`) marks it absent for some samples.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from any2policy.policy.configuration_any2policy import ENCODER_OF, Any2PolicyConfig

MASK_KEY = {"video": "obs.video_mask", "pointcloud": "obs.pointcloud_mask", "video_demo": "ins.video_demo_mask"}
GRIDS = ("image", "video", "pointcloud")  # observation modalities whose tokens are places (the goal readout's)


def batch_key(m: str) -> str:
    return f"{'ins' if m in ('text', 'audio', 'image_goal', 'video_demo') else 'obs'}.{m}"


@dataclass
class FeatureMoments:
    """Count, sum and sum of squares of one encoder's tokens (float64), so statistics gathered batch by
    batch add up to those of all the samples at once (`a + b`)."""

    n: int
    sum: torch.Tensor  # [81, D] (image encoder) or [D]
    sumsq: torch.Tensor

    def __add__(self, other: FeatureMoments) -> FeatureMoments:
        return FeatureMoments(self.n + other.n, self.sum + other.sum, self.sumsq + other.sumsq)

    def mean_std(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, unbiased std) as float32 (needs n > 1)."""
        mean = self.sum / self.n
        var = ((self.sumsq - self.n * mean.square()) / (self.n - 1)).clamp_min(0)
        return mean.float(), var.sqrt().float()


def feature_moments(batch: Mapping[str, torch.Tensor], modalities: tuple[str, ...]) -> dict[str, FeatureMoments]:
    """`{encoder: FeatureMoments}` of the frozen tokens in a collated batch of training samples.

    Only real tokens count: valid video / demo frames, real point-cloud groups, present text / speech.
    Image-encoder tokens (image, video, goal, demo) are pooled per grid position -> `[81, D]`; the
    others per channel -> `[D]`.
    """
    out: dict[str, FeatureMoments] = {}
    for m in modalities:
        enc, key = ENCODER_OF.get(m), batch_key(m)
        if enc is None or key not in batch:
            continue
        x = batch[key].detach().to("cpu", torch.float64)  # float64 sums; on CPU (mps has no float64)
        keep = batch[f"{key}_present"].cpu().bool().reshape(-1) if f"{key}_present" in batch else torch.ones(len(x), dtype=torch.bool)
        x = x[keep]
        mask = batch[MASK_KEY[m]].cpu()[keep].bool() if MASK_KEY.get(m) in batch else torch.ones(x.shape[:2], dtype=torch.bool)
        if m in MASK_KEY:  # video / demo [B, t, 81, D] -> valid frames [F, 81, D]; cloud [B, 256, D] -> real groups [G, D]
            x = x[mask]
        elif enc != "image":  # text / audio [B, 1, D] -> [B, D]
            x = x.flatten(0, -2)
        mom = FeatureMoments(len(x), x.sum(0), x.square().sum(0))
        out[enc] = out[enc] + mom if enc in out else mom
    return out


def feature_stats(batch: Mapping[str, torch.Tensor], modalities: tuple[str, ...]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """`{encoder: (mean, std)}` of the frozen tokens in a collated batch (see `feature_moments`)."""
    return {enc: m.mean_std() for enc, m in feature_moments(batch, modalities).items() if m.n > 1}


# ---------------------------------------------------------------------------------------------------
# building blocks (pre-LayerNorm transformer parts, nanoGPT style)


def zero_linear(d_in: int, d_out: int) -> nn.Linear:
    """A Linear that starts at exactly zero (a FiLM head that starts as the identity). The policy's
    weight init leaves it alone (`Any2Policy._init_weights` skips `zero_init` layers)."""
    lin = nn.Linear(d_in, d_out)
    nn.init.zeros_(lin.weight)
    nn.init.zeros_(lin.bias)
    lin.zero_init = True
    return lin


class MLP(nn.Module):
    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float = 0.0):
        super().__init__()
        self.fc, self.proj, self.drop = nn.Linear(d_in, d_hidden), nn.Linear(d_hidden, d_out), nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.proj(F.gelu(self.fc(x))))


class Attention(nn.Module):
    """Multi-head attention of queries `x [B, Nq, d]` over `context [B, Nk, d]`.

    `mask [B, Nk]` bool, True = a real key. `values` (default `context`) lets reading (c) of the
    alignment use keys and values from different tensors of the same length.
    """

    def __init__(self, d: int, n_head: int, dropout: float):
        super().__init__()
        self.n_head, self.dropout = n_head, dropout
        self.q, self.k, self.v, self.proj = (nn.Linear(d, d) for _ in range(4))
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, context: torch.Tensor, mask: torch.Tensor | None = None,
                values: torch.Tensor | None = None) -> torch.Tensor:
        B, Nq, d = x.shape
        Nk, h = context.shape[1], self.n_head
        q = self.q(x).view(B, Nq, h, d // h).transpose(1, 2)  # [B, h, Nq, d/h]
        k = self.k(context).view(B, Nk, h, d // h).transpose(1, 2)  # [B, h, Nk, d/h]
        v = self.v(context if values is None else values).view(B, Nk, h, d // h).transpose(1, 2)
        attn_mask = None if mask is None else mask[:, None, None, :]  # [B, 1, 1, Nk]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, Nq, d)))


class SelfBlock(nn.Module):
    """Self-attention + FFN: the observation fusion block (paper: one Transformer block)."""

    def __init__(self, cfg: Any2PolicyConfig):
        super().__init__()
        d = cfg.d_model
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn, self.mlp = Attention(d, cfg.n_head, cfg.dropout), MLP(d, cfg.mlp_ratio * d, d, cfg.dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.ln1(x)
        x = x + self.attn(h, h, mask)
        return x + self.mlp(self.ln2(x))


class CrossBlock(nn.Module):
    """Queries attend to a context, then FFN: one alignment stage."""

    def __init__(self, cfg: Any2PolicyConfig):
        super().__init__()
        d = cfg.d_model
        self.ln_q, self.ln_kv, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn, self.mlp = Attention(d, cfg.n_head, cfg.dropout), MLP(d, cfg.mlp_ratio * d, d, cfg.dropout)

    def forward(self, q: torch.Tensor, context: torch.Tensor, mask: torch.Tensor,
                values: torch.Tensor | None = None) -> torch.Tensor:
        kv = self.ln_kv(context)
        q = q + self.attn(self.ln_q(q), kv, mask, None if values is None else self.ln_kv(values))
        return q + self.mlp(self.ln2(q))


class PolicyBlock(nn.Module):
    """Self-attention over the rollout tokens + cross-attention to the aligned tokens + FFN (paper Sec. 3.2)."""

    def __init__(self, cfg: Any2PolicyConfig):
        super().__init__()
        d = cfg.d_model
        self.ln1, self.ln2, self.ln_mem, self.ln3 = (nn.LayerNorm(d) for _ in range(4))
        self.self_attn = Attention(d, cfg.n_head, cfg.dropout)
        self.cross_attn = Attention(d, cfg.n_head, cfg.dropout)
        self.mlp = MLP(d, cfg.mlp_ratio * d, d, cfg.dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor) -> torch.Tensor:
        h = self.ln1(x)
        x = x + self.self_attn(h, h)
        x = x + self.cross_attn(self.ln2(x), self.ln_mem(memory), memory_mask)
        return x + self.mlp(self.ln3(x))


class TokenLearner(nn.Module):
    """TokenLearner v1.1 (RT-1 / scenic): `[B, N, C]` (+ mask `[B, N]`) -> `[B, S, C]`.

    A small MLP scores every input position for each of the S outputs; the softmax runs over the N
    input POSITIONS, and the weights average the un-normalised inputs. Padded positions get -inf
    logits, hence exactly zero weight.
    """

    def __init__(self, dim: int, num_tokens: int, hidden: int = 64):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.score = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, num_tokens))

    def weights(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        logits = self.score(self.norm(x)).transpose(1, 2)  # [B, S, N]
        if mask is not None:
            logits = logits.masked_fill(~mask[:, None, :], float("-inf"))
            # An input with no real position at all (a cloud with no points) would be a 0/0 softmax; give
            # it finite weights — the caller marks that modality absent, so its tokens are never attended.
            logits = torch.where(mask.any(-1)[:, None, None], logits, torch.zeros_like(logits))
        return logits.softmax(dim=-1)  # [B, S, N], sums to 1 over positions

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.weights(x, mask) @ x  # [B, S, C]


# ---------------------------------------------------------------------------------------------------
# modality tokenisers: frozen tokens -> d-wide tokens in fixed slots


class ModalityTokens(nn.Module):
    """Projection (+ TokenLearner for visual modalities) of one modality into `n_tokens` d-wide tokens.

    `forward(x, mask) -> (tokens [B, n, d], valid [B, n])`; `x` is `[B, N, D]` (image, point cloud, text,
    audio), `[B, t, 81, D]` (video; `mask [B, t]` marks real frames) or `[B, S]` (state).
    """

    def __init__(self, modality: str, cfg: Any2PolicyConfig):
        super().__init__()
        self.modality, d = modality, cfg.d_model
        self.frames = {"video": cfg.video_frames, "video_demo": cfg.demo_frames}.get(modality, 0)
        in_dim = cfg.state_dim if modality == "state" else int(cfg.feature_dims[ENCODER_OF[modality]])
        self.proj = nn.Linear(in_dim, d)  # the paper's learnable projection
        per_input = {"image": cfg.image_tokens, "image_goal": cfg.image_tokens, "pointcloud": cfg.pointcloud_tokens,
                     "video": cfg.video_tokens, "video_demo": cfg.video_tokens}.get(modality)
        self.per_clip = self.frames > 0 and cfg.video_tokens_per == "clip"
        self.learner = TokenLearner(d, per_input, cfg.tokenlearner_hidden) if per_input and cfg.use_tokenlearner \
            else None
        if self.frames:
            self.time_emb = nn.Parameter(torch.zeros(self.frames, 1, d))  # which frame a token came from
        raw = {"image": 81, "image_goal": 81, "pointcloud": 256, "video": 81, "video_demo": 81}.get(modality, 1)
        # Where on the 9x9 grid a token sits. TokenLearner's outputs are weighted *sums* over positions, so
        # without this an image token says what it saw but not where (conv features are translation
        # equivariant): the policy could not tell the left cube from the right one. Point-cloud tokens
        # need none: their encoder embeds each group's centre.
        self.space_emb = nn.Parameter(torch.randn(raw, d) * 0.02) if raw == 81 else None
        per = per_input if self.learner is not None else raw
        self.n_tokens = per if self.per_clip else per * max(1, self.frames)
        # One extra token that reads the whole grid by position (each token squeezed to a few channels,
        # the 9x9 map flattened, one linear layer), as the instruction-blind MLP control and robomimic's
        # spatial readouts do: where the object is becomes a linear function of the input.
        k = cfg.image_grid_token
        self.grid = nn.Sequential(nn.Linear(in_dim, k), nn.Flatten(-2), nn.Linear(81 * k, d)) \
            if k and modality in ("image", "image_goal") else None
        self.n_tokens += int(self.grid is not None)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        B = x.shape[0]
        if self.modality == "state":
            t = self.proj(x)[:, None]  # [B, 1, d]
            return t, torch.ones(B, 1, dtype=torch.bool, device=x.device)
        t = self.proj(x)
        if self.space_emb is not None:
            t = t + self.space_emb  # [.., 81, d]: broadcast over batch (and frames)
        if not self.frames:  # image / point cloud / text / audio: [B, N, d]
            if self.learner is not None:
                t = self.learner(t, mask)  # [B, S, d]
            # without TokenLearner the tokens are the inputs, padding included: keep its mask (a point
            # cloud's padded groups would otherwise be attended, and normalised zeros are not small)
            valid = mask.bool() if self.learner is None and mask is not None else \
                torch.ones(B, t.shape[1], dtype=torch.bool, device=x.device)
            if self.grid is not None:
                t = torch.cat([t, self.grid(x)[:, None]], dim=1)  # [B, S + 1, d]
                valid = torch.cat([valid, torch.ones(B, 1, dtype=torch.bool, device=x.device)], dim=1)
            return t, valid
        T = t.shape[1]
        if T != self.frames:
            raise ValueError(f"{self.modality}: got {T} frames, the policy was built for {self.frames}")
        frame_mask = torch.ones(B, T, dtype=torch.bool, device=x.device) if mask is None else mask.bool()
        t = t + self.time_emb  # [B, t, 81, d]
        n = t.shape[2]
        if self.per_clip:  # one TokenLearner over all frames' tokens: [B, t*81, d] -> [B, S, d]
            pos_mask = frame_mask[:, :, None].expand(B, T, n).reshape(B, T * n)
            flat = t.reshape(B, T * n, -1)
            t = self.learner(flat, pos_mask) if self.learner is not None else flat
            valid = pos_mask if self.learner is None else torch.ones(B, t.shape[1], dtype=torch.bool, device=x.device)
            return t, valid
        # per frame (RT-1): time folded into the batch, S tokens per frame -> [B, t*S, d]
        if self.learner is not None:
            t = self.learner(t.reshape(B * T, n, -1)).reshape(B, T, -1, t.shape[-1])
        S = t.shape[2]
        return t.reshape(B, T * S, -1), frame_mask[:, :, None].expand(B, T, S).reshape(B, T * S)


class SlotSequence(nn.Module):
    """Fixed slots `[null, (sep_m, tokens_m) for m in modalities]` with absolute position embeddings.

    `forward(parts) -> (x [B, N, d], mask [B, N])` where `parts[m] = (tokens, valid, present [B])` for
    the modalities in the batch. Missing modalities are left out; the others keep their positions.
    """

    def __init__(self, modalities: tuple[str, ...], n_tokens: Mapping[str, int], d: int, separators: bool):
        super().__init__()
        self.modalities, self.separators = modalities, separators
        self.null = nn.Parameter(torch.zeros(1, 1, d))
        self.sep = nn.ParameterDict({m: nn.Parameter(torch.zeros(1, 1, d)) for m in modalities}) if separators else None
        self.offset, pos = {}, 1
        for m in modalities:
            self.offset[m] = pos + int(separators)
            pos += int(separators) + n_tokens[m]
        self.pos_emb = nn.Parameter(torch.zeros(1, pos, d))
        self.n_slots = pos

    def forward(self, parts: Mapping[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]], B: int,
                device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        xs = [self.null.expand(B, 1, -1) + self.pos_emb[:, :1]]
        masks = [torch.ones(B, 1, dtype=torch.bool, device=device)]
        for m in self.modalities:
            if m not in parts:
                continue
            tok, valid, present = parts[m]
            o = self.offset[m]
            if self.separators:
                xs.append(self.sep[m].expand(B, 1, -1) + self.pos_emb[:, o - 1:o])
                masks.append(present[:, None])
            xs.append(tok + self.pos_emb[:, o:o + tok.shape[1]])
            masks.append(valid & present[:, None])
        return torch.cat(xs, 1), torch.cat(masks, 1)


# ---------------------------------------------------------------------------------------------------
# embodied alignment


@dataclass
class InstructionCache:
    """The instruction side of one episode, computed once (paper: "we store the instruction's representation").

    tokens `[B, Ns, d]`, mask `[B, Ns]`, pooled `[B, d]`, queries `[B, n_q, d]` (reading (a): the
    queries after attending to the instruction — they do not depend on the observation).
    """

    tokens: torch.Tensor
    mask: torch.Tensor
    pooled: torch.Tensor
    queries: torch.Tensor | None = None

    def expand(self, B: int) -> InstructionCache:
        """Broadcast a cached batch-1 instruction to B observations."""
        if self.tokens.shape[0] == B:
            return self
        e = lambda t: None if t is None else t.expand(B, *t.shape[1:])
        return InstructionCache(e(self.tokens), e(self.mask), e(self.pooled), e(self.queries))


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """`[B, N, d]`, `[B, N]` -> `[B, d]` mean over real tokens."""
    w = mask.to(x.dtype)[..., None]
    return (x * w).sum(1) / w.sum(1).clamp_min(1.0)


def modality_mean(x: torch.Tensor, mask: torch.Tensor, sizes: list[int]) -> torch.Tensor:
    """`[B, 1 + sum(sizes), d]` slots (a null token, then each present modality's tokens) -> `[B, d]`: the
    mean over the null token and each modality's own mean, every modality present in a sample weighing
    the same. A plain token mean lets a demo video's 32 tokens drown a text's one."""
    means, present = [x[:, 0]], [mask[:, 0]]
    start = 1
    for n in sizes:
        means.append(masked_mean(x[:, start:start + n], mask[:, start:start + n]))
        present.append(mask[:, start:start + n].any(1))
        start += n
    return masked_mean(torch.stack(means, 1), torch.stack(present, 1))


class EmbodiedAlignment(nn.Module):
    """16 learnable queries align the observation with the instruction (paper Eq. 1).

    The paper projects "P_o into the key and P_s into the value", which cannot hold literally (K and V
    must have the same length). Readings (config `alignment`):
      a: queries attend to the instruction, then to the observation (two cross-attentions) — default;
      b: one cross-attention over [instruction; observation] with type embeddings;
      c: keys = observation, values = observation FiLM-modulated by the pooled instruction;
      none: the Table 2 ablation — no queries; each observation token is concatenated with the pooled
        instruction and passed through an MLP; the instruction tokens are appended.
    `forward(obs [B, No, d], obs_mask, cache) -> (memory [B, M, d], memory_mask [B, M])`.
    """

    def __init__(self, cfg: Any2PolicyConfig):
        super().__init__()
        d, self.mode = cfg.d_model, cfg.alignment
        if self.mode != "none":
            self.queries = nn.Parameter(torch.randn(1, cfg.n_queries, d) * 0.02)
            self.obs_stage = CrossBlock(cfg)
        if self.mode == "a":
            self.ins_stage = CrossBlock(cfg)
        elif self.mode == "b":
            self.type_emb = nn.Parameter(torch.zeros(2, d))  # 0 = instruction, 1 = observation
        elif self.mode == "c":
            self.film = zero_linear(d, 2 * d)  # starts as plain attention over the observation
        else:
            self.ln = nn.LayerNorm(2 * d)
            self.mlp = MLP(2 * d, cfg.mlp_ratio * d, d, cfg.dropout)

    def prepare(self, ins: torch.Tensor, ins_mask: torch.Tensor, pooled: torch.Tensor | None = None) -> InstructionCache:
        """`pooled [B, d]`: the instruction as one vector (default: the mean of its real tokens)."""
        cache = InstructionCache(ins, ins_mask, masked_mean(ins, ins_mask) if pooled is None else pooled)
        if self.mode == "a":
            q = self.queries.expand(ins.shape[0], -1, -1)
            cache.queries = self.ins_stage(q, ins, ins_mask)
        return cache

    def forward(self, obs: torch.Tensor, obs_mask: torch.Tensor,
                cache: InstructionCache) -> tuple[torch.Tensor, torch.Tensor]:
        B = obs.shape[0]
        if self.mode == "a":
            h = self.obs_stage(cache.queries, obs, obs_mask)
        elif self.mode == "b":
            ctx = torch.cat([cache.tokens + self.type_emb[0], obs + self.type_emb[1]], 1)
            h = self.obs_stage(self.queries.expand(B, -1, -1), ctx, torch.cat([cache.mask, obs_mask], 1))
        elif self.mode == "c":
            gamma, beta = self.film(cache.pooled)[:, None].chunk(2, dim=-1)  # [B, 1, d] each
            h = self.obs_stage(self.queries.expand(B, -1, -1), obs, obs_mask, values=obs * (1 + gamma) + beta)
        else:
            s = cache.pooled[:, None].expand(-1, obs.shape[1], -1)
            aligned = obs + self.mlp(self.ln(torch.cat([obs, s], -1)))
            return torch.cat([aligned, cache.tokens], 1), torch.cat([obs_mask, cache.mask], 1)
        return h, torch.ones(B, h.shape[1], dtype=torch.bool, device=h.device)


class GoalReadout(nn.Module):
    """Where the instruction's goal is in one observation modality: an instruction-conditioned readout.

    For each of P goal parts (e.g. where the hand ends, where it grasps) one query is built from the
    pooled instruction and attends over the modality's frozen tokens: the 81 grid cells of an image (or of
    a video's current frame) or the 256 point-cloud groups. The keys read what a cell shows and nothing of
    where it is: the tokens are standardised per channel (the same statistics at every cell) and projected
    by the readout's own layer, so "the blue cube" is matched by content wherever it stands. Where it is
    enters the value: an embedding of the cell's row and column (a fixed camera maps a cell to the
    workspace); a point-cloud group's token embeds its centre already. An MLP maps the P readouts to the
    normalised goal vector. Measured on the goal loss alone (image + text, 42 training scenes a family,
    every goal asked on held-out scenes): position-keyed cells fitted the training scenes and found the
    named reach target on 55-59 % of new ones; content keys 78 %.

    The TokenLearner's 8 tokens are weighted sums that do not depend on the instruction, so after them
    "which of three targets" is no longer a position to pick; here the instruction picks the tokens.
    Each observation modality has a readout of its own, trained on its own estimate: in one shared
    softmax over image, video and point-cloud tokens the readout learnt several times slower.

    `forward(tokens [B, N, D] standardised per channel, mask [B, N] or None, pooled [B, d]) -> goal [B, G]`.
    """

    def __init__(self, cfg: Any2PolicyConfig, in_dim: int, grid: bool):
        super().__init__()
        d, P = cfg.d_model, cfg.goal_parts
        self.n_parts, self.n_head = P, cfg.n_head
        self.proj = nn.Linear(in_dim, d)  # its own projection of the frozen tokens
        self.query = MLP(d, d, P * d)  # the pooled instruction -> one query per part
        self.part = nn.Parameter(torch.randn(1, P, d) * 0.02)  # what a part looks for whatever was asked
        self.ln = nn.LayerNorm(d)
        self.key, self.value = nn.Linear(d, d), nn.Linear(d, d)
        self.where = nn.Linear(2, d) if grid else None  # a grid cell's row and column, added to its value
        side = torch.linspace(-1.0, 1.0, 9)
        self.register_buffer("grid_xy", torch.stack(torch.meshgrid(side, side, indexing="ij"), -1).reshape(81, 2),
                             persistent=False)  # [81, 2]: row, column of each cell in [-1, 1]
        self.head = MLP(P * d, d, cfg.goal_dim)
        # PyTorch's default init here, not the policy's std 0.02: the attention logits are a product of two
        # learnt maps (query x key), and from near zero the readout sat at uniform attention for hundreds of steps
        for lin in (self.proj, self.key, self.value, self.query.fc, self.query.proj):
            lin.default_init = True

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None, pooled: torch.Tensor) -> torch.Tensor:
        B, N, _ = tokens.shape
        d = pooled.shape[-1]
        h, P = self.n_head, self.n_parts
        x = self.ln(self.proj(tokens))
        v = self.value(x)
        if self.where is not None:
            v = v + self.where(self.grid_xy)
        q = (self.query(pooled).view(B, P, d) + self.part).view(B, P, h, d // h).transpose(1, 2)  # [B, h, P, d/h]
        k, v = (t.view(B, N, h, d // h).transpose(1, 2) for t in (self.key(x), v))  # [B, h, N, d/h]
        attn_mask = None
        if mask is not None:  # a cloud with no point at all attends everywhere (its estimate is not used)
            real = mask.bool() | ~mask.bool().any(1, keepdim=True)
            attn_mask = real[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # [B, h, P, d/h]
        return self.head(out.transpose(1, 2).reshape(B, P * d))


@dataclass
class GoalEstimate:
    """The goal head's output: `goal [B, G]` (normalised) and, with the grid readout, each observation
    modality's own estimate `per_modality [B, M, G]` with `present [B, M]` (the goal is their mean)."""

    goal: torch.Tensor
    per_modality: torch.Tensor | None = None
    present: torch.Tensor | None = None


# ---------------------------------------------------------------------------------------------------
# the policy


class Any2Policy(nn.Module):
    """Frozen-encoder tokens of any instruction x observation subset -> continuous actions.

    `forward(batch, instruction=None) -> [B, H, A]` *normalised* actions (the BC target space);
    `predict_action(batch, instruction=None) -> [B, H, A]` in the dataset's units.
    """

    def __init__(self, cfg: Any2PolicyConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.tokenizers = nn.ModuleDict({m: ModalityTokens(m, cfg) for m in cfg.observations + cfg.instructions})
        n_tok = {m: t.n_tokens for m, t in self.tokenizers.items()}
        self.obs_slots = SlotSequence(cfg.observations, n_tok, d, separators=True)
        self.ins_slots = SlotSequence(cfg.instructions, n_tok, d, separators=False)
        self.emb_drop = nn.Dropout(cfg.dropout)
        self.fusion = SelfBlock(cfg)
        self.ln_obs = nn.LayerNorm(d)
        self.alignment = EmbodiedAlignment(cfg)
        # the input rollout sequence: [history action, state (state_token), H action queries]
        self.history = MLP(cfg.action_dim, d, d) if cfg.history_action else None
        self.no_prev_action = nn.Parameter(torch.zeros(1, 1, d))
        # the state token of the rollout: an MLP over the state's observation token (shared projection)
        self.state_in = MLP(d, d, d) if cfg.state_token and "state" in cfg.observations else None
        # (and a learned token where a sample has no state); neither exists without the option, so a
        # checkpoint saved before it loads with exactly its own parameters
        self.no_state = nn.Parameter(torch.zeros(1, 1, d)) if self.state_in is not None else None
        # the goal token of the rollout (`goal_token`): an MLP over the goal head's detached prediction and,
        # with `goal_state_index`, its offset from the robot's own state (goal - hand: what a controller needs)
        # (only with a goal head: `goal_dim` > 0, which training sets from the data when aux.goal_weight > 0)
        goal_in_dim = cfg.goal_dim * (2 if cfg.goal_state_index else 1)
        self.goal_in = MLP(goal_in_dim, d, d) if cfg.goal_token and cfg.goal_dim else None
        # the goal controller (`goal_controller`): an MLP from the state and what the goal token reads straight
        # to the action chunk, added to the transformer's
        self.controller = MLP(cfg.state_dim + goal_in_dim, d, cfg.chunk_size * cfg.action_dim) \
            if self.goal_in is not None and cfg.goal_controller and "state" in cfg.observations else None
        self.action_queries = nn.Parameter(torch.zeros(1, cfg.chunk_size, d))
        # rollout tokens before the action queries: history action, state (state_token), goal (goal_token)
        self.n_context = 1 + int(self.state_in is not None) + int(self.goal_in is not None)
        self.rollout_pos = nn.Parameter(torch.zeros(1, self.n_context + cfg.chunk_size, d))
        self.blocks = nn.ModuleList(PolicyBlock(cfg) for _ in range(cfg.n_layer))
        # residual links from the input rollout sequence into every layer (zero at init: plain stack)
        self.rollout_gate = nn.Parameter(torch.zeros(cfg.n_layer))
        self.ln_f = nn.LayerNorm(d)
        self.head = MLP(d, d, cfg.action_dim)
        # the goal head: an instruction-conditioned readout of each observation modality's grid (`goal_readout:
        # grid`), or an MLP over the mean aligned memory (`memory`) -> normalised goal vector (goal_dim)
        grid = bool(cfg.goal_dim) and cfg.goal_readout == "grid"
        self.goal_readouts = nn.ModuleDict({m: GoalReadout(cfg, int(cfg.feature_dims[ENCODER_OF[m]]), grid=m != "pointcloud")
                                            for m in cfg.observations if m in GRIDS}) if grid else None
        self.goal_head = MLP(d, d, cfg.goal_dim) if cfg.goal_dim and not grid else None
        for name, n in (("action", cfg.action_dim), ("state", cfg.state_dim), ("goal", cfg.goal_dim)):
            if not n:  # no goal head: no goal buffers (older checkpoints load unchanged)
                continue
            self.register_buffer(f"{name}_mean", torch.zeros(n))
            self.register_buffer(f"{name}_std", torch.ones(n))
        # Frozen-feature statistics per encoder (identity until set_feature_stats): [81, D] for image
        # tokens (per grid position), [D] for the others.
        for enc in self.feature_encoders():
            shape = (81, int(cfg.feature_dims[enc])) if enc == "image" else (int(cfg.feature_dims[enc]),)
            self.register_buffer(f"feat_{enc}_mean", torch.zeros(shape))
            self.register_buffer(f"feat_{enc}_std", torch.ones(shape))
        # per-channel statistics of the encoders the goal readouts read (pooled over grid positions)
        for enc in sorted({ENCODER_OF[m] for m in (self.goal_readouts or {})}):
            self.register_buffer(f"chan_{enc}_mean", torch.zeros(int(cfg.feature_dims[enc])))
            self.register_buffer(f"chan_{enc}_std", torch.ones(int(cfg.feature_dims[enc])))
        self.apply(self._init_weights)
        for p in (self.obs_slots.pos_emb, self.ins_slots.pos_emb, self.action_queries, self.rollout_pos):
            nn.init.normal_(p, std=0.02)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear) and not getattr(m, "zero_init", False) and not getattr(m, "default_init", False):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    # -- normalisation (stats from meta/stats.json, saved with the weights) -------------------------
    def set_stats(self, action_mean, action_std, state_mean=None, state_std=None, goal_mean=None, goal_std=None) -> None:
        """Per-dimension mean / std; a constant dimension (std ~ 0) keeps std 1 (it normalises to 0).

        State stats are ignored by a policy without a state input: its state buffers keep their
        configured size whatever the dataset's state is."""
        if "state" not in self.cfg.observations:
            state_mean = state_std = None
        if not self.cfg.goal_dim:
            goal_mean = goal_std = None
        for name, mean, std in (("action", action_mean, action_std), ("state", state_mean, state_std),
                                ("goal", goal_mean, goal_std)):
            if mean is None:
                continue
            std = torch.as_tensor(std, dtype=torch.float32).flatten()
            getattr(self, f"{name}_mean").copy_(torch.as_tensor(mean, dtype=torch.float32).flatten())
            getattr(self, f"{name}_std").copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def normalize_input(self, m: str, x: torch.Tensor) -> torch.Tensor:
        """What modality `m`'s projection reads: the state standardised with the dataset's statistics,
        frozen tokens with their encoder's (`normalize_features`; [.., 81, D] / [.., N, D] against
        [81, D] / [D] stats), the rest as it is. Auxiliary objectives that reuse the projections call it
        too, so they train them on the inputs the policy gives them."""
        if m == "state":
            return (x - self.state_mean) / self.state_std
        if self.cfg.normalize_features and m in ENCODER_OF:
            enc = ENCODER_OF[m]
            return (x - getattr(self, f"feat_{enc}_mean")) / getattr(self, f"feat_{enc}_std")
        return x

    def _channel_standardised(self, m: str, x: torch.Tensor) -> torch.Tensor:
        """Frozen tokens `[B, N, D]` standardised with their encoder's per-channel statistics (the goal
        readout's input: one scale at every grid cell, unlike `normalize_input`'s per-position one)."""
        enc = ENCODER_OF[m]
        if not self.cfg.normalize_features:
            return x
        return (x - getattr(self, f"chan_{enc}_mean")) / getattr(self, f"chan_{enc}_std")

    def feature_encoders(self) -> list[str]:
        """The frozen encoders whose tokens this policy reads (image serves video, goal and demo too)."""
        return sorted({ENCODER_OF[m] for m in self.cfg.observations + self.cfg.instructions if m in ENCODER_OF})

    def set_feature_stats(self, stats: Mapping[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        """`{encoder: (mean, std)}` of its tokens over training samples (see `feature_stats`).

        The std gets a tenth of its mean over entries added to it, so a position that never changes (the
        table) is not amplified from codec noise into a signal (every standardised feature therefore has
        a variance somewhat below 1).
        """
        for enc, (mean, std) in stats.items():
            buf_mean, buf_std = getattr(self, f"feat_{enc}_mean"), getattr(self, f"feat_{enc}_std")
            std = torch.as_tensor(std, dtype=torch.float32).reshape(buf_std.shape)
            mean = torch.as_tensor(mean, dtype=torch.float32).reshape(buf_mean.shape)
            if hasattr(self, f"chan_{enc}_mean"):  # pooled over the 81 positions (equal counts per position)
                pooled = mean.mean(0) if mean.dim() == 2 else mean
                var = (std.square() + (mean - pooled).square()).mean(0) if mean.dim() == 2 else std.square()
                getattr(self, f"chan_{enc}_mean").copy_(pooled)
                getattr(self, f"chan_{enc}_std").copy_(var.sqrt() + 0.1 * var.sqrt().mean())
            buf_mean.copy_(mean)
            if float(std.mean()) < 1e-6:
                # tokens that never changed in training (one task text in a single-task dataset): centred,
                # not scaled - a floor of 1e-7 multiplied any other instruction at inference by 1e7
                buf_std.fill_(1.0)
            else:
                buf_std.copy_(std + 0.1 * std.mean())

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.action_mean) / self.action_std

    def unnormalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std + self.action_mean

    def normalize_goal(self, g: torch.Tensor) -> torch.Tensor:
        return (g - self.goal_mean) / self.goal_std

    # -- which modalities each sample has -------------------------------------------------------------
    def presence(self, batch: Mapping[str, torch.Tensor], modalities: tuple[str, ...], B: int,
                 device: torch.device) -> dict[str, torch.Tensor]:
        """`{m: [B] bool}` for the modalities in the batch; in training `modality_sampling: subset` keeps a
        random subset of each group (instructions; non-state observations) per sample.

        At least one modality of the group survives per sample (when the sample had one to begin with):
        train as you infer, never on an empty instruction. The state is always kept.
        """
        present = {}
        for m in modalities:
            if batch_key(m) not in batch:
                continue
            p = torch.ones(B, dtype=torch.bool, device=device)
            if m in MASK_KEY and MASK_KEY[m] in batch:
                p = p & batch[MASK_KEY[m]].bool().any(-1)
            if f"{batch_key(m)}_present" in batch:  # e.g. ins.audio_present: the task has no speech
                p = p & batch[f"{batch_key(m)}_present"].bool().to(device).reshape(B)
            present[m] = p
        droppable = [m for m in present if m != "state"]
        if self.training and self.cfg.modality_sampling == "subset" and droppable:
            P = torch.stack([present[m] for m in droppable], 1)  # [B, M]
            # k ~ U{1..n} per sample, then the k modalities with the smallest random keys among those present
            r = torch.rand(P.shape, device=device).masked_fill(~P, 2.0)
            rank = r.argsort(1).argsort(1)  # [B, M]: 0 = smallest key
            k = (torch.rand(B, device=device) * P.sum(1)).floor().long() + 1
            K = P & (rank < k[:, None])
            present.update({m: K[:, i] for i, m in enumerate(droppable)})
        return present

    def _tokens(self, batch, modalities, B, device):
        """`(parts, spatial)`: `parts[m] = (tokens [B, n, d], valid [B, n], present [B])` of each modality in the
        batch; `spatial[m] = (frozen tokens [B, N, D], mask [B, N] or None, present [B])` of the observation
        modalities with a grid (`GRIDS`: the goal readout's input; a video's current frame)."""
        parts, spatial = {}, {}
        for m, present in self.presence(batch, modalities, B, device).items():
            if not bool(present.any()):
                continue  # no sample of the batch has it: leave it out, as if it were not in the batch
            x, mask = batch[batch_key(m)], batch.get(MASK_KEY.get(m, ""))
            # Only the samples that keep the modality are normalised and tokenised; the others' slots are
            # masked out anyway. Subset sampling keeps ~2/3 of the samples per modality, so this saves
            # about a third of the projection + TokenLearner work, which dominates a training step.
            idx = None if bool(present.all()) else present.nonzero().squeeze(1)
            if idx is not None:
                x, mask = x[idx], None if mask is None else mask[idx]
            if m in GRIDS:  # the goal readout's input: the frozen tokens themselves (a video's current frame)
                raw = batch[batch_key(m)]
                spatial[m] = (raw[:, -1] if m == "video" else raw, batch.get(MASK_KEY[m]) if m == "pointcloud" else None,
                              present)
            tok, valid = self.tokenizers[m](self.normalize_input(m, x), mask)
            if idx is not None:  # back to the whole batch: zero tokens, invalid, for the samples without it
                tok = tok.new_zeros(B, *tok.shape[1:]).index_copy(0, idx, tok)
                valid = valid.new_zeros(B, valid.shape[1]).index_copy(0, idx, valid)
            parts[m] = (tok, valid, present)
        return parts, spatial

    @staticmethod
    def _batch_size(batch: Mapping[str, torch.Tensor]) -> tuple[int, torch.device]:
        for k, v in batch.items():
            if torch.is_tensor(v) and (k.startswith(("obs.", "ins.")) or k == "prev_action"):
                return v.shape[0], v.device
        raise ValueError("the batch holds no obs.* / ins.* tensor")

    # -- the three stages ---------------------------------------------------------------------------
    def encode_instruction(self, batch: Mapping[str, torch.Tensor]) -> InstructionCache:
        """Instruction tokens -> the cache the alignment reuses at every control step."""
        B, device = self._batch_size(batch)
        parts = self._tokens(batch, self.cfg.instructions, B, device)[0]
        x, mask = self.ins_slots(parts, B, device)
        x = self.emb_drop(x)
        return self.alignment.prepare(x, mask, modality_mean(x, mask, [parts[m][0].shape[1] for m in
                                                                        self.cfg.instructions if m in parts]))

    def encode_observation(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Observation tokens -> fused `[B, No, d]` + mask `[B, No]` (one transformer block)."""
        obs, mask, _, _ = self._encode_observation(batch)
        return obs, mask

    def _encode_observation(self, batch):
        """`encode_observation` + the per-modality tokens it fused (the rollout's state token reads them) and
        the spatial tokens (the goal readout's): `(fused, mask, parts, spatial)`."""
        B, device = self._batch_size(batch)
        parts, spatial = self._tokens(batch, self.cfg.observations, B, device)
        x, mask = self.obs_slots(parts, B, device)
        return self.ln_obs(self.fusion(self.emb_drop(x), mask)), mask, parts, spatial

    def _state_token(self, parts, B: int) -> torch.Tensor:
        """`[B, 1, d]`: MLP of the state's observation token, or a learned token where the state is absent."""
        if "state" not in parts:
            return self.no_state.expand(B, 1, -1)
        tok, _, present = parts["state"]
        return torch.where(present.view(B, 1, 1), self.state_in(tok), self.no_state)

    def forward(self, batch: Mapping[str, torch.Tensor], instruction: InstructionCache | None = None) -> torch.Tensor:
        return self.forward_with_goal(batch, instruction)[0]

    def forward_with_goal(self, batch: Mapping[str, torch.Tensor], instruction: InstructionCache | None = None,
                          with_estimate: bool = False, goal_filter=None) -> tuple[torch.Tensor, Any]:
        """`(actions [B, H, A], goal [B, G] or None)`, both normalised; goal from the `goal_dim` head
        (`with_estimate`: the whole `GoalEstimate` instead, each modality's estimate included).
        `goal_filter`: a callable `[B, G] -> [B, G]` applied to the head's estimate before the goal token and
        controller read it (the control loop's running mean over an episode, `goal_filter: mean`)."""
        B, device = self._batch_size(batch)
        memory, memory_mask, parts, spatial, cache = self._memory(batch, instruction)
        # the rollout sequence: one history-action token, the state token (`state_token`), the goal token
        # (`goal_token`), H action queries
        first = self.no_prev_action.expand(B, 1, -1)
        if self.history is not None and "prev_action" in batch:
            h = self.history(self.normalize_action(batch["prev_action"]))[:, None]  # [B, 1, d]
            valid = batch.get("prev_action_valid", torch.ones(B, dtype=torch.bool, device=device))
            first = torch.where(valid.bool().view(B, 1, 1), h, first)
        context = [first]
        if self.state_in is not None:
            context.append(self._state_token(parts, B))
        estimate = self._goal(memory, memory_mask, spatial, cache)
        goal = None if estimate is None else estimate.goal
        read = goal if goal_filter is None or goal is None else goal_filter(goal)
        goal_input = self._goal_token_input(read, batch) if self.goal_in is not None else None
        if goal_input is not None:
            context.append(self.goal_in(goal_input)[:, None])  # [B, 1, d]
        x0 = torch.cat([*context, self.action_queries.expand(B, -1, -1)], 1) + self.rollout_pos  # [B, C+H, d]
        x = x0
        for gate, block in zip(self.rollout_gate, self.blocks):
            x = block(x, memory, memory_mask) + gate * x0
        actions = self.head(self.ln_f(x[:, self.n_context:]))  # [B, H, A]
        if self.controller is not None:
            state = self.normalize_input("state", batch["obs.state"]) if "obs.state" in batch else \
                goal_input.new_zeros(B, self.cfg.state_dim)
            control = self.controller(torch.cat([state, goal_input], -1)).view_as(actions)  # [B, H, A]
            actions = actions + control
        return (actions, estimate) if with_estimate else (actions, goal)

    def _goal_token_input(self, goal: torch.Tensor, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """What the goal token reads: the head's detached prediction `[B, G]`, or in training
        (`goal_token_teacher` of the samples) the recorded goal; with `goal_state_index` followed by its
        offset from the robot state `[B, G]` ((goal - state[index]) / goal std, e.g. target minus hand)."""
        goal = goal.detach()
        p = self.cfg.goal_token_teacher
        if self.training and p > 0 and "goal" in batch:
            label = self.normalize_goal(batch["goal"].to(goal))
            pick = torch.rand(goal.shape[0], 1, device=goal.device) < p  # [B, 1]
            goal = torch.where(pick, label, goal)
        index = self.cfg.goal_state_index
        if not index:
            return goal
        if "obs.state" in batch:
            here = batch["obs.state"].to(goal)[:, list(index)]  # [B, G] in the goal's units
            offset = (goal * self.goal_std + self.goal_mean - here) / self.goal_std
        else:
            offset = torch.zeros_like(goal)
        return torch.cat([goal, offset], -1)

    def _memory(self, batch, instruction: InstructionCache | None = None):
        """`(memory [B, M, d], memory_mask [B, M], per-modality observation tokens, spatial tokens, the
        instruction cache)`: the observation fused and aligned with the instruction (encoded from `batch`
        unless given)."""
        B, _ = self._batch_size(batch)
        obs, obs_mask, parts, spatial = self._encode_observation(batch)
        cache = (instruction or self.encode_instruction(batch)).expand(B)
        return (*self.alignment(obs, obs_mask, cache), parts, spatial, cache)

    def goal(self, batch: Mapping[str, torch.Tensor], instruction: InstructionCache | None = None) -> torch.Tensor | None:
        """The goal head's normalised prediction `[B, G]` (None without a head), without the actions' cost."""
        memory, mask, _, spatial, cache = self._memory(batch, instruction)
        estimate = self._goal(memory, mask, spatial, cache)
        return None if estimate is None else estimate.goal

    def _goal(self, memory: torch.Tensor, mask: torch.Tensor, spatial, cache: InstructionCache) -> GoalEstimate | None:
        """The goal head's normalised estimate: the mean of each present observation modality's grid
        readout (`goal_readout: grid`), or from the mean aligned memory (`memory`); None without a head."""
        if self.goal_readouts is not None:
            mods = [m for m in self.goal_readouts if m in spatial]
            if not mods:  # no spatial modality in the batch at all: nothing to read (the state alone)
                B = memory.shape[0]
                return GoalEstimate(memory.new_zeros(B, self.cfg.goal_dim))
            per = torch.stack([self.goal_readouts[m](self._channel_standardised(m, spatial[m][0]), spatial[m][1],
                                                     cache.pooled) for m in mods], 1)
            present = torch.stack([spatial[m][2].bool() for m in mods], 1)  # [B, M]
            w = present.to(per.dtype)[..., None]
            goal = (per * w).sum(1) / w.sum(1).clamp_min(1.0)  # [B, G]
            return GoalEstimate(goal, per, present)
        if self.goal_head is None:
            return None
        return GoalEstimate(self.goal_head(masked_mean(memory, mask)))

    @torch.no_grad()
    def predict_action(self, batch: Mapping[str, torch.Tensor], instruction: InstructionCache | None = None,
                       goal_filter=None) -> torch.Tensor:
        """Actions `[B, H, A]` in the dataset's units (`goal_filter`: see `forward_with_goal`)."""
        return self.unnormalize_action(self.forward_with_goal(batch, instruction, goal_filter=goal_filter)[0])

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # -- export: `pretrained_model/{config.json, model.safetensors}` ----------------------------------
    def save_pretrained(self, directory: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
        """Write config.json (policy config + `extra`, e.g. encoder and sample configs) and the weights
        (stats buffers included) atomically as one folder."""
        from safetensors.torch import save_file

        from any2policy.common.io import atomic_dir

        directory = Path(directory)
        with atomic_dir(directory) as tmp:
            cfg = {"type": "any2policy", "policy": dataclasses.asdict(self.cfg), **dict(extra or {})}
            (tmp / "config.json").write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")
            save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()},
                      str(tmp / "model.safetensors"))
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> tuple[Any2Policy, dict[str, Any]]:
        """(model in eval mode, the config.json dict) from a `save_pretrained` folder; never unpickles."""
        from safetensors.torch import load_file

        from any2policy.common.config import from_dict
        from any2policy.common.errors import MissingCheckpoint

        directory = Path(directory)
        if not (directory / "config.json").is_file() or not (directory / "model.safetensors").is_file():
            raise MissingCheckpoint(f"{directory}: no config.json + model.safetensors (an exported pretrained_model/)")
        meta = json.loads((directory / "config.json").read_text())
        model = cls(from_dict(Any2PolicyConfig, meta["policy"], where=f"{directory}/config.json:policy"))
        try:
            missing, unexpected = model.load_state_dict(load_file(str(directory / "model.safetensors")), strict=False)
        except RuntimeError as e:  # a tensor of another shape than its config.json builds
            shapes = [line.strip() for line in str(e).splitlines() if "size mismatch" in line]
            raise MissingCheckpoint(f"{directory}/model.safetensors does not match its config.json: "
                                    f"{'; '.join(shapes[:3]) or e}") from None
        if missing or unexpected:
            raise MissingCheckpoint(f"{directory}/model.safetensors does not match its config.json: "
                                    f"missing {missing[:5]}, unexpected {unexpected[:5]}")
        return model.eval(), meta

    def fusion_tokens(self) -> int:
        """Slots of the fused observation sequence: null + one separator per modality + tokens (the
        paper's 8 + 8 + 16 with video_tokens_per: clip; 8 per frame by default)."""
        return self.obs_slots.n_slots


def fusion_flops(n_tokens: int, d: int, mlp_ratio: int = 4) -> int:
    """Multiply-adds x 2 of one self-attention + FFN block over n tokens (projections, scores, FFN)."""
    proj = 4 * n_tokens * d * d
    scores = 2 * n_tokens * n_tokens * d
    ffn = 2 * n_tokens * d * mlp_ratio * d
    return 2 * (proj + scores + ffn)
