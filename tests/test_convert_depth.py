"""Depth video preset: the writer's fast x265 preset is still lossless, so a dataset decodes to exactly
the depth that lerobot's default (x265 "medium") gives -- only the encode time and file size differ."""

from __future__ import annotations

import numpy as np
import pytest

from any2policy.data.episode import AlignedEpisode
from any2policy.data.writers.lerobot import LeRobotWriter, LeRobotWriterConfig, lerobot_features

pytestmark = pytest.mark.xdist_group("convert")


def _noisy_depth_episode(n: int = 6) -> AlignedEpisode:
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:48, 0:64]
    depth = [(0.8 + 0.002 * y + 0.001 * x + rng.normal(0, 0.002, (48, 64))).astype(np.float32) for _ in range(n)]
    for d in depth:
        d[rng.random(d.shape) < 0.02] = 0.0  # holes: no return
    return AlignedEpisode(source="synthetic", index_in_source=0, fps=10, t0_ns=0,
                          frames={"observation.images.cam_depth": np.stack(depth),
                                  "observation.state": rng.normal(size=(n, 2)).astype(np.float32)})


def _decoded_depth(root, preset) -> np.ndarray:
    from lerobot.datasets import LeRobotDataset

    ep = _noisy_depth_episode()
    cfg = LeRobotWriterConfig(repo_id="local/depth", fps=10, depth_preset=preset)
    with LeRobotWriter(root, cfg, lerobot_features(ep, cfg)) as w:
        w.write(ep, "look")
    ds = LeRobotDataset("local/depth", root=root)
    return np.stack([ds[i]["observation.images.cam_depth"].numpy() for i in range(len(ds))])


def test_ultrafast_depth_preset_decodes_exactly_like_lerobots_default(tmp_path):
    fast = _decoded_depth(tmp_path / "fast", "ultrafast")
    default = _decoded_depth(tmp_path / "default", None)
    assert fast.shape == default.shape == (6, 1, 48, 64)
    np.testing.assert_array_equal(fast, default)
    # millimetres out, as lerobot decodes depth, within its 12-bit log quantisation of the input
    truth_mm = np.asarray(_noisy_depth_episode().frames["observation.images.cam_depth"]) * 1000
    valid = truth_mm > 0
    assert np.abs(fast[:, 0][valid] - truth_mm[valid]).max() < 3.0
