"""Flatland (docs/training.md): AdamW vs GD at its best fixed step vs adaptive GD (AdGD), with step × sharpness.

    .venv/bin/python benchmarks/flatland.py [--out /tmp/flatland] [--seeds 0,1,2] [--steps 1000] [--plot PNG]
        [--bc-dataset DIR [--bc-encoders SPEC] [--bc-steps 300] [--bc-batch-size 32] [--bc-config YAML]
         [--bc-gd-grid 0.01,0.03,0.1,0.3] [--bc-eval-episodes N --bc-eval-tasks T1,T2] [--bc-plot PNG]] [--no-synthetic]

Synthetic regression (always): a 10 -> 64 -> 64 -> 1 tanh MLP fits a random tanh teacher (width 32, label
noise σ = 0.1) from 256 points, full batch (so GD is gradient descent, the setting of the abstract), no
weight decay, no clipping, constant schedule; held-out loss on 2048 fresh points. Seed s draws the
data, the teacher and the student's initial weights; every method at seed s starts from the same weights.
Methods, each through the shared trainer (`sharpness_every` probes, `metrics.csv`):
- `adamw`: AdamW, lr 1e-3;
- `gd`: plain GD (`optim.name: sgd`) at each step of a small grid, the best (lowest final training loss,
  not diverged) reported per seed;
- `adgd`: AdGD as published (no cap, consecutive differences; `optim.name: adgd`, lr = inf);
- `adgd-cap`: AdGD with its step capped at that seed's best GD step (the abstract's "slightly sharper valleys").
Per method, mean ± sd over seeds: final training / held-out MSE, sharpness S at the end, the η·S trace
(η = the step: AdGD's λ, GD's lr, AdamW's effective ‖Δθ‖/‖g‖) as its median, the share of probes and of
steps with η·S ≥ 2 (the edge of stability), and the share of steps on which the training loss rose.

BC (only with --bc-dataset): the same four methods through `any2policy train` on a converted dataset, with
`--sharpness-every`; final training BC loss (mean of the last 10 rows), held-out BC loss (benchmarks/bc_tsar.py's
test-split MSE) and the η·S trace. With --bc-eval-episodes N, each reported model (GD at its best step)
is also rolled out in MuJoCo through `any2policy eval` (text -> image, N test scenes per task from seed
10000, the tasks of --bc-eval-tasks): its success rate is reported beside the losses. Runs are resumed
from OUT, so invocations over disjoint seeds can run side by side and a last one over all seeds reports.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import logging
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from torch import nn

from any2policy.train import OptimConfig, TrainConfig, Trainer, TrainingDiverged

GD_GRID = (0.03, 0.1, 0.3, 1.0, 3.0)
METHODS = ("adamw", "gd", "adgd", "adgd-cap")


# ---------------------------------------------------------------------------------------------------
# the synthetic regression


class Points(torch.utils.data.Dataset):
    """``x [N, 10]`` standard normal, ``y [N]`` = teacher(x) + 0.1·noise."""

    def __init__(self, x: torch.Tensor, y: torch.Tensor):
        self.x, self.y = x, y

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"x": self.x[i], "y": self.y[i]}


class FullBatch:
    """A trainer data source: the whole training set every step (GD), and as the sharpness probe's batch."""

    def __init__(self, data: Points):
        self.batch = {"x": data.x, "y": data.y}

    def probe_batch(self) -> dict[str, torch.Tensor]:
        return self.batch

    def batches(self, start_step: int):
        while True:
            yield self.batch


def make_data(seed: int, n_train: int = 256, n_test: int = 2048) -> tuple[Points, Points]:
    g = torch.Generator().manual_seed(1000 + seed)
    w1, w2 = torch.randn(10, 32, generator=g) / math.sqrt(10), torch.randn(32, generator=g) / math.sqrt(32)

    def draw(n: int) -> Points:
        x = torch.randn(n, 10, generator=g)
        return Points(x, torch.tanh(x @ w1) @ w2 * 2.0 + 0.1 * torch.randn(n, generator=g))

    return draw(n_train), draw(n_test)


def make_student(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(10, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1))


def mse(model: nn.Module, data: Points) -> float:
    with torch.no_grad():
        return float((model(data.x).squeeze(-1) - data.y).pow(2).mean())


def optim_for(method: str, lr: float) -> OptimConfig:
    common = dict(weight_decay=0.0, schedule="constant", warmup_frac=0.0, grad_clip=0.0)
    if method == "adamw":
        return OptimConfig(name="adamw", lr=lr, **common)
    if method == "gd":
        return OptimConfig(name="sgd", lr=lr, **common)
    # full batch: the consecutive difference is the same-batch one, without the second pass
    return OptimConfig(name="adgd", lr=lr, adgd_same_batch=False, **common)


def rows_of(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv") as f:
        return list(csv.DictReader(f))


def trace(rows: list[dict[str, str]], method: str) -> dict[str, float]:
    """Summary of one run's probes and loss curve. ``eS_steps``: the share of *steps* with η_k·S ≥ 2, S the
    last probe's (S moves slowly, AdGD's step every step): AdGD logs its step on every row, GD's is its lr,
    AdamW's effective step exists only at probes (nan)."""
    probes = [r for r in rows if r.get("sharpness") not in (None, "")]
    es = [float(r["lr_x_sharpness"]) for r in probes if math.isfinite(float(r["lr_x_sharpness"]))]
    loss = [float(r["loss"]) for r in rows]
    per_step, s = [], None
    for r in rows:
        s = float(r["sharpness"]) if r.get("sharpness") else s
        eta = float(r["lr"]) if method == "gd" else float(r["step_size"]) if method.startswith("adgd") else None
        if s is not None and eta is not None:
            per_step.append(eta * s)
    return {"S_first": float(probes[0]["sharpness"]), "S_end": float(probes[-1]["sharpness"]),
            "S_min": min(float(r["sharpness"]) for r in probes),
            "eS_first": es[0], "eS_median": statistics.median(es), "eS_end": es[-1],
            "eS_ge2": sum(v >= 2 for v in es) / len(es),
            "eS_steps": sum(v >= 2 for v in per_step) / len(per_step) if per_step else math.nan,
            "rises": sum(b > a for a, b in itertools.pairwise(loss)) / max(1, len(loss) - 1)}


def synthetic_run(out: Path, method: str, lr: float, seed: int, steps: int, every: int) -> dict[str, float]:
    train, test = make_data(seed)
    model = make_student(seed)
    c = TrainConfig(steps=steps, batch_size=len(train), seed=seed, log_every=1, ckpt_every=steps, keep_last=1,
                    progress=False, device="cpu", sharpness_every=every, sharpness_iters=20, optim=optim_for(method, lr))

    def update(batch, ctx):
        loss = (model(batch["x"]).squeeze(-1) - batch["y"]).pow(2).mean()
        ctx.optimize(loss)
        return {"loss": loss.detach()}

    run = out / f"{method}_lr{lr:g}_s{seed}"
    try:
        Trainer(run, c, modules={"policy": model}, update=update, data=FullBatch(train)).fit()
    except TrainingDiverged:  # a too-large fixed step: NaN/inf losses until the trainer's guard stops it
        return {"lr": lr, "train": math.inf, "test": math.inf, "diverged": 1.0, "run": str(run)}
    final_train = mse(model, train)
    res = {"lr": lr, "train": final_train, "test": mse(model, test), "diverged": float(not math.isfinite(final_train)
                                                                                         or final_train > 1e3)}
    if not res["diverged"]:
        res.update(trace(rows_of(run), method))
    res["run"] = str(run)
    return res


def _ms(xs: list[float], fmt: str = ".3g") -> str:
    xs = [x for x in xs if math.isfinite(x)]
    if not xs:
        return "n/a"
    return f"{statistics.mean(xs):{fmt}} ± {statistics.stdev(xs):.2g}" if len(xs) > 1 else f"{xs[0]:{fmt}}"


def report(title: str, results: dict[str, list[dict[str, float]]], keys: list[tuple[str, str]]) -> None:
    print(f"\n{title}")
    print("| method | " + " | ".join(k for _, k in keys) + " |")
    print("|---|" + "---|" * len(keys))
    for m, rs in results.items():
        print(f"| {m} | " + " | ".join(_ms([r.get(k, math.nan) for r in rs]) for k, _ in keys) + " |")
    print("\nedge of stability (η·S >= 2):")
    for m, rs in results.items():
        shares = [r.get("eS_ge2", math.nan) for r in rs]
        verdict = "at every probe" if all(s == 1.0 for s in shares) else \
            "never" if all(s == 0.0 for s in shares) else "at some probes"
        first = ", ".join(f"{r.get('eS_first', math.nan):.3g}" for r in rs)
        print(f"- {m}: {verdict} (share of probes per seed: {', '.join(f'{s:.2f}' for s in shares)}; "
              f"η·S at the first probe: {first})")


def plot(path: Path, runs: dict[str, str], loss_title: str = "training loss (full batch)") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for name, run in runs.items():
        rows = rows_of(Path(run))
        probes = [r for r in rows if r.get("sharpness")]
        # gd and adgd-cap may coincide (a cap at the best GD step that always binds): gd dashed, on top
        style = {"lw": 1.2, "label": name, "ls": "--" if name == "gd" else "-", "zorder": 3 if name == "gd" else 2}
        axes[0].semilogy([int(r["step"]) for r in rows], [float(r["loss"]) for r in rows], **style)
        axes[1].semilogy([int(r["step"]) for r in probes], [float(r["sharpness"]) for r in probes], **style)
        axes[2].semilogy([int(r["step"]) for r in probes], [float(r["lr_x_sharpness"]) for r in probes], **style)
    axes[2].axhline(2.0, color="k", ls="--", lw=0.8)
    for ax, t in zip(axes, (loss_title, "sharpness S", "step × S (dashed: 2)")):
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def synthetic(args: argparse.Namespace, seeds: list[int]) -> None:
    out = Path(args.out) / "synthetic"
    results: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS}
    first_runs: dict[str, str] = {}
    for seed in seeds:
        grid = [synthetic_run(out, "gd", lr, seed, args.steps, args.every) for lr in GD_GRID]
        ok = [r for r in grid if not r["diverged"]]
        best = min(ok, key=lambda r: r["train"])
        print(f"seed {seed}: GD final training loss per step " + ", ".join(
            f"{r['lr']:g}: {'diverged' if r['diverged'] else format(r['train'], '.3g')}" for r in grid)
            + f" -> best {best['lr']:g}")
        for m, lr in (("adamw", 1e-3), ("adgd", math.inf), ("adgd-cap", best["lr"])):
            results[m].append(synthetic_run(out, m, lr, seed, args.steps, args.every))
        results["gd"].append(best)
        if seed == seeds[0]:
            first_runs = {m: results[m][-1]["run"] for m in METHODS}
    keys = [("train", "final train MSE"), ("test", "held-out MSE"), ("S_end", "S at end"), ("S_min", "min S"),
            ("eS_median", "median η·S"), ("eS_ge2", "share of probes η·S ≥ 2"),
            ("eS_steps", "share of steps η·S ≥ 2"), ("rises", "share of steps loss rose")]
    report(f"synthetic regression: {args.steps} full-batch steps, probe every {args.every} steps "
           f"(20 products max), seeds {seeds}; mean ± sd over seeds", results, keys)
    if args.plot:
        plot(Path(args.plot), first_runs)
        print(f"\nplot (seed {seeds[0]}): {args.plot}")


# ---------------------------------------------------------------------------------------------------
# behaviour cloning (optional)


def bc_run(args: argparse.Namespace, method: str, lr: float, seed: int) -> dict[str, float]:
    from bc_tsar import held_out_loss

    from any2policy.cli import build_command_parser
    from any2policy.train.bc import train_bc
    from any2policy.train.commands import build_config

    run = Path(args.out) / "bc" / f"{method}_lr{lr:g}_s{seed}"
    name = {"adamw": "adamw", "gd": "sgd", "adgd": "adgd", "adgd-cap": "adgd"}[method]
    argv = ["--dataset", args.bc_dataset, "--out", str(run), "--steps", str(args.bc_steps), "--seed", str(seed),
            "--threads", "1", "--log-every", "10", "--ckpt-every", str(args.bc_steps), "--optim", name,
            "--lr", str(lr), "--sharpness-every", str(args.bc_every), "--batch-size", str(args.bc_batch_size)]
    if args.bc_config:
        argv += ["--config", args.bc_config]
    if args.bc_encoders:
        argv += ["--encoders", args.bc_encoders]
    parser, _ = build_command_parser("train")
    a = parser.parse_args(argv)
    cfg = build_config(a)
    # the methods as in the synthetic part: no decay, no clip, constant step; minibatch AdGD keeps same-batch Δg
    cfg.train.optim.weight_decay, cfg.train.optim.grad_clip, cfg.train.optim.schedule = 0.0, 0.0, "constant"
    cfg.train.optim.warmup_frac = 0.0
    try:
        train_bc(cfg, a.out, resume=run.exists())
    except TrainingDiverged:  # a too-large GD step of the grid (the trainer's guard stopped it)
        return {"lr": lr, "train": math.inf, "test": math.inf, "diverged": 1.0, "run": str(run)}
    rows = rows_of(run)
    res = {"lr": lr, "train": statistics.mean(float(r["loss"]) for r in rows[-10:]),
           "test": held_out_loss(run, args.bc_dataset)}
    res["diverged"] = float(not math.isfinite(res["train"]))
    if not res["diverged"]:
        res.update(trace(rows, method))
    res["run"] = str(run)
    return res


def rollout_success(args: argparse.Namespace, run: Path) -> float:
    """Share of successful episodes of RUN's policy in MuJoCo (`any2policy eval`, logged in RUN/eval)."""
    import json
    import os
    import subprocess

    log = run / "eval" / "episodes.jsonl"
    if not log.is_file():  # evaluated once; a rerun reads the log
        cmd = [sys.executable, "-m", "any2policy.cli", "eval", "--policy", str(run), "--pairs", "text:image",
               "--episodes", str(args.bc_eval_episodes), "--seed", "10000", "--out", str(run / "eval"),
               "--dataset", args.bc_dataset, "--no-report", "--videos", "0", "--workers", "1", "-q",
               *(["--tasks", args.bc_eval_tasks] if args.bc_eval_tasks else [])]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
        subprocess.run(cmd, check=True, env=env)
    recs = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return sum(bool(r["success"]) for r in recs) / len(recs)


def bc(args: argparse.Namespace, seeds: list[int]) -> None:
    results: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS}
    for seed in seeds:
        grid = [bc_run(args, "gd", lr, seed) for lr in args.bc_gd_grid]
        best = min((r for r in grid if not r["diverged"]), key=lambda r: r["train"])
        results["gd"].append(best)
        for m, lr in (("adamw", 1e-3), ("adgd", 1e3), ("adgd-cap", best["lr"])):  # 1e3: effectively no cap
            results[m].append(bc_run(args, m, lr, seed))
    keys = [("train", "final train BC loss"), ("test", "held-out BC loss"), ("S_end", "S at end"),
            ("eS_median", "median η·S"), ("eS_ge2", "share of probes η·S ≥ 2")]
    if args.bc_eval_episodes:
        for rows in results.values():
            for r in rows:
                r["success"] = rollout_success(args, Path(r["run"])) if not r["diverged"] else 0.0
        keys.append(("success", "rollout success"))
    if args.bc_plot:
        plot(Path(args.bc_plot), {m: rows[0]["run"] for m, rows in results.items() if not rows[0]["diverged"]},
             loss_title="BC training loss (minibatch)")
        print(f"\nBC plot (seed {seeds[0]}): {args.bc_plot}")
    tasks = args.bc_eval_tasks or "every task"
    report(f"BC on {args.bc_dataset}: {args.bc_steps} steps, probe every {args.bc_every}, seeds {seeds}"
           + (f"; rollouts: text -> image, {args.bc_eval_episodes} scenes of {tasks} from seed 10000"
              if args.bc_eval_episodes else " (rollout success not measured: --bc-eval-episodes)"), results, keys)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="/tmp/flatland", help="run directories (metrics.csv, curves.png per run)")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=1000, help="full-batch steps of the synthetic regression")
    p.add_argument("--every", type=int, default=25, help="steps between sharpness probes (synthetic)")
    p.add_argument("--plot", help="PNG of loss, S and η·S against step for the first seed (synthetic)")
    p.add_argument("--bc-dataset", help="also run BC on this converted dataset (off by default)")
    p.add_argument("--bc-config", help="training YAML for the BC runs (policy size, batch size)")
    p.add_argument("--bc-steps", type=int, default=300)
    p.add_argument("--bc-batch-size", type=int, default=32)
    p.add_argument("--bc-every", type=int, default=50, help="steps between probes (a multiple of 10) for BC")
    p.add_argument("--bc-gd-grid", type=lambda s: [float(v) for v in s.split(",")], default=[0.01, 0.03, 0.1, 0.3])
    p.add_argument("--bc-encoders", help="encoder spec of the dataset's cache (default: the library's builtin)")
    p.add_argument("--bc-eval-episodes", type=int, default=0, help="test scenes per task for rollouts (0 = none)")
    p.add_argument("--bc-eval-tasks", help="comma-separated tasks for the rollouts (default: every task)")
    p.add_argument("--bc-plot", help="PNG of BC loss, S and η·S against step for the first seed")
    p.add_argument("--no-synthetic", action="store_true", help="skip the synthetic regression (BC only)")
    args = p.parse_args()
    torch.set_num_threads(1)
    # a too-large GD step in the grid diverges by design: one "diverged" per run, not 20 guard warnings
    logging.getLogger("any2policy.train.trainer").setLevel(logging.ERROR)
    seeds = [int(s) for s in args.seeds.split(",")]
    t0 = time.perf_counter()
    if not args.no_synthetic:
        synthetic(args, seeds)
    if args.bc_dataset:
        bc(args, seeds)
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
