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


def test_inspect_and_train_flag_a_dataset_whose_video_leaks(tmp_path, caplog):
    """A dataset written with codec defaults (here h264, as lerobot writes it) is named by `inspect` and
    by the trainer; the writer's causal options in info.json silence both."""
    import json
    import logging
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from _synth_encoders import make_dataset
    from test_train_cli import run_in_process

    from any2policy.data.inspect import inspect_text
    from any2policy.data.writers.lerobot import CAUSAL_OPTIONS, video_leak

    root = make_dataset(tmp_path / "ds", with_pointcloud=False)
    info_path = root / "meta" / "info.json"
    assert "LEAKS LATER FRAMES: h264 without tune=zerolatency" in inspect_text(root)
    assert "warning   1 video feature(s)" in inspect_text(root)
    (tmp_path / "tiny.yaml").write_text("policy: {d_model: 16, n_head: 2, n_layer: 1, tokenlearner_hidden: 8}\n")
    argv = ["--dataset", str(root), "--config", str(tmp_path / "tiny.yaml"), "--steps", "1", "--batch-size", "2",
            "--threads", "1", "--observations", "image,state", "--instructions", "text"]
    logging.getLogger("any2policy").addHandler(caplog.handler)  # the package logger does not propagate
    try:
        run_in_process([*argv, "--out", str(tmp_path / "leaky")])
        assert "observation.images.scene: h264 without tune=zerolatency" in caplog.text
        caplog.clear()
        info = json.loads(info_path.read_text())
        info["features"]["observation.images.scene"]["info"]["video.extra_options"] = dict(CAUSAL_OPTIONS["h264"])
        info_path.write_text(json.dumps(info))
        run_in_process([*argv, "--out", str(tmp_path / "causal")])
        assert "video_causal" not in caplog.text
    finally:
        logging.getLogger("any2policy").removeHandler(caplog.handler)
    assert "observation.images.scene  video" in inspect_text(root) and "h264, causal" in inspect_text(root)
    # the rules: AV1 needs both low delay and no temporal filter; lossless depth video never leaks
    av1 = {"dtype": "video", "info": {"video.codec": "av1", "video.extra_options": {}}}
    assert "SVT-AV1 defaults" in video_leak(av1)
    av1["info"]["video.extra_options"] = {"svtav1-params": "pred-struct=1"}
    assert video_leak(av1)
    av1["info"]["video.extra_options"] = dict(CAUSAL_OPTIONS["libsvtav1"])
    assert video_leak(av1) is None
    assert video_leak({"dtype": "video", "info": {"video.codec": "hevc", "is_depth_map": True}}) is None
    assert video_leak({"dtype": "image"}) is None
