"""`Any2PolicyConfig` for lerobot: the architecture fields of `any2policy.policy.Any2PolicyConfig` that a
plain lerobot dataset can feed (one camera, robot state, the `task` text), plus lerobot's training presets."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig


@PreTrainedConfig.register_subclass("any2policy")
@dataclass
class Any2PolicyConfig(PreTrainedConfig):
    """Any2Policy (image + state observation, text instruction from lerobot's `task`) as a lerobot policy."""

    encoders: str = "builtin"  # any2policy encoder preset name or YAML path (frozen; tokens computed on the fly)
    image_key: str | None = None  # camera feature to use; None = the first non-depth visual input
    use_state: bool = True  # robot state as an observation token (ablatable)
    use_task_text: bool = True  # the `task` string as the text instruction
    d_model: int = 256  # token width after the learnable projections
    n_head: int = 8  # attention heads
    n_layer: int = 4  # L: policy transformer blocks
    dropout: float = 0.1  # attention / FFN dropout
    alignment: str = "a"  # embodied alignment reading: a | b | c | none (see docs/policy.md)
    n_queries: int = 16  # alignment queries (paper: 16)
    image_tokens: int = 8  # TokenLearner outputs per image (paper: 8)
    chunk_size: int = 1  # H predicted actions per step (1 = the paper)
    history_action: bool = True  # the paper's history-action token (the previous action)
    image_grid_token: int = 0  # + 1 image token reading the flattened 9x9 grid, k channels a cell (0 = off)
    n_action_steps: int = 1  # actions of each chunk executed before predicting again
    # which modalities a training sample keeps (any2policy's `policy.modality_sampling`): subset | none
    modality_sampling: str = "subset"
    # Frozen tokens are standardised per encoder, as `any2policy train` does from its cache: here from
    # the first `stats_samples` training samples (a running estimate until then, fixed after; saved).
    stats_samples: int = 512
    # Optimiser: the paper's real-robot recipe (AdamW 3e-5, wd 1e-6, grad clip 1.0, 2 % warm-up).
    optimizer_lr: float = 3e-5  # peak learning rate
    optimizer_weight_decay: float = 1e-6  # AdamW weight decay
    optimizer_grad_clip_norm: float = 1.0  # global grad-norm clip
    scheduler_warmup_frac: float = 0.02  # warm-up fraction of the decay steps
    scheduler_decay_steps: int = 100_000  # steps over which the lr decays (set to --steps)
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY,  # the frozen image encoder does its own preprocessing
        "STATE": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MEAN_STD,  # BC MSE on per-dimension normalised actions
    })

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.alignment not in ("a", "b", "c", "none"):
            raise ValueError(f"policy.alignment: {self.alignment!r} is not one of a, b, c, none")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"n_action_steps {self.n_action_steps} must be in [1, chunk_size={self.chunk_size}]")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay,
                           grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        # lerobot has no linear-decay scheduler; cosine with the paper's 2 % warm-up is the closest preset.
        warmup = max(1, int(self.scheduler_warmup_frac * self.scheduler_decay_steps))
        return CosineDecayWithWarmupSchedulerConfig(peak_lr=self.optimizer_lr, decay_lr=self.optimizer_lr * 0.01,
                                                    num_warmup_steps=warmup, num_decay_steps=self.scheduler_decay_steps)

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError("any2policy needs at least one camera (an image/video feature) in the dataset")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        # -1 is the previous action (the history-action token); its pad flag marks t = 0.
        return list(range(-1, self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
