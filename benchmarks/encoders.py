"""Encoder and feature-cache figures: encode throughput per modality and backend, cache size per frame,
and training-sample throughput from the cache vs decoding video + encoding on the fly.

    .venv/bin/python benchmarks/encoders.py                 # all figures (~3-5 min on 2 cores)
    .venv/bin/python benchmarks/encoders.py --skip-hf       # builtin only

The dataset is a copy of the real SO-101 LeRobot v3 dataset (AV1 640x360, 1782 frames) unless
`--dataset DIR` names another. `hf` throughput uses randomly initialised towers of the real sizes
(DINOv2-S/14 at 126 px, CLIP ViT-B/32 at 224 px, wav2vec2-base): speed does not depend on the weights.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("ANY2POLICY_NO_PROGRESS", "1")

from any2policy.encoders import CachedBCDataset, SampleConfig, create_encoders, ensure_cache

REAL = ROOT.parent / "shared" / "data" / "real" / "so101_lerobot_v30"


def rate(fn, n_items: int, repeat: int = 3) -> float:
    """Items per second of `fn()` (best of `repeat`, after one warm-up call)."""
    fn()
    best = min(_timed(fn) for _ in range(repeat))
    return n_items / best


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def encode_throughput(enc, label: str, rows: list, batch: int = 32) -> None:
    """Items/s per modality. Pretrained-size towers get smaller batches (they run at ~1-3 items/s here)."""
    rng = np.random.default_rng(0)
    small = not label.startswith("builtin")
    batch = 8 if small else batch
    for h, w in ((128, 128), (360, 640)):
        img = rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8)
        rows.append((label, f"image {w}x{h} -> 81 x {enc.dims['image']}", rate(lambda img=img: enc.encode_image(img), batch)))
    vid = rng.integers(0, 256, (1 if small else 4, 8, 128, 128, 3), dtype=np.uint8)
    rows.append((label, "video 8 x 128x128 (frames/s)", rate(lambda: enc.encode_video(vid), vid.shape[0] * 8)))
    if label.startswith("builtin"):
        pc = rng.normal(size=(16, 1024, 6)).astype(np.float32)
        rows.append((label, f"point cloud 1024 pts -> 256 x {enc.dims['pointcloud']}", rate(lambda: enc.encode_pointcloud(pc), 16)))
    texts = ["pick up the red cube and put it in the drawer"] * batch
    rows.append((label, f"text -> 1 x {enc.dims['text']}", rate(lambda: enc.encode_text(texts), batch)))
    clips = [rng.normal(size=32000).astype(np.float32) * 0.1 for _ in range(2 if small else 8)]
    rows.append((label, f"audio 2 s @ 16 kHz -> 1 x {enc.dims['audio']}", rate(lambda: enc.encode_audio(clips), len(clips))))


def real_size_hf(tmp: Path):
    import transformers as tf

    tf.Dinov2Model(tf.Dinov2Config()).save_pretrained(tmp / "dinov2-s")  # defaults: ViT-S/14 sizes of DINOv2-small
    cv = tf.CLIPVisionConfig(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                             image_size=224, patch_size=32)
    tf.CLIPVisionModel(cv).save_pretrained(tmp / "clip-b32")
    tf.Wav2Vec2Model(tf.Wav2Vec2Config()).save_pretrained(tmp / "wav2vec2-base")
    return (create_encoders({"image": {"backend": "hf", "path": str(tmp / "dinov2-s"), "image_size": 126},
                             "audio": {"backend": "hf", "path": str(tmp / "wav2vec2-base")}}),
            create_encoders({"image": {"backend": "hf", "path": str(tmp / "clip-b32")}}))


def sample_throughput(root: Path, cache, batch: int = 64, batches: int = 20) -> tuple[float, float]:
    """(cached samples/s, on-the-fly samples/s) for the same random batches of frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg = SampleConfig(split=None, video_frames=4)
    ds = CachedBCDataset(root, cache, cfg)
    rng = np.random.default_rng(0)
    idx = [rng.choice(len(ds), batch, replace=False) for _ in range(batches)]
    collate = torch.utils.data.default_collate

    def cached():
        for b in idx:
            collate([ds[int(i)] for i in b])

    cam = cache.cameras[0]
    lr = LeRobotDataset("local/bench", root=root, video_backend="pyav")
    enc = create_encoders(cache.encoder_config)

    def on_the_fly(n_batches: int):
        for b in idx[:n_batches]:
            frames = [(lr[int(i)][cam].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for i in b]
            # The current frame only, no video window or point cloud: a lower bound on the on-the-fly cost,
            # so the speed-up printed is conservative.
            enc.encode_image(np.stack(frames))

    cached()  # warm-up: first touch of the memory maps (page cache)
    t_cached = min(_timed(cached) for _ in range(3)) / batches
    on_the_fly(1)  # warm-up: decoder and encoder start-up
    n_fly = 3
    t_fly = _timed(lambda: on_the_fly(n_fly)) / n_fly
    return batch / t_cached, batch / t_fly


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, default=None, help="LeRobot v3 root to cache (default: a copy of SO-101)")
    p.add_argument("--skip-hf", action="store_true", help="builtin encoders only")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2: the target machine)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows: list[tuple[str, str, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        encode_throughput(create_encoders("builtin"), "builtin", rows)
        if not args.skip_hf:
            dino, clip = real_size_hf(tmp)
            encode_throughput(dino, "hf dinov2-s/14 126px + wav2vec2-base", rows)
            rows.append(("hf clip vit-b/32 224px", "image 128x128 -> 81 x 768",
                         rate(lambda: clip.encode_image(np.zeros((8, 128, 128, 3), np.uint8)), 8)))
        print(f"\nencode throughput ({args.threads} torch threads, items/s)")
        for label, what, r in rows:
            print(f"  {label:<40} {what:<40} {r:9.1f}")

        src = args.dataset or REAL
        if not Path(src).is_dir():
            print(f"no dataset: {src} missing; pass --dataset")
            return 1
        # a scratch copy without its cache: a dataset that has one would time a no-op (and get a cache written)
        root = tmp / Path(src).name
        shutil.copytree(src, root, ignore=shutil.ignore_patterns("cache"))
        frames = None
        t = time.perf_counter()
        cache = ensure_cache(root, "builtin")
        build_s = time.perf_counter() - t
        frames = sum(cache.manifest["episodes"].values())
        print(f"\ncache build ({root.name}, builtin): {frames} frames in {build_s:.1f} s = {frames / build_s:.1f} frames/s "
              f"(decode + encode, 1 worker)")
        print(f"cache size: {cache.size_bytes / 1e6:.1f} MB = {cache.size_bytes / frames / 1e3:.1f} kB per frame "
              f"(float32; --dtype float16 halves it)")
        cached, fly = sample_throughput(root, cache)
        print("\ntraining samples/s, batch 64 (obs.image + obs.video t=4 + text + actions):")
        print(f"  from the cache:                  {cached:9.1f}")
        print(f"  decode video + encode on the fly:{fly:9.1f}")
        print(f"  speed-up: {cached / fly:.0f}x (target >= 20x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
