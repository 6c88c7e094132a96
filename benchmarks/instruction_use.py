"""Does a trained policy use the instruction on the multi-goal families? (printed figures, not a test)

    .venv/bin/python benchmarks/instruction_use.py --policy runs/demo/run --dataset runs/demo/dataset

For every test-split frame of a family's goal tasks (e.g. reach-blue / -green / -yellow) the policy
predicts the next action three times: with the frame's own text instruction and with each sibling
goal's, everything else unchanged. It prints, per family:

* how much the swap moves the predicted action (mean |delta|, normalised action units);
* how often the frame's own instruction gives the prediction closest to the demonstrated action
  (chance: 1 in the number of goals). A policy that reads the goal scores well above chance here;
* how far apart the goals' text tokens are (cosine within one goal's paraphrases vs between goals);
* the first two again on each episode's opening frames alone (`--opening`), where only the instruction
  can tell the goal: later, the hand's heading already shows which target the demo goes to.

An instruction the policy ignores moves the action by ~0; one that it reads but cannot ground moves it
without the own instruction winning more often than chance.

For a policy trained with the goal head (`train --goal-weight`) it also prints where the head puts the
asked target: with each goal's instruction in turn, how often the predicted point is nearer that
goal's target than the family's other targets (chance: 1 in the number of goals), and its error in cm.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

from any2policy.common.config import from_dict
from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache
from any2policy.envs.tasks import get_task
from any2policy.eval.loading import dataset_tasks
from any2policy.policy.modeling_any2policy import Any2Policy

# what the policy reads of a collated batch: every observation it was trained on, the text instruction,
# the action targets (other instruction modalities are not sampled: they would tell the goal themselves)
KEEP = ("obs.", "ins.text", "action", "prev_")


def family_figures(policy: Any2Policy, frames: dict[str, list[dict]], goals: list[str]) -> tuple[float, int, int]:
    """(mean |delta action| on a swap, own-instruction-closest count, frames) over the goals' frames."""
    texts = {g: frames[g][0]["ins.text"] for g in goals}  # one paraphrase per goal, as a whole-batch swap
    moved, own_best, total = [], 0, 0
    for g in goals:
        batch = {k: v for k, v in torch.utils.data.default_collate(frames[g]).items() if k.startswith(KEEP)}
        target = policy.normalize_action(batch["action"][:, 0] if batch["action"].dim() == 3 else batch["action"])
        pred = {}
        with torch.no_grad():
            for h in goals:
                swapped = dict(batch, **{"ins.text": texts[h].expand_as(batch["ins.text"]).clone()})
                pred[h] = policy(swapped)[:, 0]  # [F, A], normalised
        err = torch.stack([((pred[h] - target) ** 2).mean(1) for h in goals])  # [goals, F]
        own_best += int((err.argmin(0) == goals.index(g)).sum())
        total += len(target)
        moved += [(pred[h] - pred[g]).abs().mean(1) for h in goals if h != g]
    return float(torch.cat(moved).mean()), own_best, total


def goal_figures(policy: Any2Policy, frames: dict[str, list[dict]], goals: list[str],
                 targets: dict[int, dict[str, torch.Tensor]]) -> tuple[int, int, float]:
    """(frames whose predicted target is nearest the named goal's, frames x goals, mean error in m).

    `targets`: episode -> goal task -> that goal's target position [3] in the episode's layout."""
    texts = {g: frames[g][0]["ins.text"] for g in goals}
    hit, total, errors = 0, 0, []
    for g in goals:
        batch = {k: v for k, v in torch.utils.data.default_collate(frames[g]).items()
                 if k.startswith(KEEP + ("episode_index",))}  # (the policy reads no episode index)
        where = torch.stack([torch.stack([targets[int(e)][h] for h in goals]) for e in batch["episode_index"]])
        for i, h in enumerate(goals):  # ask for goal h in goal g's scenes: the same layout, another target
            with torch.no_grad():
                _, pred = policy.forward_with_goal(dict(batch, **{"ins.text": texts[h].expand_as(batch["ins.text"])}))
            pred = pred * policy.goal_std + policy.goal_mean  # [F, 3] in metres
            dist = (where - pred[:, None]).norm(dim=-1)  # [F, goals]
            hit += int((dist.argmin(1) == i).sum())
            total += len(pred)
            errors.append(dist[:, i])
    return hit, total, float(torch.cat(errors).mean())


def family_targets(dataset: Path, goals: list[str]) -> dict[int, dict[str, torch.Tensor]]:
    """episode -> {goal task: its target's xyz} from the recorded layouts (`init_positions.target_<goal>`)."""
    from any2policy.encoders.dataset import episode_rows, episode_vector

    out = {}
    for e, row in episode_rows(dataset).items():
        try:
            out[e] = {g: torch.from_numpy(episode_vector(row, f"init_positions.target_{g.rsplit('-', 1)[1]}"))
                      for g in goals}
        except KeyError:
            continue
    return out


def text_separation(dataset: Path, encoders) -> dict[str, torch.Tensor]:
    """Task name -> its paraphrases' text tokens [k, D], unit length (meta/any2policy/instructions.json)."""
    from any2policy.encoders import create_encoders

    enc = create_encoders(encoders)
    tasks = json.loads((dataset / "meta" / "any2policy" / "instructions.json").read_text())
    out = {}
    for t in tasks.values():
        if len(t.get("texts") or []) > 1:
            e = torch.as_tensor(enc.encode_text(list(t["texts"]))).reshape(len(t["texts"]), -1).float()
            out[t["name"]] = torch.nn.functional.normalize(e, dim=-1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", type=Path, required=True, help="training run (or its pretrained_model)")
    ap.add_argument("--dataset", type=Path, required=True, help="the converted dataset it was trained on")
    ap.add_argument("--split", default="test", help="episodes to read (default: the held-out test split)")
    ap.add_argument("--opening", type=int, default=5,
                    help="also report the first N frames of each episode alone, before the hand's heading "
                         "shows the goal (default: %(default)s; 0: off)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    path = args.policy / "pretrained_model" if (args.policy / "pretrained_model").is_dir() else args.policy
    policy, meta = Any2Policy.from_pretrained(path)
    policy.eval()
    if "text" not in policy.cfg.instructions:
        sys.exit(f"{path}: the policy takes no text instruction")
    cache = ensure_cache(args.dataset, meta.get("encoders", "builtin"))
    # the policy's own sampling (camera, observations, video window, chunk), with the text instruction alone:
    # probing a video / point-cloud policy on image + state only measured another input set
    trained = dict(meta.get("sample") or {"observations": policy.cfg.observations, "chunk_size": policy.cfg.chunk_size,
                                          "video_frames": policy.cfg.video_frames})
    trained.pop("goal_relabel", None)  # read the frames as recorded
    ds = CachedBCDataset(args.dataset, cache, from_dict(SampleConfig, {
        **trained, "observations": tuple(trained.get("observations", policy.cfg.observations)),
        "instructions": ("text",), "split": args.split, "instruction_split": "test"}, where="sample"))
    names = {i: n for n, i in dataset_tasks(args.dataset).items()}
    frames = collections.defaultdict(list)
    for i in range(len(ds)):
        x = ds[i]
        frames[names[int(x["task_index"])]].append(x)
    families = collections.defaultdict(list)  # "reach-blue" -> family "reach" (multi-goal families only:
    for task in sorted(frames):                # drawer-open / -close share a prefix, not a scene)
        spec = get_task(task).family_spec
        if spec is not None:
            families[spec.base].append(task)
    paraphrases = text_separation(args.dataset, meta.get("encoders", "builtin"))
    for fam, goals in families.items():
        if len(goals) < 2:
            continue
        if all(g in paraphrases for g in goals):
            e = {g: paraphrases[g] for g in goals}
            # mean cosine over distinct pairs of one goal's k paraphrases (unit vectors: the diagonal is k)
            within = torch.stack([((e[g] @ e[g].T).sum() - len(e[g])) / (len(e[g]) * (len(e[g]) - 1))
                                  for g in goals]).mean()
            across = torch.stack([(e[a] @ e[b].T).mean() for a in goals for b in goals if a < b]).mean()
            print(f"{fam:10s} text tokens: cosine {float(within):.2f} between paraphrases of one goal, "
                  f"{float(across):.2f} between goals")
        moved, own, total = family_figures(policy, frames, goals)
        print(f"{fam:10s} goals {', '.join(goals)}: swapping the instruction moves the action by {moved:.3f} "
              f"(normalised units); own instruction closest to the demo action {own}/{total} "
              f"= {own / total:.0%} (chance {1 / len(goals):.0%})")
        first = {g: [x for x in frames[g] if int(x["frame_index"]) < args.opening] for g in goals}
        if args.opening > 0 and all(first.values()):
            moved, own, total = family_figures(policy, first, goals)
            print(f"{fam:10s} first {args.opening} frames only: moved by {moved:.3f}; own instruction closest "
                  f"{own}/{total} = {own / total:.0%}")
        if policy.goal_head is not None:
            targets = family_targets(args.dataset, goals)
            for label, part in (("all frames", frames), (f"first {args.opening} frames", first)):
                if all(part.get(g) for g in goals) and all(int(x["episode_index"]) in targets
                                                           for g in goals for x in part[g]):
                    hit, n, err = goal_figures(policy, {g: part[g] for g in goals}, goals, targets)
                    print(f"{fam:10s} goal head, {label}: predicted target nearest the named goal {hit}/{n} "
                          f"= {hit / n:.0%} (chance {1 / len(goals):.0%}), error {100 * err:.1f} cm")


if __name__ == "__main__":
    main()
