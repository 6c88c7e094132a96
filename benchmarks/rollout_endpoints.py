"""Where do a policy's multi-goal rollouts end? (printed figures, not a test)

    .venv/bin/python benchmarks/rollout_endpoints.py --policy runs/demo/run --dataset runs/demo/dataset

A family rollout that fails has either gone to another target than the one named (the instruction was
not followed) or reached none (the control failed, whatever was understood). For each test episode of a
family's goal tasks (text -> image unless `--pairs`, test seeds `--seed`+i as `any2policy eval` uses) it
measures, at the last step, the distance from the point that must reach the goal (the hand for reach,
the puck for push) to every target of the scene, and prints per family how many episodes

* succeeded;
* ended within `--near` metres of the named target / of another target / of none;

which target each episode's hand (reach) or puck (push) came within 5 cm of first (the named one,
another, none: an instruction-blind policy's first target is the same whichever goal is asked), and
how the policy's actions agree with the scripted expert's for the same states along the rollout
(cosine and the ratio of their lengths at control steps 0, 2, 4, ...): a policy that heads the right way
and then slows down long before the goal shows a falling ratio.

On push it also prints the hand-to-puck distance (fingertip centre to puck centre) at the step the
gripper command first passes half-way to closed: a grasp the expert makes within ~2 cm, and one that
starts farther off closes the fingers beside the puck.

`--goal-given` (models with a goal head on hindsight labels) gives every episode the goal the scripted
expert's own episode of the scene gives in hindsight, as `any2policy eval --goal-given` does: what the
actions do when the goal is known. `--split train` rolls out on the recorded training scenes (pass their
seeds, e.g. `--seed 1000000`): a policy that fails there too fails at control, not at generalising.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path
from typing import Self

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np

from any2policy.envs.operators import OPERATORS

OUTCOMES = ("success", "near the named target", "near another target", "near no target")


def classify(success: bool, dist: np.ndarray, named: int, near: float) -> str:
    if success:
        return "success"
    if dist[named] < near:
        return "near the named target"
    return "near another target" if (dist < near).any() else "near no target"


class ExpertTrace:
    """Wraps an env's `step` for one episode: the policy's xyz action and the expert's for the same state."""

    def __init__(self, env):
        self.env = env
        self.policy, self.expert = [], []
        self.hand, self.obj = [], []  # [3] per step after the action: fingertips, object (world, m)
        self.grip = []  # the gripper command per step, as the env applies it
        self.before = []  # fingertips - object distance (m) before each step's action
        self.first = ""  # the episode's first target (any2policy.eval.rollout.FirstTarget), set by `tally`
        self.success = False  # set by `tally`

    def __enter__(self) -> Self:
        self._step = self.env.step

        def step(action):
            self.policy.append(np.clip(np.asarray(action, np.float64), -1.0, 1.0)[:3])  # as the env applies it
            self.grip.append(float(np.clip(np.asarray(action, np.float64)[3], -1.0, 1.0)))
            self.before.append(float(np.linalg.norm(self.env.mw.tcp_center - self.env.mw._get_pos_objects()[:3])))
            self.expert.append(np.clip(self.env.expert_action(), -1.0, 1.0)[:3])
            out = self._step(action)
            self.hand.append(np.array(self.env.mw.tcp_center))
            self.obj.append(np.array(self.env.mw._get_pos_objects()[:3]))
            return out

        self.env.step = step
        return self

    def __exit__(self, *exc) -> None:
        self.env.step = self._step  # envs are reused across episodes


def agreement(traces: list[ExpertTrace], steps) -> list[tuple[int, int, float, float]]:
    """(step, episodes still running, mean cosine policy vs expert, mean |policy| / mean |expert|) per step."""
    rows = []
    for k in steps:
        live = [t for t in traces if len(t.policy) > k]
        if not live:
            break
        a, e = np.stack([t.policy[k] for t in live]), np.stack([t.expert[k] for t in live])
        na, ne = np.linalg.norm(a, axis=1), np.linalg.norm(e, axis=1)
        rows.append((k, len(live), float(((a * e).sum(1) / np.maximum(na * ne, 1e-9)).mean()),
                     float(na.mean() / max(ne.mean(), 1e-9))))
    return rows


PUSH_PHASES = ("over the puck", "on the puck", "puck moved 2 cm", "success")


def push_phases(traces: list[ExpertTrace], successes: list[bool]) -> dict[str, int]:
    """How far push episodes got through the scripted expert's phases (metaworld's SawyerPushV3Policy):
    fingertips within 2 cm of the puck in xy ("over": where the expert stops hovering and descends), then
    also within 4 cm in height ("on": where it closes the gripper and heads for the goal), the puck moved
    2 cm from its start, success. Each count includes the episodes that got further."""
    out = dict.fromkeys(PUSH_PHASES, 0)
    for t, ok in zip(traces, successes):
        if not t.hand:
            continue
        hand, obj = np.stack(t.hand), np.stack(t.obj)
        xy = np.linalg.norm(hand[:, :2] - obj[:, :2], axis=1) < 0.02
        on = xy & (np.abs(hand[:, 2] - obj[:, 2]) < 0.04)
        moved = np.linalg.norm(obj[:, :2] - obj[0, :2], axis=1).max() > 0.02
        reached = [xy.any() or on.any() or moved or ok, on.any() or moved or ok, moved or ok, ok]
        for k, r in zip(PUSH_PHASES, reached):
            out[k] += int(r)
    return out


GRIP_HALF = 0.3  # half-way to the push expert's closed command (0.6; open is 0)


def grasp_distances(traces: list[ExpertTrace]) -> list[float]:
    """Per push episode whose gripper command passes GRIP_HALF: the fingertip-puck distance (m) then."""
    out = []
    for t in traces:
        k = next((i for i, g in enumerate(t.grip) if g > GRIP_HALF), None)
        if k is not None:
            out.append(t.before[k])
    return out


def tally(ctx: dict, tasks: list[str], pair: str, seeds: range, near: float,
          traces: dict[str, list[ExpertTrace]] | None = None, goal_given: bool = False) -> dict[str, collections.Counter]:
    """family -> Counter of `classify` outcomes over `tasks` x `seeds`, rolled out in the harness's
    context `ctx` (`any2policy.eval.loading.build_context`) exactly as `any2policy eval` rolls them.
    `traces` (family -> list) collects each episode's `ExpertTrace`; `goal_given`: each episode's goal
    token and controller read the expert's hindsight goal of the scene (`rollout.give_expert_goal`)."""
    from any2policy.envs.tasks import get_task
    from any2policy.eval.harness import _env_for
    from any2policy.eval.pairings import Pairing
    from any2policy.eval.rollout import give_expert_goal, run_episode

    pairing = Pairing.parse(pair)
    out: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)

    for task in tasks:
        fam = get_task(task).family_spec.base  # "reach" / "push" / "pick-place"
        for seed in seeds:
            env = _env_for(ctx, task, seed)
            instruction, _ = ctx["instructions"](task, pairing, seed)
            if goal_given:
                give_expert_goal(ctx["policy"], env, ctx["max_steps"])
            with ExpertTrace(env) as trace:
                ep = run_episode(env, ctx["policy"], instruction, pairing, ctx["builder"], seed, ctx["max_steps"])
            trace.first, trace.success = ep.first_target, ep.success
            if traces is not None:
                traces.setdefault(fam, []).append(trace)
            dist, named = env.target_distances()
            out[fam][classify(ep.success, dist, named, near)] += 1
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
    ap.add_argument("--seed", type=int, default=EvalConfig.seed,
                    help="first test seed, as `any2policy eval --seed` (default: %(default)s)")
    ap.add_argument("--mesh-faces", type=int, default=EvalConfig.mesh_faces,
                    help="triangles per mesh the renderer draws; match the recording, as for `any2policy eval` "
                         "(default: %(default)s)")
    ap.add_argument("--near", type=float, default=0.08, help="'near' radius in metres (default: %(default)s)")
    ap.add_argument("--operator", choices=OPERATORS, default="metaworld",
                    help="the scripted operator the agreement is measured against: the one the data was recorded "
                         "with (default: %(default)s)")
    ap.add_argument("--goal-given", action="store_true",
                    help="give every episode the expert's hindsight goal of its scene (as `any2policy eval --goal-given`)")
    ap.add_argument("--split", choices=("test", "train"), default="test",
                    help="test scenes (default), or the recorded training scenes (with their seeds, e.g. --seed 1000000)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    ctx = build_context(EvalConfig(policy=args.policy, out=str(ROOT / "runs" / "rollout_endpoints"),
                                   dataset=str(args.dataset), episodes=args.episodes, seed=args.seed,
                                   operator=args.operator, mesh_faces=args.mesh_faces))
    from any2policy.envs.suite import make_env
    from any2policy.envs.tasks import get_task
    from any2policy.eval.harness import check_goal_given

    if args.goal_given:
        check_goal_given(args.policy)
    if args.split == "train":
        ctx["make_env"] = lambda task, seed: make_env(task, seed, ctx["sim"], split="train")
    # the multi-goal families' tasks only: the stock `reach` / `push` of the paper suite have no targets
    tasks = sorted(t for t in dataset_tasks(args.dataset)
                   if get_task(t).family_spec is not None and get_task(t).family_spec.base in args.families.split(","))
    for pair in args.pairs.split(","):
        traces: dict[str, list[ExpertTrace]] = {}
        seeds = range(args.seed, args.seed + args.episodes)
        for fam, c in tally(ctx, tasks, pair, seeds, args.near, traces, args.goal_given).items():
            print(f"{pair:18s} {fam:6s} ({sum(c.values())} episodes): " + ", ".join(f"{k} {c[k]}" for k in OUTCOMES))
            first = collections.Counter(t.first for t in traces[fam])
            print("    first target within 5 cm: " + ", ".join(f"{k} {first[k]}" for k in ("named", "another", "none")))
            if fam == "push":
                phases = push_phases(traces[fam], [t.success for t in traces[fam]])
                print("    push phases reached: " + ", ".join(f"{k} {v}" for k, v in phases.items()))
                d = np.asarray(grasp_distances(traces[fam])) * 100
                if len(d):
                    print(f"    hand-puck distance when the gripper passes half-way ({len(d)} episodes): median "
                          f"{np.median(d):.1f} cm, quartiles {np.percentile(d, 25):.1f}-{np.percentile(d, 75):.1f} cm")
            print("    agreement with the expert (step: episodes, cosine, |policy|/|expert|): " + " | ".join(
                f"{k}: {n}, {cos:+.2f}, {ratio:.2f}" for k, n, cos, ratio in agreement(traces[fam], range(0, 40, 2))))


if __name__ == "__main__":
    main()
