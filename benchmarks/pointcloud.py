"""Milliseconds per frame of `depth_to_points` (numpy and Open3D unprojection), 640x480 and 128x128.

    .venv/bin/python benchmarks/pointcloud.py [--repeats 20]

The depth is a tabletop scene (a plane with boxes and sensor noise), not random noise, so the voxel
grid and FPS see realistic occupancy. Prints median wall and CPU milliseconds per configuration and
the per-stage split for the numpy path.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np

from any2policy.data import pointcloud as pc


def tabletop_depth(h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A camera 0.8 m above a tilted table with three boxes; 2 mm noise, 1 % dropouts. -> depth, K, rgb."""
    rng = np.random.default_rng(seed)
    f = 0.9 * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    depth = 0.8 + 0.25 * (v / h)  # table tilted away from the camera
    for cu, cv, s, top in ((0.3, 0.5, 0.12, 0.1), (0.6, 0.6, 0.08, 0.15), (0.75, 0.35, 0.1, 0.05)):
        box = (np.abs(u / w - cu) < s / 2) & (np.abs(v / h - cv) < s / 2)
        depth[box] -= top
    depth += rng.normal(0, 0.002, depth.shape)
    depth[rng.random(depth.shape) < 0.01] = 0
    rgb = np.stack([(u * 255 / w), (v * 255 / h), np.full_like(u, 128)], -1).astype(np.uint8)
    return depth.astype(np.float32), K, rgb


def timeit(fn, repeats: int) -> tuple[float, float]:
    """(median wall ms, median CPU ms of this process). CPU time is the steadier figure on a shared
    machine; wall time is what a user waits (Open3D may use more than one thread)."""
    fn()  # warm caches (ray grid, imports)
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t) * 1000)
        cpu.append((time.process_time() - c) * 1000)
    return float(np.median(wall)), float(np.median(cpu))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    print(f"{'frame':>8} {'method':>7} {'voxel':>6} {'N':>5} {'wall ms':>8} {'cpu ms':>7} {'valid':>6}")
    for h, w in ((480, 640), (128, 128)):
        depth, K, rgb = tabletop_depth(h, w)
        for method in pc.METHODS:
            for voxel in (0.005, 0.0):
                cfg = pc.PointCloudConfig(num_points=1024, voxel_size=voxel, method=method)
                run = partial(pc.depth_to_points, depth, K, rgb, cfg)
                wall, cpu = timeit(run, args.repeats)
                _, mask = run()
                print(f"{w}x{h:<4} {method:>7} {voxel:>6} {1024:>5} {wall:>8.1f} {cpu:>7.1f} {int(mask.sum()):>6}")
        cfg = pc.PointCloudConfig(num_points=1024)
        xyz, col = pc.unproject(depth, K, rgb, cfg)
        vx, _ = pc.voxel_downsample(xyz, col, cfg.voxel_size)
        stages = {
            "unproject": partial(pc.unproject, depth, K, rgb, cfg),
            "voxel": partial(pc.voxel_downsample, xyz, col, cfg.voxel_size),
            "fps": partial(pc.farthest_point_indices, vx, cfg.num_points),
        }
        split = ", ".join(f"{k} {timeit(f, args.repeats)[1]:.1f}" for k, f in stages.items())
        print(f"  {w}x{h} numpy stages (median cpu ms): {split}; {len(xyz)} valid pixels -> {len(vx)} voxels")

if __name__ == "__main__":
    main()
