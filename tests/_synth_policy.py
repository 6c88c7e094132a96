"""Synthetic §5 training samples for the policy tests (the real cache dataset is tested in test_train_cli)."""

from __future__ import annotations

import torch

from any2policy.policy import Any2PolicyConfig

DIMS = {"image": 12, "pointcloud": 10, "text": 9, "audio": 7}


def tiny_config(**kw) -> Any2PolicyConfig:
    base = dict(observations=("image", "video", "pointcloud", "state"),
                instructions=("text", "audio", "image_goal", "video_demo"), feature_dims=dict(DIMS),
                state_dim=3, action_dim=2, video_frames=2, demo_frames=3, d_model=32, n_head=2, n_layer=2,
                dropout=0.0, tokenlearner_hidden=16,
                # the paper's single action, history token and no grid token, which these tests were written for
                history_action=True, chunk_size=1, image_grid_token=0)
    base.update(kw)
    return Any2PolicyConfig(**base)


def synth_batch(B: int = 3, cfg: Any2PolicyConfig | None = None, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tokens in the contract's shapes, with some padding in every mask."""
    cfg = cfg or tiny_config()
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)
    pc_mask = torch.ones(B, 256, dtype=torch.bool)
    pc_mask[:, 200:] = False  # a cloud with padded groups
    video_mask = torch.ones(B, cfg.video_frames, dtype=torch.bool)
    video_mask[0, 0] = False  # episode start: no past frame
    demo_mask = torch.ones(B, cfg.demo_frames, dtype=torch.bool)
    demo_mask[:, -1] = False
    prev_valid = torch.ones(B, dtype=torch.bool)
    prev_valid[0] = False
    return {
        "obs.image": r(B, 81, DIMS["image"]), "obs.video": r(B, cfg.video_frames, 81, DIMS["image"]),
        "obs.video_mask": video_mask, "obs.pointcloud": r(B, 256, DIMS["pointcloud"]), "obs.pointcloud_mask": pc_mask,
        "obs.state": r(B, cfg.state_dim), "ins.text": r(B, 1, DIMS["text"]), "ins.audio": r(B, 1, DIMS["audio"]),
        "ins.image_goal": r(B, 81, DIMS["image"]), "ins.video_demo": r(B, cfg.demo_frames, 81, DIMS["image"]),
        "ins.video_demo_mask": demo_mask, "prev_action": r(B, cfg.action_dim), "prev_action_valid": prev_valid,
        "action": r(B, cfg.action_dim), "action_is_pad": torch.zeros(B, 1, dtype=torch.bool),
    }


MODALITY_KEYS = {"image": ["obs.image"], "video": ["obs.video", "obs.video_mask"],
                 "pointcloud": ["obs.pointcloud", "obs.pointcloud_mask"], "state": ["obs.state"],
                 "text": ["ins.text"], "audio": ["ins.audio"], "image_goal": ["ins.image_goal"],
                 "video_demo": ["ins.video_demo", "ins.video_demo_mask"]}


def without(batch: dict, *modalities: str) -> dict:
    """The batch with these modalities' tensors removed."""
    drop = {k for m in modalities for k in MODALITY_KEYS[m]}
    return {k: v for k, v in batch.items() if k not in drop}
