"""`Any2PolicyConfig`: every architectural choice of the Any2Policy policy.

The paper (Any2Policy, Sec. 3.1-3.2) fixes the token budgets (TokenLearner: image -> 8, video -> 8,
point cloud -> 16, 8+8+16 = 32 fused observation tokens; ours add a separator per modality and a null
token, 36 slots, and by default 8 per video frame instead of 8 per clip: docs/policy.md), one fusion block,
16 learnable alignment queries, and an L-block policy transformer with a history-action token. What
it leaves open (docs/policy.md, "Choices") is a field here. The defaults are the recipe that works best
as measured on the simulated suite (a CPU-sized model with action chunks and the instruction-conditioned
goal readout); the paper's own layout is the bundled preset `any2policy/presets/paper.yaml`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from any2policy.common.errors import ConfigError

OBSERVATIONS = ("image", "video", "pointcloud", "state")
INSTRUCTIONS = ("text", "audio", "image_goal", "video_demo")
# Which frozen encoder (contract §5) produces each modality's tokens.
ENCODER_OF = {"image": "image", "video": "image", "pointcloud": "pointcloud", "text": "text", "audio": "audio",
              "image_goal": "image", "video_demo": "image"}
ALIGNMENTS = ("a", "b", "c", "none")
GOAL_FILTERS = ("step", "mean")  # goal_filter: what the goal token reads over an episode at inference


@dataclass
class Any2PolicyConfig:
    """Architecture of one Any2Policy model. Shapes: B batch, t video frames, d = `d_model`."""

    # -- inputs -----------------------------------------------------------------------------------
    observations: tuple[str, ...] = ("image", "video", "pointcloud", "state")  # observation modalities it reads
    #                       (training keeps those the dataset has)
    instructions: tuple[str, ...] = ("text", "audio", "image_goal", "video_demo")  # instruction modalities it reads
    feature_dims: dict[str, int] = field(default_factory=lambda: {"image": 128, "pointcloud": 128, "text": 256,
                                                                  "audio": 256})  # frozen-encoder token widths
    state_dim: int = 4  # robot state (proprioception) size S
    action_dim: int = 4  # action size A
    video_frames: int = 2  # t: observation video window (current frame and t-1 past frames)
    demo_frames: int = 4  # t_d: frames of an instruction demo video
    # -- model size -------------------------------------------------------------------------------
    d_model: int = 128  # width of every token after the learnable projections (paper: 256)
    n_head: int = 4  # attention heads everywhere
    n_layer: int = 2  # L: policy transformer blocks
    mlp_ratio: int = 4  # FFN hidden = mlp_ratio * d_model
    dropout: float = 0.1  # attention / FFN / embedding dropout
    # -- TokenLearner v1.1 (RT-1) -----------------------------------------------------------------
    image_tokens: int = 8  # TokenLearner outputs per image (paper: 8)
    video_tokens: int = 8  # TokenLearner outputs per video frame or per clip (paper: 8)
    pointcloud_tokens: int = 16  # TokenLearner outputs per point cloud (paper: 16)
    video_tokens_per: str = "frame"  # frame: 8 per frame, time folded into batch (RT-1) | clip: 8 per whole clip
    tokenlearner_hidden: int = 64  # hidden width of TokenLearner's attention MLP
    use_tokenlearner: bool = True  # False feeds all 81 / 256 tokens to fusion (cost comparison only)
    # -- embodied alignment -----------------------------------------------------------------------
    alignment: str = "a"  # a: queries attend instruction then observation | b: one attention over [ins; obs]
    #                       with type embeddings | c: keys = obs, values = obs FiLM-modulated by pooled ins
    #                       | none: Table 2 ablation, concatenation + MLP alignment
    n_queries: int = 16  # learnable alignment queries (paper: 16)
    # -- policy -----------------------------------------------------------------------------------
    # One history-action token from the previous action (VIMA; the paper's). Off by default: on the noisy
    # teleop data (pauses, corrections) a policy with it learnt to repeat its own previous action and
    # stalled in closed loop, the copycat failure of behaviour cloning (docs/policy.md).
    history_action: bool = False
    chunk_size: int = 8  # H future actions predicted per step (ACT-style targets; 1 = the paper's single action)
    # The robot state also enters the policy transformer directly, as one more rollout token beside the
    # history action (as ACT feeds its decoder the proprioception). Without it the state reaches the action
    # head only through the fusion block and the alignment queries' attention.
    state_token: bool = True
    # ACT's temporal ensembling at inference (chunk_size > 1): the executed action is the weighted mean
    # of every chunk's prediction for this step, weight exp(-coeff * i), i = 0 the oldest prediction.
    # None executes the first action of the newest chunk (receding horizon).
    temporal_ensemble_coeff: float | None = None
    # An auxiliary head reading the aligned memory (the alignment queries' outputs, pooled) to predict an
    # episode-level goal vector of this size, e.g. the asked target's xyz (train `aux.goal_weight`). It
    # is a training signal only: actions never read it. Where the scene alone cannot tell the goal, its
    # loss can only fall by tying what was asked to where that is in the observation. 0 = no head.
    goal_dim: int = 0
    # What the goal head reads: "grid" = the instruction-conditioned readout of each observation's grid
    # before the TokenLearner (`GoalReadout`: one query per goal part, built from the instruction, picks
    # the cells), or "memory" = the mean of the alignment memory.
    goal_readout: str = "grid"
    goal_parts: int = 1  # located parts in the goal vector (goal_dim / goal_parts values each), one query each
    # For each goal value, the robot-state index it is measured in (a hindsight goal is the hand's position:
    # ee x, y, z), so the goal token also reads goal - state, the offset a controller acts on. () = none.
    goal_state_index: tuple[int, ...] = ()
    # Beside the transformer, an MLP from the robot state and what the goal token reads (goal, goal - hand)
    # straight to the action chunk, the two summed. Given the goal a demonstration of the same push scene
    # ends at, a policy with the goal token alone went straight to the pad, past the puck (0/12), while an
    # MLP on the same inputs and nothing else pushed the puck in 17 of 24 new scenes.
    goal_controller: bool = True
    # The goal head's prediction (detached: BC never moves it) joins the rollout sequence as one more
    # token, so the action head can read where the asked target is from the head trained to find it
    # (with `aux.goal_relabel`, by reading the instruction). Needs the goal head (goal_dim > 0).
    goal_token: bool = True
    # Teacher forcing of that token: in training, each sample's token reads its recorded goal (the
    # batch's `goal`, normalised) instead of the head's prediction with this probability. A token fed
    # only the head's early, noisy guesses teaches the action head to ignore it; inference always reads
    # the prediction.
    goal_token_teacher: float = 0.5
    # At inference, what the goal token reads over an episode: "step" = each step's own estimate, "mean" =
    # the running mean of the episode's estimates so far. The goal it was trained on (hindsight:final) is
    # one point per episode, so every step's estimate is a noisy reading of the same value.
    goal_filter: str = "step"
    # -- input scaling ----------------------------------------------------------------------------
    # Standardise every frozen-encoder token with training-set statistics before its projection (stored
    # with the weights, like the state's): image tokens per grid position and channel, the others per
    # channel. Measured on the demo's data, an image token varies ~10x less across frames than its mean
    # (the static scene), while the normalised state varies ~1: without this the trained policy's output
    # did not change at all when the image was swapped for another frame's (docs/policy.md).
    normalize_features: bool = True
    image_grid_token: int = 16  # image / goal image: + 1 token reading the flattened grid, k channels per position; 0 = off
    # -- training ---------------------------------------------------------------------------------
    modality_sampling: str = "subset"  # which modalities a training sample keeps, per group (instructions,
    #                       observations; state always): subset: k ~ U{1..n} of its n modalities, a random
    #                       k of them, so every single modality and every pairing is trained on (the
    #                       per-pairing evaluation feeds exactly one of each) | none: keep all

    def __post_init__(self) -> None:
        self.observations, self.instructions = tuple(self.observations), tuple(self.instructions)
        for name, got, allowed in (("observations", self.observations, OBSERVATIONS),
                                   ("instructions", self.instructions, INSTRUCTIONS)):
            bad = [m for m in got if m not in allowed]
            if bad or len(set(got)) != len(got):
                raise ConfigError(f"policy.{name}: {list(got)} must be distinct names from {', '.join(allowed)}")
        if not any(m != "state" for m in self.observations):
            raise ConfigError("policy.observations: needs at least one of image, video, pointcloud")
        if self.alignment not in ALIGNMENTS:
            raise ConfigError(f"policy.alignment: {self.alignment!r} is not one of {', '.join(ALIGNMENTS)}")
        if self.modality_sampling not in ("subset", "none"):
            raise ConfigError(f"policy.modality_sampling: {self.modality_sampling!r} is not subset or none")
        if self.video_tokens_per not in ("frame", "clip"):
            raise ConfigError(f"policy.video_tokens_per: {self.video_tokens_per!r} is not frame or clip")
        if self.d_model % self.n_head:
            raise ConfigError(f"policy.d_model {self.d_model} must be divisible by policy.n_head {self.n_head}")
        for m in self.observations + self.instructions:
            enc = ENCODER_OF.get(m)
            if enc is not None and int(self.feature_dims.get(enc, 0)) < 1:
                raise ConfigError(f"policy.feature_dims: no token width for encoder {enc!r} (needed by {m})")
        if self.goal_filter not in GOAL_FILTERS:
            raise ConfigError(f"policy.goal_filter must be one of {GOAL_FILTERS} (got {self.goal_filter!r})")
        if self.temporal_ensemble_coeff is not None and float(self.temporal_ensemble_coeff) < 0:
            raise ConfigError(f"policy.temporal_ensemble_coeff must be >= 0 or null (got {self.temporal_ensemble_coeff})")
        if int(self.goal_dim) < 0:
            raise ConfigError(f"policy.goal_dim must be >= 0 (got {self.goal_dim})")
        if not 0.0 <= float(self.goal_token_teacher) <= 1.0 or (self.goal_token_teacher and not self.goal_token):
            raise ConfigError(f"policy.goal_token_teacher must be in [0, 1] and needs goal_token "
                              f"(got {self.goal_token_teacher}, goal_token {self.goal_token})")
        if self.goal_readout not in ("grid", "memory"):
            raise ConfigError(f"policy.goal_readout must be grid or memory (got {self.goal_readout!r})")
        self.goal_state_index = tuple(int(i) for i in self.goal_state_index)
        if self.goal_dim and (int(self.goal_parts) < 1 or self.goal_dim % int(self.goal_parts)):
            raise ConfigError(f"policy.goal_parts {self.goal_parts} must divide goal_dim {self.goal_dim}")
        if self.goal_state_index and (len(self.goal_state_index) != self.goal_dim
                                      or not all(0 <= i < self.state_dim for i in self.goal_state_index)):
            raise ConfigError(f"policy.goal_state_index {list(self.goal_state_index)} must give one state index "
                              f"(< state_dim {self.state_dim}) per goal value (goal_dim {self.goal_dim})")
        for k in ("state_dim", "action_dim", "video_frames", "demo_frames", "n_layer", "chunk_size",
                  "image_tokens", "video_tokens", "pointcloud_tokens", "n_queries"):
            if int(getattr(self, k)) < 1:
                raise ConfigError(f"policy.{k} must be >= 1 (got {getattr(self, k)})")

    @property
    def uses_instruction(self) -> bool:
        return bool(self.instructions)
