"""BC vs BC + TSAR (`any2policy train --aux tsar`) on one converted dataset: step cost and held-out BC loss.

    .venv/bin/python benchmarks/bc_tsar.py --dataset DIR --out OUT [--config YAML] [--steps 300]
        [--seeds 0,1,2] [--weight 0.1] [--batch-size 32] [--threads 1]

For every seed, two runs with the same config and seed (`OUT/bc_s<seed>`, `OUT/tsar_s<seed>`); a run that
already reached --steps is read back from its files, so the script can be called one seed at a time and
once more to print the table. Figures per variant, mean ± sd over seeds:
- wall seconds per step (from metrics.csv: wall_s of the last row / steps) and TSAR's overhead ratio;
- the final training BC loss (mean of the last 10 logged rows);
- the held-out BC loss: the exported policy's normalised action MSE over every frame of the dataset's
  `test` split episodes (eval mode, no modality dropout), the offline proxy for generalisation.
Success rates need `any2policy eval` on the exported policies (not run here).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from any2policy.cli import build_command_parser
from any2policy.objectives.bc import bc_loss


def _rows(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv") as f:
        return list(csv.DictReader(f))


def _finished(run: Path, steps: int) -> bool:
    return (run / "pretrained_model" / "model.safetensors").is_file() and (run / "metrics.csv").is_file() \
        and int(_rows(run)[-1]["step"]) >= steps


def train(args: argparse.Namespace, run: Path, seed: int, aux: str) -> None:
    from any2policy.train.bc import train_bc
    from any2policy.train.commands import build_config

    if _finished(run, args.steps):
        return
    argv = ["--dataset", args.dataset, "--out", str(run), "--steps", str(args.steps), "--seed", str(seed),
            "--batch-size", str(args.batch_size), "--threads", str(args.threads), "--log-every", "10",
            "--ckpt-every", str(args.steps), "--aux", aux, "--aux-weight", str(args.weight)]
    if args.config:
        argv += ["--config", args.config]
    parser, _ = build_command_parser("train")
    a = parser.parse_args(argv)
    train_bc(build_config(a), a.out, resume=run.exists())


@torch.no_grad()
def held_out_loss(run: Path, dataset: str, batch: int = 64) -> float:
    """Mean normalised action MSE of RUN/pretrained_model over every unpadded action of the test split."""
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache
    from any2policy.policy.modeling_any2policy import Any2Policy

    policy, meta = Any2Policy.from_pretrained(run / "pretrained_model")
    cache = ensure_cache(Path(dataset), meta["encoders"])
    sample = SampleConfig(**{**meta["sample"], "split": "test"})
    ds = CachedBCDataset(dataset, cache, sample)
    total, n = 0.0, 0
    for b in torch.utils.data.DataLoader(ds, batch_size=batch):
        loss, _ = bc_loss(policy, b)
        # bc_loss averages over the unpadded chunk entries: weight each batch by those, not by its size
        real = int((~b["action_is_pad"].bool()).sum()) if "action_is_pad" in b else len(b["action"])
        total, n = total + float(loss) * real, n + real
    return total / max(n, 1)


def _ms(xs: list[float]) -> str:
    return f"{statistics.mean(xs):.4g} ± {statistics.stdev(xs):.2g}" if len(xs) > 1 else f"{xs[0]:.4g}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--config", help="training YAML shared by both variants (policy size, optimiser, aux.tsar)")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--weight", type=float, default=0.1, help="λ of the TSAR variant")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--train", action=argparse.BooleanOptionalAction, default=True,
                   help="train missing runs (--no-train: only report the finished ones)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    seeds = [int(s) for s in args.seeds.split(",")]
    figures: dict[str, dict[str, list[float]]] = {"bc": {}, "tsar": {}}
    for seed in seeds:
        for variant, aux in (("bc", "none"), ("tsar", "tsar")):
            run = out / f"{variant}_s{seed}"
            if args.train:
                train(args, run, seed, aux)
            if not _finished(run, args.steps):
                continue
            rows = _rows(run)
            f = figures[variant]
            f.setdefault("s/step", []).append(float(rows[-1]["wall_s"]) / int(rows[-1]["step"]))
            f.setdefault("train BC loss", []).append(statistics.mean(float(r["loss"]) for r in rows[-10:]))
            f.setdefault("held-out BC loss", []).append(held_out_loss(run, args.dataset))
    print(f"{Path(args.dataset).name}: {args.steps} steps, batch {args.batch_size}, λ = {args.weight}, "
          f"seeds {[s for s in seeds]}, {args.threads} thread(s)")
    print("| figure | BC | BC + TSAR |\n|---|---|---|")
    for key in ("s/step", "train BC loss", "held-out BC loss"):
        a, b = figures["bc"].get(key), figures["tsar"].get(key)
        print(f"| {key} | {_ms(a) if a else 'n/a'} ({len(a or [])} runs) | {_ms(b) if b else 'n/a'} ({len(b or [])} runs) |")
    if figures["bc"].get("s/step") and figures["tsar"].get("s/step"):
        print(f"TSAR overhead per step: {statistics.mean(figures['tsar']['s/step']) / statistics.mean(figures['bc']['s/step']):.2f}×")


if __name__ == "__main__":
    main()
