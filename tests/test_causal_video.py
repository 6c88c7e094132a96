"""The converter's RGB video is causal: a decoded frame never depends on a later frame.

Encoded through lerobot's own `encode_video_frames` with the settings the writer hands lerobot
(`rgb_encoder_config`), two clips that share their first frames and then diverge must decode to the
same pixels on the shared part. lerobot's default SVT-AV1 settings fail this (shown below), which is
why the writer does not use them."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image

from any2policy.data.writers.lerobot import LeRobotWriterConfig, rgb_encoder_config

FRAMES = 12


def clip(direction: int, shared: int) -> list[np.ndarray]:
    """A textured square on a textured background that moves right, then `direction` after `shared` frames."""
    rng = np.random.default_rng(0)
    background = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    square = rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)
    out, x = [], 20
    for k in range(FRAMES):
        x += 2 if k < shared else 2 * direction
        f = background.copy()
        f[24:40, x:x + 16] = square
        out.append(f)
    return out


def encode_decode(frames: list[np.ndarray], encoder, tmp: Path) -> list[np.ndarray]:
    from lerobot.datasets.video_utils import encode_video_frames

    tmp.mkdir()
    for i, f in enumerate(frames):
        Image.fromarray(f).save(tmp / f"frame-{i:06d}.png")
    encode_video_frames(tmp, tmp / "clip.mp4", fps=20, video_encoder=encoder, overwrite=True)
    with av.open(str(tmp / "clip.mp4")) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def shared_part_difference(encoder, tmp: Path, shared: int) -> int:
    """Largest decoded difference on the first `shared` frames of two clips that diverge after them."""
    a = encode_decode(clip(+1, shared), encoder, tmp / "right")
    b = encode_decode(clip(-1, shared), encoder, tmp / "left")
    assert len(a) == len(b) == FRAMES
    assert not np.array_equal(clip(+1, shared)[shared], clip(-1, shared)[shared])  # the clips do diverge
    return max(int(np.abs(a[i].astype(int) - b[i].astype(int)).max()) for i in range(shared))


@pytest.mark.parametrize("codec", ["libsvtav1", "h264"])
@pytest.mark.parametrize("shared", [1, 2, 3])
def test_writer_video_settings_are_causal(codec, shared, tmp_path):
    encoder = rgb_encoder_config(LeRobotWriterConfig(repo_id="local/x", fps=20, video_codec=codec))
    assert shared_part_difference(encoder, tmp_path, shared) == 0


def test_lerobots_default_av1_lets_later_frames_change_earlier_ones(tmp_path):
    """What the option exists for: with lerobot's defaults a key frame is filtered with the frame after it,
    so the first frame decodes differently when only the second differs (as in the simulated suite)."""
    assert rgb_encoder_config(LeRobotWriterConfig(repo_id="local/x", fps=20, video_causal=False)) is None
    from lerobot.configs.video import RGBEncoderConfig

    assert shared_part_difference(RGBEncoderConfig(), tmp_path, 1) > 0
