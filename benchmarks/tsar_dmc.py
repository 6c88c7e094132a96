"""SAC vs SAC + TSAR on DMC state tasks: final evaluation return (mean ± sd over seeds), wall time,
and the TSAR overhead per update.

    .venv/bin/python benchmarks/tsar_dmc.py --steps 100000 --seeds 0 1 2          # the issue's protocol (hours on CPU)
    .venv/bin/python benchmarks/tsar_dmc.py --steps 3000 --seeds 0 1 2 --batch-size 64 --seed-steps 1000   # short

Each run is a normal `any2policy rl` run directory under --out (metrics.csv, curves.png, checkpoints),
so an interrupted benchmark resumes: finished runs are read back, not re-trained.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import time
from pathlib import Path

import torch

from any2policy.common.mujoco_setup import setup_mujoco

TASKS = ["dmc:cheetah-run", "dmc:walker-walk", "dmc:reacher-hard"]


def logged_wall(rows: list[dict]) -> float:
    """A run's training seconds from its metrics.csv: the logger's `wall_s` restarts at every resume, so
    the pieces are added up (setup and the final checkpoint are not in it, for a fresh or a resumed run)."""
    total, last = 0.0, 0.0
    for r in rows:
        if r.get("wall_s") in (None, ""):
            continue
        w = float(r["wall_s"])
        if w < last:  # a resumed process started its clock again
            total += last
        last = w
    return total + last


def update_seconds(sac, tsar, obs_dim: int, action_dim: int, reps: int = 20) -> float:
    """Wall seconds of one agent update on random data, with the runs' own SAC and TSAR configs
    (`tsar` None: plain SAC): batch sizes, widths and TSAR's reward horizon per task."""
    from any2policy.objectives.tsar import TSARConfig
    from any2policy.rl.sac import SACAgent

    batch = sac.batch_size
    agent = SACAgent(obs_dim, action_dim, sac, tsar)
    opts = agent.optimizers()
    k = (tsar or TSARConfig()).seq_len
    b = {"transitions": {"obs": torch.randn(batch, obs_dim), "next_obs": torch.randn(batch, obs_dim),
                         "action": torch.rand(batch, action_dim) * 2 - 1, "reward": torch.randn(batch),
                         "discount": torch.full((batch,), 0.99)},
         "sequences": {"obs": torch.randn(batch, k + 1, obs_dim), "action": torch.rand(batch, k, action_dim),
                       "reward": torch.randn(batch, k)}}

    class Ctx:
        step = 0

        @staticmethod
        def optimize(loss, name):
            opts[name].zero_grad()
            loss.backward()
            opts[name].step()

    for _ in range(3):
        agent.update(b, Ctx)
    t = time.perf_counter()
    for _ in range(reps):
        agent.update(b, Ctx)
    return (time.perf_counter() - t) / reps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--seed-steps", type=int, default=5000)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 on a shared CPU machine)")
    p.add_argument("--out", default="runs/bench_tsar")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    setup_mujoco()
    from any2policy.rl.envs import make_rl_env
    from any2policy.rl.online import rl_preset, train_rl

    results = []
    for task in args.tasks:
        env = make_rl_env(task)
        for aux in ("none", "tsar"):
            returns, walls = [], []
            for seed in args.seeds:
                run = Path(args.out) / f"{task.replace(':', '_')}_{aux}_s{seed}"
                cfg = rl_preset("sac", task, aux=aux, steps=args.steps, seed=seed, eval_every=args.steps,
                                eval_episodes=args.eval_episodes, log_every=max(1, args.steps // 20),
                                ckpt_every=max(1, args.steps // 4))
                cfg.collector.seed_steps = args.seed_steps
                cfg.collector.batch_size = cfg.sac.batch_size = args.batch_size
                cfg.collector.seq_batch_size = cfg.tsar.batch_size = args.batch_size
                cfg.sac.hidden = args.hidden
                final = run / "checkpoints" / f"step_{args.steps:08d}.safetensors"
                if not final.is_file():  # else finished earlier: its log is read back
                    train_rl(cfg, run, resume=True)
                with open(run / "metrics.csv", newline="") as f:
                    rows = list(csv.DictReader(f))
                walls.append(logged_wall(rows))  # one definition for fresh, resumed and read-back runs
                last = [r for r in rows if r.get("eval/return") not in (None, "")]
                returns.append(float(last[-1]["eval/return"]))
            sec = update_seconds(cfg.sac, cfg.tsar if aux == "tsar" else None, env.obs_shape[0], env.action_dim)
            results.append({"task": task, "agent": "sac" + ("+tsar" if aux == "tsar" else ""), "steps": args.steps,
                            "seeds": args.seeds, "returns": returns, "mean": statistics.mean(returns),
                            "sd": statistics.stdev(returns) if len(returns) > 1 else 0.0,
                            "wall_s_per_run": statistics.mean(walls), "update_s": sec})
    base = {r["task"]: r["update_s"] for r in results if r["agent"] == "sac"}
    print(f"\nSAC vs SAC+TSAR, {args.steps} agent steps, seeds {args.seeds}, batch {args.batch_size}, "
          f"hidden {args.hidden}, {args.eval_episodes} eval episodes; wall s / run = the training loop's logged "
          f"seconds, resumed pieces added up, setup excluded (it includes this machine's load)\n")
    print("| task | agent | eval return (mean ± sd) | per-seed | wall s / run | s / update | TSAR overhead |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        over = r["update_s"] / base[r["task"]]
        print(f"| {r['task']} | {r['agent']} | {r['mean']:.1f} ± {r['sd']:.1f} | "
              f"{', '.join(f'{x:.0f}' for x in r['returns'])} | {r['wall_s_per_run']:.0f} | {r['update_s']:.4f} | "
              f"{over:.1f}x |")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "results.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
