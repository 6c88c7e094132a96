"""Where do a policy's multi-goal rollouts end? (printed figures, not a test)

    .venv/bin/python benchmarks/rollout_endpoints.py --policy runs/demo/run --dataset runs/demo/dataset

A family rollout that fails has either gone to another target than the one named (the instruction was
not followed) or reached none (the control failed, whatever was understood). For each test episode of a
family's goal tasks (text -> image unless `--pairs`, test seeds `--seed`+i as `any2policy eval` uses) it
measures, at the last step, the distance from the point that must reach the goal (the hand for reach,
the puck for push) to every target of the scene, and prints per family how many episodes

* succeeded;
* ended within `--near` metres of the named target / of another target / of none.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np


def endpoint(env, task: str) -> tuple[np.ndarray, int]:
    """(distance [G] from the moved point to each target of the scene, index of the named target)."""
    mw, fam = env.mw, env.task.family_spec
    point = np.asarray(mw.tcp_center if task.startswith("reach") else mw._get_pos_objects()[:3])
    names = [t.colour for t in fam.targets]
    return np.linalg.norm(mw.target_positions() - point, axis=1), names.index(task.rsplit("-", 1)[1])


OUTCOMES = ("success", "near the named target", "near another target", "near no target")


def classify(success: bool, dist: np.ndarray, named: int, near: float) -> str:
    if success:
        return "success"
    if dist[named] < near:
        return "near the named target"
    return "near another target" if (dist < near).any() else "near no target"


def tally(ctx: dict, tasks: list[str], pair: str, seeds: range, near: float) -> dict[str, collections.Counter]:
    """family -> Counter of `classify` outcomes over `tasks` x `seeds`, rolled out in the harness's
    context `ctx` (`any2policy.eval.loading.build_context`) exactly as `any2policy eval` rolls them."""
    from any2policy.eval.harness import _env_for
    from any2policy.eval.pairings import Pairing
    from any2policy.eval.rollout import run_episode

    pairing = Pairing.parse(pair)
    out: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for task in tasks:
        for seed in seeds:
            env = _env_for(ctx, task, seed)
            instruction, _ = ctx["instructions"](task, pairing, seed)
            ep = run_episode(env, ctx["policy"], instruction, pairing, ctx["builder"], seed, ctx["max_steps"])
            dist, named = endpoint(env, task)
            out[task.rsplit("-", 1)[0]][classify(ep.success, dist, named, near)] += 1
    return out


def main() -> None:
    from any2policy.common.mujoco_setup import setup_mujoco

    setup_mujoco()
    import torch

    from any2policy.eval.harness import EvalConfig
    from any2policy.eval.loading import build_context, dataset_tasks

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", required=True, help="a training run, expert or random (as for `any2policy eval`)")
    ap.add_argument("--dataset", required=True, type=Path, help="the dataset with the instruction assets")
    ap.add_argument("--families", default="reach,push", help="comma-separated families (default: %(default)s)")
    ap.add_argument("--pairs", default="text:image", help="comma-separated pairings (default: %(default)s)")
    ap.add_argument("--episodes", type=int, default=6, help="test episodes per task x pairing (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=10000, help="first test seed (default: %(default)s)")
    ap.add_argument("--near", type=float, default=0.08, help="'near' radius in metres (default: %(default)s)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    ctx = build_context(EvalConfig(policy=args.policy, out=str(ROOT / "runs" / "rollout_endpoints"),
                                   dataset=str(args.dataset), episodes=args.episodes, seed=args.seed))
    tasks = sorted(t for t in dataset_tasks(args.dataset) if t.rsplit("-", 1)[0] in args.families.split(","))
    for pair in args.pairs.split(","):
        for fam, c in tally(ctx, tasks, pair, range(args.seed, args.seed + args.episodes), args.near).items():
            print(f"{pair:18s} {fam:6s} ({sum(c.values())} episodes): " + ", ".join(f"{k} {c[k]}" for k in OUTCOMES))


if __name__ == "__main__":
    main()
