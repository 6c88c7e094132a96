"""Milliseconds per frame of the bird's-eye map (`any2policy.data.bev.lift_to_bev`), on the suite's own scene.

    MUJOCO_GL=osmesa .venv/bin/python benchmarks/bev.py [--task drawer-open] [--repeats 200] [--png docs/bev_example.png]

Renders the scene camera of one simulated task (128 x 128 RGB + metric depth, the dataset's resolution),
lifts it into the table's map with the suite recipe's camera -> world extrinsics (5 cm cells over
x -0.4..0.4, y 0.3..1.0 m: 16 x 14), pooling 9 x 9 grid features of width 128 (the builtin image
encoder's grid) and the rgb, and prints the median wall and CPU milliseconds per frame on one thread (issue
29's budget: <= 5 ms), with the share of cells the camera sees. `--png` draws the camera frame beside the
map's occupancy, height and colour.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "osmesa")
ROOT = Path(__file__).resolve().parents[1]


def scene_frame(task: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rgb [H, W, 3], depth [H, W] m, K [3, 3], camera -> world [4, 4]) of the task's scene camera."""
    from any2policy.data.recipe import Recipe
    from any2policy.envs.suite import make_env

    env = make_env(task, seed, split="test")
    obs = env.reset()
    cam = next(iter(obs.depth))
    recipe = Recipe.load(ROOT / "datasets" / "metaworld-any" / "recipe.yaml")
    return obs.images[cam], obs.depth[cam], np.asarray(obs.K[cam]), np.asarray(recipe.pointcloud.extrinsics)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="drawer-open")
    p.add_argument("--seed", type=int, default=20000)
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--png", help="write the camera frame beside the map here")
    args = p.parse_args()

    from any2policy.data.bev import BevConfig, lift_to_bev

    rgb, depth, K, T = scene_frame(args.task, args.seed)
    cfg = BevConfig()
    grid = np.random.default_rng(0).standard_normal((9, 9, 128)).astype(np.float32)
    lift_to_bev(depth, K, T, cfg, grid=grid, rgb=rgb)  # warm the per-camera ray cache
    wall, cpu = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        bev = lift_to_bev(depth, K, T, cfg, grid=grid, rgb=rgb)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    seen = float((bev[..., -2] > 0).mean())
    print(f"{args.task} seed {args.seed}: depth {depth.shape[1]}x{depth.shape[0]}, map {cfg.shape[0]}x{cfg.shape[1]} "
          f"cells of {cfg.cell * 100:g} cm, {bev.shape[-1]} channels (grid 128 + rgb 3 + occupancy + height)")
    print(f"lift_to_bev: median {1e3 * statistics.median(wall):.2f} ms wall, {1e3 * statistics.median(cpu):.2f} ms CPU "
          f"per frame over {args.repeats} (p90 wall {1e3 * sorted(wall)[int(0.9 * len(wall))]:.2f} ms); "
          f"cells seen {100 * seen:.0f} %")
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 4, figsize=(13, 3.3))
        ext = (cfg.x[0], cfg.x[1], cfg.y[0], cfg.y[1])
        ax[0].imshow(rgb)
        ax[0].set_title("scene camera", fontsize=9)
        ax[0].axis("off")
        for a, img, title in ((ax[1], bev[..., -2], "occupancy log(1 + points)"),
                              (ax[2], bev[..., -1], "height above the table (m)")):
            im = a.imshow(img.T, origin="lower", extent=ext)
            fig.colorbar(im, ax=a, fraction=0.046)
            a.set_title(title, fontsize=9)
        ax[3].imshow(np.clip(bev[..., 128:131], 0, 1).transpose(1, 0, 2), origin="lower", extent=ext)
        ax[3].set_title("mean colour per cell", fontsize=9)
        for a in ax[1:]:
            a.set_xlabel("x (m)", fontsize=8)
            a.set_ylabel("y (m)", fontsize=8)
        fig.tight_layout()
        fig.savefig(args.png, dpi=100)
        print(f"picture: {args.png}")


if __name__ == "__main__":
    main()
