"""`any2policy eval`: roll a policy out per pairing, log every episode, write the report."""

from __future__ import annotations

from pathlib import Path

from any2policy.envs.operators import OPERATORS
from any2policy.eval.harness import EvalConfig, evaluate, pairings_for
from any2policy.policy.configuration_any2policy import GOAL_FILTERS


def add_arguments(p) -> None:
    d = EvalConfig(policy="", out="")
    p.add_argument("--policy", required=True,
                   help="a training run folder, a LeRobot pretrained_model folder, a control folder, "
                        "or `expert` / `random`")
    p.add_argument("--out", required=True, help="output folder (episodes.jsonl, results.md/.csv, plots, videos)")
    p.add_argument("--suite", default=d.suite, help="simulated suite (default: %(default)s)")
    p.add_argument("--tasks", default="", help="comma-separated task names, a family name for all its goals "
                   "(e.g. reach-colors,drawer-open; default: the dataset's tasks)")
    p.add_argument("--size", default=d.size, help="suite size for the task list when no dataset names it")
    p.add_argument("--pairs", default="text:image",
                   help="all | table1 | table4 | comma-separated INSTRUCTIONS:OBSERVATIONS, e.g. "
                        "text:image,audio:pointcloud,text+audio:image+video; a group means the pairings of it the "
                        "policy was trained to take, naming those it skips (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="test episodes per task x pairing (default: %(default)s)")
    p.add_argument("--workers", type=int, default=d.workers, help="worker processes (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="episode i uses test seed SEED + i (default: %(default)s)")
    p.add_argument("--max-steps", type=int, default=d.max_steps, help="step limit per episode (0 = the suite's)")
    p.add_argument("--videos", type=int, default=d.videos_per_pairing, help="rollout mp4s per pairing (default: %(default)s)")
    p.add_argument("--dataset", default="", help="dataset root with the instruction assets (default: the run's)")
    p.add_argument("--label", default="", help="policy label in the log and report (default: from the policy)")
    p.add_argument("--device", default=d.device, help="torch device (default: %(default)s)")
    p.add_argument("--temporal-ensemble", type=float, default=None, metavar="COEFF",
                   help="Any2Policy runs with action chunks: execute ACT's temporal ensemble of the chunks "
                   "(weights exp(-COEFF * i), oldest first; default: the run's policy.temporal_ensemble_coeff)")
    p.add_argument("--goal-filter", choices=GOAL_FILTERS, default=None,
                   help="Any2Policy runs with a goal token: each step's goal estimate (step) or the running mean of "
                   "the episode's (mean); default: the run's policy.goal_filter")
    p.add_argument("--mesh-faces", type=int, default=d.mesh_faces,
                   help="triangles per mesh the renderer draws; match the recording (0 = full meshes, as recorded "
                   "before simplified meshes existed; default: %(default)s)")
    p.add_argument("--scene-view", choices=("workspace", "corner3"), default=d.scene_view,  # envs/suite.py SCENE_VIEWS
                   help="where the scene camera stands; match the recording (corner3 for datasets recorded before "
                   "the workspace view; default: %(default)s)")
    p.add_argument("--operator", choices=OPERATORS, default=d.operator,
                   help="scripted operator behind `--policy expert` (as `record-sim --operator`; default: %(default)s)")
    p.add_argument("--swap", action="store_true",
                   help="the swap control: also run every family episode with a sibling goal's instruction (same "
                   "scene, success on the asked goal); the report gives the swap gap")
    p.add_argument("--goal-given", action="store_true",
                   help="Any2Policy runs with a goal head: give each episode the goal the scripted expert's episode "
                   "of the same scene gives in hindsight, in place of the head's estimate (how the policy acts once "
                   "it knows the goal); logged as LABEL+given-goal")
    p.add_argument("--train-seed", type=int, default=None, metavar="SEED",
                   help="training seed logged with every episode (the bootstrap's upper level; default: the run's "
                   "config.yaml train.seed, a control's seed, else 0)")
    p.add_argument("--no-report", action="store_true", help="only append to episodes.jsonl (several policies, one report)")


def run(args) -> int:
    from any2policy.eval.records import read_records
    from any2policy.eval.report import summary_lines, write_report

    cfg = EvalConfig(policy=args.policy, out=args.out, suite=args.suite,
                     tasks=[t.strip() for t in args.tasks.split(",") if t.strip()], size=args.size,
                     pairings=pairings_for(args.policy, args.pairs), episodes=args.episodes, seed=args.seed,
                     workers=args.workers, max_steps=args.max_steps, videos_per_pairing=args.videos,
                     dataset=args.dataset, label=args.label, device=args.device,
                     temporal_ensemble=args.temporal_ensemble, goal_filter=args.goal_filter, mesh_faces=args.mesh_faces, operator=args.operator,
                     scene_view=args.scene_view, swap=args.swap, goal_given=args.goal_given,
                     train_seed=args.train_seed)
    mine = evaluate(cfg)
    for line in summary_lines(mine):
        print(line)
    if not args.no_report:
        records = read_records([Path(cfg.out) / "episodes.jsonl"])  # every policy in this folder, with controls
        paths = write_report(records, Path(cfg.out))
        print("report:", ", ".join(str(p) for p in paths.values()))
    return 0


COMMANDS = {"eval": (add_arguments, run)}
