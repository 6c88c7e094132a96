"""On-the-fly tokens for raw inputs (evaluation, a real robot): the cache's encoders and preprocessing.

`OnlineEncoder(encoders, cfg)` turns contract §6 raw inputs into the §5 sample keys, batched with
B = 1, so a policy trained on :class:`CachedBCDataset` sees the same tensors at test time:

- `encode_instruction({"text": str, "audio": int16 [S], "image_goal": uint8 [H, W, 3],
  "video_demo": uint8 [T, H, W, 3]})` -> `ins.*` (+ masks, `_present` flags);
- `reset()` then `encode_observation({"image": uint8 [H, W, 3], "pointcloud": float32 [N, 6],
  "pointcloud_mask": bool [N], "state": float32 [S]})` per step -> `obs.*`; the video window is kept
  here from past image tokens (each frame is encoded once), masked before the episode start.
"""

from __future__ import annotations

import collections

import numpy as np
import torch

from any2policy.encoders.base import Encoders
from any2policy.encoders.dataset import SampleConfig, subsample_demo


class OnlineEncoder:
    def __init__(self, encoders: Encoders, cfg: SampleConfig | None = None):
        self.enc, self.cfg = encoders, cfg or SampleConfig()
        span = (self.cfg.video_frames - 1) * self.cfg.video_stride + 1
        self._frames: collections.deque = collections.deque(maxlen=span)  # past image tokens [81, D]

    def reset(self) -> None:
        """Start a new episode: forget the video window."""
        self._frames.clear()

    def encode_instruction(self, raw: dict) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        if raw.get("text") is not None:
            out["ins.text"] = self.enc.encode_text([raw["text"]])  # [1, 1, D]
        if raw.get("audio") is not None:
            out["ins.audio"] = self.enc.encode_audio([np.asarray(raw["audio"])])  # [1, 1, D]
        if raw.get("image_goal") is not None:
            out["ins.image_goal"] = self.enc.encode_image(np.asarray(raw["image_goal"])[None])  # [1, 81, D]
        if raw.get("video_demo") is not None:
            from any2policy.encoders.cache import DEMO_MAX_FRAMES

            # the cache keeps a demo's first DEMO_MAX_FRAMES frames: subsample the same ones here
            tok = self.enc.encode_image(np.asarray(raw["video_demo"])[:DEMO_MAX_FRAMES]).numpy()  # [T, 81, D]
            tok, mask = subsample_demo(tok, self.cfg.demo_frames)
            out["ins.video_demo"], out["ins.video_demo_mask"] = torch.from_numpy(tok)[None], torch.from_numpy(mask)[None]
        for k in list(out):
            if not k.endswith("_mask"):
                out[f"{k}_present"] = torch.ones(1, dtype=torch.bool)
        return out

    def encode_observation(self, raw: dict) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        if raw.get("image") is not None:
            tok = self.enc.encode_image(np.asarray(raw["image"])[None])[0]  # [81, D]
            self._frames.append(tok)
            out["obs.image"] = tok[None]
            out["obs.video"], out["obs.video_mask"] = (x[None] for x in self._window())
        if raw.get("pointcloud") is not None:
            tok, mask = self.enc.encode_pointcloud(np.asarray(raw["pointcloud"], np.float32)[None],
                                                   None if raw.get("pointcloud_mask") is None
                                                   else np.asarray(raw["pointcloud_mask"], bool)[None])
            out["obs.pointcloud"], out["obs.pointcloud_mask"] = tok, mask
        if raw.get("state") is not None:
            out["obs.state"] = torch.from_numpy(np.array(raw["state"], np.float32))[None]  # a copy: inputs may be read-only
        return out

    def _window(self) -> tuple[torch.Tensor, torch.Tensor]:
        """`[t, 81, D]` oldest first + mask `[t]`, by the same rule as CachedBCDataset._video."""
        n, stride = self.cfg.video_frames, self.cfg.video_stride
        frames = list(self._frames)
        cur = len(frames) - 1
        out = torch.zeros(n, *frames[-1].shape)
        mask = torch.zeros(n, dtype=torch.bool)
        for j in range(n):
            i = cur - stride * (n - 1 - j)
            if i >= 0:
                out[j], mask[j] = frames[i], True
        return out, mask
