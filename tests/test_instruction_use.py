"""benchmarks/instruction_use.py: the instruction-swap figures, on a tiny policy with synthetic tokens."""

from __future__ import annotations

from pathlib import Path

import torch
from _bench import load_benchmark
from _synth_policy import synth_batch, tiny_config

from any2policy.policy import Any2Policy

REPO = Path(__file__).resolve().parents[1]


def _module():
    return load_benchmark("instruction_use")


def _frames(cfg, goals, n=4):
    """Per goal, n single-frame samples (image + state + that goal's text), as CachedBCDataset yields them."""
    out = {}
    for k, g in enumerate(goals):
        b = synth_batch(n, cfg, seed=k)
        text = torch.randn(1, b["ins.text"].shape[-1], generator=torch.Generator().manual_seed(100 + k))
        out[g] = [{"obs.image": b["obs.image"][i], "obs.state": b["obs.state"][i], "ins.text": text,
                   "action": b["action"][i]} for i in range(n)]
    return out


def test_swap_figures_measure_whether_the_instruction_moves_the_action():
    mod = _module()
    cfg = tiny_config(observations=("image", "state"), instructions=("text",))
    torch.manual_seed(0)
    policy = Any2Policy(cfg).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.normal_(0.0, 0.3)
    goals = ["reach-a", "reach-b", "reach-c"]
    frames = _frames(cfg, goals)
    moved, own, total = mod.family_figures(policy, frames, goals)
    assert total == 12 and 0 <= own <= total and moved > 1e-3

    # Every goal given the same text: swapping changes nothing, and no goal's own instruction can win.
    same = {g: [dict(x, **{"ins.text": frames[goals[0]][0]["ins.text"]}) for x in fs] for g, fs in frames.items()}
    moved, own, total = mod.family_figures(policy, same, goals)
    assert moved == 0.0
    # ties go to the first goal: only its own frames count as "closest"
    assert own == len(frames[goals[0]])


class _GoalOracle:
    """Stands in for a goal-head policy: predicts the target of the goal whose text it is given (or,
    `stuck`, always the first goal's), in metres, from the layouts it was handed."""

    def __init__(self, texts, targets, stuck=False):
        self.texts, self.targets, self.stuck = texts, targets, stuck
        self.goal_mean, self.goal_std = torch.zeros(3), torch.ones(3)

    def forward_with_goal(self, batch):
        asked = next(g for g, t in self.texts.items() if torch.equal(batch["ins.text"][0], t))
        asked = next(iter(self.texts)) if self.stuck else asked
        return None, torch.stack([self.targets[int(e)][asked] for e in batch["episode_index"]])


def test_goal_figures_score_where_the_head_puts_the_named_target():
    mod = _module()
    cfg = tiny_config(observations=("image", "state"), instructions=("text",))
    goals = ["reach-a", "reach-b", "reach-c"]
    frames = _frames(cfg, goals)
    for k, g in enumerate(goals):  # goal k's frames come from episodes 10k.. with their own layouts
        for i, x in enumerate(frames[g]):
            x["episode_index"] = torch.tensor(10 * k + i)
    gen = torch.Generator().manual_seed(5)
    targets = {int(x["episode_index"]): {h: torch.rand(3, generator=gen) for h in goals}
               for fs in frames.values() for x in fs}
    texts = {g: frames[g][0]["ins.text"] for g in goals}
    hit, total, err = mod.goal_figures(_GoalOracle(texts, targets), frames, goals, targets)
    assert (hit, total) == (36, 36) and err < 1e-6  # every (scene, asked goal) pair
    hit, total, err = mod.goal_figures(_GoalOracle(texts, targets, stuck=True), frames, goals, targets)
    assert (hit, total) == (12, 36) and err > 0.05  # right only when the first goal is the one asked
