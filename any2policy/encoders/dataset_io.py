"""Read a LeRobot v3.0 root directly (pyarrow + PyAV): metadata, per-episode columns, camera frames.

The feature cache streams every frame of every episode once; going through `LeRobotDataset.__getitem__`
would seek and decode per frame. Here each episode's video segment is decoded once, in order, and
each decoded frame is matched to its parquet timestamp (lerobot's own rule: `from_timestamp +
timestamp`, within half a frame), so cached tokens line up with lerobot's frames exactly.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from any2policy.common.errors import DataError

# Files whose content defines the dataset (hashed); big files are keyed by size + mtime (cheap).
_CONTENT_GLOBS = ("meta/info.json", "meta/tasks.parquet", "meta/episodes/**/*.parquet", "meta/any2policy/*.json")
_STAT_GLOBS = ("data/**/*.parquet", "videos/**/*.mp4", "meta/any2policy/instructions/**/*")


@dataclass
class DatasetMeta:
    root: Path  # the LeRobot v3 root
    info: dict  # meta/info.json
    episodes: list[dict]  # one row per episode of meta/episodes/*.parquet (stats columns dropped)
    tasks: dict[int, str]  # task_index -> lerobot task text
    fps: float = field(init=False)  # frames per second

    def __post_init__(self):
        self.fps = float(self.info["fps"])
        self._by_index = {int(r["episode_index"]): r for r in self.episodes}

    @property
    def features(self) -> dict:
        return self.info["features"]

    @property
    def camera_keys(self) -> list[str]:
        """RGB camera features (video or image dtype, 3 channels); depth maps are not image-encoded."""
        keys = []
        for k, f in self.features.items():
            if f["dtype"] in ("video", "image") and tuple(f["shape"])[-1] == 3 and not _is_depth(f):
                keys.append(k)
        return keys

    def episode(self, ep: int) -> dict:
        if ep not in self._by_index:
            raise DataError(f"no episode {ep} (the dataset has {len(self.episodes)})", file=str(self.root))
        return self._by_index[ep]

    def data_file(self, ep: int) -> Path:
        r = self.episode(ep)
        return self.root / self.info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])

    def video_file(self, key: str, ep: int) -> Path:
        r = self.episode(ep)
        return self.root / self.info["video_path"].format(video_key=key, chunk_index=r[f"videos/{key}/chunk_index"],
                                                          file_index=r[f"videos/{key}/file_index"])


def _is_depth(f: dict) -> bool:
    info = f.get("info") or f.get("video_info") or {}
    return bool(info.get("video.is_depth_map") or info.get("is_depth_map"))


def load_meta(root: str | Path) -> DatasetMeta:
    """Parse meta/info.json, meta/episodes/*.parquet and meta/tasks.parquet; errors name the file."""
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DataError("not a LeRobot v3 dataset (meta/info.json missing)", file=str(root))
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != "v3.0":
        raise DataError(f"codebase_version {info.get('codebase_version')!r}; the cache reads LeRobot v3.0",
                        file=str(info_path))
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise DataError("no episode metadata (meta/episodes/chunk-*/file-*.parquet)", file=str(root))
    rows = []
    for f in files:
        t = pq.read_table(f)
        t = t.select([c for c in t.column_names if not c.startswith("stats/")])
        rows += t.to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    tasks_t = pq.read_table(root / "meta" / "tasks.parquet").to_pandas()
    tasks = {int(i): str(name) for name, i in zip(tasks_t.index, tasks_t["task_index"])}
    return DatasetMeta(root, info, rows, tasks)


def fingerprint(root: str | Path) -> str:
    """Hash of what the dataset is: metadata content + names, sizes and mtimes of data/video/asset files.

    The cache folder is keyed by it, so a re-converted or appended dataset never reuses old tokens.
    """
    root = Path(root)
    h = hashlib.sha256()
    for pattern in _CONTENT_GLOBS:
        for p in sorted(root.glob(pattern)):
            if p.is_file():
                h.update(f"{p.relative_to(root)}\0".encode())
                h.update(p.read_bytes())
    for pattern in _STAT_GLOBS:
        for p in sorted(root.glob(pattern)):
            if p.is_file():
                st = p.stat()
                h.update(f"{p.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    return h.hexdigest()[:16]


def read_columns(meta: DatasetMeta, ep: int, columns: list[str]) -> dict[str, np.ndarray]:
    """Columns of one episode from its data parquet, as numpy arrays `[T, ...]` in frame order."""
    import pyarrow.parquet as pq

    path = meta.data_file(ep)
    t = pq.read_table(path, columns=sorted(set(columns) | {"episode_index", "frame_index"}),
                      filters=[("episode_index", "=", ep)])
    t = t.sort_by("frame_index")
    length = int(meta.episode(ep)["length"])
    if t.num_rows != length:
        raise DataError(f"episode {ep} has {t.num_rows} rows, metadata says {length}", file=str(path))
    out = {}
    for c in columns:
        col = t.column(c).combine_chunks()
        shape = tuple(meta.features[c]["shape"]) if c in meta.features else ()
        out[c] = _to_numpy(col, shape)
    return out


def _to_numpy(col, shape: tuple) -> np.ndarray:
    import pyarrow as pa

    if hasattr(col, "storage"):  # datasets' Array2D extension type
        col = col.storage
    flat = col
    while pa.types.is_list(flat.type) or pa.types.is_fixed_size_list(flat.type) or pa.types.is_large_list(flat.type):
        flat = flat.flatten()
    arr = flat.to_numpy(zero_copy_only=False)
    n = len(col)
    if shape in ((), (1,)) and arr.size == n:
        return arr.reshape(n)
    return arr.reshape(n, *shape)


def iter_camera_frames(meta: DatasetMeta, key: str, ep: int) -> Iterator[np.ndarray]:
    """Yield the episode's frames of camera `key` in order, uint8 `[H, W, 3]` (video or image dtype)."""
    if meta.features[key]["dtype"] == "image":
        yield from _iter_parquet_images(meta, key, ep)
        return
    import av

    path = meta.video_file(key, ep)
    r = meta.episode(ep)
    length = int(r["length"])
    t0 = float(r[f"videos/{key}/from_timestamp"])
    ts = read_columns(meta, ep, ["timestamp"])["timestamp"].astype(np.float64) + t0  # wanted frame times
    half = 0.5 / meta.fps
    if not path.is_file():
        raise DataError("video file missing", file=str(path), topic=key)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        if t0 > 0:  # seek to the keyframe at or before the episode's first frame
            container.seek(int(max(t0 - half, 0) / stream.time_base), stream=stream, backward=True, any_frame=False)
        i = 0
        for frame in container.decode(stream):
            t = float(frame.pts * stream.time_base)
            if t < ts[i] - half:
                continue  # frames of the previous episode after a keyframe seek
            if abs(t - ts[i]) > half:
                raise DataError(f"episode {ep} frame {i}: decoded a frame at {t:.4f} s, expected {ts[i]:.4f} s",
                                file=str(path), topic=key, t_ns=int(ts[i] * 1e9))
            yield frame.to_ndarray(format="rgb24")
            i += 1
            if i == length:
                return
    raise DataError(f"episode {ep}: the video ends after {i} of {length} frames", file=str(path), topic=key,
                    t_ns=int(ts[min(i, length - 1)] * 1e9))


def _iter_parquet_images(meta: DatasetMeta, key: str, ep: int) -> Iterator[np.ndarray]:
    import pyarrow.parquet as pq
    from PIL import Image

    path = meta.data_file(ep)
    t = pq.read_table(path, columns=[key, "episode_index", "frame_index"], filters=[("episode_index", "=", ep)])
    for cell in t.sort_by("frame_index").column(key).to_pylist():
        data = cell["bytes"] if cell.get("bytes") else (meta.root / cell["path"]).read_bytes()
        yield np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def read_video_file(path: Path, max_frames: int | None = None) -> np.ndarray:
    """All frames of a small mp4 (demo videos) as uint8 `[T, H, W, 3]`."""
    import av

    frames = []
    with av.open(str(path)) as c:
        for f in c.decode(c.streams.video[0]):
            frames.append(f.to_ndarray(format="rgb24"))
            if max_frames and len(frames) >= max_frames:
                break
    if not frames:
        raise DataError("demo video has no frames", file=str(path))
    return np.stack(frames)
