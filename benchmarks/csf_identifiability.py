"""CSF vs the DIAYN-style I(s'; z) baseline vs a random policy on Ant and HalfCheetah (states):
linear-probe R² of φ(o) and of φ(o')−φ(o), state coverage over 48 skills, CDR² and oracle return.

    .venv/bin/python benchmarks/csf_identifiability.py --steps 300000               # the issue's scale (hours on CPU)
    .venv/bin/python benchmarks/csf_identifiability.py --steps 20000 --hidden 256   # short

CDR² uses C_max = the largest coverage in this table per environment (the paper's empirical estimate
when no literature value is at hand). The random baseline rolls out uniform actions and probes an
untrained φ. Runs are `any2policy skills` run folders under --out and resume when re-invoked.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from any2policy.common.mujoco_setup import setup_mujoco


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=300_000)
    p.add_argument("--envs", nargs="+", default=["gym:Ant-v5", "gym:HalfCheetah-v5"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hidden", type=int, default=1024)
    p.add_argument("--skill-dim", type=int, default=2)
    p.add_argument("--seed-steps", type=int, default=10_000)
    p.add_argument("--update-every", type=int, default=32)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="runs/bench_csf")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    setup_mujoco()
    from any2policy.rl import identifiability as ident
    from any2policy.rl.collector import sample_skills
    from any2policy.rl.envs import EnvConfig, make_rl_env
    from any2policy.rl.skills import SkillAgent, SkillAgentConfig, SkillsConfig, train_skills

    rows = []
    for env_name in args.envs:
        env_cfg = EnvConfig(name=env_name, full_state=True, max_episode_steps=200)
        env = make_rl_env(env_cfg)
        # random policy + untrained φ, seeded: its R² must not depend on what ran before it
        torch.manual_seed(args.seed)
        agent = SkillAgent(env.obs_shape[0], env.action_dim, SkillAgentConfig(hidden=args.hidden, skill_dim=args.skill_dim))
        skills = sample_skills(np.random.default_rng(12345), 48, args.skill_dim)
        rng = np.random.default_rng(args.seed)
        roll = ident.rollout_skills(env, lambda o, z, rng=rng, a=env.action_dim: rng.uniform(-1, 1, a), skills)
        with torch.no_grad():
            obs = torch.as_tensor(roll["obs"])
            feats = agent.phi(obs.reshape(-1, obs.shape[-1])).reshape(*obs.shape[:2], -1).numpy().astype(np.float64)
        m = ident.identifiability(feats, roll["states"], roll["rewards"], env.coverage_dims)
        rows.append({"env": env_name, "method": "random", "steps": 0, "wall_s": 0.0, **m})
        for method in ("csf", "diayn"):
            cfg = SkillsConfig(env=env_cfg, agent=SkillAgentConfig(method=method, hidden=args.hidden,
                                                                   skill_dim=args.skill_dim),
                               steps=args.steps, seed=args.seed, seed_steps=args.seed_steps,
                               update_every=args.update_every, eval_every=max(1, args.steps // 5),
                               log_every=max(1, args.steps // 20), ckpt_every=max(1, args.steps // 4))
            run = Path(args.out) / f"{env_name.replace(':', '_')}_{method}"
            done = run / "identifiability.json"
            if done.is_file() and json.loads(done.read_text())["step"] == args.steps:  # finished earlier
                m = {k: v for k, v in json.loads(done.read_text()).items() if k != "step"}
                rows.append({"env": env_name, "method": method, "steps": args.steps, "wall_s": float("nan"), **m})
                continue
            t = time.perf_counter()
            _, evaluator = train_skills(cfg, run, resume=True)
            rows.append({"env": env_name, "method": method, "steps": args.steps,
                         "wall_s": time.perf_counter() - t, **evaluator.last["metrics"]})
    for env_name in args.envs:
        cmax = max(r["coverage"] for r in rows if r["env"] == env_name)
        for r in rows:
            if r["env"] == env_name:
                r["cdr2_phi"] = ident.cdr2(r["coverage"], cmax, r["r2_phi"])
                r["cdr2_delta"] = ident.cdr2(r["coverage"], cmax, r["r2_delta"])
    print(f"\nSkill discovery, {args.steps} env steps, seed {args.seed}, skill dim {args.skill_dim}, hidden "
          f"{args.hidden}, 48 evaluation skills × 200 steps (C_max = best coverage per env in this table)\n")
    print("| env | method | R² φ(o) | R² Δφ | R² φ→position | coverage | CDR² φ | CDR² Δφ | oracle return (γ 0.99) | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['method']} | {r['r2_phi']:.3f} | {r['r2_delta']:.3f} | "
              f"{r.get('r2_phi_pos', float('nan')):.3f} | {r['coverage']:.0f} | "
              f"{r['cdr2_phi']:.3f} | {r['cdr2_delta']:.3f} | {r['oracle_return']:.1f} | {r['wall_s']:.0f} |")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "results.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
