"""`any2policy train`: behaviour cloning of the Any2Policy policy (one process, or `torchrun`).

    any2policy train --dataset DIR --out RUN [--config YAML] [--steps N] [--resume] [--batch-size B]
                     [--preset paper|sim] [--observations image,pointcloud] [--instructions text,audio,...]
                     [--aux tsar [--aux-weight λ] [--aux-seq-len K]] [--optim adgd] [--sharpness-every N]

Config precedence: defaults < `RUN/config.yaml` (with --resume) < `--config YAML` < flags. `--steps` is
the total; `--resume` continues the run in RUN up to it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from any2policy.common.errors import ConfigError


def _csv(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", help="converted LeRobot v3 dataset root")
    p.add_argument("--out", required=True, help="run directory (config, logs, checkpoints, pretrained_model/)")
    p.add_argument("--config", help="YAML with any of: dataset, encoders, data, policy, train, aux; or the name of "
                   "a bundled preset (any2policy/presets: paper); default: the library's measured recipe")
    p.add_argument("--steps", type=int, help="total optimiser steps")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    p.add_argument("--batch-size", type=int, help="global batch size (split over torchrun processes)")
    p.add_argument("--preset", choices=("paper", "sim"), help="optimiser preset: paper (AdamW 3e-5, linear) | "
                   "sim (Adam 1e-3, cosine)")
    p.add_argument("--lr", type=float, help="peak learning rate (after the preset; adgd: the cap on its step)")
    p.add_argument("--optim", choices=("adamw", "adam", "adgd", "sgd"), help="optimiser (after the preset): adgd = "
                   "adaptive GD from the local Lipschitz constant of the gradient (docs/training.md)")
    p.add_argument("--sharpness-every", type=int, help="log the top Hessian eigenvalue of the loss and step x "
                   "sharpness every N steps (a multiple of --log-every; 0 = off)")
    p.add_argument("--observations", type=_csv, help="observation modalities, e.g. image,pointcloud,state")
    p.add_argument("--instructions", type=_csv, help="instruction modalities, e.g. text,audio (empty: none)")
    p.add_argument("--alignment", choices=("a", "b", "c", "none"), help="embodied-alignment reading")
    p.add_argument("--encoders", help="encoder preset name or YAML (default builtin)")
    p.add_argument("--seed", type=int, help="seed of weights, data order and modality dropout")
    p.add_argument("--device", help="auto | cpu | cuda")
    p.add_argument("--log-every", type=int, help="steps between logged rows")
    p.add_argument("--ckpt-every", type=int, help="steps between checkpoints")
    p.add_argument("--workers", type=int, help="DataLoader worker processes")
    p.add_argument("--threads", type=int, help="torch threads per process (0 = torch default)")
    p.add_argument("--aux", choices=("none", "tsar"), help="auxiliary objective beside BC: tsar (masked "
                   "state-action-reward prediction on K+1-frame windows of the training episodes)")
    p.add_argument("--aux-weight", type=float, help="λ in L_BC + λ·L_aux (default 0.1)")
    p.add_argument("--aux-seq-len", type=int, help="TSAR's K: steps per window (default 16)")
    p.add_argument("--goal-weight", type=float, help="λ_g of the goal head: predict each episode's goal (where the "
                   "demo's hand ended, where its gripper acted) from the observation and instruction (default 10; 0 = off)")
    p.add_argument("--goal-key", help="the goal label: hindsight:final | hindsight:grasp (from the robot's state) or "
                   "a dotted path into episodes.json metadata, e.g. init_positions.goal (default hindsight:final)")
    p.add_argument("--goal-context", type=lambda v: [k for k in v.split(",") if k],
                   help="comma-separated goal parts appended to the goal label, of the same kinds as --goal-key "
                        "(default hindsight:grasp)")
    p.add_argument("--goal-relabel", type=float, help="probability that a sample is asked for the goal of a sibling "
                   "episode of its scene (same scene_id; instruction and goal label swapped, no action loss; default 0.5)")


def build_config(args: argparse.Namespace):
    """Merge defaults, the run's saved config (resume), --config and flags into a BCRunConfig."""
    from any2policy.encoders import EncoderConfig
    from any2policy.train.bc import BCRunConfig
    from any2policy.train.config import AuxConfig, OptimConfig, from_dict, load_yaml, to_dict

    data: dict = {}
    saved = Path(args.out) / "config.yaml"
    if args.resume and saved.is_file():
        data = load_yaml(saved)
    if args.config:
        from any2policy.presets import resolve_config

        user = load_yaml(resolve_config(args.config))
        for k, v in user.items():  # one level deep: a YAML may set only some policy/train fields
            data[k] = {**data.get(k, {}), **v} if isinstance(v, dict) and isinstance(data.get(k), dict) else v
    cfg = from_dict(BCRunConfig, data, where=str(args.config or saved))
    if args.dataset:
        cfg.dataset = args.dataset
    if not cfg.dataset:
        raise ConfigError("--dataset is required (or `dataset:` in --config)")
    # The path is hashed with the config: stored absolute, a run resumes from any working directory
    # (`runs/x/dataset` and `/work/runs/x/dataset` made two hashes, and the resume was refused). A run
    # saved with a relative path that still names the same folder keeps it, and so its checkpoints' hash.
    before = data.get("dataset") if args.resume and saved.is_file() else None
    same = before and Path(before).resolve() == Path(cfg.dataset).resolve()
    cfg.dataset = before if same else str(Path(cfg.dataset).resolve())
    if args.encoders:
        cfg.encoders = EncoderConfig.load(args.encoders).to_dict()
    t = cfg.train
    if args.preset:
        t.optim = OptimConfig.preset(args.preset)
    if args.optim is not None:
        t.optim.name = args.optim
    if args.lr is not None:
        t.optim.lr = args.lr
    for flag, name in (("steps", "steps"), ("batch_size", "batch_size"), ("seed", "seed"), ("device", "device"),
                       ("log_every", "log_every"), ("ckpt_every", "ckpt_every"), ("workers", "num_workers"), ("threads", "threads"),
                       ("sharpness_every", "sharpness_every")):
        if getattr(args, flag) is not None:
            setattr(t, name, getattr(args, flag))
    policy = to_dict(cfg.policy)
    if args.observations is not None:
        policy["observations"] = list(args.observations)
    if args.instructions is not None:
        policy["instructions"] = list(args.instructions)
    if args.alignment:
        policy["alignment"] = args.alignment
    from any2policy.policy.configuration_any2policy import Any2PolicyConfig

    cfg.policy = from_dict(Any2PolicyConfig, policy, where="policy")
    cfg.train = from_dict(type(t), to_dict(t), where="train")  # re-validate after the flags
    aux = to_dict(cfg.aux)
    for flag, name in (("aux", "name"), ("aux_weight", "weight"), ("goal_weight", "goal_weight"), ("goal_key", "goal_key"),
                       ("goal_relabel", "goal_relabel"), ("goal_context", "goal_context")):
        if getattr(args, flag) is not None:
            aux[name] = getattr(args, flag)
    if args.aux_seq_len is not None:
        aux["tsar"]["seq_len"] = args.aux_seq_len
    cfg.aux = from_dict(AuxConfig, aux, where="aux")
    return cfg


def run(args: argparse.Namespace) -> int:
    from any2policy.common.log import get_logger
    from any2policy.train.bc import train_bc

    cfg = build_config(args)
    state = train_bc(cfg, args.out, resume=args.resume)
    get_logger(__name__).info("done: %d steps (%d skipped as non-finite); model in %s", state.step,
                              state.nonfinite_steps, Path(args.out) / "pretrained_model")
    return 0


COMMANDS = {"train": (add_arguments, run)}
