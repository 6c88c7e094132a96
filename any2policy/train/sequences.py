"""Windows of K+1 consecutive frames of one episode from the feature cache: TSAR's batches in BC.

`SequenceSampler(dataset, K, B)` reads through a :class:`~any2policy.encoders.CachedBCDataset` (its
episode list of the training split, per-episode actions and states, its cache and camera), so the
frames a sequence holds are exactly the frames BC trains on. One window, frames ``t0 .. t0+K`` of
episode e, all inside the episode (a window never crosses an episode boundary, never pads):

```
obs.image [B, K+1, 81, D_img]      the camera's tokens (read by both the image and the video projection)
obs.pointcloud [B, K+1, 256, D_pc] + obs.pointcloud_mask [B, K+1, 256]
obs.state [B, K+1, S]
action [B, K, A]                   the demonstrated action at frames t0 .. t0+K-1 (dataset units)
reward [B, K]                      reward[j] = 1 iff frame t0+j+1 is the last frame of a successful episode
episode_index [B], frame_index [B, K+1]   (int64, where the window came from)
```

Reward alignment: as in the replay buffer, ``reward[j]`` is what ``action[j]`` earned, so the sparse
success reward the episode's last frame carries lands on the step that reaches that frame. Success comes
from ``meta/any2policy/episodes.json`` (`success` per episode; missing = 0 reward, with a warning).

Windows are drawn uniformly, with replacement, by a generator seeded by (seed, step): the batch of
step k does not depend on what was drawn before, so a resumed run draws exactly what an uninterrupted
one drew, and W data-parallel processes each take their 1/W slice of the same global draw.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from any2policy.common.errors import ConfigError
from any2policy.common.log import get_logger
from any2policy.encoders.cache import POINTCLOUD
from any2policy.encoders.dataset import episode_rows
from any2policy.train.trainer import DataSource, Dist

log = get_logger(__name__)


def episode_success(root: str | Path) -> dict[int, bool]:
    """episode_index -> success flag from meta/any2policy/episodes.json (episodes without one are left out)."""
    return {e: bool(r["success"]) for e, r in episode_rows(root).items() if r.get("success") is not None}


class SequenceSampler:
    """Uniformly drawn K+1-frame windows of the training episodes of `dataset`; see the module docstring."""

    def __init__(self, dataset: Any, seq_len: int, batch_size: int, *, seed: int = 0,
                 success: Mapping[int, bool] | None = None, dist_: Dist | None = None):
        dist_ = dist_ or Dist()
        if batch_size % dist_.world:
            raise ConfigError(f"aux.batch_size {batch_size} is not divisible by the {dist_.world} processes")
        self.dataset, self.k, self.batch_size, self.seed, self.dist = dataset, seq_len, batch_size, seed, dist_
        success = episode_success(dataset.root) if success is None else dict(success)
        unknown = [e for e in dataset.episodes if e not in success]
        if unknown:
            log.warning("%d of %d episodes have no success flag in meta/any2policy/episodes.json: their reward is 0",
                        len(unknown), len(dataset.episodes))
        self.success = {e: bool(success.get(e, False)) for e in dataset.episodes}
        # (episode, first frame) of every window that fits: t0 + K <= length - 1
        self.windows = np.array([(e, t0) for e in dataset.episodes for t0 in range(dataset.lengths[e] - seq_len)],
                                np.int64).reshape(-1, 2)
        if len(self.windows) == 0:
            longest = max(dataset.lengths.values())
            raise ConfigError(f"aux.tsar.seq_len {seq_len}: no training episode has the {seq_len + 1} frames a "
                              f"sequence needs (longest: {longest}); lower aux.tsar.seq_len")
        self.observations = tuple(m for m in dataset.observations if m != "video")  # video reads the image tokens
        if "video" in dataset.observations and "image" not in self.observations:
            self.observations = ("image", *self.observations)

    def window(self, ep: int, t0: int) -> dict[str, torch.Tensor]:
        """One window: the module docstring's tensors without the batch dimension."""
        ds, k = self.dataset, self.k
        frames = slice(t0, t0 + k + 1)
        out: dict[str, np.ndarray] = {}
        if "image" in self.observations:
            out["obs.image"] = ds.cache.obs(ds.camera, ep)[frames]
        if "pointcloud" in self.observations:
            out["obs.pointcloud"] = ds.cache.obs(POINTCLOUD, ep)[frames]
            out["obs.pointcloud_mask"] = ds.cache.obs_mask(ep)[frames]
        if "state" in self.observations:
            out["obs.state"] = ds.states[ep][frames]
        out["action"] = ds.actions[ep][t0:t0 + k]
        reward = np.zeros(k, np.float32)
        last = ds.lengths[ep] - 1
        if self.success[ep] and t0 + k == last:  # the window's last step reaches the successful last frame
            reward[k - 1] = 1.0
        out["reward"] = reward
        s = {name: torch.from_numpy(np.array(v)) for name, v in out.items()}  # copies the memory-mapped slices
        s = {name: v.float() if v.dtype == torch.float16 else v for name, v in s.items()}  # float16 cache storage
        s["episode_index"] = torch.tensor(ep, dtype=torch.int64)
        s["frame_index"] = torch.arange(t0, t0 + k + 1, dtype=torch.int64)
        return s

    def sample(self, step: int) -> dict[str, torch.Tensor]:
        """This process's share of step `step`'s global batch of windows, stacked: ``[B/W, ...]``."""
        rng = np.random.default_rng([self.seed, int(step)])
        picks = rng.integers(len(self.windows), size=self.batch_size)
        local = self.batch_size // self.dist.world
        picks = picks[self.dist.rank * local:(self.dist.rank + 1) * local]
        items = [self.window(int(e), int(t0)) for e, t0 in self.windows[picks]]
        return {name: torch.stack([it[name] for it in items]) for name in items[0]}


class WithSequences:
    """A :class:`DataSource`: each batch of `data` with step k's sequence batch added under `key`."""

    def __init__(self, data: DataSource, sampler: SequenceSampler, key: str = "tsar"):
        self.data, self.sampler, self.key = data, sampler, key

    def probe_batch(self) -> dict[str, Any]:
        """The wrapped source's fixed probe batch with step 0's windows (the trainer's sharpness probe)."""
        return {**self.data.probe_batch(), self.key: self.sampler.sample(0)}

    def batches(self, start_step: int) -> Iterator[dict[str, Any]]:
        for step, batch in enumerate(self.data.batches(start_step), start_step):
            yield {**batch, self.key: self.sampler.sample(step)}
