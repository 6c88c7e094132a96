"""Shard-merge benchmark (printed figures, not a test): how the merge step of `any2policy convert`
scales with the number of recordings.

    .venv/bin/any2policy record-sim --size small --out /tmp/rec          # 180 recordings, ~1.5 min
    .venv/bin/python benchmarks/merge.py /tmp/rec --counts 20,45,90,180   # add --profile for cProfile

Each recording is converted once into its own shard (as `convert` does, in a worker pool), then the
first N shards are merged with :func:`any2policy.data.writers.lerobot.merge_datasets` for every N and
every `--modes` entry, each merge in a fresh forked child (CPU seconds and peak RSS are the child's):

* ``flat``: one `aggregate_datasets` call over all N shards (lerobot's own packing);
* ``grouped``: shards merged in groups of ~sqrt(N), then the groups merged;
* ``parallel``: the default of `convert --workers W` -- grouped, `--workers` groups at a time.

Columns: wall seconds, CPU seconds (user + system), seconds per episode, peak RSS of the child, and
the number of mp4 files in the merged dataset.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("ANY2POLICY_NO_PROGRESS", "1")


def make_shards(recordings: list[Path], staging: Path, workers: int) -> list[Path]:
    """Convert each recording into ``staging/<id>/ds`` (the shards `convert` would merge), in order."""
    from any2policy.data.convert import convert_recording
    from any2policy.data.recipe import Recipe

    recipe = Recipe.load(ROOT / "datasets" / "metaworld-any" / "recipe.yaml")
    recipe.depth_codec = "image"  # as `make demo` converts
    args = [(str(p), recipe, str(staging), "skip", False) for p in recordings]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = list(pool.map(convert_recording, *zip(*args)))
    bad = [r.error for r in results if r.error]
    if bad:
        raise SystemExit("conversion failed:\n" + "\n".join(bad))
    return [staging / r.shard / "ds" for r in results]


def timed_merge(shards: list[Path], out: Path, group: int | None, workers: int, profile: Path | None) -> dict:
    """Merge in a forked child; returns wall/CPU seconds, peak RSS (MiB) and mp4 count."""
    # imported before the fork and the clock: each child would otherwise time importing lerobot and
    # datasets (seconds of CPU), which inflated the seconds per shard of small merges
    import lerobot.datasets.aggregate  # noqa: F401

    import datasets  # noqa: F401
    from any2policy.data.writers.lerobot import merge_datasets

    r, w = os.pipe()
    t0 = time.perf_counter()
    pid = os.fork()
    if pid == 0:  # child
        os.close(r)
        code = 0
        try:
            from any2policy.data.writers.lerobot import merge_datasets

            prof = cProfile.Profile() if profile else None
            if prof:
                prof.enable()
            merge_datasets(shards, "bench/merge", out, group=group, workers=workers)
            if prof:
                prof.disable()
                prof.dump_stats(profile)
        except BaseException as e:  # noqa: BLE001 - reported by the parent
            os.write(w, f"{type(e).__name__}: {e}".encode())
            code = 1
        os._exit(code)
    os.close(w)
    _, status, usage = os.wait4(pid, 0)
    wall = time.perf_counter() - t0
    err = os.read(r, 65536).decode()
    os.close(r)
    if status:
        raise SystemExit(f"merge of {len(shards)} shards failed: {err}")
    return {"wall": wall, "cpu": usage.ru_utime + usage.ru_stime, "rss": usage.ru_maxrss / 1024,
            "mp4": len(list(out.rglob("*.mp4")))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", type=Path, help="a record-sim output folder (or any folder of .mcap)")
    ap.add_argument("--counts", default="20,45,90,180", help="numbers of shards to merge")
    ap.add_argument("--modes", default="flat,grouped,parallel", help="flat, grouped and/or parallel")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="conversion / parallel-merge processes")
    ap.add_argument("--profile", action="store_true", help="cProfile each merge; print the top 15")
    args = ap.parse_args()
    counts = [int(c) for c in args.counts.split(",")]
    recordings = sorted(args.recordings.rglob("*.mcap"))[: max(counts)]
    if len(recordings) < max(counts):
        raise SystemExit(f"{args.recordings}: {len(recordings)} recordings, fewer than {max(counts)}")
    work = Path(tempfile.mkdtemp(prefix="a2p_merge_"))
    try:
        t0 = time.perf_counter()
        shards = make_shards(recordings, work / "staging", args.workers)
        print(f"converted {len(shards)} recordings into shards in {time.perf_counter() - t0:.0f} s")
        print(f"{'mode':8} {'shards':>6} {'wall s':>7} {'cpu s':>7} {'s/shard':>8} {'RSS MiB':>8} {'mp4':>5}")
        for n in counts:
            for mode in args.modes.split(","):
                out = work / f"out_{mode}_{n}"
                prof = work / f"{mode}_{n}.prof" if args.profile else None
                res = timed_merge(shards[:n], out, 0 if mode == "flat" else None,
                                  args.workers if mode == "parallel" else 1, prof)
                print(f"{mode:8} {n:6d} {res['wall']:7.1f} {res['cpu']:7.1f} {res['wall'] / n:8.2f} "
                      f"{res['rss']:8.0f} {res['mp4']:5d}", flush=True)
                if prof:
                    pstats.Stats(str(prof)).sort_stats("cumulative").print_stats(15)
                shutil.rmtree(out)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
