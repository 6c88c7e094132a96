"""How far is a test layout from the training layouts? Prints nearest-neighbour distances per family.

    .venv/bin/python benchmarks/split_gap.py [--families reach-colors,push-colors] [--train 42] [--test 60]

Draws `--train` training-split and `--test` test-split layouts of each family from the suite's own
sampler (`any2policy/envs/positions.py`, no rendering) and prints, for every target of every test
layout, the xy distance to the nearest target of any training layout: median and minimum. `--train 42`
is the `small` suite (14 training episodes x 3 goal tasks a family). The same figures for the rule used
until d4d7180 (one hash over the whole reset vector) are printed beside them; that rule is rebuilt
here from `cell_split`, since the sampler no longer uses it. Figures: docs/sim_suite.md ("Positions and
splits").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from any2policy.common.mujoco_setup import setup_mujoco

setup_mujoco()
import numpy as np

from any2policy.envs.positions import SPLITS, PositionSampler, cell_size, cell_split
from any2policy.envs.suite import make_env
from any2policy.envs.tasks import family_tasks


def whole_vector_draw(low: np.ndarray, high: np.ndarray, split: str, seed: int) -> np.ndarray:
    """The rule before d4d7180: a reset vector is kept when the cell of the whole vector is the split's."""
    rng, cell_m = np.random.default_rng([SPLITS.index(split), seed]), cell_size(low, high)
    for _ in range(100_000):
        vec = rng.uniform(low, high)
        if cell_split(vec, cell_m) == split:
            return vec
    raise RuntimeError(f"no {split} cell found in the reset space")


RULES = ("per part (now)", "whole vector (until d4d7180)")


def draw(rule: str, low: np.ndarray, high: np.ndarray, family: str, split: str, seed: int) -> np.ndarray:
    """One layout of `split` under `rule` (one of RULES)."""
    if rule == RULES[0]:
        return PositionSampler(low, high, split, family, seed).draw()
    return whole_vector_draw(low, high, split, seed)


def nearest_target_cm(train: np.ndarray, test: np.ndarray) -> np.ndarray:
    """[n_test * G] xy distance (cm) from each test target to the nearest training target (layouts [N, 3 + 3G])."""
    tr, te = train[:, 3:].reshape(-1, 3)[:, :2], test[:, 3:].reshape(-1, 3)[:, :2]
    return 100 * np.linalg.norm(te[:, None] - tr[None], axis=-1).min(axis=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--families", default="reach-colors,push-colors")
    ap.add_argument("--train", type=int, default=42, help="training layouts per family (default: %(default)s, as at small)")
    ap.add_argument("--test", type=int, default=60, help="test layouts per family (default: %(default)s)")
    args = ap.parse_args(argv)
    print("| family | rule | nearest training target to a test target (xy): median | min |")
    print("|---|---|---|---|")
    for family in args.families.split(","):
        env = make_env(family_tasks(family)[0], 0, render=False)
        low, high = env.mw.reset_space()
        env.close()
        for rule in RULES:
            train = np.array([draw(rule, low, high, family, "train", k) for k in range(args.train)])
            test = np.array([draw(rule, low, high, family, "test", 10**6 + k) for k in range(args.test)])
            d = nearest_target_cm(train, test)
            print(f"| {family} | {rule} | {np.median(d):.2f} cm | {d.min():.2f} cm |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
