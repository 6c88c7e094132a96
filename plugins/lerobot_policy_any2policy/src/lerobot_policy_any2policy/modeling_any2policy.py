"""`Any2PolicyPolicy`: lerobot's PreTrainedPolicy interface over `any2policy.policy.Any2Policy`.

A lerobot batch (one camera `[B, 3, H, W]` float 0..1, `observation.state` normalised by the
processor, `task` strings, `action [B, 1+H, A]` with the previous action first) is turned into
Any2Policy tokens on the fly by the frozen any2policy encoders, then trained with the same BC loss as
`any2policy train`. Actions are normalised by lerobot's processor, so the inner model's own action /
state statistics stay at identity. The frozen tokens' statistics, which `any2policy train` takes from
its feature cache before the first step, are gathered here from the first `stats_samples` training
samples: lerobot's loop has no pass over the data before training.
"""

from __future__ import annotations

from collections import deque

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from any2policy.encoders import create_encoders
from any2policy.objectives.bc import bc_loss
from any2policy.policy import Any2Policy
from any2policy.policy.configuration_any2policy import Any2PolicyConfig as CoreConfig
from any2policy.policy.modeling_any2policy import FeatureMoments, feature_moments
from lerobot_policy_any2policy.configuration_any2policy import Any2PolicyConfig

STATE = "observation.state"


class Any2PolicyPolicy(PreTrainedPolicy):
    config_class = Any2PolicyConfig
    name = "any2policy"

    def __init__(self, config: Any2PolicyConfig, dataset_stats=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        cams = [k for k in config.image_features if not k.endswith("_depth")]
        self.image_key = config.image_key or (cams or list(config.image_features))[0]
        self.use_state = config.use_state and STATE in config.input_features
        # Keep only what the model reads, so lerobot's normaliser never touches point clouds or masks.
        keep = {self.image_key} | ({STATE} if self.use_state else set())
        config.input_features = {k: v for k, v in config.input_features.items() if k in keep}
        encoders = create_encoders(config.encoders)
        self._encoders = [encoders]  # frozen and seeded: kept out of the state dict (and of the optimiser)
        core = CoreConfig(
            observations=("image", "state") if self.use_state else ("image",),
            instructions=("text",) if config.use_task_text else (),
            feature_dims=encoders.dims,
            state_dim=config.input_features[STATE].shape[0] if self.use_state else 1,
            action_dim=config.output_features["action"].shape[0],
            d_model=config.d_model, n_head=config.n_head, n_layer=config.n_layer, dropout=config.dropout,
            alignment=config.alignment, n_queries=config.n_queries, image_tokens=config.image_tokens,
            chunk_size=config.chunk_size, history_action=config.history_action,
            image_grid_token=config.image_grid_token, modality_sampling=config.modality_sampling)
        self.model = Any2Policy(core)
        # training samples whose tokens set the standardisation so far (saved: a finished estimate is
        # not redone on resume; one cut short by a resume is gathered again from the start)
        self.register_buffer("feature_stats_seen", torch.zeros((), dtype=torch.long))
        self._moments: dict[str, FeatureMoments] = {}
        self._text_cache: dict[str, Tensor] = {}
        self.reset()

    # -- lerobot batch -> any2policy tokens ---------------------------------------------------------
    @property
    def encoders(self):
        return self._encoders[0]

    def _tokens(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        img = batch[self.image_key]  # [B, 3, H, W] float in [0, 1]
        device = img.device
        u8 = (img.detach().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu()
        out = {"obs.image": self.encoders.encode_image(u8).to(device)}  # [B, 81, D_img]
        if self.use_state:
            out["obs.state"] = batch[STATE]
        if self.config.use_task_text and "task" in batch:
            tasks = [batch["task"]] if isinstance(batch["task"], str) else list(batch["task"])
            for t in set(tasks) - set(self._text_cache):  # each instruction encoded once
                self._text_cache[t] = self.encoders.encode_text([t])[0]
            out["ins.text"] = torch.stack([self._text_cache[t] for t in tasks]).to(device)  # [B, 1, D_txt]
        return out

    # -- training -----------------------------------------------------------------------------------
    def get_optim_params(self) -> dict:
        return self.model.parameters()

    def _gather_feature_stats(self, tokens: dict[str, Tensor]) -> None:
        """Running token statistics over the first `stats_samples` training samples, then fixed.

        Without them the projections read raw encoder outputs (identity statistics) where `any2policy
        train` gives them standardised ones: the same policy trained two ways saw different inputs."""
        if not self.training or not self.model.cfg.normalize_features or \
                int(self.feature_stats_seen) >= self.config.stats_samples:
            return
        if not self._moments:  # a fresh start, or a resume cut short: its sums were not saved
            self.feature_stats_seen.zero_()
        for enc, m in feature_moments(tokens, self.model.cfg.observations + self.model.cfg.instructions).items():
            self._moments[enc] = self._moments[enc] + m if enc in self._moments else m
        self.feature_stats_seen += len(tokens["obs.image"])
        self.model.set_feature_stats({e: m.mean_std() for e, m in self._moments.items() if m.n > 1})

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # A checkpoint from before the plugin standardised tokens was trained on raw ones: it loads with its
        # (identity) statistics kept and nothing gathered, instead of switching inputs mid-training.
        if prefix + "feature_stats_seen" not in state_dict:
            self.feature_stats_seen.fill_(self.config.stats_samples)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        act, pad = batch["action"], batch["action_is_pad"]  # [B, 1+H, A], [B, 1+H]
        tokens = self._tokens(batch)
        self._gather_feature_stats(tokens)
        sample = {**tokens, "prev_action": act[:, 0], "prev_action_valid": ~pad[:, 0],
                  "action": act[:, 1:], "action_is_pad": pad[:, 1:]}
        loss, metrics = bc_loss(self.model, sample)
        return loss, {k: float(v) for k, v in metrics.items() if k != "loss"}

    # -- acting -------------------------------------------------------------------------------------
    def reset(self) -> None:
        self._prev_action: Tensor | None = None
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """`[B, H, A]` normalised actions (lerobot's post-processor unnormalises)."""
        tokens = self._tokens(batch)
        B, device = tokens["obs.image"].shape[0], tokens["obs.image"].device
        A = self.model.cfg.action_dim
        prev = self._prev_action if self._prev_action is not None else torch.zeros(B, A, device=device)
        tokens["prev_action"] = prev
        tokens["prev_action_valid"] = torch.full((B,), self._prev_action is not None, device=device)
        return self.model(tokens)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))  # n_action_steps x [B, A]
        action = self._queue.popleft()
        self._prev_action = action
        return action
