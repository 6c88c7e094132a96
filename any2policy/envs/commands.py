"""`any2policy record-sim`: record the simulated Meta-World teleop suite as ROS 2 MCAP files."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from any2policy.common.errors import ConfigError
from any2policy.common.log import get_logger
from any2policy.envs.operators import OPERATORS

if TYPE_CHECKING:
    from any2policy.envs.record import RecordConfig

log = get_logger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", default="metaworld-any", help="suite name (only metaworld-any exists)")
    p.add_argument("--tasks", default="", help="comma-separated tasks or families (default: the --size's set), "
                   "e.g. drawer-open,door-open,reach-colors")
    p.add_argument("--episodes", type=int, default=0, help="episodes per task (default: the --size's count)")
    p.add_argument("--size", default="small", choices=["tiny", "small", "paper"],
                   help="tiny: CI seconds; small: the `make demo` suite, minutes; paper: every task x 30")
    p.add_argument("--out", required=True, type=Path, help="output folder (one MCAP per episode + suite.json)")
    p.add_argument("--workers", type=int, default=1, help="recording processes")
    p.add_argument("--seed", type=int, default=0, help="base seed: same seed, same recordings")
    p.add_argument("--clean", action="store_true", help="no operator noise, pauses or corrections")
    p.add_argument("--noise", type=float, default=None, help="std of the xyz command noise (default 0.1)")
    p.add_argument("--label", choices=["command", "expert"], default="command",
                   help="recorded action: the operator's command (as on a real rig), or the expert's own action "
                        "for the state the imperfect command led to (DART-style labels)")
    p.add_argument("--operator", choices=OPERATORS, default="metaworld",
                   help="scripted operator: Meta-World's policies, or the same with push approached along a funnel "
                        "(a continuous action near the puck; envs/operators.py) (default: %(default)s)")
    p.add_argument("--resolution", type=int, default=128, help="camera images are RESxRES")
    p.add_argument("--cameras", default="scene,gripper", help="cameras to record (scene first)")
    p.add_argument("--no-depth", action="store_true", help="do not record the scene depth")
    p.add_argument("--no-audio", action="store_true", help="do not record the spoken instruction")
    p.add_argument("--train-layouts", choices=("task", "family"), default="family",
                   help="multi-goal families: each training scene demonstrated once per goal from the same reset "
                        "(family: only the instruction tells the demos apart), or a scene of its own per goal "
                        "(task); test scenes are always shared (default: %(default)s)")
    p.add_argument("--mesh-faces", type=int, default=800,
                   help="triangles per mesh the renderer draws (0 = full meshes, 3.5x slower on CPU; default 800)")
    p.add_argument("--resume", action="store_true", help="keep episodes an earlier run of the same command finished")


def config_from_args(args) -> RecordConfig:
    from any2policy.envs.record import RecordConfig
    from any2policy.envs.suite import SimConfig
    from any2policy.envs.teleop import TeleopConfig

    cams = tuple(c for c in args.cameras.split(",") if c)
    sim = SimConfig(cameras=cams, width=args.resolution, height=args.resolution,
                    depth_cameras=() if args.no_depth else ("scene",) if "scene" in cams else (),
                    train_layouts=args.train_layouts, mesh_faces=args.mesh_faces, operator=args.operator)
    teleop = TeleopConfig.clean() if args.clean else TeleopConfig()
    teleop.label = args.label
    if args.noise is not None:
        if args.noise < 0:
            raise ConfigError(f"--noise must be >= 0, got {args.noise}")
        teleop.noise_std = args.noise
    return RecordConfig(sim=sim, teleop=teleop, audio=not args.no_audio)


def run(args) -> int:
    from any2policy.envs.record import record_suite, resolve_tasks

    if args.suite != "metaworld-any":
        raise ConfigError(f"--suite {args.suite!r}: only metaworld-any exists")
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    episodes = resolve_tasks([t for t in args.tasks.split(",") if t] or None, args.size, args.episodes)
    tasks = list(episodes)
    results = record_suite(args.out, tasks, episodes, config_from_args(args), seed=args.seed,
                           workers=args.workers, resume=args.resume)
    ok = sum(r.success for r in results)
    print(f"any2policy record-sim: {len(results)} episodes of {len(tasks)} tasks in {args.out} "
          f"({ok} successful, {len(results) - ok} failed demos flagged success=false; manifest {args.out / 'suite.json'})")
    return 0


COMMANDS = {"record-sim": (add_arguments, run)}
