"""`any2policy cache DATASET --encoders <name|config.yaml>`: build (or resume) the feature cache."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", type=Path, help="LeRobot v3 dataset root (a `convert --out` folder)")
    p.add_argument("--encoders", default="builtin",
                   help="encoder preset name (builtin) or a YAML/JSON EncoderConfig file (default: builtin)")
    p.add_argument("--workers", type=int, default=1, help="encoding processes, one shard at a time each (default 1)")
    p.add_argument("--batch-size", type=int, default=64, help="frames per encoder call (default 64)")
    p.add_argument("--dtype", choices=("float32", "float16"), default="float32",
                   help="token storage type; float16 halves the cache (default float32: tokens equal on-the-fly ones)")


def run(args: argparse.Namespace) -> int:
    from any2policy.common.log import get_logger
    from any2policy.encoders.cache import build_cache

    cache = build_cache(args.dataset, args.encoders, workers=args.workers, batch_size=args.batch_size, dtype=args.dtype)
    m = cache.manifest
    frames = sum(m["episodes"].values())
    get_logger(__name__).info("%s: %d episodes, %d frames, cameras %s, point cloud %s, %.1f MB (%.1f kB/frame)",
                              cache.path, len(m["episodes"]), frames, ", ".join(m["cameras"]) or "none",
                              "yes" if m["pointcloud"] else "no", cache.size_bytes / 1e6,
                              cache.size_bytes / max(frames, 1) / 1e3)
    print(cache.path)
    return 0


COMMANDS = {"cache": (add_arguments, run)}
