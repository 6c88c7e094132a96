"""Synthetic inputs for the converter tests: message streams for the aligner, small recordings on disk.

Recordings are written with the readers engineer's :class:`Ros2McapWriter` (ROS 2 CDR MCAP, exactly
what `ros2 bag record -s mcap` writes), so the converter tests go through the real readers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from any2policy.data.messages import DepthMsg, ImageMsg, JointStateMsg, TextMsg, VectorMsg

S = 1_000_000_000  # ns per second
T0_S = 1  # recordings start at 1 s: a header stamp of 0 means "unset" in ROS
K_TINY = np.array([[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]])


def ticks(rate_hz: float, t0_s: float, t1_s: float, jitter_s: float = 0.0, seed: int = 0) -> list[int]:
    """Sample times in ns at `rate_hz` over [t0, t1), with optional uniform jitter."""
    rng = np.random.default_rng(seed)
    n = round((t1_s - t0_s) * rate_hz)
    t = t0_s + np.arange(n) / rate_hz + (rng.uniform(-jitter_s, jitter_s, n) if jitter_s else 0.0)
    return [round(x * S) for x in t]


def scene_rgb(k: int, h: int = 24, w: int = 32) -> np.ndarray:
    """A textured moving scene: a gradient background and a square that moves one pixel per frame."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 255 // w), (y * 255 // h), np.full_like(x, 80)], axis=-1).astype(np.uint8)
    c = k % (w - 6)
    img[8:14, c:c + 6] = (250, 40, 40)
    return img


def scene_depth_mm(k: int, h: int = 24, w: int = 32) -> np.ndarray:
    d = np.full((h, w), 800, np.uint16)
    c = k % (w - 6)
    d[8:14, c:c + 6] = 500
    return d


def write_rig_mcap(path: Path, *, seconds: float = 1.0, cam_hz: float = 30, joint_hz: float = 100,
                   cmd_hz: float = 30, text: str | None = "pick up the red cube", audio: bool = True,
                   depth: bool = True, camera_info: bool = True, h: int = 24, w: int = 32, seed: int = 0,
                   metadata: dict | None = None, faults: dict | None = None,
                   cmd_window_s: tuple[float, float] | None = None, chunk_size: int = 1 << 20,
                   points_hz: float = 0, points_frame: str = "") -> Path:
    """A small rig recording: RGB + depth + CameraInfo @ cam_hz, joint states @ joint_hz, commands @ cmd_hz,
    an instruction string and its audio. `cmd_window_s` = (start, end) of the commands relative to the
    start (default: the whole recording); small `chunk_size` makes a truncated copy salvageable.
    `points_hz` > 0 adds a PointCloud2 topic (/points: a coloured 400-point box at 0.6-0.9 m, in the
    header frame `points_frame`). `faults` injects problems: {"nan_joint_at": k, "points_frame_at": (k, frame),
    "resize_at": k, "reencode_at": k, "dup_joint_at": k, "info_of_another_size": True,
    "cmd_silence_s": (a, b) (no command in that span, relative to the start)}."""
    from any2policy.data.writers.ros2_mcap import Ros2McapWriter

    faults = faults or {}
    rng = np.random.default_rng(seed)
    names = [f"j{i}" for i in range(3)]
    events: list[tuple[int, int, str, object]] = []  # (t_ns, order, kind, payload)
    for k, t in enumerate(ticks(cam_hz, T0_S, T0_S + seconds)):
        events.append((t, 0, "rgb", k))
        if depth:
            events.append((t, 1, "depth", k))
        if camera_info:
            events.append((t, 2, "info", k))
    for k, t in enumerate(ticks(joint_hz, T0_S, T0_S + seconds)):
        events.append((t, 3, "joint", k))
    c0, c1 = cmd_window_s or (0.0, seconds)
    silent = faults.get("cmd_silence_s", (0.0, 0.0))
    for k, t in enumerate(ticks(cmd_hz, T0_S + c0, T0_S + c1)):
        if not silent[0] <= t / S - T0_S < silent[1]:
            events.append((t + 1_000_000, 4, "cmd", k))  # commands 1 ms after the camera tick
    if points_hz:
        for k, t in enumerate(ticks(points_hz, T0_S, T0_S + seconds)):
            events.append((t, 5, "points", k))
    events.sort(key=lambda e: (e[0], e[1]))
    with Ros2McapWriter(path, chunk_size=chunk_size) as wr:
        if metadata:
            wr.metadata("episode", {k: str(v) for k, v in metadata.items()})
        if text is not None:
            wr.string("/instruction", T0_S * S, text)
        if audio:
            wr.audio_info("/instruction_audio_info", T0_S * S, sample_rate=16000, channels=1)
            wr.audio("/instruction_audio", T0_S * S, (rng.standard_normal(1600) * 1000).astype(np.int16))
        for t, _, kind, k in events:
            if kind == "rgb":
                img = scene_rgb(k, h, w)
                if faults.get("resize_at") is not None and k >= faults["resize_at"]:
                    img = scene_rgb(k, h // 2, w // 2)
                enc = "bgr8" if faults.get("reencode_at") is not None and k >= faults["reencode_at"] else None
                if enc == "bgr8":
                    img = img[..., ::-1].copy()
                wr.image("/camera/scene/image_raw", t, img, **({"encoding": enc} if enc else {}))
            elif kind == "depth":
                wr.image("/camera/scene/depth", t, scene_depth_mm(k, h, w))
            elif kind == "info":
                scale = 2 if faults.get("info_of_another_size") else 1
                wr.camera_info("/camera/scene/camera_info", t, K_TINY, width=w * scale, height=h * scale)
            elif kind == "joint":
                pos = np.sin(np.arange(3) + t / S)
                if faults.get("nan_joint_at") == k:
                    pos[1] = np.nan
                wr.joint_state("/joint_states", t, names, pos)
                if faults.get("dup_joint_at") == k:
                    wr.joint_state("/joint_states", t, names, pos)
            elif kind == "points":
                xyz = rng.uniform([-0.2, -0.2, 0.6], [0.2, 0.2, 0.9], (400, 3)).astype(np.float32)
                at, other = faults.get("points_frame_at", (-1, ""))
                wr.pointcloud2("/points", t, xyz, rgb=rng.integers(0, 256, (400, 3), dtype=np.uint8),
                               frame_id=other if k >= at >= 0 else points_frame)
            elif kind == "cmd":
                wr.float_array("/cmd", t, np.cos(np.arange(4) + k * 0.1))
    return path


def rig_recipe(name: str = "rig", **over) -> dict:
    """The recipe for :func:`write_rig_mcap` recordings (tiny fps keeps tests fast)."""
    r = {
        "name": name, "fps": 10, "robot_type": "synthetic", "time_base": "header",
        "streams": {
            "/camera/scene/image_raw": {"feature": "observation.images.scene", "sync": "nearest",
                                        "tolerance_s": 0.02},
            "/camera/scene/depth": {"feature": "observation.images.scene_depth", "sync": "nearest",
                                    "tolerance_s": 0.02, "camera_info": "/camera/scene/camera_info"},
            "/joint_states": {"feature": "observation.state", "sync": "interpolate"},
            "/cmd": {"feature": "action", "sync": "hold", "max_age_s": 0.2},
            "/instruction": {"feature": "instruction.text", "sync": "hold"},
            "/instruction_audio": {"feature": "instruction.audio"},
        },
    }
    r.update(over)
    return r


# ---- in-memory message streams for aligner unit tests ------------------------------------------
def vec(values, stamp=None) -> VectorMsg:
    return VectorMsg(np.asarray(values, float), stamp_ns=stamp)


def joint(values, stamp=None) -> JointStateMsg:
    v = np.asarray(values, float)
    return JointStateMsg([f"j{i}" for i in range(len(v))], v, np.zeros(0), np.zeros(0), stamp_ns=stamp)


def image(k: int, stamp=None) -> ImageMsg:
    return ImageMsg(scene_rgb(k, 4, 4), "rgb8", stamp_ns=stamp)


def text(s: str, stamp=None) -> TextMsg:
    return TextMsg(s, stamp_ns=stamp)


def depth(k: int, stamp=None) -> DepthMsg:
    return DepthMsg(scene_depth_mm(k, 4, 4).astype(np.float32) / 1000, "16UC1", stamp_ns=stamp)


def merge(*streams: list[tuple[str, int, object]]) -> list[tuple[str, int, object]]:
    """Interleave per-topic lists into one log-time-ordered message list (stable)."""
    out = [m for s in streams for m in s]
    out.sort(key=lambda m: m[1])
    return out


# ---- comparing datasets -----------------------------------------------------------------------
def dataset_contents(root: Path, repo_id: str) -> dict:
    """Everything a user sees in a dataset: data parquet rows, decoded frames of every item, episodes, tasks."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets import LeRobotDataset

    # pyarrow, not pandas: pandas cannot concatenate lerobot's Array2D (point cloud) columns
    tables = [pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))]
    data = pa.concat_tables([t.replace_schema_metadata(None) for t in tables]).to_pydict()
    ds = LeRobotDataset(repo_id, root=root)
    items = []
    for i in range(len(ds)):
        it = ds[i]
        items.append({k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in it.items()})
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    return {"data": data, "items": items, "tasks": list(tasks.index), "episodes": ds.meta.total_episodes}


def assert_same_dataset(a: dict, b: dict) -> None:
    assert a["episodes"] == b["episodes"] and a["tasks"] == b["tasks"]
    assert a["data"].keys() == b["data"].keys()
    for col in a["data"]:
        assert a["data"][col] == b["data"][col], f"data column {col} differs"
    assert len(a["items"]) == len(b["items"])
    for x, y in zip(a["items"], b["items"]):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], np.ndarray):
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
            else:
                assert x[k] == y[k], k
