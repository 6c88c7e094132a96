"""Seconds per agent step of our SAC (`any2policy rl`) against a minimal plain-PyTorch SAC of the same sizes.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sac_speed.py [--env gym:HalfCheetah-v5] [--warmup 500]
        [--steps 1500] [--repeats 3] [--tsar-env dmc:cheetah-run --tsar-steps 100]

Both loops run in this process, one after the other, on one torch thread, with the same sizes: batch 256,
actor and twin critic MLPs of 2 x 256, Adam 3e-4, one update per agent step after `--warmup` random steps,
and no evaluation. Each is timed over its update phase only, with the environment step, the replay and the
update all included. Ours goes through the shared trainer (`rl.online.train_rl`: collector, metrics rows,
one checkpoint at the end). The plain loop is CleanRL's `sac_continuous_action.py` in outline, written out
below so that the comparison needs nothing from the package. Printed: ms per step of each and their
ratio (issue 27's bar: ours <= 1.2x), then, with --tsar-steps, ours SAC + TSAR against ours SAC on
--tsar-env per update-phase step (issue 27's bar: <= 2x).
"""

from __future__ import annotations

import argparse
import csv
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# ------------------------------------------------------------------------------------------------
# the plain loop


def _mlp(inp: int, out: int, hidden: int = 256) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out))


class _Actor(nn.Module):
    def __init__(self, obs: int, act: int):
        super().__init__()
        self.net = _mlp(obs, 2 * act)

    def forward(self, s):
        mu, log_std = self.net(s).chunk(2, -1)
        log_std = -5 + 3.5 * (torch.tanh(log_std) + 1)
        std = log_std.exp()
        u = mu + std * torch.randn_like(mu)
        a = torch.tanh(u)
        logp = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        return a, logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)


def plain_sac(env_id: str, warmup: int, steps: int, batch: int = 256, seed: int = 0) -> float:
    """Seconds per agent step over steps warmup..steps of a textbook SAC on the gymnasium env `env_id`."""
    from any2policy.common.mujoco_setup import setup_mujoco

    setup_mujoco()  # torch._dynamo before MuJoCo, as every MuJoCo user in the package does
    import gymnasium as gym

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = gym.make(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor, q1, q2 = _Actor(obs_dim, act_dim), _mlp(obs_dim + act_dim, 1), _mlp(obs_dim + act_dim, 1)
    q1_t, q2_t = _mlp(obs_dim + act_dim, 1), _mlp(obs_dim + act_dim, 1)
    q1_t.load_state_dict(q1.state_dict())
    q2_t.load_state_dict(q2.state_dict())
    log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
    opt_q = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=3e-4)
    opt_pi = torch.optim.Adam(actor.parameters(), lr=3e-4)
    opt_a = torch.optim.Adam([log_alpha], lr=3e-4)
    S = np.zeros((steps, obs_dim), np.float32)
    A = np.zeros((steps, act_dim), np.float32)
    R = np.zeros(steps, np.float32)
    S2 = np.zeros((steps, obs_dim), np.float32)
    D = np.zeros(steps, np.float32)
    s, _ = env.reset(seed=seed)
    t0 = None
    for t in range(steps):
        if t == warmup:
            t0 = time.perf_counter()
        if t < warmup:
            a = rng.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            with torch.no_grad():
                a = actor(torch.as_tensor(s, dtype=torch.float32)[None])[0][0].numpy()
        s2, r, term, trunc, _ = env.step(a)
        S[t], A[t], R[t], S2[t], D[t] = s, a, r, s2, float(term)
        s = s2 if not (term or trunc) else env.reset()[0]
        if t < warmup:
            continue
        idx = rng.integers(0, t + 1, batch)
        b = [torch.from_numpy(x[idx]) for x in (S, A, R, S2, D)]
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = actor(b[3])
            sa2 = torch.cat([b[3], a2], -1)
            y = b[2] + 0.99 * (1 - b[4]) * (torch.min(q1_t(sa2), q2_t(sa2))[:, 0] - alpha * logp2)
        sa = torch.cat([b[0], b[1]], -1)
        loss_q = F.mse_loss(q1(sa)[:, 0], y) + F.mse_loss(q2(sa)[:, 0], y)
        opt_q.zero_grad()
        loss_q.backward()
        opt_q.step()
        a_new, logp = actor(b[0])
        sa_new = torch.cat([b[0], a_new], -1)
        loss_pi = (alpha * logp - torch.min(q1(sa_new), q2(sa_new))[:, 0]).mean()
        opt_pi.zero_grad()
        loss_pi.backward()
        opt_pi.step()
        loss_a = -(log_alpha.exp() * (logp.detach() - act_dim)).mean()
        opt_a.zero_grad()
        loss_a.backward()
        opt_a.step()
        with torch.no_grad():
            for net, tgt in ((q1, q1_t), (q2, q2_t)):
                for p, pt in zip(net.parameters(), tgt.parameters()):
                    pt.lerp_(p, 0.005)
    env.close()
    return (time.perf_counter() - t0) / (steps - warmup)


# ------------------------------------------------------------------------------------------------
# ours


def ours(env: str, warmup: int, steps: int, aux: str = "none", seed: int = 0) -> float:
    """Seconds per agent step of `any2policy rl` between the first metric row after `warmup` and the last."""
    from any2policy.rl.online import rl_preset, train_rl

    log_every = max(10, (steps - warmup) // 10)
    cfg = rl_preset("sac", env, aux=aux, steps=steps, seed=seed, eval_every=0, log_every=log_every, ckpt_every=steps)
    cfg.collector.seed_steps = warmup
    with tempfile.TemporaryDirectory() as out:
        train_rl(cfg, Path(out) / "run")
        with open(Path(out) / "run" / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
    rows = [r for r in rows if int(r["step"]) > warmup]
    if len(rows) < 2:
        raise SystemExit(f"--steps {steps} leaves fewer than two metric rows after --warmup {warmup}: time more steps")
    (s0, w0), (s1, w1) = ((int(r["step"]), float(r["wall_s"])) for r in (rows[0], rows[-1]))
    return (w1 - w0) / (s1 - s0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="gym:HalfCheetah-v5")
    p.add_argument("--warmup", type=int, default=500, help="random agent steps before the first update")
    p.add_argument("--steps", type=int, default=1500, help="agent steps in all (updates: steps - warmup)")
    p.add_argument("--tsar-env", default="dmc:cheetah-run")
    p.add_argument("--tsar-steps", type=int, default=0, help="update-phase steps of the TSAR comparison (0 = skip)")
    p.add_argument("--repeats", type=int, default=3, help="alternating runs of each loop; medians are compared")
    args = p.parse_args()
    torch.set_num_threads(1)
    # Alternate the two loops and compare medians: on a shared machine the speed drifts between minutes,
    # and one run of each measured back to back can land on either side of a drift.
    plain, mine = [], []
    for _ in range(args.repeats):
        plain.append(plain_sac(args.env.split(":", 1)[1], args.warmup, args.steps))
        mine.append(ours(args.env, args.warmup, args.steps))
    med = lambda xs: sorted(xs)[len(xs) // 2]
    runs = lambda xs: ", ".join(f"{1e3 * x:.1f}" for x in xs)
    print(f"{args.env}, batch 256, 2 x 256 MLPs, {args.steps - args.warmup} updates after {args.warmup} random steps, "
          f"one thread, {args.repeats} alternating runs each:")
    print(f"  plain-PyTorch SAC loop: median {1e3 * med(plain):.1f} ms per agent step (runs {runs(plain)})")
    print(f"  any2policy rl (SAC):    median {1e3 * med(mine):.1f} ms per agent step (runs {runs(mine)})")
    print(f"  ours / plain = {med(mine) / med(plain):.2f} (bar: <= 1.2)")
    if args.tsar_steps:
        end = args.warmup + args.tsar_steps
        sac = ours(args.tsar_env, args.warmup, end)
        tsar = ours(args.tsar_env, args.warmup, end, aux="tsar")
        print(f"{args.tsar_env}, {args.tsar_steps} updates, TSAR at its defaults (K = 16 windows, batch 256):")
        print(f"  SAC {1e3 * sac:.1f} ms, SAC + TSAR {1e3 * tsar:.1f} ms per agent step: TSAR / SAC = {tsar / sac:.2f} "
              "(bar: <= 2.0)")


if __name__ == "__main__":
    main()
