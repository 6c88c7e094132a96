"""A policy trained by `lerobot-train` (ACT, Diffusion, ...) behind the evaluation protocol.

It loads `pretrained_model/` exactly as `lerobot-eval` does (`PreTrainedConfig.from_pretrained`, the
policy class from lerobot's registry, the saved pre/post-processor pipelines with their dataset
statistics), and feeds it the frames the harness built, in lerobot's batch format: every image feature
as float32 `[1, 3, H, W]` in [0, 1], `observation.state` `[1, S]`, and the instruction text as `task`.
So ACT is evaluated through the very same rollout code as Any2Policy, on the text -> image pairing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from any2policy.common.errors import ConfigError, MissingCheckpoint


def find_pretrained(path: str | Path) -> Path:
    """A `pretrained_model` folder from a lerobot output dir, a checkpoint dir, or the folder itself."""
    path = Path(path)
    for cand in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").exists() and (cand / "model.safetensors").exists():
            return cand
    raise MissingCheckpoint(f"{path}: no lerobot pretrained_model (config.json + model.safetensors)")


def is_lerobot_checkpoint(path: str | Path) -> bool:
    try:
        import json

        cfg = json.loads((find_pretrained(path) / "config.json").read_text())
        return "type" in cfg and cfg["type"] != "any2policy"
    except (MissingCheckpoint, ValueError, OSError):
        return False


class LeRobotPolicy:
    """`reset(instruction)` / `act(observation)` over a lerobot `PreTrainedPolicy`."""

    def __init__(self, path: str | Path, name: str | None = None, device: str = "cpu"):
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        folder = find_pretrained(path)
        cfg = PreTrainedConfig.from_pretrained(str(folder))
        cfg.device = device
        self.name = name or f"lerobot-{cfg.type}"
        self.policy = get_policy_class(cfg.type).from_pretrained(str(folder), config=cfg)
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(
            cfg, pretrained_path=str(folder), preprocessor_overrides={"device_processor": {"device": device}})
        self.image_keys = [k for k, f in cfg.input_features.items() if getattr(f.type, "name", "") == "VISUAL"]
        self.task = ""

    def seed(self, seed: int) -> None:
        """Seed the policy's sampling (Diffusion's noise) per episode, as the harness does for every
        policy: from torch's global RNG, results moved with --workers, scheduling and resume."""
        import torch

        torch.manual_seed(int(seed))

    def reset(self, instruction: dict[str, Any]) -> None:
        if "text" not in instruction:
            raise ConfigError(f"{self.name} takes a text instruction only (got {', '.join(instruction)})")
        self.task = instruction["text"]
        self.policy.reset()  # clears ACT's action queue / temporal ensemble
        self.pre.reset() if hasattr(self.pre, "reset") else None

    @torch.inference_mode()
    def act(self, observation: dict[str, Any]) -> np.ndarray:
        batch: dict[str, Any] = {"observation.state": torch.from_numpy(np.asarray(observation["state"],
                                                                                   np.float32))[None]}
        for key in self.image_keys:
            if key not in observation["images"]:
                raise ConfigError(f"{self.name} needs image feature {key!r}; the simulator gives "
                                  f"{', '.join(observation['images'])}")
            img = np.asarray(observation["images"][key])
            if img.ndim == 2:
                img = img[..., None]
            batch[key] = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div(255.0)[None]
        batch["task"] = [self.task]
        action = self.post(self.policy.select_action(self.pre(batch)))
        return action[0].detach().cpu().numpy().astype(np.float32)
