"""Cost of the per-episode Foxglove MCAP: milliseconds per frame and file size, JPEG vs H.264.

    .venv/bin/python benchmarks/mcap_episode.py [--seconds 5] [--fps 30]

Content: a 640x480 textured scene moving under the camera (not random noise, which no codec
compresses), a matching depth map with 2 mm noise, a 1024-point cloud from that depth, a 7-joint
state, a 7-d action and an instruction. Prints wall and CPU ms per episode frame and MB per second of
recording for each image format, and the real-time factor (recording seconds per wall second).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from any2policy.data.episode import AlignedEpisode
from any2policy.data.messages import CameraInfoMsg
from any2policy.data.pointcloud import PointCloudConfig, depth_to_points
from any2policy.data.writers.mcap_episode import McapEpisodeConfig, write_episode_mcap

H, W = 480, 640
K = np.array([[550.0, 0, W / 2], [0, 550.0, H / 2], [0, 0, 1]])


def scene(T: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    texture = rng.integers(0, 255, (H // 8, (W + 8 * T) // 8, 3), dtype=np.uint8).repeat(8, 0).repeat(8, 1)
    rgb = np.empty((T, H, W, 3), np.uint8)
    depth = np.empty((T, H, W), np.float32)
    for k in range(T):
        shift = 2 * k  # the table slides 2 px per frame
        rgb[k] = texture[:, shift:shift + W]
        d = 0.9 + 0.2 * v / H
        box = (np.abs(u - (200 + shift) % W) < 60) & (np.abs(v - 260) < 50)
        d[box] -= 0.1
        depth[k] = d + rng.normal(0, 0.002, (H, W))
    return {"rgb": rgb, "depth": depth}


def episode(T: int, fps: float) -> AlignedEpisode:
    s = scene(T)
    clouds = [depth_to_points(s["depth"][k], K, s["rgb"][k], PointCloudConfig()) for k in range(T)]
    t = np.arange(T)[:, None] / fps
    state = np.sin(t + np.arange(7)).astype(np.float32)
    info = CameraInfoMsg(W, H, K, np.zeros(5), "plumb_bob", "scene_cam")
    return AlignedEpisode(
        source=Path("bench.mcap"), index_in_source=0, fps=fps, t0_ns=0,
        frames={"observation.images.scene": s["rgb"], "observation.images.scene_depth": s["depth"],
                "observation.pointcloud": np.stack([c[0] for c in clouds]),
                "observation.pointcloud_mask": np.stack([c[1] for c in clouds]),
                "observation.state": state, "action": np.roll(state, -1, 0)},
        texts={"instruction.text": ["open the drawer"] * T}, task="open the drawer",
        feature_names={"observation.state": [f"j{i}" for i in range(7)]},
        camera_info={"observation.images.scene": info, "observation.images.scene_depth": info})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--fps", type=float, default=30.0)
    args = ap.parse_args()
    T = int(args.seconds * args.fps)
    ep = episode(T, args.fps)
    print(f"episode: {T} frames ({args.seconds:g} s at {args.fps:g} fps), RGB + depth {W}x{H}, 1024-point cloud")
    print(f"{'images':>10} {'wall ms/frame':>14} {'cpu ms/frame':>13} {'MB/s of rec.':>13} {'real-time x':>12}")
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, comp in (("jpeg", "zstd"), ("h264", "zstd"), ("jpeg", "lz4")):
            path = Path(tmp) / f"{fmt}.mcap"
            t, c = time.perf_counter(), time.process_time()
            write_episode_mcap(path, ep, McapEpisodeConfig(image_format=fmt, compression=comp))
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            mb = path.stat().st_size / 1e6
            print(f"{fmt + '/' + comp:>10} {1e3 * wall / T:>14.1f} {1e3 * cpu / T:>13.1f} {mb / args.seconds:>13.2f} "
                  f"{args.seconds / wall:>12.2f}")


if __name__ == "__main__":
    main()
