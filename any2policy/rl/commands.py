"""`any2policy rl` (SAC / DrQ-v2, optional TSAR) and `any2policy skills` (CSF / DIAYN-style)."""

from __future__ import annotations

import argparse

from any2policy.common.errors import ConfigError
from any2policy.common.log import get_logger

log = get_logger(__name__)


def add_rl_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="dmc:cheetah-run", help="dmc:<domain>-<task> or gym:<Name>-v5 (default dmc:cheetah-run)")
    p.add_argument("--agent", default="sac", choices=["sac", "drqv2"], help="sac (states) or drqv2 (84x84 pixels)")
    p.add_argument("--aux", default="none", choices=["none", "tsar"], help="auxiliary representation objective")
    p.add_argument("--steps", type=int, default=100_000, help="total agent steps (a resumed run continues up to it)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seed-steps", type=int, help="random-action warm-up steps (default: agent preset)")
    p.add_argument("--batch-size", type=int, help="transitions per update (default 256)")
    p.add_argument("--hidden", type=int, help="actor/critic MLP width (default: SAC 256, DrQ-v2 1024)")
    p.add_argument("--eval-every", type=int, default=10_000, help="steps between deterministic evaluations (0 = never)")
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--log-every", type=int, default=1000)
    p.add_argument("--ckpt-every", type=int, default=10_000)
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--optim", default="adam", choices=["adam", "adgd", "sgd"],
                   help="each loss's optimiser at the agent's lr: Adam, adaptive GD (docs/training.md) or plain GD")


def run_rl(args: argparse.Namespace) -> int:
    from any2policy.rl.online import rl_preset, train_rl

    cfg = rl_preset(args.agent, args.env, aux=args.aux, steps=args.steps, seed=args.seed, eval_every=args.eval_every,
                    eval_episodes=args.eval_episodes, log_every=args.log_every, ckpt_every=args.ckpt_every,
                    device=args.device, optim=args.optim)
    if args.seed_steps is not None:
        cfg.collector.seed_steps = args.seed_steps
    if args.batch_size is not None:
        cfg.collector.batch_size = cfg.sac.batch_size = cfg.drqv2.batch_size = args.batch_size
    if args.hidden is not None:
        cfg.sac.hidden = cfg.drqv2.hidden = args.hidden
    trainer = train_rl(cfg, args.out, resume=args.resume)
    last = trainer.final_metrics()
    shown = {k: round(v, 2) for k, v in last.items() if k in ("eval/return", "train/return")}
    log.info("done: %d steps in %s %s", trainer.state.step, args.out, shown)
    return 0


def add_skills_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="gym:Ant-v5", help="gym:Ant-v5, gym:HalfCheetah-v5, dmc:<domain>-<task> or toy:pointmass")
    p.add_argument("--method", default="csf", choices=["csf", "diayn"], help="csf: I(s,s';z); diayn: I(s';z) baseline")
    p.add_argument("--steps", type=int, default=300_000, help="total environment steps")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skill-dim", type=int, default=2, help="d (2 for Ant / HalfCheetah)")
    p.add_argument("--hidden", type=int, default=1024, help="MLP width of phi, psi, pi")
    p.add_argument("--episode-steps", type=int, default=200, help="steps per skill rollout")
    p.add_argument("--seed-steps", type=int, default=10_000, help="random-action warm-up")
    p.add_argument("--update-every", type=int, default=32, help="environment steps per gradient update")
    p.add_argument("--eval-every", type=int, default=50_000, help="steps between identifiability evaluations")
    p.add_argument("--eval-skills", type=int, default=48)
    p.add_argument("--log-every", type=int, default=2000)
    p.add_argument("--ckpt-every", type=int, default=50_000)
    p.add_argument("--device", default="auto")


def run_skills(args: argparse.Namespace) -> int:
    from any2policy.rl.envs import EnvConfig
    from any2policy.rl.skills import SkillAgentConfig, SkillsConfig, train_skills

    if args.skill_dim < 1:
        raise ConfigError(f"--skill-dim must be >= 1 (got {args.skill_dim})")
    cfg = SkillsConfig(env=EnvConfig(name=args.env, full_state=True, max_episode_steps=args.episode_steps),
                       agent=SkillAgentConfig(method=args.method, skill_dim=args.skill_dim, hidden=args.hidden),
                       steps=args.steps, seed=args.seed, seed_steps=args.seed_steps, update_every=args.update_every,
                       eval_every=args.eval_every, eval_skills=args.eval_skills, log_every=args.log_every,
                       ckpt_every=args.ckpt_every, device=args.device)
    _, evaluator = train_skills(cfg, args.out, resume=args.resume)
    m = evaluator.last.get("metrics", {})
    if m:
        log.info("done: R² φ %.3f, R² Δφ %.3f, coverage %.0f, oracle return %.1f (%s/identifiability.json)",
                 m["r2_phi"], m["r2_delta"], m["coverage"], m["oracle_return"], args.out)
    return 0


COMMANDS = {"rl": (add_rl_arguments, run_rl), "skills": (add_skills_arguments, run_skills)}
