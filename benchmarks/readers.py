"""Reader throughput and memory: ``python benchmarks/readers.py [--seconds 10 40]``.

Synthesises a ROS 2 MCAP like a real rig (two 640x480 RGB cameras and one 16UC1 depth camera at 30 Hz,
joint states at 100 Hz, commands at 30 Hz; textured moving images with sensor noise), then reads it
back through ``open_recording(...).messages()`` into normalised messages, each length in a fresh
process. Prints write and read rates and peak RSS, so a flat RSS across lengths shows that reading is
streamed (not a timed test: figures depend on the machine).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

H, W, CAM_HZ, JOINT_HZ = 480, 640, 30, 100


def _frame(k: int, rng: np.random.Generator, phase: float) -> np.ndarray:
    """A textured scene that moves (stripes + a moving blob) with a little sensor noise: [H, W, 3] uint8."""
    y, x = np.mgrid[0:H, 0:W]
    base = (127 + 60 * np.sin((x + 4 * k) / 23.0 + phase) * np.cos(y / 31.0)).astype(np.float32)
    blob = 90 * np.exp(-(((x - (W / 2 + 150 * np.sin(k / 20))) ** 2 + (y - H / 2) ** 2) / 3000.0))
    img = np.stack([base + blob, base * 0.8, 255 - base], -1) + rng.normal(0, 3, (H, W, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def synthesise(path: Path, seconds: float) -> dict:
    from any2policy.data.writers.ros2_mcap import Ros2McapWriter

    rng = np.random.default_rng(0)
    t0, n_cam, n_joint = 1_700_000_000_000_000_000, int(seconds * CAM_HZ), int(seconds * JOINT_HZ)
    # Pre-render a short loop of frames so writing measures the writer, not numpy.
    loop = [(_frame(k, rng, 0.0), _frame(k, rng, 1.0)) for k in range(30)]
    xx = np.mgrid[0:H, 0:W][1]
    K = np.array([[525.0, 0, W / 2], [0, 525.0, H / 2], [0, 0, 1]])
    start = time.perf_counter()
    events = sorted([(t0 + k * 10**9 // CAM_HZ, 0, k) for k in range(n_cam)]
                    + [(t0 + k * 10**9 // JOINT_HZ, 1, k) for k in range(n_joint)])
    with Ros2McapWriter(path) as w:
        for t, kind, k in events:
            if kind == 0:
                a, b = loop[k % len(loop)]
                depth = (800 + 200 * np.sin(xx / 50.0 + k / 10) + rng.normal(0, 2, (H, W))).astype(np.uint16)
                w.camera_info("/camera/scene/camera_info", t, K, W, H)
                w.image("/camera/scene/image_raw", t, a)
                w.image("/camera/wrist/image_raw", t, b)
                w.image("/camera/scene/depth", t, depth)
                w.float_array("/cmd", t, [0.1, 0.0, -0.1, 1.0])
            else:
                w.joint_state("/joint_states", t, [f"j{i}" for i in range(7)], np.sin(np.arange(7) + k / 100))
    return {"write_s": time.perf_counter() - start, "bytes": path.stat().st_size, "messages": n_cam * 5 + n_joint}


def read_all(path: Path) -> dict:
    from any2policy.data.readers import open_recording

    start, cpu0 = time.perf_counter(), time.process_time()
    n = raw = 0
    with open_recording(path) as rec:
        for _, _, msg in rec.messages():
            n += 1
            px = getattr(msg, "pixels", None)
            raw += px.nbytes if px is not None else getattr(getattr(msg, "depth_m", None), "nbytes", 0)
    return {"read_s": time.perf_counter() - start, "read_cpu_s": time.process_time() - cpu0, "read_messages": n,
            "decoded_bytes": raw}


def _child(*args: str) -> dict:
    """Run one phase in a fresh process so its peak RSS is its own."""
    out = subprocess.run([sys.executable, __file__, *args], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, nargs="+", default=[10.0, 40.0], help="recording lengths")
    ap.add_argument("--write", nargs=2, metavar=("PATH", "SECONDS"), help=argparse.SUPPRESS)  # internal
    ap.add_argument("--read", metavar="PATH", help=argparse.SUPPRESS)  # internal
    args = ap.parse_args()
    rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.write:
        print(json.dumps({**synthesise(Path(args.write[0]), float(args.write[1])), "rss_mib": rss()}))
        return
    if args.read:
        print(json.dumps({**read_all(Path(args.read)), "rss_mib": rss()}))
        return
    print(f"ROS 2 MCAP, 2x RGB {W}x{H} + 16UC1 depth @ {CAM_HZ} Hz, joint states @ {JOINT_HZ} Hz, zstd chunks")
    for s in args.seconds:
        with tempfile.TemporaryDirectory() as d:
            p = str(Path(d) / "bench.mcap")
            w = _child("--write", p, str(s))
            r = _child("--read", p)
        print(f"{s:5.0f} s recording: {w['bytes'] / 2**20:6.1f} MiB, {w['messages']} msgs | "
              f"write {w['bytes'] / 2**20 / w['write_s']:5.1f} MiB/s | read+decode {r['read_messages'] / r['read_s']:6.0f}"
              f" msg/s = {s / r['read_s']:5.2f}x real time ({r['decoded_bytes'] / 2**20 / r['read_s']:5.0f} MiB/s of "
              f"pixels; CPU {s / r['read_cpu_s']:.2f}x real time) | reader peak RSS {r['rss_mib']:.0f} MiB")


if __name__ == "__main__":
    main()
