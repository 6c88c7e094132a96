"""The reader -> converter contract: normalised, ROS-free message types.

Every reader (MCAP of any encoding, ROS 1 bag, ROS 2 bag folder, plain folder) yields
``(stream, log_time_ns, message)`` with ``message`` one of the dataclasses below, so the aligner and
writers never see ROS, protobuf or JSON objects. ``stamp_ns`` is the header stamp when the source
has one (``None`` otherwise, or when the stamp is 0: callers then fall back to the log time).

Units and layouts are fixed here once:
* images are ``[H, W, 3] uint8`` RGB (bgr8/rgba8/mono8 are converted) or ``[H, W] uint8/uint16``
  mono; depth is ``[H, W] float32`` metres (16UC1 millimetres and compressedDepth are converted);
* point clouds are ``[N, 3] float32`` xyz in metres plus optional ``[N, 3] uint8`` rgb, NaN points removed;
* audio is ``[samples, channels] int16`` PCM with its sample rate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ImageMsg:
    """A colour or mono camera frame. ``pixels``: [H, W, 3] uint8 RGB or [H, W] mono (uint8/uint16)."""

    pixels: np.ndarray
    encoding: str  # source encoding, e.g. "rgb8", "bgr8", "jpeg", "h264"
    frame_id: str = ""
    stamp_ns: int | None = None


@dataclass
class DepthMsg:
    """A depth frame in metres, ``[H, W] float32``; 0 or NaN = no return."""

    depth_m: np.ndarray
    encoding: str  # "16UC1", "32FC1", "compressedDepth png", ...
    frame_id: str = ""
    stamp_ns: int | None = None


@dataclass
class CameraInfoMsg:
    """Pinhole intrinsics. ``K``: [3, 3] float64; ``D``: distortion coefficients."""

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray = field(default_factory=lambda: np.zeros(0))
    distortion_model: str = ""
    frame_id: str = ""
    stamp_ns: int | None = None


@dataclass
class PointCloudMsg:
    """Points in metres: ``xyz`` [N, 3] float32, optional ``rgb`` [N, 3] uint8 and extra scalar fields."""

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)  # e.g. {"intensity": [N] float32}
    frame_id: str = ""
    stamp_ns: int | None = None


@dataclass
class JointStateMsg:
    """Joint names with position/velocity/effort arrays (any may be empty)."""

    name: list[str]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    stamp_ns: int | None = None


@dataclass
class VectorMsg:
    """A flat float vector (Float64MultiArray, Twist, Pose, a jsonl row, ...). ``names`` label the entries."""

    values: np.ndarray  # [D] float64
    names: list[str] = field(default_factory=list)
    kind: str = "vector"  # "vector" | "twist" | "pose" | "numeric" (fields of an unmapped type) | ...
    frame_id: str = ""
    stamp_ns: int | None = None


@dataclass
class TransformMsg:
    """A rigid transform parent -> child: translation [3], rotation quaternion [4] as (x, y, z, w)."""

    parent: str
    child: str
    translation: np.ndarray
    rotation_xyzw: np.ndarray
    stamp_ns: int | None = None


@dataclass
class TextMsg:
    """A string (instruction, marker, log line)."""

    text: str
    stamp_ns: int | None = None


@dataclass
class AudioMsg:
    """PCM audio: ``samples`` [S, C] int16 at ``sample_rate`` Hz."""

    samples: np.ndarray
    sample_rate: int
    stamp_ns: int | None = None


@dataclass
class AudioInfoMsg:
    """Format of the audio stream that follows (audio_common_msgs/AudioInfo)."""

    sample_rate: int
    channels: int
    sample_format: str = "S16LE"
    coding_format: str = "wave"
    stamp_ns: int | None = None


@dataclass
class UnknownMsg:
    """A message the normaliser has no mapping for; carried so `inspect` can list it. ``reason``: why
    it is not a numeric vector either (e.g. "no numeric fields"), when it was decoded to find out."""

    type_name: str
    stamp_ns: int | None = None
    reason: str = ""


Message = (ImageMsg | DepthMsg | CameraInfoMsg | PointCloudMsg | JointStateMsg | VectorMsg | TransformMsg
           | TextMsg | AudioMsg | AudioInfoMsg | UnknownMsg)
