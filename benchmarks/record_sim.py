#!/usr/bin/env python
"""How fast the simulated suite records (printed figures, not a test).

1. Sensing cost: control steps/s and rendered frames/s of one environment (drawer-open, scripted
   expert) per camera resolution (84, 128, 224), per number of cameras (1, 2), with and without the
   scene depth; plus physics alone (no cameras). One control step = 4 Meta-World steps (50 ms).
2. Suite wall time with `--workers W` (default 2): `small` recorded in full, `paper` timed on a
   fraction of its episodes (every task, `--paper-episodes` each) and extrapolated linearly to 30 per
   task — the printout says which figure is extrapolated.

    .venv/bin/python benchmarks/record_sim.py                   # everything (several minutes)
    .venv/bin/python benchmarks/record_sim.py --skip-suites     # sensing table only
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def sensing_table(steps: int) -> None:
    from any2policy.envs.suite import SimConfig, make_env

    print(f"\n== sensing cost: drawer-open, scripted expert, {steps} control steps per row ==")
    print(f"{'resolution':>10} {'cameras':>7} {'depth':>5} {'steps/s':>8} {'frames/s':>9} {'ms/frame':>9}")
    rows = [(None, 0, False)] + [(r, n, d) for r in (84, 128, 224) for n in (1, 2) for d in (False, True)]
    for res, ncam, depth in rows:
        cams = ("scene", "gripper")[:ncam]
        cfg = SimConfig(cameras=cams, width=res or 128, height=res or 128,
                        depth_cameras=("scene",) if depth else (), max_steps=10_000)
        env = make_env("drawer-open", 0, cfg)
        obs = env.reset()
        t = time.perf_counter()
        for _ in range(steps):
            obs, _, _ = env.step(env.expert_action(obs))
        dt = time.perf_counter() - t
        env.close()
        sps = steps / dt
        fps = sps * ncam
        ms = f"{1000 * dt / (steps * ncam):9.2f}" if ncam else f"{'-':>9}"
        print(f"{res or '-':>10} {ncam:>7} {'yes' if depth else 'no':>5} {sps:8.1f} {fps:9.1f} {ms}", flush=True)


def time_suite(size: str, workers: int, episodes: int | None, tmp: Path) -> tuple[float, int]:
    from any2policy.envs.record import RecordConfig, record_suite, resolve_tasks

    tasks, n = resolve_tasks(None, size)
    n = episodes or n
    out = tmp / size
    t = time.perf_counter()
    results = record_suite(out, tasks, n, RecordConfig(), workers=workers)
    dt = time.perf_counter() - t
    ok = sum(r.success for r in results)
    print(f"  {size}: {len(results)} episodes ({len(tasks)} tasks x {n}) in {dt:.1f} s with {workers} workers "
          f"({dt / len(results):.2f} s/episode, {ok}/{len(results)} successful, "
          f"{sum(f.stat().st_size for f in out.glob('*.mcap')) / 1e6:.0f} MB)", flush=True)
    shutil.rmtree(out, ignore_errors=True)
    return dt, len(results)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=60, help="control steps per sensing row")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--paper-episodes", type=int, default=3, help="episodes per task timed for the paper estimate")
    ap.add_argument("--suites", default="small,paper", help="which suite wall times to measure")
    ap.add_argument("--skip-suites", action="store_true")
    ap.add_argument("--skip-sensing", action="store_true")
    args = ap.parse_args()

    import os

    os.environ.setdefault("ANY2POLICY_NO_PROGRESS", "1")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (figures scale with load)")
    if not args.skip_sensing:
        sensing_table(args.steps)
    if not args.skip_suites:
        from any2policy.envs.record import SIZES

        print(f"\n== suite wall time, --workers {args.workers}, default cameras (2 x 128x128 + depth), noisy operator ==")
        suites = args.suites.split(",")
        with tempfile.TemporaryDirectory() as d:
            if "small" in suites:
                time_suite("small", args.workers, None, Path(d))
            if "paper" not in suites:
                return
            dt, n = time_suite("paper", args.workers, args.paper_episodes, Path(d))
            tasks, per_task = SIZES["paper"]
            total = len(tasks) * per_task
            print(f"  paper (EXTRAPOLATED from the {n} episodes above): {total} episodes ~ {dt / n * total / 60:.1f} min "
                  f"with {args.workers} workers")


if __name__ == "__main__":
    main()
