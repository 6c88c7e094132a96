"""Can a family's targets be located from the frozen builtin image tokens? Prints probe errors.

    .venv/bin/python benchmarks/target_probe.py [--family reach-colors] [--layouts 300]
        [--scale 1.0] [--height none|0.15|0.08:0.3] [--train 40,200]

Renders the first scene frame of `--layouts` training-split layouts (no rollouts), encodes it with the
builtin image encoder (81 tokens x 128, the tokens every policy gets), and fits a ridge regression
from the flattened tokens to every target's (x, y, z). Errors are mean absolute errors on the last 100
layouts, with each training-set size of `--train`, next to the error of predicting the mean.
`--scale` multiplies the targets' sizes and `--height` sets the targets' height, one value or a LOW:HIGH
range (both relative to the suite's definition), so a scene change can be measured before anything is
recorded. The suite before 2316dc3 (2026-12-16) is `--scale 0.625 --height 0.08:0.3`. Figures and the
decision they led to: docs/sim_suite.md ("Air targets").
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from any2policy.common.mujoco_setup import setup_mujoco

setup_mujoco()
import numpy as np
import torch

from any2policy.envs import tasks as suite_tasks

N_TEST = 100


def render_layouts(family: str, n: int, scale: float, height: tuple[float, float] | None) -> tuple[np.ndarray, np.ndarray]:
    """(first frames [n, H, W, 3] uint8, target positions [n, 3 * n_targets]) of n training layouts."""
    fam = suite_tasks.FAMILIES[family]
    targets = tuple(dataclasses.replace(t, size=tuple(s * scale for s in t.size)) for t in fam.targets)
    low, high = list(fam.target_low), list(fam.target_high)
    if height is not None:
        low[2], high[2] = height
    # The env reads FAMILIES when it is built: patch this process's copy only.
    suite_tasks.FAMILIES[family] = dataclasses.replace(fam, targets=targets, target_low=tuple(low),
                                                        target_high=tuple(high))
    from any2policy.envs.suite import make_env

    env = make_env(suite_tasks.family_tasks(family)[0], 0, split="train")
    frames, pos = [], []
    try:
        for seed in range(n):
            obs = env.reset(seed=seed, split="train")
            frames.append(obs.images["scene"])
            pos.append(env.mw.target_positions().reshape(-1))
    finally:
        env.close()
    return np.stack(frames), np.stack(pos)


LAMBDAS = (1e1, 1e2, 1e3, 1e4)


def ridge_predict(xtr: np.ndarray, ytr: np.ndarray, xte: np.ndarray, lam: float) -> np.ndarray:
    """Ridge regression fitted on (xtr, ytr), predicting xte (features standardised on xtr)."""
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    a, b = (xtr - mu) / sd, (xte - mu) / sd
    alpha = np.linalg.solve(a @ a.T + lam * np.eye(len(a)), ytr - ytr.mean(0))  # dual form: features >> rows
    return b @ (a.T @ alpha) + ytr.mean(0)


def mae(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Mean absolute error [3] (x, y, z) over layouts and targets."""
    return np.abs(pred - y).reshape(len(y), -1, 3).mean(axis=(0, 1))


def choose_lambda(xtr: np.ndarray, ytr: np.ndarray, folds: int = 5) -> float:
    """The ridge strength with the lowest cross-validated error on the training layouts alone (picking it
    by the held-out error, as this script once did, reported the best of four fits to the test set)."""
    idx = np.array_split(np.arange(len(xtr)), folds)
    def cv(lam: float) -> float:
        err = 0.0
        for k in idx:
            rest = np.setdiff1d(np.arange(len(xtr)), k)
            err += float(mae(ridge_predict(xtr[rest], ytr[rest], xtr[k], lam), ytr[k]).sum()) * len(k)
        return err
    return min(LAMBDAS, key=cv)


def ridge_mae(x: np.ndarray, y: np.ndarray, n_train: int) -> tuple[np.ndarray, float]:
    """(MAE [3] on the last N_TEST rows, lambda) of a ridge fit on the first n_train, its lambda chosen by
    cross-validation on those n_train only."""
    xtr, ytr, xte, yte = x[:n_train], y[:n_train], x[-N_TEST:], y[-N_TEST:]
    lam = choose_lambda(xtr, ytr)
    return mae(ridge_predict(xtr, ytr, xte, lam), yte), lam


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--family", default="reach-colors", choices=list(suite_tasks.FAMILIES))
    p.add_argument("--layouts", type=int, default=300)
    p.add_argument("--scale", type=float, default=1.0, help="multiply the targets' sizes")
    p.add_argument("--height", default="none", help="targets' height (m): Z or LOW:HIGH, or none (the suite's)")
    p.add_argument("--train", default="40,200", help="training-set sizes (layouts)")
    args = p.parse_args()
    sizes = [int(s) for s in args.train.split(",")]
    if args.layouts < max(sizes) + N_TEST:
        p.error(f"--layouts must be at least max(--train) + {N_TEST}")
    torch.set_num_threads(1)
    height = None
    if args.height != "none":
        lo, _, hi = args.height.partition(":")
        height = (float(lo), float(hi or lo))
    frames, pos = render_layouts(args.family, args.layouts, args.scale, height)
    from any2policy.encoders import create_encoders

    with torch.no_grad():
        tokens = create_encoders("builtin").encode_image(frames).reshape(len(frames), -1).numpy()
    base = np.abs(pos[:max(sizes)].mean(0) - pos[-N_TEST:]).reshape(N_TEST, -1, 3).mean(axis=(0, 1))
    cm = lambda v: " ".join(f"{100 * e:.1f}" for e in v)
    print(f"{args.family}: targets x{args.scale:g}, height {args.height}; {args.layouts} layouts, "
          f"MAE x y z (cm) on {N_TEST} held-out layouts")
    print(f"  predict the mean:        {cm(base)}")
    for n in sizes:
        err, lam = ridge_mae(tokens, pos, n)
        print(f"  ridge on {n:>4} layouts:    {cm(err)}   (lambda {lam:g}, 5-fold CV on the training layouts)")


if __name__ == "__main__":
    main()
