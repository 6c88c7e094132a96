"""LeRobot v2.0 / v2.1 datasets cut from the real SO-101 v3.0 dataset (`../shared/data/real/so101_lerobot_v30`).

The v2 layout as lerobot <= 0.3 wrote it: one parquet per episode, one mp4 per camera per episode (here
H.264 at 160x96, re-encoded from the real AV1 wrist video so the files are small), `meta/episodes.jsonl`,
`meta/tasks.jsonl`, and per-episode stats in `meta/episodes_stats.jsonl` (v2.1) or a global
`meta/stats.json` (v2.0). The frame values are the real recording's.
"""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pandas as pd

SIZE = (96, 160)  # H, W of the cut videos
CAMERA = "observation.images.wrist"


def real_episodes(src: Path, episodes: tuple[int, ...]) -> tuple[pd.DataFrame, dict[int, np.ndarray]]:
    """The v3 dataset's frames of `episodes` and their wrist-camera frames ``[T, H, W, 3]`` (resized)."""
    data = pd.read_parquet(src / "data/chunk-000/file-000.parquet")
    wanted = data[data.episode_index.isin(episodes)]
    index_of = dict(zip(wanted["index"], wanted["episode_index"]))
    frames: dict[int, list] = {e: [] for e in episodes}
    with av.open(str(src / f"videos/{CAMERA}/chunk-000/file-000.mp4")) as c:
        for k, f in enumerate(c.decode(c.streams.video[0])):
            if k in index_of:
                frames[index_of[k]].append(f.to_ndarray(format="rgb24", width=SIZE[1], height=SIZE[0]))
    return wanted, {e: np.stack(v) for e, v in frames.items()}


def _encode(path: Path, frames: np.ndarray, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = SIZE[1], SIZE[0], "yuv420p"
        for img in frames:
            c.mux(s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        c.mux(s.encode())


def _stats(arr: np.ndarray, image: bool = False) -> dict:
    if image:  # [T, H, W, 3] uint8 -> per channel, 0..1, shape (3, 1, 1) as lerobot keeps them
        x = arr.astype(np.float64) / 255.0
        red = lambda f: f(x, axis=(0, 1, 2)).reshape(3, 1, 1).tolist()
        return {"min": red(np.min), "max": red(np.max), "mean": red(np.mean), "std": red(np.std), "count": [len(arr)]}
    arr = arr.reshape(len(arr), -1).astype(np.float64)
    return {"min": arr.min(0).tolist(), "max": arr.max(0).tolist(), "mean": arr.mean(0).tolist(),
            "std": arr.std(0).tolist(), "count": [len(arr)]}


def _png(img: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def write_v2_dataset(src: Path, dst: Path, version: str = "v2.1", episodes: tuple[int, ...] = (4, 5, 3),
                     images_in_parquet: bool = False) -> Path:
    """A v2.x dataset at `dst` holding the real episodes `episodes` of `src` (renumbered 0..); the camera as
    mp4 videos, or (`images_in_parquet`) as an `image` feature of PNGs inside the parquet files."""
    info3 = json.loads((src / "meta/info.json").read_text())
    data, frames = real_episodes(src, episodes)
    feats = {k: dict(v) for k, v in info3["features"].items()}
    video_meta = {"video.fps": 30.0, "video.height": SIZE[0], "video.width": SIZE[1], "video.channels": 3,
                  "video.codec": "h264", "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "has_audio": False}
    cam = {"dtype": "video", "shape": [*SIZE, 3], "names": ["height", "width", "channel"]}
    cam["info" if version == "v2.1" else "video_info"] = video_meta
    if images_in_parquet:
        cam = {"dtype": "image", "shape": [*SIZE, 3], "names": ["height", "width", "channel"]}
    feats[CAMERA] = cam
    ep_rows, stats_rows, offset = [], [], 0
    for j, e in enumerate(episodes):
        df = data[data.episode_index == e].copy()
        df["episode_index"] = j
        df["index"] = np.arange(offset, offset + len(df))
        path = dst / f"data/chunk-000/episode_{j:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        if images_in_parquet:
            df[CAMERA] = [{"bytes": _png(img), "path": None} for img in frames[e]]
        df.to_parquet(path, index=False)
        if not images_in_parquet:
            _encode(dst / f"videos/chunk-000/{CAMERA}/episode_{j:06d}.mp4", frames[e], 30)
        ep_rows.append({"episode_index": j, "tasks": ["pick and place"], "length": len(df)})
        st = {k: _stats(np.stack(df[k].to_numpy()) if df[k].dtype == object else df[k].to_numpy())
              for k in df.columns if k != CAMERA}
        st[CAMERA] = _stats(frames[e], image=True)
        stats_rows.append({"episode_index": j, "stats": st})
        offset += len(df)
    info = {"codebase_version": version, "robot_type": info3["robot_type"], "total_episodes": len(episodes),
            "total_frames": offset, "total_tasks": 1, "total_videos": 0 if images_in_parquet else len(episodes), "total_chunks": 1,
            "chunks_size": 1000, "fps": 30, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None if images_in_parquet else
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": feats}
    meta = dst / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ep_rows))
    (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "pick and place"}) + "\n")
    if version == "v2.1":
        (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(r) + "\n" for r in stats_rows))
    else:
        (meta / "stats.json").write_text(json.dumps(stats_rows[0]["stats"]))
    return dst
