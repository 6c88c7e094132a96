"""The control API (contract §6): raw instruction once per episode, raw observation per step -> action.

    agent = load_agent("RUN/pretrained_model")
    agent.reset({"text": "open the drawer"})                 # encoded and cached once per episode
    while not done:
        a = agent.act({"image": rgb, "state": q})           # np.float32 [A]

The agent keeps the video window (through :class:`~any2policy.encoders.OnlineEncoder`, the same
preprocessing as the feature cache) and the previous action (the history-action token). Used by the
evaluator and by a real-robot loop alike.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from any2policy.common.errors import ConfigError
from any2policy.policy.configuration_any2policy import GOAL_FILTERS
from any2policy.policy.modeling_any2policy import MASK_KEY, Any2Policy, InstructionCache

RAW_FOR = {"image": "image", "video": "image", "pointcloud": "pointcloud", "state": "state"}


class TemporalEnsemble:
    """ACT's temporal ensembling over action chunks (Zhao et al. 2023, Sec. 3.3).

    Every step the policy predicts a chunk `[H, A]` of actions for this step and the H-1 next ones; the
    action executed now is the mean of every kept chunk's prediction for *this* step, weighted
    `exp(-coeff * i)` with i = 0 the oldest chunk (coeff 0: plain mean). It smooths the switches between
    chunks that executing only the newest chunk's first action makes at every step.
    """

    def __init__(self, coeff: float):
        self.coeff = float(coeff)
        self._chunks: list[np.ndarray] = []  # newest last; chunk j (of n) was predicted n-1-j steps ago

    def reset(self) -> None:
        self._chunks = []

    def __call__(self, chunk: np.ndarray) -> np.ndarray:
        """chunk `[H, A]` predicted now -> the action `[A]` to execute now."""
        self._chunks = (self._chunks + [np.asarray(chunk, np.float64)])[-len(chunk):]
        n = len(self._chunks)
        preds = np.stack([c[n - 1 - j] for j, c in enumerate(self._chunks)])  # [n, A], oldest first
        w = np.exp(-self.coeff * np.arange(n))
        return (w[:, None] * preds).sum(0) / w.sum()


class RunningMean:
    """The running mean of the goal estimates `[B, G]` of one episode (`goal_filter: mean`).

    The goal the head is trained on is one value per episode (where the demonstration ended), so each
    step's estimate is a noisy reading of the same point; their mean over the steps so far has less noise.
    """

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self._sum, self._n = None, 0

    def __call__(self, goal: torch.Tensor) -> torch.Tensor:
        self._sum = goal.clone() if self._sum is None else self._sum + goal
        self._n += 1
        return self._sum / self._n


class GivenGoal:
    """A fixed goal `[G]` in the dataset's units in place of the goal head's estimate (`Agent.give_goal`).

    The evaluation's diagnostic row "with the goal given": what the controller and the action head do once
    the goal is known, apart from how well the head reads it from the instruction.
    """

    def __init__(self, policy: Any2Policy, goal: np.ndarray):
        goal = torch.as_tensor(np.asarray(goal, np.float32)).reshape(1, -1)
        if goal.shape[1] != policy.cfg.goal_dim:
            raise ConfigError(f"give_goal: a goal of {goal.shape[1]} values, but the policy's goal head has "
                              f"goal_dim {policy.cfg.goal_dim}")
        self._normalised = policy.normalize_goal(goal.to(policy.goal_mean))  # [1, G]

    def __call__(self, estimate: torch.Tensor) -> torch.Tensor:
        return self._normalised.expand_as(estimate)


class Any2PolicyAgent:
    """`reset(instruction)` / `act(observation)` around a trained :class:`Any2Policy` and its encoders.

    instruction: `{"text": str, "audio": int16 [S] @ 16 kHz, "image_goal": uint8 [H, W, 3],
    "video_demo": uint8 [T, H, W, 3]}` (any subset; modalities the policy was not trained on are ignored).
    observation: `{"image": uint8 [H, W, 3], "pointcloud": float32 [N, 6], "pointcloud_mask": bool [N],
    "state": float32 [S]}` (any subset the policy reads).
    With `goal_filter: mean` the goal token reads the running mean of the episode's goal estimates;
    `give_goal(goal)` after `reset` replaces the estimates with a known goal for that episode.
    With action chunking (H > 1) the first action of each predicted chunk is executed (receding horizon),
    or, with `temporal_ensemble` (default: the policy config's `temporal_ensemble_coeff`), the
    :class:`TemporalEnsemble` of every chunk's prediction for this step.
    """

    def __init__(self, policy: Any2Policy, encoders, sample_cfg=None, device: str | torch.device = "cpu",
                 temporal_ensemble: float | None = None, goal_filter: str | None = None):
        from any2policy.encoders import OnlineEncoder, SampleConfig

        cfg = policy.cfg
        self.policy = policy.to(device).eval()
        self.device = torch.device(device)
        sample_cfg = sample_cfg or SampleConfig(video_frames=cfg.video_frames, demo_frames=cfg.demo_frames)
        self.sample = sample_cfg  # how the policy's training samples were built (its goal labels included)
        self.encoder = OnlineEncoder(encoders, sample_cfg)
        self._wanted_obs = {RAW_FOR[m] for m in cfg.observations}
        self.use_observations(None)
        self._instruction: InstructionCache | None = None
        self._prev_action: torch.Tensor | None = None
        coeff = cfg.temporal_ensemble_coeff if temporal_ensemble is None else temporal_ensemble
        self.ensemble = TemporalEnsemble(coeff) if coeff is not None and cfg.chunk_size > 1 else None
        if goal_filter is not None and goal_filter not in GOAL_FILTERS:
            raise ConfigError(f"goal_filter must be one of {GOAL_FILTERS} (got {goal_filter!r})")
        self.goal_filter = RunningMean() if (goal_filter or cfg.goal_filter) == "mean" else None
        self._given: GivenGoal | None = None  # this episode's known goal (`give_goal`)

    def use_observations(self, modalities: tuple[str, ...] | None = None) -> None:
        """Feed only these observation modalities to the policy from now on (None: all it was trained on).

        An evaluation of one pairing (e.g. text -> video) hides the current image *as an image* while the
        video window still needs the frame, so raw inputs are still encoded; only the policy's view narrows.
        """
        mods = self.policy.cfg.observations if modalities is None else \
            tuple(m for m in self.policy.cfg.observations if m in modalities)
        self._obs_keys = {f"obs.{m}" for m in mods} | {MASK_KEY[m] for m in mods if m in MASK_KEY}

    def _to_device(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {k: v.to(self.device) for k, v in batch.items()}

    @torch.inference_mode()
    def reset(self, instruction: Mapping[str, Any] | None = None) -> None:
        """New episode: encode and cache the instruction; forget the video window and previous action."""
        used = set(self.policy.cfg.instructions)
        raw = {k: v for k, v in (instruction or {}).items() if k in used and v is not None}
        self.encoder.reset()
        for filt in (self.ensemble, self.goal_filter):
            if filt is not None:
                filt.reset()
        self._instruction = self.policy.encode_instruction(
            {**self._to_device(self.encoder.encode_instruction(raw)),
             "prev_action": torch.zeros(1, self.policy.cfg.action_dim, device=self.device)})
        self._prev_action = None
        self._given = None

    def give_goal(self, goal: np.ndarray) -> None:
        """For this episode, the goal token and the goal controller read `goal` `[G]` (dataset units, in
        the order of the policy's goal labels: `goal_key`, then each `goal_context`), not the head's estimate."""
        if self.policy.goal_in is None:  # no goal token, so no controller either: nothing reads a goal
            raise ConfigError("give_goal: this policy has no goal token or goal controller to give a goal to")
        self._given = GivenGoal(self.policy, goal)

    @torch.inference_mode()
    def act(self, observation: Mapping[str, Any]) -> np.ndarray:
        """One control step -> action `[A]` in the dataset's units (float32)."""
        if self._instruction is None:
            raise ConfigError("Any2PolicyAgent.act() before reset(instruction): call reset at each episode start")
        raw = {k: v for k, v in observation.items() if k in self._wanted_obs or k == "pointcloud_mask"}
        batch = self._to_device(self.encoder.encode_observation(raw))
        batch = {k: v for k, v in batch.items() if k in self._obs_keys}
        A = self.policy.cfg.action_dim
        batch["prev_action"] = self._prev_action if self._prev_action is not None else torch.zeros(1, A, device=self.device)
        batch["prev_action_valid"] = torch.tensor([self._prev_action is not None], device=self.device)
        goal_filter = self._given if self._given is not None else self.goal_filter
        chunk = self.policy.predict_action(batch, instruction=self._instruction, goal_filter=goal_filter)  # [1, H, A]
        if self.ensemble is None:
            action = chunk[:, 0]  # [1, A]
        else:
            action = torch.as_tensor(self.ensemble(chunk[0].float().cpu().numpy()), dtype=chunk.dtype,
                                     device=self.device)[None]
        self._prev_action = action  # the history token sees the action executed, not the chunk's first
        return action[0].float().cpu().numpy()


def load_agent(pretrained: str | Path, device: str = "cpu", temporal_ensemble: float | None = None,
               goal_filter: str | None = None) -> Any2PolicyAgent:
    """An agent from `RUN/pretrained_model` (or RUN): the policy plus the encoders its cache was built with.

    `temporal_ensemble` overrides the policy config's `temporal_ensemble_coeff`, `goal_filter` its
    `goal_filter` (None: keep them).
    """
    from any2policy.common.config import from_dict
    from any2policy.encoders import EncoderConfig, SampleConfig, create_encoders

    path = Path(pretrained)
    if (path / "pretrained_model").is_dir():
        path = path / "pretrained_model"
    policy, meta = Any2Policy.from_pretrained(path)
    if "encoders" not in meta:
        raise ConfigError(f"{path}/config.json: no `encoders` section; export with any2policy train")
    enc_cfg = EncoderConfig.from_dict({k: v for k, v in meta["encoders"].items()}, f"{path}/config.json:encoders")
    enc_cfg.device = device
    encoders = create_encoders(enc_cfg)
    if meta.get("encoder_digest") and encoders.digest() != meta["encoder_digest"]:
        raise ConfigError(f"{path}: the encoders built here (digest {encoders.digest()}) differ from those the policy "
                          f"was trained on ({meta['encoder_digest']}); the policy would see different tokens")
    sample = from_dict(SampleConfig, meta["sample"], where=f"{path}/config.json:sample") if "sample" in meta else None
    return Any2PolicyAgent(policy, encoders, sample, device=device, temporal_ensemble=temporal_ensemble,
                           goal_filter=goal_filter)
