"""Any2Policy speed figures: training samples/s, control-step latency, fusion tokens / FLOPs with and
without TokenLearner.

    .venv/bin/python benchmarks/policy.py [--threads 2] [--iters 20] [--dataset DIR]

1. Training throughput: forward + backward + optimiser step (the `sim` preset: Adam, grad clip 1.0) of the default-size policy (d 256, L 4) on a
   batch of 64 cached-feature samples (contract §5 shapes; with --dataset, real samples from that
   dataset's feature cache through the DataLoader, so reading the cache is included).
2. Control latency: `Any2PolicyAgent.act` per observation set with the instruction cached, raw inputs
   (128x128 RGB, 1024-point cloud) through the builtin frozen encoders; and the policy alone.
3. Fusion cost: tokens entering the observation-fusion block and its FLOPs with and without
   TokenLearner (the paper's "34 tokens"), and the measured speed-up of `encode_observation`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from any2policy.objectives.bc import bc_loss
from any2policy.policy import Any2Policy, Any2PolicyConfig
from any2policy.policy.modeling_any2policy import fusion_flops
from any2policy.train.config import OptimConfig
from any2policy.train.optim import build_optimizer

DIMS = {"image": 128, "pointcloud": 128, "text": 256, "audio": 256}  # the builtin encoders' token widths


def synthetic_batch(cfg: Any2PolicyConfig, B: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    d = cfg.feature_dims
    r = lambda *s: torch.randn(*s, generator=g)
    return {"obs.image": r(B, 81, d["image"]), "obs.video": r(B, cfg.video_frames, 81, d["image"]),
            "obs.video_mask": torch.ones(B, cfg.video_frames, dtype=torch.bool),
            "obs.pointcloud": r(B, 256, d["pointcloud"]), "obs.pointcloud_mask": torch.ones(B, 256, dtype=torch.bool),
            "obs.state": r(B, cfg.state_dim), "ins.text": r(B, 1, d["text"]), "ins.audio": r(B, 1, d["audio"]),
            "ins.image_goal": r(B, 81, d["image"]), "ins.video_demo": r(B, cfg.demo_frames, 81, d["image"]),
            "ins.video_demo_mask": torch.ones(B, cfg.demo_frames, dtype=torch.bool),
            "prev_action": r(B, cfg.action_dim), "prev_action_valid": torch.ones(B, dtype=torch.bool),
            "action": r(B, cfg.action_dim)}


def train_throughput(cfg: Any2PolicyConfig, batches, iters: int, B: int) -> float:
    model = Any2Policy(cfg).train()
    opt = build_optimizer(model, OptimConfig.preset("sim"))
    it = iter(batches)
    for _ in range(2):  # warm-up: the same step as the timed ones
        loss, _ = bc_loss(model, next(it))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    t = time.perf_counter()
    for _ in range(iters):
        loss, _ = bc_loss(model, next(it))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    return iters * B / (time.perf_counter() - t)


def cache_batches(dataset: Path, cfg: Any2PolicyConfig, B: int):
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache

    cache = ensure_cache(dataset, "builtin")
    ds = CachedBCDataset(dataset, cache, SampleConfig(observations=cfg.observations, instructions=cfg.instructions,
                                                      video_frames=cfg.video_frames, demo_frames=cfg.demo_frames))
    first = ds[0]
    cfg.feature_dims, cfg.action_dim = dict(cache.dims), int(first["action"].shape[-1])
    cfg.state_dim = int(first["obs.state"].shape[-1]) if "obs.state" in first else cfg.state_dim
    cfg.observations = tuple(m for m in cfg.observations if m in ds.observations)
    cfg.instructions = tuple(m for m in cfg.instructions if m in ds.instructions)
    sampler = torch.utils.data.RandomSampler(ds, replacement=True, num_samples=10**9)
    return torch.utils.data.DataLoader(ds, batch_size=B, sampler=sampler), len(ds)


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def control_latency(iters: int) -> list[tuple[str, float, float, float, float]]:
    from any2policy.encoders import create_encoders
    from any2policy.policy.control import Any2PolicyAgent

    encoders = create_encoders("builtin")
    rng = np.random.default_rng(0)
    raw = {"image": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
           "pointcloud": rng.uniform(-0.5, 0.5, (1024, 6)).astype(np.float32),
           "pointcloud_mask": np.ones(1024, bool), "state": np.zeros(4, np.float32)}
    rows = []
    for obs in (("image",), ("image", "state"), ("video", "state"), ("pointcloud", "state"),
                ("image", "pointcloud", "state"), ("image", "video", "pointcloud", "state")):
        cfg = Any2PolicyConfig(observations=obs, instructions=("text",), feature_dims=dict(encoders.dims))
        agent = Any2PolicyAgent(Any2Policy(cfg), encoders)
        agent.reset({"text": "open the drawer"})
        full, policy_only = [], []
        for i in range(iters + 2):
            t = time.perf_counter()
            agent.act(raw)
            if i >= 2:
                full.append((time.perf_counter() - t) * 1e3)
        batch = agent._to_device(agent.encoder.encode_observation({k: v for k, v in raw.items()
                                                                   if k in agent._wanted_obs}))
        batch = {k: v for k, v in batch.items() if k in agent._obs_keys}
        with torch.inference_mode():
            for i in range(iters + 2):
                t = time.perf_counter()
                agent.policy(batch, instruction=agent._instruction)
                if i >= 2:
                    policy_only.append((time.perf_counter() - t) * 1e3)
        rows.append(("+".join(obs), pct(full, 50), pct(full, 95), pct(policy_only, 50), pct(policy_only, 95)))
    return rows


def fusion_cost(iters: int, B: int = 64) -> list[tuple[str, int, float, float]]:
    rows = []
    for name, kw in (("TokenLearner, video per clip", dict(video_tokens_per="clip")),
                     ("TokenLearner, video per frame", dict(video_tokens_per="frame")),
                     ("no TokenLearner", dict(use_tokenlearner=False))):
        cfg = Any2PolicyConfig(observations=("image", "video", "pointcloud"), instructions=("text",),
                               feature_dims=dict(DIMS), **kw)
        model = Any2Policy(cfg).eval()
        batch = synthetic_batch(cfg, B)
        n = model.fusion_tokens()
        with torch.inference_mode():
            model.encode_observation(batch)
            t = time.perf_counter()
            for _ in range(iters):
                model.encode_observation(batch)
        ms = (time.perf_counter() - t) / iters * 1e3
        rows.append((name, n, fusion_flops(n, cfg.d_model, cfg.mlp_ratio) / 1e6, ms))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (the target box has 2 cores)")
    p.add_argument("--iters", type=int, default=20, help="timed iterations per figure")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--dataset", type=Path, help="a converted dataset: time training from its feature cache")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    B = args.batch_size
    print(f"# Any2Policy benchmarks — torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
          f"{'CUDA' if torch.cuda.is_available() else 'CPU'}")

    cfg = Any2PolicyConfig(observations=("image", "pointcloud", "state"), feature_dims=dict(DIMS))
    if args.dataset:
        loader, n = cache_batches(args.dataset, cfg, B)
        source = f"feature cache of {args.dataset} ({n} samples)"
        batches = loader
    else:
        batch = synthetic_batch(cfg, B)
        source = "in-memory cached-feature tensors (contract §5 shapes)"
        batches = iter(lambda: batch, None)
    sps = train_throughput(cfg, batches, args.iters, B)
    params = Any2Policy(cfg).num_params()
    print(f"\n## Training (BC, batch {B}, d_model {cfg.d_model}, L {cfg.n_layer}, {params / 1e6:.2f} M params, "
          f"{'+'.join(cfg.instructions)} -> {'+'.join(cfg.observations)}; {source})")
    print(f"samples/s: {sps:.1f}   ({B / sps * 1e3:.0f} ms per step)")

    print("\n## Control step (instruction cached), ms — agent.act incl. frozen encoders | policy only")
    print(f"{'observations':<34} {'act p50':>8} {'act p95':>8} {'pol p50':>8} {'pol p95':>8}")
    for name, a50, a95, p50, p95 in control_latency(args.iters):
        print(f"{name:<34} {a50:8.1f} {a95:8.1f} {p50:8.1f} {p95:8.1f}")

    print(f"\n## Observation fusion (image + 4-frame video + point cloud, batch {B}, d_model {cfg.d_model})")
    print(f"{'variant':<32} {'tokens':>7} {'fusion MFLOPs/sample':>21} {'encode_observation ms':>22}")
    rows = fusion_cost(args.iters, B)
    for name, n, mflops, ms in rows:
        print(f"{name:<32} {n:7d} {mflops:21.1f} {ms:22.1f}")
    base = rows[-1]
    for name, n, mflops, ms in rows[:-1]:
        print(f"speed-up of '{name}' over no TokenLearner: {base[3] / ms:.1f}x measured, "
              f"{base[2] / mflops:.1f}x fewer fusion FLOPs, {base[1] / n:.1f}x fewer tokens")


if __name__ == "__main__":
    main()
