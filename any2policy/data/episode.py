"""An episode after time alignment: the hand-off from `sync.py` to every writer.

All per-frame arrays share the time grid: frame k is at ``t0_ns + grid_index[k] / fps``, and
``grid_index[k] = k`` unless frames were dropped mid-episode (``gaps``). Converting writes the stretches
between gaps as episodes of their own (``parts``), so a dataset's ``frame_index / fps`` is always true
time. Writers never resample; they only encode.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from any2policy.data.messages import AudioMsg, CameraInfoMsg


@dataclass
class AlignedEpisode:
    """One episode on a fixed-fps grid.

    frames: feature name -> array ``[T, ...]`` with the dataset dtype, e.g.
        ``observation.images.scene`` [T, H, W, 3] uint8, ``observation.images.scene_depth`` [T, H, W] float32 m,
        ``observation.pointcloud`` [T, N, 6] float32, ``observation.pointcloud_mask`` [T, N] bool,
        ``observation.state`` [T, S] float32, ``action`` [T, A] float32.
    texts: string feature -> list of T strings (e.g. ``instruction.text``).

    Large per-frame features (images, depth, point clouds) may be a :class:`SpillArray` instead of an
    in-memory array: it has ``shape``, ``dtype``, ``len`` and ``[k]`` like an array but keeps the frames
    in a file, so a long episode never sits in RAM. Writers index frames one at a time.
    """

    source: Path                      # the recording this episode came from
    index_in_source: int              # 0 for one-file-one-episode; k-th segment otherwise
    fps: float
    t0_ns: int                        # time of frame 0 in the recording's time base
    frames: dict[str, np.ndarray]
    texts: dict[str, list[str]] = field(default_factory=dict)
    task: str = ""                    # lerobot `task` text for every frame
    task_name: str | None = None      # key into tasks.yaml (e.g. "drawer-open"), if known
    feature_names: dict[str, list[str]] = field(default_factory=dict)  # e.g. state/action labels
    camera_info: dict[str, CameraInfoMsg] = field(default_factory=dict)  # image feature -> intrinsics
    pointcloud_frame: str = ""        # frame_id of a native PointCloud2 stream ("" = none / not given)
    audio: dict[str, AudioMsg] = field(default_factory=dict)  # episode-level audio (spoken instruction)
    metadata: dict = field(default_factory=dict)     # recording metadata (task, seed, success, ...)
    diagnostics: dict = field(default_factory=dict)  # sync diagnostics (see sync.py)
    # grid point of each frame, frame 0's = 0 (consecutive unless frames were dropped: see `gaps`)
    grid_index: list[int] = field(default_factory=list)
    # where frames were dropped mid-episode: {"before_frame", "from_s", "to_s", "missing_frames", "topics"}
    gaps: list[dict] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return len(next(iter(self.frames.values()))) if self.frames else 0

    def parts(self) -> list[tuple[int, int]]:
        """Frame ranges [a, b) between the gaps: what converting writes as separate episodes."""
        cuts = [0, *(g["before_frame"] for g in self.gaps), self.num_frames]
        return list(itertools.pairwise(cuts))

    def part(self, a: int, b: int, spill_dir: str | Path | None = None) -> AlignedEpisode:
        """Frames [a, b) as an episode of their own, starting at frame a's time; spilled features are copied
        into `spill_dir` (the whole episode's spill is left as is). Recording-level data (metadata, audio,
        camera info) is shared; the diagnostics say which part of which span it is."""
        rows = list(range(a, b))
        frames = {}
        for feat, arr in self.frames.items():
            if isinstance(arr, SpillArray):
                frames[feat] = arr.select(rows, Path(spill_dir or arr.path.parent) / f"{arr.path.stem}.{a}-{b}.raw")
            else:
                frames[feat] = arr[a:b]
        g0 = self.grid_index[a] if self.grid_index else a
        dt_ns = round(1e9 / self.fps)
        return dataclasses.replace(
            self, t0_ns=int(self.t0_ns + g0 * dt_ns), frames=frames,
            texts={f: v[a:b] for f, v in self.texts.items()},
            grid_index=[g - g0 for g in self.grid_index[a:b]], gaps=[],
            diagnostics={**self.diagnostics, "part": {"frames": [a, b], "of": len(self.parts()), "gaps": self.gaps}})

    @property
    def timestamps_s(self) -> np.ndarray:
        """Regenerated timestamps ``frame_index / fps`` (what lerobot stores and checks to 1e-4 s)."""
        return np.arange(self.num_frames, dtype=np.float64) / self.fps


class SpillArray:
    """An append-only ``[T, *frame_shape]`` array kept in a raw file (one frame = one fixed-size record).

    Reads use ``os.pread`` of one record, not ``mmap``: the page cache holds the data, so the
    process's resident memory does not grow with the episode length (an mmap'd read would count
    every touched page in RSS).
    """

    def __init__(self, path: str | Path, frame_shape: tuple[int, ...], dtype: np.dtype | str):
        self.path = Path(path)
        self.frame_shape = tuple(int(x) for x in frame_shape)
        self.dtype = np.dtype(dtype)
        self._frame_bytes = int(np.prod(self.frame_shape, dtype=np.int64)) * self.dtype.itemsize
        self._len = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)

    @property
    def shape(self) -> tuple[int, ...]:
        return (self._len, *self.frame_shape)

    @property
    def ndim(self) -> int:
        return 1 + len(self.frame_shape)

    def __len__(self) -> int:
        return self._len

    def append(self, frame: np.ndarray) -> None:
        frame = np.ascontiguousarray(frame, dtype=self.dtype)
        if frame.shape != self.frame_shape:
            raise ValueError(f"{self.path.name}: frame shape {frame.shape} != {self.frame_shape}")
        # the array itself as the buffer: tobytes() copied every frame (14-17 % of the aligner thread)
        os.pwrite(self._fd, frame.data, self._len * self._frame_bytes)
        self._len += 1

    def truncate(self, n: int) -> None:
        """Keep the first `n` frames (used when the last frames have no derived action)."""
        self._len = min(self._len, n)
        os.ftruncate(self._fd, self._len * self._frame_bytes)

    def select(self, rows: list[int], path: str | Path) -> SpillArray:
        """A new SpillArray at `path` holding frames `rows` (in that order); this one is left as is."""
        out = SpillArray(path, self.frame_shape, self.dtype)
        for k in rows:
            out.append(self[k])
        return out

    def __getitem__(self, k: int) -> np.ndarray:
        if isinstance(k, (int, np.integer)):
            k = int(k) + self._len if k < 0 else int(k)
            if not 0 <= k < self._len:
                raise IndexError(f"frame {k} out of range [0, {self._len})")
            raw = os.pread(self._fd, self._frame_bytes, k * self._frame_bytes)
            return np.frombuffer(raw, dtype=self.dtype).reshape(self.frame_shape).copy()
        if isinstance(k, slice):
            return np.stack([self[i] for i in range(*k.indices(self._len))]) if self._len else \
                np.zeros((0, *self.frame_shape), self.dtype)
        raise TypeError(f"SpillArray index must be an int or a slice, not {type(k).__name__}")

    def __iter__(self):
        for k in range(self._len):
            yield self[k]

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out.astype(dtype) if dtype is not None else out

    def close(self, delete: bool = False) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        if delete:
            self.path.unlink(missing_ok=True)

    def __del__(self):
        with contextlib.suppress(OSError):
            self.close()
