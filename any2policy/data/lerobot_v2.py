"""LeRobot v2.0 / v2.1 datasets (most community datasets) as inputs: check every episode, upgrade to v3.

    report = check_v2(root)           # every episode's parquet and each camera's mp4: present, decodable, long enough
    summary = upgrade_v2(root, out)   # the complete episodes -> LeRobot v3 (lerobot's own converter)
                                      # + meta/any2policy/episodes.json, instruction assets (text + speech), card

The v2 layout (lerobot <= 0.3): ``meta/info.json`` (``codebase_version`` v2.0 | v2.1, ``data_path`` and
``video_path`` templates over ``episode_chunk``, ``episode_index``, ``video_key``), ``meta/episodes.jsonl``
(``{episode_index, tasks, length}``), ``meta/tasks.jsonl``, per-episode stats in
``meta/episodes_stats.jsonl`` (v2.1; v2.0 has only a global ``stats.json``), one parquet and one mp4 per
camera per episode. A camera's codec sits in its feature's ``info`` (v2.1) or ``video_info`` (v2.0).

lerobot's converter (``lerobot/scripts/convert_dataset_v21_to_v30.py``) concatenates the files without
re-encoding, but it needs every file of every episode and the v2.1 layout. So :func:`upgrade_v2` first
builds a v2.1 copy of the complete episodes only -- renumbered, files hard-linked where the file system
allows, per-episode stats computed for a v2.0 source (what lerobot's v2.0 -> v2.1 step did) -- runs
lerobot's converter on that copy, and publishes the result as a whole (:func:`atomic_dir`): a killed
upgrade leaves no half dataset. Every episode left out is named with its file and the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from any2policy.common.errors import DataError
from any2policy.common.io import atomic_dir, atomic_write_json
from any2policy.common.log import get_logger

log = get_logger(__name__)

V2_VERSIONS = ("v2.0", "v2.1")
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
FRAME_SLACK = 1  # a video may be one frame shorter than its episode (encoder rounding of the last timestamp)


def lerobot_version(root: Path) -> str | None:
    """`codebase_version` of the LeRobot dataset at `root` (a folder with meta/info.json; "unknown" when the
    file does not say or cannot be read), else None."""
    info = Path(root) / "meta" / "info.json"
    if not info.is_file():
        return None
    try:
        version = json.loads(info.read_text()).get("codebase_version")
    except (OSError, json.JSONDecodeError, AttributeError):
        version = None
    return str(version) if version else "unknown"


def video_codec(feature: dict) -> str | None:
    """A video feature's codec from either layout: ``info`` (v2.1, v3) or ``video_info`` (v2.0)."""
    for key in ("info", "video_info"):
        codec = (feature.get(key) or {}).get("video.codec")
        if codec:
            return str(codec)
    return None


@dataclass
class Problem:
    """Why one episode cannot be upgraded."""

    episode: int
    file: str  # relative to the dataset root
    reason: str

    def __str__(self) -> str:
        return f"episode {self.episode}: {self.file}: {self.reason}"


@dataclass
class V2Check:
    """What :func:`check_v2` found: the episodes (episodes.jsonl rows) and what is wrong with which."""

    root: Path
    version: str
    info: dict
    episodes: list[dict]
    problems: list[Problem] = field(default_factory=list)

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.info.get("features", {}).items() if f.get("dtype") == "video"]

    @property
    def complete(self) -> list[dict]:
        bad = {p.episode for p in self.problems}
        return [e for e in self.episodes if int(e["episode_index"]) not in bad]


def _read_jsonl(path: Path) -> list[dict]:
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise DataError(f"line {n} is not JSON ({e.msg})", file=path) from None
    return rows


def episode_files(info: dict, episode: int, video_keys: list[str]) -> tuple[str, dict[str, str]]:
    """(data file, {camera: video file}) of `episode`, from info.json's templates (relative paths)."""
    chunk = episode // int(info.get("chunks_size") or 1000)
    keys = {"episode_chunk": chunk, "episode_index": episode}
    try:
        data = info["data_path"].format(**keys)
        videos = {k: info["video_path"].format(**keys, video_key=k) for k in video_keys}
    except (KeyError, IndexError, ValueError) as e:
        raise DataError(f"meta/info.json: path template names {e}, which the v2 layout does not define "
                        f"(data_path {info.get('data_path')!r}, video_path {info.get('video_path')!r})") from None
    return data, videos


def _probe_video(path: Path) -> tuple[int, str | None]:
    """(frames in the file, None) or (0, why it cannot be read): opens the container, decodes a frame."""
    import av

    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                return 0, "no video stream"
            s = c.streams.video[0]
            frames = int(s.frames or 0)
            if not frames and s.duration is not None and s.average_rate:
                frames = round(float(s.duration * s.time_base) * float(s.average_rate))
            next(c.decode(s))
            return frames, None
    except StopIteration:
        return 0, "no frame decodes"
    except (av.FFmpegError, OSError) as e:
        return 0, f"cannot be decoded ({type(e).__name__}: {e})"


def check_v2(root: Path, decode: bool = True) -> V2Check:
    """Every episode of the v2.x dataset at `root`: its parquet present with `length` rows, and each
    camera's mp4 present, decodable (`decode`) and as long as the episode. Raises DataError when the
    dataset's own metadata cannot be read."""
    import pyarrow.parquet as pq

    root = Path(root)
    version = lerobot_version(root)
    if version not in V2_VERSIONS:
        raise DataError(f"not a LeRobot v2.0 / v2.1 dataset (codebase_version {version!r})", file=root / "meta/info.json")
    info = json.loads((root / "meta" / "info.json").read_text())
    episodes_path = root / "meta" / "episodes.jsonl"
    if not episodes_path.is_file():
        raise DataError("no meta/episodes.jsonl: the episodes of a v2 dataset are listed there", file=root)
    check = V2Check(root, version, info, sorted(_read_jsonl(episodes_path), key=lambda e: int(e["episode_index"])))
    for ep in check.episodes:
        i, length = int(ep["episode_index"]), int(ep["length"])
        data, videos = episode_files(info, i, check.video_keys)
        if not (root / data).is_file():
            check.problems.append(Problem(i, data, "no such file"))
        else:
            try:
                rows = pq.ParquetFile(root / data).metadata.num_rows
            except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a damaged file
                check.problems.append(Problem(i, data, f"not a readable parquet file ({type(e).__name__}: {e})"))
            else:
                if rows != length:
                    check.problems.append(Problem(i, data, f"{rows} rows, but episodes.jsonl says {length} frames"))
        for key, video in videos.items():
            if not (root / video).is_file():
                check.problems.append(Problem(i, video, f"no such file (camera {key})"))
                continue
            if decode:
                frames, why = _probe_video(root / video)
                if why:
                    check.problems.append(Problem(i, video, why))
                elif frames and frames < length - FRAME_SLACK:
                    check.problems.append(Problem(i, video, f"{frames} frames for an episode of {length}"))
    return check


# ---- the upgrade ------------------------------------------------------------------------------
def _column(df, key: str) -> np.ndarray:
    values = df[key].to_numpy()
    return np.stack(values) if values.dtype == object else values


def _sample_video_frames(path: Path, length: int) -> np.ndarray:
    """The frames lerobot samples for an episode's image stats, ``[n, C, H, W]`` uint8 (downsampled as it does)."""
    import av
    from lerobot.datasets.compute_stats import auto_downsample_height_width, sample_indices

    wanted = set(sample_indices(length))
    out = []
    with av.open(str(path)) as c:
        for k, frame in enumerate(c.decode(c.streams.video[0])):
            if k in wanted:
                out.append(auto_downsample_height_width(frame.to_ndarray(format="rgb24").transpose(2, 0, 1)))
            if k >= max(wanted):
                break
    return np.stack(out)


def _sample_parquet_images(column, length: int) -> np.ndarray:
    """The same sample of an `image` feature stored in the parquet (``{"bytes": PNG/JPEG, "path": ...}``)."""
    import io

    from lerobot.datasets.compute_stats import auto_downsample_height_width, sample_indices
    from PIL import Image

    out = []
    for k in sample_indices(length):
        cell = column.iloc[k]
        img = np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))
        out.append(auto_downsample_height_width(img.transpose(2, 0, 1)))
    return np.stack(out)


def episode_stats(df, features: dict, videos: dict[str, Path]) -> dict:
    """Per-episode stats in lerobot's v2.1 layout (``{feature: {min, max, mean, std, count, q..}}``): numeric
    columns from the parquet, cameras (mp4 videos, or images in the parquet) from the frames lerobot samples
    (per channel, in 0..1)."""
    from lerobot.datasets.compute_stats import get_feature_stats

    stats = {}
    for key, feat in features.items():
        if feat.get("dtype") in ("string", "language"):
            continue
        if feat.get("dtype") in ("video", "image"):
            frames = _sample_video_frames(videos[key], len(df)) if feat["dtype"] == "video" else \
                _sample_parquet_images(df[key], len(df))
            st = get_feature_stats(frames, axis=(0, 2, 3), keepdims=True)
            stats[key] = {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in st.items()}
        elif key in df.columns:
            arr = _column(df, key)
            stats[key] = get_feature_stats(arr, axis=0, keepdims=arr.ndim == 1)
    return stats


def _jsonable_stats(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:  # another file system, or links not allowed
        shutil.copyfile(src, dst)


def _v21_copy(check: V2Check, dst: Path) -> list[dict]:
    """The complete episodes of `check` as a v2.1 dataset at `dst`, renumbered 0..K-1. Returns the rows of
    meta/any2policy/episodes.json for them (source file, index in the source, frames, task)."""
    import pandas as pd

    src, info = check.root, json.loads(json.dumps(check.info))
    feats = info["features"]
    for key in check.video_keys:  # v2.0 keeps the codec and size in video_info; v2.1 and lerobot's converter in info
        if "info" not in feats[key] and "video_info" in feats[key]:
            feats[key]["info"] = feats[key].pop("video_info")
    old_stats = {}
    if (src / "meta" / "episodes_stats.jsonl").is_file():
        old_stats = {int(r["episode_index"]): r["stats"] for r in _read_jsonl(src / "meta" / "episodes_stats.jsonl")}
    chunks = int(info.get("chunks_size") or 1000)
    new_info = {**info, "codebase_version": "v2.1", "data_path": V21_DATA_PATH,
                "video_path": V21_VIDEO_PATH if check.video_keys else None}
    episodes, stats_rows, rows, offset = [], [], [], 0
    for j, ep in enumerate(check.complete):
        i = int(ep["episode_index"])
        data, videos = episode_files(check.info, i, check.video_keys)
        keys = {"episode_chunk": j // chunks, "episode_index": j}
        df = pd.read_parquet(src / data)
        df["episode_index"] = j
        df["index"] = np.arange(offset, offset + len(df), dtype=np.int64)
        out = dst / V21_DATA_PATH.format(**keys)
        out.parent.mkdir(parents=True, exist_ok=True)
        df.to_parquet(out, index=False)
        for key, video in videos.items():
            _link(src / video, dst / V21_VIDEO_PATH.format(**keys, video_key=key))
        st = old_stats.get(i)
        if st is None:  # a v2.0 source (or a v2.1 one missing this row): computed as lerobot's v2.1 step did
            st = _jsonable_stats(episode_stats(df, feats, {k: src / v for k, v in videos.items()}))
        for k in ("episode_index", "index"):  # renumbered: their stats follow the new numbers
            if k in st:
                st[k] = _jsonable_stats(episode_stats(df[[k]], {k: feats[k]}, {}))[k]
        episodes.append({**ep, "episode_index": j})
        stats_rows.append({"episode_index": j, "stats": st})
        tasks = ep.get("tasks") or [""]
        rows.append({"source": str(src / data), "index_in_source": i, "frames": len(df), "task": tasks[0],
                     "task_name": None, "t0_ns": None, "seed": None, "success": None, "split": "train",
                     "scene_id": None, "metadata": {"lerobot": check.version}})
        offset += len(df)
    k = len(episodes)
    new_info.update(total_episodes=k, total_frames=offset, total_videos=k * len(check.video_keys),
                    total_chunks=(k - 1) // chunks + 1, splits={"train": f"0:{k}"})
    meta = dst / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "info.json").write_text(json.dumps(new_info, indent=4))
    shutil.copyfile(src / "meta" / "tasks.jsonl", meta / "tasks.jsonl")
    (meta / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(r) + "\n" for r in stats_rows))
    return rows


@dataclass
class V2Upgrade:
    """What :func:`upgrade_v2` wrote: episodes and frames kept, the episodes left out (one line each), and
    the dataset-health warnings of the result."""

    check: V2Check
    episodes: int
    frames: int
    left_out: list[str]
    health: list[str]
    seconds: float


def upgrade_v2(root: Path, out: Path, write_assets: bool = True) -> V2Upgrade:
    """Upgrade the LeRobot v2.x dataset at `root` to a v3 dataset at `out` (module docstring)."""
    from lerobot.scripts.convert_dataset_v21_to_v30 import convert_dataset

    from any2policy.data.health import check_training_ready
    from any2policy.data.instructions import build_dataset_assets
    from any2policy.data.writers.card import SIDECAR, write_dataset_card

    t0, root, out = time.time(), Path(root), Path(out)
    check = check_v2(root)
    left_out = [f"{root}: left out {p}" for p in check.problems]
    for w in left_out:
        log.warning("%s", w)
    if not check.complete:
        raise DataError(f"no complete episode to upgrade ({len(check.problems)} problem(s); first: "
                        f"{check.problems[0] if check.problems else 'no episodes listed'})", file=root)
    with atomic_dir(out) as tmp:
        stage = tmp / "v21"
        rows = _v21_copy(check, stage)
        convert_dataset(f"local/{out.name}", root=stage, push_to_hub=False)  # stage -> v3; the copy -> v21_old
        shutil.rmtree(tmp / "v21_old", ignore_errors=True)
        for entry in stage.iterdir():
            os.replace(entry, tmp / entry.name)
        stage.rmdir()
        atomic_write_json(tmp / SIDECAR / "episodes.json", {str(j): r for j, r in enumerate(rows)})
        health = check_training_ready(tmp)
        if write_assets:
            build_dataset_assets(tmp)  # text and speech per task (a v2 dataset has no tasks.yaml)
            write_dataset_card(tmp, {"name": out.name, "repo_id": f"local/{out.name}", "root_hint": str(out),
                                     "provenance": f"Upgraded by any2policy from the LeRobot {check.version} dataset "
                                                   f"`{root}` ({len(rows)} of its {len(check.episodes)} episodes)"})
    return V2Upgrade(check, len(rows), sum(r["frames"] for r in rows), left_out, health, time.time() - t0)
