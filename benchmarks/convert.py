"""Converter benchmark (printed figures, not a test).

    .venv/bin/python benchmarks/convert.py --seconds 60 --long 240                     # hevc depth (default)
    .venv/bin/python benchmarks/convert.py --seconds 60 --long 240 --depth-codec image

Synthesises a rig recording with realistic content -- a textured scene scrolling past two 640x480
cameras with a moving object and sensor noise (JPEG CompressedImage @ 30 Hz), a 16UC1 depth camera
@ 30 Hz with CameraInfo (tilted plane + moving box, 2 mm noise, holes), 7 joint states @ 100 Hz and
7-D commands @ 30 Hz -- converts it with point clouds at 10 Hz (1024 points), and prints:

* wall time, frames/s, real-time factor (recording seconds per wall second), peak RSS;
* the same already-aligned frames written by lerobot's own ``add_frame``/``save_episode`` alone
  (our overhead = ours / lerobot);
* the bare cost of encoding those frames with the same codecs through PyAV (the floor);
* peak RSS of a conversion of a `--long` recording (memory must not grow with length) and the slope
  in MiB per frame between the two lengths.

Every measured stage runs in a forked child, so peak RSS and CPU seconds (``wait4`` rusage: user +
system of the child and its threads) are per stage. CPU seconds are the figure to compare on a busy
machine: wall time there depends on what else runs, CPU time much less.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("ANY2POLICY_NO_PROGRESS", "1")

W, H = 640, 480
CAM_HZ, JOINT_HZ, CMD_HZ, FPS = 30, 100, 30, 30
K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
JOINTS = [f"joint_{i}" for i in range(7)]


# ---- synthetic content ----------------------------------------------------------------------------
class Scene:
    """A smooth random texture (2x the frame) scrolled past the cameras, a moving box, sensor noise."""

    def __init__(self, seed: int = 0):
        import cv2

        rng = np.random.default_rng(seed)
        tex = rng.integers(0, 256, (2 * H, 2 * W, 3), dtype=np.uint8)
        self.texture = cv2.GaussianBlur(tex, (0, 0), 6)
        self.texture = cv2.normalize(self.texture, None, 0, 255, cv2.NORM_MINMAX)
        rng = np.random.default_rng(seed + 1)
        # sensor noise: a bank of independent noise frames, cycled (drawing fresh noise per frame would
        # make synthesis, not conversion, the slow part of this benchmark)
        self.rgb_noise = rng.normal(0, 3, (16, H, W, 3)).astype(np.int16)
        self.depth_noise = rng.normal(0, 2, (16, H, W)).astype(np.float32)
        self.holes = rng.random((16, H, W)) < 0.01
        y, x = np.mgrid[0:H, 0:W]
        self.plane_mm = (900 + 0.4 * y + 0.1 * x).astype(np.float32)

    def rgb(self, k: int, cam: int) -> np.ndarray:
        t = k / CAM_HZ
        ox = int(W / 2 + W / 2 * np.sin(0.3 * t + cam)) % W
        oy = int(H / 2 + H / 2 * np.cos(0.2 * t)) % H
        img = self.texture[oy:oy + H, ox:ox + W].astype(np.int16)
        bx = int((W - 80) * (0.5 + 0.5 * np.sin(t)))
        img[200:280, bx:bx + 80] = (230, 60, 40)
        img += self.rgb_noise[(7 * k + cam) % 16]
        return np.clip(img, 0, 255).astype(np.uint8)

    def depth_mm(self, k: int) -> np.ndarray:
        t = k / CAM_HZ
        d = self.plane_mm.copy()
        bx = int((W - 80) * (0.5 + 0.5 * np.sin(t)))
        d[200:280, bx:bx + 80] = 600
        d += self.depth_noise[k % 16]
        d[self.holes[(3 * k) % 16]] = 0  # holes: no return
        return np.clip(d, 0, 65535).astype(np.uint16)


def synthesise(path: Path, seconds: float) -> float:
    """Write the recording; returns the seconds it took."""
    from any2policy.data.writers.ros2_mcap import Ros2McapWriter

    t_start = time.time()
    scene = Scene()
    events = [(int(k * 1e9 / CAM_HZ), 0, k) for k in range(int(seconds * CAM_HZ))]
    events += [(int(k * 1e9 / JOINT_HZ), 1, k) for k in range(int(seconds * JOINT_HZ))]
    events += [(int(k * 1e9 / CMD_HZ) + 2_000_000, 2, k) for k in range(int(seconds * CMD_HZ))]
    events.sort()
    t0 = 1_000_000_000
    with Ros2McapWriter(path) as w:
        for t, kind, k in events:
            t += t0
            if kind == 0:
                w.compressed_image("/left/image_raw/compressed", t, scene.rgb(k, 0), format="jpeg")
                w.compressed_image("/right/image_raw/compressed", t, scene.rgb(k, 1), format="jpeg")
                w.image("/left/depth/image_raw", t, scene.depth_mm(k))
                w.camera_info("/left/depth/camera_info", t, K, width=W, height=H)
            elif kind == 1:
                w.joint_state("/joint_states", t, JOINTS, np.sin(np.arange(7) + t / 1e9))
            else:
                w.float_array("/cmd", t, np.cos(np.arange(7) + t / 1e9))
    return time.time() - t_start


def recipe(depth_codec: str, pointcloud_hz: float = 10):
    from any2policy.data.recipe import Recipe

    pointcloud = {"from": "observation.images.left_depth", "rgb_from": "observation.images.left",
                  "num_points": 1024, "voxel_size": 0.01, "rate_hz": pointcloud_hz}
    return Recipe.from_dict({
        "name": "bench", "fps": FPS, "robot_type": "synthetic-arm", "time_base": "header",
        "depth_codec": depth_codec,
        "streams": {
            "/left/image_raw/compressed": {"feature": "observation.images.left", "tolerance_s": 0.017},
            "/right/image_raw/compressed": {"feature": "observation.images.right", "tolerance_s": 0.017},
            "/left/depth/image_raw": {"feature": "observation.images.left_depth", "tolerance_s": 0.017,
                                      "camera_info": "/left/depth/camera_info"},
            "/joint_states": {"feature": "observation.state", "sync": "interpolate"},
            "/cmd": {"feature": "action", "sync": "hold", "max_age_s": 0.1},
        },
        **({"pointcloud": pointcloud} if pointcloud_hz else {}),
    })


# ---- measured stages (each in a forked child) ------------------------------------------------------
def in_child(fn, *args) -> tuple[float, float, float]:
    """Run fn(*args) in a forked child; returns (wall s, peak RSS MiB, CPU s) of the child (+ its children)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        code = 0
        try:
            t = time.time()
            fn(*args)
            os.write(w, f"{time.time() - t}".encode())
        except BaseException as e:  # noqa: BLE001 - report and exit non-zero
            print(f"stage failed: {type(e).__name__}: {e}", file=sys.stderr)
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    _, status, ru = os.wait4(pid, 0)
    wall = os.read(r, 64).decode()
    os.close(r)
    if status != 0 or not wall:
        raise SystemExit("a benchmark stage failed (see above)")
    # wait4's own rusage: this child (and what it waited for). RUSAGE_CHILDREN would be the largest of
    # every stage run so far, which once reported an earlier stage's peak as the long run's.
    return float(wall), ru.ru_maxrss / 1024, ru.ru_utime + ru.ru_stime


def stage_convert(rec: Path, out: Path, depth_codec: str, pointcloud_hz: float) -> None:
    from any2policy.data.convert import ConvertOptions, convert

    shutil.rmtree(out, ignore_errors=True)
    s = convert(ConvertOptions(inputs=[rec], out=out, recipe=recipe(depth_codec, pointcloud_hz), write_mcap=False,
                               write_assets=False))
    if s.exit_code != 0:
        raise RuntimeError(s.text())


def align_to_spill(rec: Path, spill: Path, depth_codec: str, pointcloud_hz: float = 10):
    """The aligned episode (frames spilled to disk), produced outside the timed stages."""
    from any2policy.data.convert import pointcloud_hook
    from any2policy.data.readers import open_recording
    from any2policy.data.sync import Aligner

    shutil.rmtree(spill, ignore_errors=True)
    r = recipe(depth_codec, pointcloud_hz)
    with open_recording(rec) as f:
        al = Aligner(r, rec, available_topics={s.name for s in f.streams()}, spill_dir=spill,
                     hook=pointcloud_hook(r))
        ep, = list(al.episodes(f.messages(streams=sorted(al.topics()))))
    return ep


def stage_lerobot_alone(rec: Path, out: Path, depth_codec: str, pointcloud_hz: float, streaming: bool) -> None:
    """lerobot's own writer on already-aligned frames (alignment + point clouds done before the clock),
    with the settings the converter uses (streaming encoder, depth preset) or lerobot's defaults.

    Through the converter's ``LeRobotWriter``, so ``save_episode`` runs with the same exact-output fast
    paths as in a conversion (``distinct_column_stats``, ``batched_image_embedding``): the ratio
    compares the rest of the converter with one and the same writer."""
    from any2policy.data.writers.lerobot import LeRobotWriter, LeRobotWriterConfig, lerobot_features

    ep = align_to_spill(rec, out.parent / f"spill_lr{int(streaming)}", depth_codec, pointcloud_hz)
    cfg = LeRobotWriterConfig(repo_id="local/bench", fps=FPS, robot_type="synthetic-arm", depth_codec=depth_codec,
                              streaming_encoding=streaming)
    if not streaming:
        cfg.depth_preset = None  # lerobot's defaults all the way: its depth preset and its (non-causal) RGB
        cfg.video_causal = False
    shutil.rmtree(out, ignore_errors=True)
    t, c = time.time(), _cpu()
    w = LeRobotWriter(out, cfg, lerobot_features(ep, cfg))
    w.write(ep, "move the arm")
    w.finalize()
    _report_inner(time.time() - t, _cpu() - c)


def stage_floor(rec: Path, out: Path, depth_codec: str, pointcloud_hz: float) -> None:
    """Encode the aligned frames with the same codecs and options, straight through PyAV."""
    import av
    from lerobot.configs.video import DepthEncoderConfig, RGBEncoderConfig
    from lerobot.datasets.depth_utils import quantize_depth

    from any2policy.data.writers.lerobot import LeRobotWriterConfig, rgb_encoder_config

    ep = align_to_spill(rec, out.parent / "spill_floor", depth_codec, pointcloud_hz)
    rgb = rgb_encoder_config(LeRobotWriterConfig(repo_id="", fps=FPS)) or RGBEncoderConfig()  # the converter's
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    preset = LeRobotWriterConfig(repo_id="", fps=FPS).depth_preset  # the converter's depth preset
    t, cpu0 = time.time(), _cpu()
    for key, arr in ep.frames.items():
        if not key.startswith("observation.images."):
            continue
        depth = key.endswith("_depth")
        if depth and depth_codec == "image":  # lerobot's depth image path: one raw uint16 TIFF per frame
            from PIL import Image
            for k in range(len(arr)):
                Image.fromarray(np.rint(arr[k] * 1000).astype(np.uint16)).save(out / f"{k:06d}.tiff",
                                                                                 compression="raw")
            continue
        enc = DepthEncoderConfig(preset=preset) if depth else rgb
        with av.open(str(out / f"{key}.mp4"), "w") as c:
            s = c.add_stream(enc.vcodec, FPS, options=enc.get_codec_options(as_strings=True))
            s.pix_fmt, s.width, s.height = enc.pix_fmt, W, H
            for k in range(len(arr)):
                if depth:
                    frame = quantize_depth(arr[k], depth_min=enc.depth_min, depth_max=enc.depth_max, shift=enc.shift,
                                           use_log=enc.use_log, pix_fmt=enc.pix_fmt, video_backend="pyav")
                else:
                    frame = av.VideoFrame.from_ndarray(arr[k], format="rgb24")
                for p in s.encode(frame):
                    c.mux(p)
            for p in s.encode():
                c.mux(p)
    _report_inner(time.time() - t, _cpu() - cpu0)


def stage_lerobot_pointcloud_rss(out: Path, frames: int) -> None:
    """lerobot alone, no video: one episode of `frames` [1024, 6] float32 clouds (+ mask, state). Reports
    RSS growth during add_frame (its episode buffer) and the peak inside save_episode, per frame."""
    import threading

    from lerobot.datasets import LeRobotDataset

    def rss() -> float:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024

    feats = {"observation.pointcloud": {"dtype": "float32", "shape": (1024, 6), "names": ["points", "xyzrgb"]},
             "observation.pointcloud_mask": {"dtype": "bool", "shape": (1024,), "names": None},
             "observation.state": {"dtype": "float32", "shape": (7,), "names": list(JOINTS)}}
    shutil.rmtree(out, ignore_errors=True)
    ds = LeRobotDataset.create("local/rss", FPS, feats, root=out, use_videos=False)
    cloud = np.random.default_rng(0).random((1024, 6), dtype=np.float32)
    base = rss()
    for _ in range(frames):
        ds.add_frame({"observation.pointcloud": cloud.copy(), "observation.pointcloud_mask": np.ones(1024, bool),
                      "observation.state": np.zeros(7, np.float32), "task": "t"})
    buffered, peak, done = rss(), [0.0], threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], rss())
            time.sleep(0.02)

    sampler = threading.Thread(target=sample)
    sampler.start()
    ds.save_episode()
    done.set()
    sampler.join()
    _INNER.write_text(f"{(buffered - base) * 1024 / frames} {(peak[0] - buffered) * 1024 / frames}")


_INNER = Path(tempfile.gettempdir()) / f"bench_inner_{os.getpid()}.txt"


def _cpu() -> float:
    """CPU seconds (user + system) of this process so far, every thread and every finished child process
    included (lerobot's default writer encodes the cameras in a process pool)."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def _report_inner(seconds: float, cpu: float) -> None:
    """The timed part of a stage whose set-up (alignment) must not count."""
    _INNER.write_text(f"{seconds} {cpu}")


def inner_time() -> tuple[float, float]:
    wall, cpu = _INNER.read_text().split()
    return float(wall), float(cpu)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60, help="length of the main recording")
    ap.add_argument("--long", type=float, default=240, help="length of the RSS-growth recording (0 = skip)")
    ap.add_argument("--depth-codec", choices=("hevc", "image"), default="hevc")
    ap.add_argument("--pointcloud-hz", type=float, default=10, help="point-cloud rate (0 = no point clouds)")
    ap.add_argument("--skip-default-baseline", action="store_true",
                    help="skip lerobot's default (PNG then encode) writer baseline")
    ap.add_argument("--lerobot-rss", type=str, default="600,2400", metavar="N1,N2",
                    help="episode lengths (frames) for the lerobot-only point-cloud RSS check ('' = skip)")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temp dir, removed); "
                    "a recording already there is reused")
    args = ap.parse_args(argv)

    from any2policy.common.mujoco_setup import setup_mujoco

    setup_mujoco()  # torch._dynamo first, as everywhere (lerobot imports torch)
    import lerobot.datasets  # noqa: F401  (import once in the parent: children inherit it)

    import any2policy.data.convert
    import any2policy.data.pointcloud
    import any2policy.data.readers.mcap_reader  # noqa: F401

    work = args.work or Path(tempfile.mkdtemp(prefix="bench_convert_"))
    work.mkdir(parents=True, exist_ok=True)
    codec, pc_hz = args.depth_codec, args.pointcloud_hz
    try:
        print(f"cores: {os.cpu_count()}, load average: {os.getloadavg()[0]:.1f} (other work on the machine "
              "slows every wall-clock figure alike; CPU seconds are less affected)")
        rec = _recording(work, args.seconds)
        n = int(args.seconds * FPS)
        print(f"recording: {args.seconds:g} s, 2x RGB {W}x{H} jpeg @ {CAM_HZ} Hz + depth 16UC1 @ {CAM_HZ} Hz + "
              f"CameraInfo, {len(JOINTS)} joints @ {JOINT_HZ} Hz, commands @ {CMD_HZ} Hz: "
              f"{rec.stat().st_size / 2**20:.0f} MiB")
        from any2policy.data.writers.lerobot import LeRobotWriterConfig

        preset = LeRobotWriterConfig(repo_id="", fps=FPS).depth_preset
        print(f"dataset: {FPS} fps, depth_codec={codec}"
              + (f" (lossless HEVC, x265 preset {preset})" if codec == "hevc" else " (uint16 mm images)")
              + ", RGB libsvtav1 (causal: low-delay prediction, no temporal filter), "
              + (f"point clouds 1024 pts @ {pc_hz:g} Hz" if pc_hz else "no point clouds"))

        wall, rss, cpu = in_child(stage_convert, rec, work / "ours", codec, pc_hz)
        print(f"ours (any2policy convert):  {wall:7.1f} s  {n / wall:6.1f} frames/s  real-time factor "
              f"{args.seconds / wall:5.2f}x  peak RSS {rss:6.0f} MiB  CPU {cpu:6.1f} s ({cpu / n * 1000:.0f} ms/frame)")
        in_child(stage_lerobot_alone, rec, work / "lerobot_stream", codec, pc_hz, True)
        lr, lr_cpu = inner_time()
        print(f"lerobot add_frame/save_episode alone, aligned frames, same settings (streaming encoder): "
              f"{lr:7.1f} s  CPU {lr_cpu:6.1f} s   ours / lerobot = {wall / lr:4.2f}x wall, {cpu / lr_cpu:4.2f}x CPU")
        if not args.skip_default_baseline:
            in_child(stage_lerobot_alone, rec, work / "lerobot_default", codec, pc_hz, False)
            lr_d, lr_d_cpu = inner_time()
            print(f"lerobot add_frame/save_episode alone, aligned frames, lerobot defaults (PNG frames, then "
                  f"encode; x265 default preset, non-causal RGB): {lr_d:7.1f} s  CPU {lr_d_cpu:6.1f} s   ours / lerobot = "
                  f"{wall / lr_d:4.2f}x wall")
        in_child(stage_floor, rec, work / "floor", codec, pc_hz)
        fl, fl_cpu = inner_time()
        print(f"floor (PyAV encode of the same frames, same codecs, one process): {fl:7.1f} s  CPU {fl_cpu:6.1f} s"
              f"   ours / floor = {wall / fl:4.2f}x wall, {cpu / fl_cpu:4.2f}x CPU")
        if args.long:
            for stale in ("ours", "lerobot_stream", "lerobot_default", "floor"):
                shutil.rmtree(work / stale, ignore_errors=True)
            rec_long = _recording(work, args.long)
            n_long = int(args.long * FPS)
            wall_l, rss_l, cpu_l = in_child(stage_convert, rec_long, work / "ours_long", codec, pc_hz)
            shutil.rmtree(work / "ours_long", ignore_errors=True)
            print(f"long recording {args.long:g} s: {wall_l:7.1f} s, real-time factor {args.long / wall_l:5.2f}x, "
                  f"CPU {cpu_l:6.1f} s, peak RSS {rss_l:6.0f} MiB (vs {rss:.0f} MiB for {args.seconds:g} s: "
                  f"{(rss_l - rss) / max(n_long - n, 1):+.3f} MiB per frame)")
        for frames in [int(x) for x in args.lerobot_rss.split(",") if x]:
            in_child(stage_lerobot_pointcloud_rss, work / "lerobot_rss", frames)
            buffered, save_peak = inner_time()
            print(f"lerobot alone, {frames} frames of [1024, 6] float32 point clouds, no video: episode buffer "
                  f"{buffered:+.1f} KiB/frame, save_episode peak {save_peak:+.1f} KiB/frame more "
                  "(the cloud is 24 KiB)")
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
        _INNER.unlink(missing_ok=True)
    return 0


def _recording(work: Path, seconds: float) -> Path:
    """The synthetic recording of `seconds` in `work` (reused when an earlier run left it there)."""
    rec = work / f"rec_{seconds:g}s.mcap"
    if not rec.is_file():
        tmp = rec.with_suffix(".tmp")
        print(f"synthesising {rec.name} ... {synthesise(tmp, seconds):.0f} s")
        os.replace(tmp, rec)
    return rec


if __name__ == "__main__":
    sys.exit(main())
