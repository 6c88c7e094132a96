"""An episode after time alignment: the hand-off from `sync.py` to every writer.

All per-frame arrays share the time grid ``t_k = t0_ns + k / fps`` (k = 0..T-1). Writers never
resample; they only encode.
"""

from __future__ import annotations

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
    audio: dict[str, AudioMsg] = field(default_factory=dict)  # episode-level audio (spoken instruction)
    metadata: dict = field(default_factory=dict)     # recording metadata (task, seed, success, ...)
    diagnostics: dict = field(default_factory=dict)  # sync diagnostics (see sync.py)

    @property
    def num_frames(self) -> int:
        return len(next(iter(self.frames.values()))) if self.frames else 0

    @property
    def timestamps_s(self) -> np.ndarray:
        """Regenerated timestamps ``frame_index / fps`` (what lerobot stores and checks to 1e-4 s)."""
        return np.arange(self.num_frames, dtype=np.float64) / self.fps
