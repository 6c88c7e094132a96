"""Control policies that tell what a success rate means: *blind* and *instruction-blind*.

In Meta-World a policy that sees only its own hand position already solves part of the episodes
(measured here: 11/20 single-task drawer-open), so a pairing "works" only by its margin over:

* **blind** - behaviour cloning on the robot state alone (no observation, no instruction);
* **instruction-blind** - behaviour cloning on the frozen scene-image tokens + state (no instruction).
  On a multi-goal family it can do no better than pick a goal, ~1 in 3.

Both are small MLPs trained here by plain MSE on per-dimension normalised actions, from the same
converted dataset (train split) and, for the image control, the same frozen encoder the policies use.
They are deliberately simple and strong enough to fit the data: a control that underfits would flatter
every result. Their image tokens are *not* standardised as the policy's are (`normalize_features`):
measured on the demo's data, the standardised MLP memorised its training frames (final loss 0.004 vs
0.18) and scored 6/72 on text -> image against 15/36 raw, so the raw control is the stronger one.
Saved as `control.json` (kind, stats, sizes) + `model.safetensors`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from any2policy.common.errors import ConfigError, DataError, MissingCheckpoint
from any2policy.common.io import atomic_path, atomic_write_json
from any2policy.common.log import get_logger, progress

log = get_logger(__name__)
KINDS = ("blind", "instruction-blind")


@dataclass
class ControlConfig:
    """How a control is trained."""

    kind: str = "blind"  # blind (state -> action) | instruction-blind (image tokens + state -> action)
    steps: int = 3000  # optimiser steps
    batch_size: int = 256  # samples per step
    lr: float = 1e-3  # Adam, cosine-decayed to 0
    hidden: int = 256  # MLP width (2 hidden layers)
    token_dim: int = 16  # instruction-blind: per-image-token projection width before flattening
    seed: int = 0  # init + batch order
    camera: str = "scene"  # instruction-blind: which camera's tokens (observation.images.<camera>)
    skip_failed: bool = True  # leave out failed demos (episodes.json success: false), as the policy's training does

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"control kind {self.kind!r}: choose from {', '.join(KINDS)}")


class ControlNet(nn.Module):
    """MLP on state [B, S] (+ image tokens [B, 81, D] projected per token to [B, 81, d] and flattened)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int, image_tokens: int = 0, image_dim: int = 0,
                 token_dim: int = 16):
        super().__init__()
        self.token_proj = nn.Linear(image_dim, token_dim) if image_tokens else None
        in_dim = state_dim + image_tokens * token_dim
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, action_dim))

    def forward(self, state: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        x = state
        if self.token_proj is not None:
            x = torch.cat([self.token_proj(image).flatten(1), state], dim=-1)  # [B, 81*d + S]
        return self.mlp(x)


# ------------------------------------------------------------------------------------------------
# data

def load_state_actions(root: Path, skip_failed: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(state [F, S], action [F, A]) of the train-split frames, from the dataset's parquet files."""
    import pyarrow.parquet as pq

    from any2policy.encoders.dataset import episode_splits, failed_episodes

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DataError("no data/chunk-*/file-*.parquet: not a LeRobot v3 dataset", file=str(root))
    tables = [pq.read_table(f, columns=["observation.state", "action", "episode_index"]) for f in files]
    state = np.concatenate([np.stack(t.column("observation.state").to_numpy(zero_copy_only=False)) for t in tables])
    action = np.concatenate([np.stack(t.column("action").to_numpy(zero_copy_only=False)) for t in tables])
    ep = np.concatenate([t.column("episode_index").to_numpy() for t in tables])
    splits = episode_splits(root)
    failed = failed_episodes(root) if skip_failed else set()
    keep = np.array([splits.get(int(e), "train") == "train" and int(e) not in failed for e in ep])
    return state[keep].astype(np.float32), action[keep].astype(np.float32)


def load_image_state_actions(root: Path, cfg: ControlConfig, encoder_spec: Any):
    """(image tokens [F, 81, D], state [F, S], action [F, A]) of the train frames, from the feature cache
    (built if missing) - the frozen tokens every policy of the comparison gets."""
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache

    ds = CachedBCDataset(root, ensure_cache(root, encoder_spec),
                         SampleConfig(camera=f"observation.images.{cfg.camera}", observations=("image", "state"),
                                      instructions=(), split="train", skip_failed=cfg.skip_failed))
    samples = [ds[i] for i in progress(range(len(ds)), desc="control features", leave=False)]
    return tuple(np.stack([x[k].numpy() for x in samples]) for k in ("obs.image", "obs.state", "action"))


# ------------------------------------------------------------------------------------------------
# training

def train_control(dataset: str | Path, out: str | Path, cfg: ControlConfig, encoder_spec: Any = "builtin") -> Path:
    """Fit a control on the train split of `dataset`; writes `out/{control.json, model.safetensors}`."""
    from safetensors.torch import save_file

    root, out = Path(dataset), Path(out)
    t0 = time.perf_counter()
    if cfg.kind == "instruction-blind":
        image, state, action = load_image_state_actions(root, cfg, encoder_spec)
    else:
        (state, action), image = load_state_actions(root, cfg.skip_failed), None
    stats = {k: {"mean": v.mean(0).tolist(), "std": (v.std(0) + 1e-6).tolist()}
             for k, v in (("state", state), ("action", action))}
    g = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    net = ControlNet(state.shape[1], action.shape[1], cfg.hidden, *(image.shape[1:] if image is not None else (0, 0)),
                     token_dim=cfg.token_dim)
    s = torch.from_numpy((state - np.array(stats["state"]["mean"])) / np.array(stats["state"]["std"])).float()
    a = torch.from_numpy((action - np.array(stats["action"]["mean"])) / np.array(stats["action"]["std"])).float()
    im = torch.from_numpy(image) if image is not None else None
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    bar = progress(range(cfg.steps), desc=f"train {cfg.kind} control", leave=False)
    for _ in bar:
        idx = torch.randint(0, len(s), (cfg.batch_size,), generator=g)
        loss = nn.functional.mse_loss(net(s[idx], im[idx] if im is not None else None), a[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(loss=f"{loss.item():.4f}", refresh=False)
    meta = {"kind": cfg.kind, "config": asdict(cfg), "stats": stats, "state_dim": int(state.shape[1]),
            "action_dim": int(action.shape[1]), "image_shape": list(image.shape[1:]) if image is not None else None,
            "encoders": encoder_spec if isinstance(encoder_spec, str) else str(encoder_spec),
            "dataset": str(root), "frames": len(s), "final_loss": float(loss.item()),
            "train_seconds": round(time.perf_counter() - t0, 1)}
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "model.safetensors") as tmp:
        save_file(net.state_dict(), str(tmp))
    atomic_write_json(out / "control.json", meta)  # written last: its presence marks a finished control
    log.info("%s control: %d frames, final loss %.4f, %.0f s -> %s", cfg.kind, len(s), loss.item(),
             meta["train_seconds"], out)
    return out


class ControlPolicy:
    """A trained control behind the policy protocol (it ignores the instruction by construction)."""

    def __init__(self, folder: str | Path, name: str | None = None):
        from safetensors.torch import load_file

        folder = Path(folder)
        if not (folder / "control.json").exists():
            raise MissingCheckpoint(f"{folder}: no control.json (train it with any2policy.eval.controls)")
        self.meta = json.loads((folder / "control.json").read_text())
        self.name = name or self.meta["kind"]
        cfg = ControlConfig(**self.meta["config"])
        img = self.meta["image_shape"] or (0, 0)
        self.net = ControlNet(self.meta["state_dim"], self.meta["action_dim"], cfg.hidden, img[0], img[1],
                              token_dim=cfg.token_dim)
        self.net.load_state_dict(load_file(str(folder / "model.safetensors")))
        self.net.eval()
        st = self.meta["stats"]
        self._s_mean, self._s_std = (np.array(st["state"][k], np.float32) for k in ("mean", "std"))
        self._a_mean, self._a_std = (np.array(st["action"][k], np.float32) for k in ("mean", "std"))
        self._encoder = None
        if self.meta["kind"] == "instruction-blind":
            from any2policy.encoders import create_encoders

            self._encoder = create_encoders(self.meta["encoders"])

    def reset(self, instruction: dict[str, Any]) -> None:
        pass

    @torch.inference_mode()
    def act(self, observation: dict[str, Any]) -> np.ndarray:
        s = torch.from_numpy((np.asarray(observation["state"], np.float32) - self._s_mean) / self._s_std)[None]
        image = None
        if self._encoder is not None:
            rgb = observation["images"][f"observation.images.{self.meta['config']['camera']}"]
            image = self._encoder.encode_image(np.asarray(rgb)[None])  # [1, 81, D], as cached
        a = self.net(s, image)[0].numpy()
        return a * self._a_std + self._a_mean
