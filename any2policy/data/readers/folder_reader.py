"""The plain episode folder (``docs/formats.md``): for rigs that log files instead of ROS topics.

    episode_dir/
      meta.yaml                          optional: {metadata: {...}, audio_start_ns: int, instruction_t_ns: int}
      cam_<name>/<t_ns>.png|.jpg         colour frames (or 000123_<t_ns>.png: the last "_" part is the time)
      cam_<name>.mp4                     ... or a video, with
      cam_<name>.timestamps.csv          one t_ns per frame (header line "t_ns")
      cam_<name>/camera_info.yaml        optional intrinsics {width, height, K: [9], D: [...], distortion_model}
      cam_<name>.camera_info.yaml        (the same, for a video camera)
      depth_<name>/<t_ns>.png            16-bit PNG depth in millimetres (+ depth_<name>/camera_info.yaml)
      audio.wav                          PCM audio, streamed in 100 ms blocks from audio_start_ns
      <name>.jsonl                       one JSON object per line, each with "t_ns" and either
                                         {"name", "position", ["velocity", "effort"]} -> joint state,
                                         {"values", ["names"]} -> vector, or {"text"} -> text
      <name>.csv                         header "t_ns,<col>,..."; joint state if <name> starts with
                                         "state"/"joint" (columns = joint names), else a vector
      instruction.txt                    the task instruction (one text message at instruction_t_ns)

Stream names are the file/folder stems (``cam_front``, ``depth_front``, ``cam_front/camera_info``,
``state``, ``action``, ``audio``, ``instruction``) and stream types the equivalent ROS types, so the
auto recipe and the converter treat a folder like a bag. Everything is read lazily, file by file.
"""

from __future__ import annotations

import csv
import heapq
import json
import math
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from any2policy.common.errors import DataError
from any2policy.data.messages import (
    AudioMsg,
    CameraInfoMsg,
    DepthMsg,
    ImageMsg,
    JointStateMsg,
    TextMsg,
    VectorMsg,
)
from any2policy.data.readers.base import Recording, StreamInfo
from any2policy.data.readers.ordering import reorder

IMAGE_EXT = (".png", ".jpg", ".jpeg")
AUDIO_BLOCK_S = 0.1  # audio is yielded in blocks of this length
TYPE_OF = {"image": "sensor_msgs/msg/Image", "camera_info": "sensor_msgs/msg/CameraInfo",
           "joint": "sensor_msgs/msg/JointState", "vector": "std_msgs/msg/Float64MultiArray",
           "text": "std_msgs/msg/String", "audio": "audio_common_msgs/msg/AudioData"}


def _starts_with_time(p: Path) -> bool:
    """A .csv / .jsonl of the folder format: its first line is a "t_ns" header / has a "t_ns" key."""
    try:
        with open(p, encoding="utf-8", errors="replace") as f:
            first = f.readline()
    except OSError:
        return False
    return first.split(",", 1)[0].strip() == "t_ns" if p.suffix == ".csv" else '"t_ns"' in first


def is_episode_folder(path: Path) -> bool:
    """True when `path` holds at least one stream of the folder format (and no MCAP or bag files: a
    folder of recordings with a labels.csv beside them is not one episode)."""
    children = list(Path(path).iterdir())
    if any(p.is_file() and p.suffix in (".mcap", ".bag") for p in children):
        return False
    for p in children:
        n = p.name
        if (p.is_dir() and n.startswith(("cam_", "depth_"))) or n == "audio.wav" \
                or n == "instruction.txt" or (n.startswith("cam_") and p.suffix == ".mp4") \
                or (p.suffix in (".jsonl", ".csv") and not n.endswith(".timestamps.csv") and _starts_with_time(p)):
            return True
    return False


def _frame_time(p: Path) -> int:
    try:
        return int(p.stem.rsplit("_", 1)[-1])
    except ValueError:
        raise DataError("frame file name must end in its timestamp in ns (e.g. 000012_1700000000123456789.png)",
                        file=str(p)) from None


class _Stream:
    """One stream of the folder: its info plus a generator of (t_ns, message)."""

    def __init__(self, name: str, kind: str, count: int, start: int | None, end: int | None,
                 read: Callable[[], Iterator[tuple[int, Any]]], source: Path):
        self.info = StreamInfo(name=name, type_name=TYPE_OF[kind], encoding="folder", count=count, start_ns=start,
                               end_ns=end, extra={"source": str(source), "decodable": True, "known_type": True})
        self.read = read


class FolderRecording(Recording):
    def __init__(self, path: str | Path):
        super().__init__(path)
        meta_path = self.path / "meta.yaml"
        self.meta: dict = {}
        if meta_path.is_file():
            try:
                self.meta = yaml.safe_load(meta_path.read_text()) or {}
            except yaml.YAMLError as e:
                raise DataError(f"invalid YAML: {e}", file=str(meta_path)) from None
        self._streams = self._discover()

    # -- discovery -------------------------------------------------------------------------------
    def _discover(self) -> dict[str, _Stream]:
        streams: dict[str, _Stream] = {}
        for p in sorted(self.path.iterdir()):
            if p.is_dir() and (p.name.startswith("cam_") or p.name.startswith("depth_")):
                frames = sorted((_frame_time(f), f) for f in p.iterdir() if f.suffix.lower() in IMAGE_EXT)
                depth = p.name.startswith("depth_")
                streams[p.name] = _Stream(p.name, "image", len(frames), frames[0][0] if frames else None,
                                          frames[-1][0] if frames else None,
                                          lambda frames=frames, depth=depth: self._read_frames(frames, depth), p)
                self._camera_info(streams, p.name, p / "camera_info.yaml", frames[0][0] if frames else None)
            elif p.suffix == ".mp4" and p.name.startswith("cam_"):
                ts_path = p.with_name(p.stem + ".timestamps.csv")
                if not ts_path.is_file():
                    raise DataError(f"video has no {ts_path.name} with one t_ns per frame", file=str(p))
                times = self._read_times(ts_path)
                streams[p.stem] = _Stream(p.stem, "image", len(times), times[0] if times else None,
                                          times[-1] if times else None,
                                          lambda p=p, times=times: self._read_video(p, times), p)
                self._camera_info(streams, p.stem, p.with_name(p.stem + ".camera_info.yaml"), times[0] if times else None)
            elif p.suffix == ".jsonl":
                times, first = [], {}
                for t, row in self._iter_jsonl(p):  # one pass for count and span; rows are not kept
                    first = first or row
                    times.append(t)
                kind = "joint" if "position" in first else "text" if "text" in first else "vector"
                streams[p.stem] = self._table_stream(p, kind, times, lambda p=p: (
                    (t, self._jsonl_msg(p, t, row)) for t, row in self._iter_jsonl(p)))
            elif p.suffix == ".csv" and not p.name.endswith(".timestamps.csv"):
                _, times = self._csv_header_and_times(p)
                kind = "joint" if p.stem.startswith(("state", "joint")) else "vector"
                streams[p.stem] = self._table_stream(p, kind, times, lambda p=p, kind=kind: self._read_csv(p, kind))
        start = min((s.info.start_ns for s in streams.values() if s.info.start_ns is not None), default=0)
        if (self.path / "audio.wav").is_file():
            streams["audio"] = self._audio_stream(self.path / "audio.wav", int(self.meta.get("audio_start_ns", start)))
        if (self.path / "instruction.txt").is_file():
            t = int(self.meta.get("instruction_t_ns", start))
            text = (self.path / "instruction.txt").read_text().strip()
            streams["instruction"] = _Stream("instruction", "text", 1, t, t, lambda: iter([(t, TextMsg(text=text))]),
                                             self.path / "instruction.txt")
        return streams

    def _camera_info(self, streams, cam: str, path: Path, t: int | None) -> None:
        if not path.is_file() or t is None:
            return
        try:
            d = yaml.safe_load(path.read_text()) or {}
            info = CameraInfoMsg(width=int(d["width"]), height=int(d["height"]),
                                 K=np.asarray(d["K"], np.float64).reshape(3, 3),
                                 D=np.asarray(d.get("D", []), np.float64),
                                 distortion_model=str(d.get("distortion_model", "")), frame_id=str(d.get("frame_id", "")))
        except (yaml.YAMLError, KeyError, ValueError, TypeError) as e:
            raise DataError(f"camera_info needs width, height and K (9 values): {type(e).__name__}: {e}",
                            file=str(path)) from None
        name = f"{cam}/camera_info"
        streams[name] = _Stream(name, "camera_info", 1, t, t, lambda: iter([(t, info)]), path)

    def _table_stream(self, p: Path, kind: str, times: list[int], read) -> _Stream:
        return _Stream(p.stem, kind, len(times), min(times) if times else None, max(times) if times else None,
                       lambda: (item for _, item in reorder(((t, 0, (t, m)) for t, m in read()), what=str(p))), p)

    def _audio_stream(self, path: Path, start: int) -> _Stream:
        import soundfile as sf

        try:
            info = sf.info(str(path))
        except RuntimeError as e:
            raise DataError(f"unreadable audio: {e}", file=str(path)) from None
        block = max(1, round(info.samplerate * AUDIO_BLOCK_S))
        n = math.ceil(info.frames / block)
        end = start + int((n - 1) * block * 1e9 / info.samplerate) if n else start

        def read():
            for i, samples in enumerate(sf.blocks(str(path), blocksize=block, dtype="int16", always_2d=True)):
                yield start + int(i * block * 1e9 / info.samplerate), AudioMsg(samples=samples.copy(),
                                                                               sample_rate=int(info.samplerate))
        return _Stream("audio", "audio", n, start, end, read, path)

    # -- file readers ----------------------------------------------------------------------------
    @staticmethod
    def _read_times(path: Path) -> list[int]:
        times = []
        with open(path, newline="") as f:
            for i, row in enumerate(csv.reader(f)):
                if not row or (i == 0 and not row[0].strip().lstrip("-").isdigit()):
                    continue
                try:
                    times.append(int(row[0]))
                except ValueError:
                    raise DataError(f"line {i + 1}: {row[0]!r} is not an integer time in ns", file=str(path)) from None
        return times

    @staticmethod
    def _iter_jsonl(path: Path) -> Iterator[tuple[int, dict]]:
        with open(path) as f:
            for i, line in enumerate(f):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                    yield int(row["t_ns"]), row
                except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                    raise DataError(f"line {i + 1}: expected a JSON object with an integer \"t_ns\" "
                                    f"({type(e).__name__}: {e})", file=str(path)) from None

    @staticmethod
    def _jsonl_msg(path: Path, t: int, row: dict):
        if "position" in row:
            arr = lambda k: np.asarray(row.get(k, []), np.float64)
            return JointStateMsg(name=[str(n) for n in row.get("name", [])], position=arr("position"),
                                 velocity=arr("velocity"), effort=arr("effort"), stamp_ns=t)
        if "text" in row:
            return TextMsg(text=str(row["text"]), stamp_ns=t)
        if "values" in row:
            return VectorMsg(values=np.asarray(row["values"], np.float64), names=[str(n) for n in row.get("names", [])],
                             kind=path.stem, stamp_ns=t)
        raise DataError("a row needs \"position\", \"values\" or \"text\"", file=str(path), t_ns=t)

    @staticmethod
    def _csv_header_and_times(path: Path) -> tuple[list[str], list[int]]:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if not header or header[0].strip() != "t_ns":
                raise DataError("the first column of a CSV stream must be \"t_ns\"", file=str(path))
            times = []
            for i, row in enumerate(reader):
                if row:
                    try:
                        times.append(int(row[0]))
                    except ValueError:
                        raise DataError(f"line {i + 2}: {row[0]!r} is not an integer time in ns",
                                        file=str(path)) from None
        return header[1:], times

    @staticmethod
    def _read_csv(path: Path, kind: str) -> Iterator[tuple[int, Any]]:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            cols = [c.strip() for c in next(reader)[1:]]
            for i, row in enumerate(reader):
                if not row:
                    continue
                t = int(row[0])
                try:
                    values = np.asarray([float(v) for v in row[1:]], np.float64)
                except ValueError as e:
                    raise DataError(f"line {i + 2}: {e}", file=str(path), t_ns=t) from None
                if len(values) != len(cols):
                    raise DataError(f"line {i + 2} has {len(values)} values for {len(cols)} columns",
                                    file=str(path), t_ns=t)
                if kind == "joint":
                    yield t, JointStateMsg(name=cols, position=values, velocity=np.zeros(0), effort=np.zeros(0), stamp_ns=t)
                else:
                    yield t, VectorMsg(values=values, names=cols, kind=path.stem, stamp_ns=t)

    @staticmethod
    def _read_frames(frames: list[tuple[int, Path]], depth: bool) -> Iterator[tuple[int, Any]]:
        import cv2

        for t, f in frames:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise DataError("unreadable image", file=str(f), t_ns=t)
            if depth:
                if img.dtype != np.uint16 or img.ndim != 2:
                    raise DataError(f"depth must be a 16-bit single-channel PNG in mm, not {img.dtype} "
                                    f"with shape {img.shape}", file=str(f), t_ns=t)
                yield t, DepthMsg(depth_m=img.astype(np.float32) / 1000.0, encoding="png16 mm", stamp_ns=t)
            else:
                if img.ndim == 3:
                    img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
                yield t, ImageMsg(pixels=img, encoding=f.suffix.lstrip(".").lower(), stamp_ns=t)

    @staticmethod
    def _read_video(path: Path, times: list[int]) -> Iterator[tuple[int, Any]]:
        import av

        n = 0
        try:
            with av.open(str(path)) as container:
                for frame in container.decode(video=0):
                    if n >= len(times):
                        raise DataError(f"video has more frames than the {len(times)} timestamps", file=str(path))
                    yield times[n], ImageMsg(pixels=frame.to_ndarray(format="rgb24"), encoding="mp4", stamp_ns=times[n])
                    n += 1
        except av.error.FFmpegError as e:
            raise DataError(f"video decoding failed after {n} frames: {e}", file=str(path)) from None
        if n != len(times):
            raise DataError(f"video has {n} frames but {len(times)} timestamps", file=str(path))

    # -- Recording API ---------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        return [s.info for _, s in sorted(self._streams.items())]

    def metadata(self) -> dict:
        md = self.meta.get("metadata", {})
        return {"episode": {str(k): str(v) for k, v in md.items()}} if md else {}

    def messages(self, streams: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """Every stream is time-sorted on its own (frame names, bounded reorder for tables); a k-way merge
        gives the global log-time order with one pending message per stream in memory."""
        names = sorted(self._streams) if streams is None else list(streams)
        missing = [n for n in names if n not in self._streams]
        if missing:
            raise DataError(f"no such stream(s): {', '.join(missing)} (streams: {', '.join(sorted(self._streams))})",
                            file=str(self.path))
        def tagged(i: int, name: str):
            for t, m in self._streams[name].read():
                yield t, i, name, m

        iters = [tagged(i, name) for i, name in enumerate(names)]
        for t, _, name, msg in heapq.merge(*iters, key=lambda x: (x[0], x[1])):
            yield name, t, msg
