"""One mapping from decoded ROS 1 / ROS 2 / Foxglove (protobuf or JSON) objects to ROS-free messages.

Every reader hands its decoded objects to a :class:`Normalizer` (one per ``messages()`` call), so
MCAP, bag and folder inputs agree on units and layouts (see :mod:`any2policy.data.messages`).
The objects come from different decoders and differ only in spelling, which the accessors below
absorb: ``mcap_ros2`` / ``mcap_ros1`` give ``bytes`` for ``uint8[]`` and lists for other arrays,
``rosbags`` gives numpy arrays, protobuf gives ``bytes``/repeated fields, JSON gives dicts with
base64 strings for bytes. ROS 1 spells stamps ``secs/nsecs`` and ``K``/``D``; ROS 2 ``sec/nanosec``
and ``k``/``d``; protobuf ``seconds/nanos``; Foxglove JSON ``sec/nsec``.

The normaliser is stateful on purpose: ``AudioData`` takes its sample rate from the last
``AudioInfo`` of the same namespace, and ``CompressedVideo`` keeps one decoder per stream.

A type the table below does not map (``turtlesim/Pose``, ``sensor_msgs/Imu``, a custom protobuf or
JSON schema) is decoded only on a topic the caller asked for by name (``generic``), and then becomes
a :class:`VectorMsg` of kind ``numeric`` holding its numeric fields (:func:`numeric_fields`), named by
their field paths (``pose.position.x``, ``joints.0``); its header stamp is the message's stamp.
"""

from __future__ import annotations

import base64
import logging
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from types import SimpleNamespace
from typing import Any

import numpy as np

from any2policy.common.errors import DataError, one_line
from any2policy.data.messages import (
    AudioInfoMsg,
    AudioMsg,
    CameraInfoMsg,
    DepthMsg,
    ImageMsg,
    JointStateMsg,
    Message,
    PointCloudMsg,
    TextMsg,
    TransformMsg,
    UnknownMsg,
    VectorMsg,
)
from any2policy.data.writers.ros2_mcap import COMPRESSED_DEPTH_HEADER_BYTES, POINTFIELD_DTYPES

log = logging.getLogger(__name__)

DEFAULT_AUDIO_RATE = 16_000  # audio_capture's default when no AudioInfo was recorded

# Foxglove PackedElementField.NumericType -> numpy dtype.
FOXGLOVE_DTYPES: dict[int, np.dtype] = {
    1: np.dtype(np.uint8), 2: np.dtype(np.int8), 3: np.dtype(np.uint16), 4: np.dtype(np.int16),
    5: np.dtype(np.uint32), 6: np.dtype(np.int32), 7: np.dtype(np.float32), 8: np.dtype(np.float64),
}

# PyAV decoders for Foxglove CompressedVideo.format, best first. FFmpeg's native `av1` decoder only
# works with a hardware accelerator ("Function not implemented" on CPU): use dav1d or libaom.
VIDEO_DECODERS = {"h264": ("h264",), "h265": ("hevc",), "hevc": ("hevc",), "av1": ("libdav1d", "libaom-av1", "av1"),
                  "vp9": ("libvpx-vp9", "vp9")}


def canonical_type(type_name: str) -> str:
    """``sensor_msgs/msg/Image`` and ``sensor_msgs/Image`` -> ``sensor_msgs/Image``; Foxglove names unchanged."""
    return type_name.replace("/msg/", "/")


def audio_namespace(topic: str) -> str:
    """``/mic/audio`` and ``/mic/audio_info`` share the namespace ``/mic``."""
    return topic.rsplit("/", 1)[0]


def audio_info_companions(requested: set[str] | None, streams: list[tuple[str, str]]) -> set[str]:
    """AudioInfo topics a reader must also read (but not yield) for the requested AudioData topics:
    the sample rate lives there. streams: (topic, type name)."""
    if requested is None:
        return set()
    audio_ns = {audio_namespace(t) for t, ty in streams if t in requested
                and canonical_type(ty).startswith("audio_common_msgs/AudioData")}
    return {t for t, ty in streams if canonical_type(ty) == "audio_common_msgs/AudioInfo"
            and audio_namespace(t) in audio_ns} - requested


def normalized(file: str, items: Iterable[tuple[str, str, int, Callable[[], Any] | None]],
               companions: set[str] = frozenset(),
               generic: set[str] | None = None) -> Iterator[tuple[str, int, Message]]:
    """The loop every reader shares: raw ``(topic, type, log time, decode)`` items -> ``(topic, t, message)``.

    ``decode()`` returns the decoded object (called only for types the normaliser maps, so unknown
    types such as ``ouster_ros/PacketMsg`` cost nothing); ``decode=None`` means no decoder exists for
    the encoding. Both become :class:`UnknownMsg`, except on the `generic` topics (those the caller
    asked for by name): an unknown type is decoded there and its numeric fields become a
    ``VectorMsg(kind="numeric")``. `companions` are read but not yielded (AudioInfo).
    """
    norm = Normalizer(file)
    last_t = None
    for topic, type_name, t, decode in items:
        known = decode is not None and norm.knows(type_name)
        if decode is None or not (known or (generic is not None and topic in generic)):
            if topic not in companions:
                last_t = t
                yield topic, t, UnknownMsg(type_name=type_name,
                                           reason="" if decode is not None else "no decoder for its encoding")
            continue
        try:
            obj = decode()
        except Exception as e:  # noqa: BLE001  (each decoder has its own error classes)
            why = f"{type(e).__name__}: {one_line(e)}" if str(e) else f"{type(e).__name__} (no message)"
            raise DataError(f"cannot decode {type_name}: {why}", file=file, topic=topic, t_ns=t) from None
        converted = norm.convert(topic, type_name, obj, t) if known else [norm.numeric(topic, type_name, obj, t)]
        for msg in converted:
            if topic not in companions:
                last_t = t
                yield topic, t, msg
    yield from norm.flush(not_before=last_t)


# -- accessors over the decoders' spellings ----------------------------------------------------------
def _get(obj: Any, *names: str, default: Any = None) -> Any:
    for n in names:
        if isinstance(obj, dict):
            if n in obj:
                return obj[n]
        elif hasattr(obj, n):
            return getattr(obj, n)
    return default


def _bytes(x: Any) -> bytes:
    if x is None:
        return b""
    if isinstance(x, (bytes, bytearray, memoryview)):
        return bytes(x)
    if isinstance(x, str):  # JSON encodes bytes as base64
        return base64.b64decode(x)
    if isinstance(x, np.ndarray):
        return x.astype(np.uint8, copy=False).tobytes()
    return bytes(bytearray(x))


def _floats(x: Any) -> np.ndarray:
    return np.asarray([] if x is None else list(x) if not isinstance(x, np.ndarray) else x, dtype=np.float64)


def stamp_ns(stamp: Any) -> int | None:
    """A ROS/protobuf/JSON time as integer ns; ``None`` for a missing or zero stamp."""
    if stamp is None:
        return None
    for s_name, ns_name in (("sec", "nanosec"), ("secs", "nsecs"), ("seconds", "nanos"), ("sec", "nsec")):
        s = _get(stamp, s_name)
        ns = _get(stamp, ns_name)
        if s is not None and ns is not None:
            t = int(s) * 1_000_000_000 + int(ns)
            return t or None
    return None


def _header(obj: Any) -> tuple[int | None, str]:
    """(stamp ns, frame_id) from a ROS header or Foxglove ``timestamp``/``frame_id``."""
    header = _get(obj, "header")
    if header is not None:
        return stamp_ns(_get(header, "stamp")), str(_get(header, "frame_id", default="") or "")
    return stamp_ns(_get(obj, "timestamp")), str(_get(obj, "frame_id", default="") or "")


def as_namespace(obj: Any) -> Any:
    """JSON dicts -> attribute objects, recursively (lists kept), so JSON and protobuf share code."""
    if isinstance(obj, dict):
        return SimpleNamespace(**{k: as_namespace(v) for k, v in obj.items()})
    if isinstance(obj, list):
        return [as_namespace(v) for v in obj]
    return obj


# -- any message: its numeric fields ------------------------------------------------------------------
NUMERIC_MAX_ARRAY = 64     # longer arrays are data (a blob, a scan, a buffer), not state entries
NUMERIC_MAX_VALUES = 256   # a state vector longer than this is no state
_TIME_FIELDS = ({"sec", "nanosec"}, {"secs", "nsecs"}, {"seconds", "nanos"}, {"sec", "nsec"})


def _children(obj: Any) -> list[tuple[str, Any]] | None:
    """Named fields of a decoded struct in declaration order (rosbags dataclasses, mcap_ros1/ros2 slot
    objects, protobuf messages, JSON dicts / namespaces); None for something that is no struct."""
    if isinstance(obj, dict):
        return list(obj.items())
    descriptor = getattr(obj, "DESCRIPTOR", None)
    if descriptor is not None and hasattr(descriptor, "fields"):  # protobuf: every field, set or not
        return [(f.name, getattr(obj, f.name)) for f in descriptor.fields]
    fields = getattr(obj, "__dataclass_fields__", None)
    if fields is not None:
        return [(n, getattr(obj, n)) for n in fields if not n.startswith("_")]
    slots = [n for cls in type(obj).__mro__ for n in getattr(cls, "__slots__", ())]
    if slots:
        return [(n, getattr(obj, n)) for n in slots if not n.startswith("_") and hasattr(obj, n)]
    if isinstance(obj, SimpleNamespace):
        return list(vars(obj).items())
    return None


def numeric_fields(obj: Any) -> tuple[list[str], list[float], int | None, list[str]]:
    """(names, values, stamp ns, skipped) of any decoded message's numeric fields, flattened in field order.

    Nested structs give dotted paths (``pose.position.x``), arrays of up to :data:`NUMERIC_MAX_ARRAY`
    entries one name per entry (``position.0``). Left out, and listed in `skipped`: the ``header``
    (its stamp is returned), other time fields (``sec``/``nanosec`` pairs: a clock, not a state),
    strings, byte arrays (``uint8[]``: images, buffers), longer arrays, and fields named
    ``*covariance`` (constant calibration in every ROS message that has one). Booleans count as 0/1.
    """
    names: list[str] = []
    values: list[float] = []
    skipped: list[str] = []
    stamp: int | None = None

    def walk(v: Any, path: str, depth: int) -> None:
        if isinstance(v, (bool, int, float, np.bool_, np.integer, np.floating)):
            names.append(path)
            values.append(float(v))
            return
        if isinstance(v, (str, bytes, bytearray, memoryview)) or depth > 8:
            skipped.append(path)
            return
        if isinstance(v, np.ndarray):
            if v.dtype.kind not in "biuf" or v.dtype == np.uint8 or v.size > NUMERIC_MAX_ARRAY:
                skipped.append(path)
                return
            for i, x in enumerate(v.ravel()):
                names.append(f"{path}.{i}")
                values.append(float(x))
            return
        children = _children(v)
        if children is None:
            try:
                items = list(v)  # list, tuple, protobuf repeated field
            except TypeError:
                skipped.append(path)
                return
            if len(items) > NUMERIC_MAX_ARRAY:
                skipped.append(path)
                return
            for i, x in enumerate(items):
                walk(x, f"{path}.{i}", depth + 1)
            return
        if {n for n, _ in children} in _TIME_FIELDS:
            skipped.append(path)
            return
        for name, x in children:
            if name.lower().endswith("covariance"):
                skipped.append(f"{path}.{name}" if path else name)
                continue
            walk(x, f"{path}.{name}" if path else name, depth + 1)

    top = _children(obj)
    if top is None:  # a bare value (JSON number or list)
        walk(obj, "value", 0)
        return names, values, None, skipped
    for name, v in top:
        if name == "header" and _children(v) is not None:
            stamp = stamp_ns(_get(v, "stamp"))
            skipped.append(name)
            continue
        kids = _children(v)
        if name in ("stamp", "timestamp") and kids is not None and {n for n, _ in kids} in _TIME_FIELDS:
            stamp = stamp if stamp is not None else stamp_ns(v)
            skipped.append(name)
            continue
        if name.lower().endswith("covariance"):
            skipped.append(name)
            continue
        walk(v, name, 1)
    return names, values, stamp, skipped


# -- images ------------------------------------------------------------------------------------------
_RAW_LAYOUT = {  # encoding -> (dtype, channels)
    "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
    "mono8": (np.uint8, 1), "8UC1": (np.uint8, 1), "mono16": (np.uint16, 1), "16UC1": (np.uint16, 1),
    "32FC1": (np.float32, 1),
}


def raw_image(height: int, width: int, encoding: str, step: int, data: bytes, bigendian: bool,
              where: dict) -> ImageMsg | DepthMsg:
    """Decode raw pixels (sensor_msgs/Image or foxglove.RawImage), honouring ``step`` row padding."""
    if encoding not in _RAW_LAYOUT:
        raise DataError(f"unsupported image encoding {encoding!r} (supported: {', '.join(_RAW_LAYOUT)})", **where)
    dtype, ch = _RAW_LAYOUT[encoding]
    dtype = np.dtype(dtype).newbyteorder(">" if bigendian else "<")
    row_bytes = width * ch * dtype.itemsize
    step = step or row_bytes
    if step < row_bytes or len(data) != height * step:
        raise DataError(f"Image data is {len(data)} bytes but height x step = {height} x {step} = {height * step} "
                        f"({width}x{height} {encoding} needs step >= {row_bytes})", **where)
    rows = np.frombuffer(data, np.uint8).reshape(height, step)[:, :row_bytes]
    px = np.ascontiguousarray(rows).view(dtype).reshape(height, width, ch).astype(dtype.newbyteorder("="))
    if encoding == "16UC1":
        return DepthMsg(depth_m=px[..., 0].astype(np.float32) / 1000.0, encoding=encoding)
    if encoding == "32FC1":
        return DepthMsg(depth_m=px[..., 0].astype(np.float32), encoding=encoding)
    if ch == 1:
        return ImageMsg(pixels=px[..., 0], encoding=encoding)
    rgb = {"rgb8": px, "bgr8": px[..., ::-1], "rgba8": px[..., :3], "bgra8": px[..., 2::-1]}[encoding]
    return ImageMsg(pixels=np.ascontiguousarray(rgb), encoding=encoding)


def compressed_image(fmt: str, data: bytes, where: dict) -> ImageMsg | DepthMsg:
    """JPEG/PNG/WebP via OpenCV, and the ``compressedDepth`` transport (12-byte header + PNG)."""
    import cv2

    fmt_l = fmt.lower()
    if "compresseddepth" in fmt_l:
        if len(data) <= COMPRESSED_DEPTH_HEADER_BYTES:
            raise DataError(f"compressedDepth image of {len(data)} bytes has no PNG after its 12-byte header", **where)
        quant_a, quant_b = np.frombuffer(data[4:12], "<f4")
        png = cv2.imdecode(np.frombuffer(data[COMPRESSED_DEPTH_HEADER_BYTES:], np.uint8), cv2.IMREAD_UNCHANGED)
        if png is None:
            raise DataError(f"could not decode the PNG of a compressedDepth image ({fmt!r})", **where)
        if fmt_l.startswith("32fc1"):
            # Inverse-depth quantisation of image_transport's compressed_depth: d = A / (v - B), v = 0 -> no return.
            v = png.astype(np.float32)
            depth = np.where(v > 0, quant_a / np.maximum(v - quant_b, 1e-6), 0.0).astype(np.float32)
        else:
            depth = png.astype(np.float32) / 1000.0
        return DepthMsg(depth_m=depth, encoding=fmt)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"could not decode a {fmt!r} CompressedImage of {len(data)} bytes", **where)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return ImageMsg(pixels=img, encoding=fmt)


class VideoStreamDecoder:
    """One PyAV decoder per CompressedVideo stream; each input packet's timestamp goes to the next frame out
    (Foxglove requires no B-frames, so decode order is presentation order)."""

    def __init__(self, fmt: str, where: dict):
        import av

        names = VIDEO_DECODERS.get(fmt.lower())
        if names is None:
            raise DataError(f"unsupported CompressedVideo format {fmt!r} (supported: {', '.join(VIDEO_DECODERS)})", **where)
        self.fmt = fmt
        self.codec = None
        for name in names:
            try:
                self.codec = av.CodecContext.create(name, "r")
                if name == "libdav1d":
                    # dav1d holds frames back for frame threading: each came out with the log time of a
                    # packet 1-3 later (the last ones clamped to one time, then dropped as duplicates)
                    self.codec.options = {"max_frame_delay": "1"}
                break
            except (av.error.FFmpegError, ValueError):  # decoder not built into this FFmpeg
                continue
        if self.codec is None:
            raise DataError(f"no {fmt} decoder in this FFmpeg build (tried {', '.join(names)})", **where)
        self.pending: deque[tuple[int, int | None, str]] = deque()  # (log time, stamp, frame_id) per packet
        self.last_log_t = 0
        self.decoded = self.skipped = 0  # frames out; packets skipped before the first decodable one

    def decode(self, data: bytes, stamp: int | None, frame_id: str, where: dict) -> list[ImageMsg]:
        import av

        self.pending.append((where["t_ns"], stamp, frame_id))
        try:
            frames = self.codec.decode(av.Packet(data))
        except av.error.FFmpegError as e:
            if self.decoded:
                raise DataError(f"{self.fmt} decoding failed: {e}", **where) from None
            # A recording started mid-stream (or a split bag's second file) opens on frames that refer to
            # a keyframe it does not have: skip them until the first frame decodes.
            self.pending.pop()
            if not self.skipped:
                log.warning("%s: %s @ %.3f s: no keyframe yet, skipping packets until one decodes",
                            where["file"], where["topic"], where["t_ns"] / 1e9)
            self.skipped += 1
            return []
        self.decoded += len(frames)
        return [self._frame(f) for f in frames]

    def flush(self) -> list[tuple[int, ImageMsg]]:
        """(log time of its packet, frame) for frames the decoder still held at the end of the stream."""
        import av

        try:
            frames = self.codec.decode(None)
        except av.error.FFmpegError:  # a decoder that never got a keyframe has nothing to flush
            return []
        out = []
        for f in frames:
            log_t = self.pending[0][0] if self.pending else self.last_log_t
            out.append((log_t, self._frame(f)))
        return out

    def _frame(self, frame) -> ImageMsg:
        log_t, stamp, frame_id = self.pending.popleft() if self.pending else (self.last_log_t, None, "")
        self.last_log_t = log_t
        return ImageMsg(pixels=frame.to_ndarray(format="rgb24"), encoding=self.fmt, frame_id=frame_id, stamp_ns=stamp)


# -- point clouds ------------------------------------------------------------------------------------
def unpack_points(data: bytes, fields: list[tuple[str, int, np.dtype, int]], point_stride: int,
                  height: int, width: int, row_step: int, bigendian: bool, where: dict) -> PointCloudMsg:
    """Any PointCloud2/foxglove.PointCloud layout -> xyz [N, 3] float32 (+ rgb, extra fields); NaN points dropped.

    fields: (name, offset, dtype, count). Rows may be padded (``row_step`` > width * point_stride).
    """
    names = [f[0] for f in fields]
    for axis in "xyz":
        if axis not in names:
            raise DataError(f"point cloud has no {axis!r} field (fields: {', '.join(names)})", **where)
    if point_stride <= 0:
        raise DataError("point cloud has point_step 0", **where)
    row_step = row_step or width * point_stride
    if len(data) < height * row_step or row_step < width * point_stride:
        raise DataError(f"point cloud data is {len(data)} bytes, expected height x row_step = "
                        f"{height} x {row_step}", **where)
    order = ">" if bigendian else "<"
    dtype = np.dtype({"names": names,
                      "formats": [(dt.newbyteorder(order), (c,)) if c > 1 else dt.newbyteorder(order)
                                  for _, _, dt, c in fields],
                      "offsets": [off for _, off, _, _ in fields], "itemsize": point_stride})
    rows = np.frombuffer(data, np.uint8, count=height * row_step).reshape(height, row_step)[:, :width * point_stride]
    pts = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float32)
    keep = np.isfinite(xyz).all(axis=1)
    xyz = xyz[keep]
    rgb = None
    packed = next((n for n in ("rgb", "rgba") if n in names), None)
    if packed is not None:
        # the packed value's bytes in the cloud's own byte order (a native view byte-swaps a big-endian cloud)
        u = np.ascontiguousarray(pts[packed][keep]).view(np.dtype(np.uint32).newbyteorder(order)).astype(np.uint32) \
            if pts[packed].dtype.itemsize == 4 else None
        if u is not None:
            rgb = np.stack([(u >> 16) & 255, (u >> 8) & 255, u & 255], axis=1).astype(np.uint8)
    else:
        chans = [next((n for n in (c, c[0]) if n in names), None) for c in ("red", "green", "blue")]
        if all(chans):
            cols = np.stack([pts[c][keep].astype(np.float64) for c in chans], axis=1)
            if pts[chans[0]].dtype.kind == "f" and (cols.size == 0 or cols.max() <= 1.0):
                cols = cols * 255.0  # float colours in 0..1
            rgb = np.clip(np.rint(cols), 0, 255).astype(np.uint8)
    skip = {"x", "y", "z", "rgb", "rgba", "red", "green", "blue", "alpha", "r", "g", "b", "a"}
    extra = {n: np.asarray(pts[n][keep], dtype=np.float32) for n in names if n not in skip}
    return PointCloudMsg(xyz=xyz, rgb=rgb, fields=extra)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / (np.linalg.norm(q) or 1.0)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _xyz(v: Any) -> np.ndarray:
    return np.array([float(_get(v, "x", default=0.0)), float(_get(v, "y", default=0.0)),
                     float(_get(v, "z", default=0.0))])


def _xyzw(q: Any) -> np.ndarray:
    """A quaternion (x, y, z, w). An unset protobuf Quaternion reads all zeros: that means identity."""
    v = np.array([float(_get(q, "x", default=0.0)), float(_get(q, "y", default=0.0)),
                  float(_get(q, "z", default=0.0)), float(_get(q, "w", default=1.0))])
    return v if v.any() else np.array([0.0, 0.0, 0.0, 1.0])


POSE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
TWIST_NAMES = ["vx", "vy", "vz", "wx", "wy", "wz"]


# -- the normaliser ----------------------------------------------------------------------------------
class Normalizer:
    """Decoded object -> list of :mod:`messages` (a TFMessage holds several transforms, a video packet
    may yield zero frames). One instance per pass over a recording."""

    def __init__(self, file: str):
        self.file = file
        self.audio_info: dict[str, AudioInfoMsg] = {}
        self.video: dict[str, VideoStreamDecoder] = {}
        self._warned: set[str] = set()
        self._table: dict[str, Callable[[str, Any, dict], list[Message]]] = {
            "sensor_msgs/Image": self._ros_image, "foxglove.RawImage": self._ros_image,
            "sensor_msgs/CompressedImage": self._compressed, "foxglove.CompressedImage": self._compressed,
            "foxglove.CompressedVideo": self._video,
            "sensor_msgs/CameraInfo": self._camera_info, "foxglove.CameraCalibration": self._camera_info,
            "sensor_msgs/PointCloud2": self._pointcloud2, "foxglove.PointCloud": self._fox_pointcloud,
            "sensor_msgs/JointState": self._joint_state, "foxglove.JointStates": self._fox_joint_states,
            "geometry_msgs/Twist": self._twist, "geometry_msgs/TwistStamped": self._twist,
            "geometry_msgs/Pose": self._pose, "geometry_msgs/PoseStamped": self._pose,
            "foxglove.PoseInFrame": self._pose,
            "std_msgs/String": self._string,
            "std_msgs/Float64MultiArray": self._multiarray, "std_msgs/Float32MultiArray": self._multiarray,
            "tf2_msgs/TFMessage": self._tf, "foxglove.FrameTransform": self._fox_tf,
            "foxglove.FrameTransforms": self._fox_tfs,
            "audio_common_msgs/AudioData": self._audio, "audio_common_msgs/AudioDataStamped": self._audio,
            "audio_common_msgs/AudioInfo": self._audio_info, "foxglove.RawAudio": self._raw_audio,
        }

    def knows(self, type_name: str) -> bool:
        return canonical_type(type_name) in self._table

    def convert(self, topic: str, type_name: str, obj: Any, log_time_ns: int) -> list[Message]:
        where = {"file": self.file, "topic": topic, "t_ns": log_time_ns}
        fn = self._table.get(canonical_type(type_name))
        if fn is None:
            return [UnknownMsg(type_name=type_name)]
        if isinstance(obj, dict):
            obj = as_namespace(obj)
        try:
            return fn(topic, obj, where)
        except DataError:
            raise
        except (ValueError, TypeError, KeyError, AttributeError, IndexError) as e:
            raise DataError(f"malformed {type_name}: {e}", **where) from None

    def numeric(self, topic: str, type_name: str, obj: Any, log_time_ns: int) -> Message:
        """A message of a type without a mapping: its numeric fields as ``VectorMsg(kind="numeric")``
        (:func:`numeric_fields`), or an :class:`UnknownMsg` saying why when it has none."""
        try:
            names, values, stamp, skipped = numeric_fields(obj)
        except (ValueError, TypeError, AttributeError, OverflowError) as e:
            raise DataError(f"cannot read the fields of {type_name}: {type(e).__name__}: {e}", file=self.file,
                            topic=topic, t_ns=log_time_ns) from None
        if not values:
            why = "no numeric fields" + (f" (left out: {', '.join(skipped[:8])})" if skipped else "")
            return UnknownMsg(type_name=type_name, reason=why)
        if len(values) > NUMERIC_MAX_VALUES:
            return UnknownMsg(type_name=type_name, reason=f"{len(values)} numeric fields, more than a state vector "
                                                          f"takes ({NUMERIC_MAX_VALUES})")
        frame = ""
        header = _get(obj, "header")
        if header is not None:
            frame = str(_get(header, "frame_id", default="") or "")
        return VectorMsg(values=np.asarray(values, np.float64), names=names, kind="numeric", frame_id=frame,
                         stamp_ns=stamp)

    def flush(self, not_before: int | None = None) -> list[tuple[str, int, Message]]:
        """(topic, log time, frame) for frames still inside the video decoders at the end of a pass.
        Their times are clamped to `not_before` (the last time yielded) so the output stays in order."""
        out = [(topic, t if not_before is None else max(t, not_before), f)
               for topic, dec in self.video.items() for t, f in dec.flush()]
        return sorted(out, key=lambda x: x[1])

    # images
    def _ros_image(self, topic, m, where):
        stamp, frame = _header(m)
        out = raw_image(int(m.height), int(m.width), str(m.encoding), int(_get(m, "step", default=0) or 0),
                        _bytes(m.data), bool(_get(m, "is_bigendian", default=False)), where)
        out.frame_id, out.stamp_ns = frame, stamp
        return [out]

    def _compressed(self, topic, m, where):
        stamp, frame = _header(m)
        out = compressed_image(str(m.format), _bytes(m.data), where)
        out.frame_id, out.stamp_ns = frame, stamp
        return [out]

    def _video(self, topic, m, where):
        stamp, frame = _header(m)
        dec = self.video.get(topic)
        if dec is None:
            dec = self.video[topic] = VideoStreamDecoder(str(m.format), where)
        return dec.decode(_bytes(m.data), stamp, frame, where)

    def _camera_info(self, topic, m, where):
        stamp, frame = _header(m)
        K = _floats(_get(m, "k", "K"))
        if K.size != 9:
            raise DataError(f"camera info K has {K.size} values, not 9", **where)
        return [CameraInfoMsg(width=int(m.width), height=int(m.height), K=K.reshape(3, 3), D=_floats(_get(m, "d", "D")),
                              distortion_model=str(_get(m, "distortion_model", default="") or ""),
                              frame_id=frame, stamp_ns=stamp)]

    # point clouds
    def _pointcloud2(self, topic, m, where):
        stamp, frame = _header(m)
        fields = []
        for f in m.fields:
            dt = POINTFIELD_DTYPES.get(int(f.datatype))
            if dt is None:
                raise DataError(f"PointField {f.name!r} has unknown datatype {f.datatype}", **where)
            fields.append((str(f.name), int(f.offset), dt, max(int(_get(f, "count", default=1) or 1), 1)))
        out = unpack_points(_bytes(m.data), fields, int(m.point_step), int(m.height), int(m.width),
                            int(m.row_step), bool(m.is_bigendian), where)
        out.frame_id, out.stamp_ns = frame, stamp
        return [out]

    def _fox_pointcloud(self, topic, m, where):
        stamp, frame = _header(m)
        fields = []
        for f in m.fields:
            dt = FOXGLOVE_DTYPES.get(int(f.type))
            if dt is None:
                raise DataError(f"PointCloud field {f.name!r} has unknown type {f.type}", **where)
            fields.append((str(f.name), int(f.offset), dt, 1))
        data = _bytes(m.data)
        stride = int(m.point_stride)
        n = len(data) // stride if stride else 0
        out = unpack_points(data, fields, stride, 1, n, n * stride, False, where)
        pose = _get(m, "pose")
        if pose is not None and _get(pose, "position") is not None:
            # Foxglove points live in the frame of `pose` relative to frame_id: apply it.
            R = _quat_to_matrix(_xyzw(_get(pose, "orientation")))
            t = _xyz(_get(pose, "position"))
            if not (np.allclose(R, np.eye(3)) and not t.any()):
                out.xyz = (out.xyz @ R.T.astype(np.float32) + t.astype(np.float32)).astype(np.float32)
        out.frame_id, out.stamp_ns = frame, stamp
        return [out]

    # state and commands
    def _joint_state(self, topic, m, where):
        stamp, _ = _header(m)
        return [JointStateMsg(name=[str(n) for n in m.name], position=_floats(m.position),
                              velocity=_floats(_get(m, "velocity")), effort=_floats(_get(m, "effort")), stamp_ns=stamp)]

    def _fox_joint_states(self, topic, m, where):
        stamp, _ = _header(m)
        joints = list(m.joints)
        col = lambda k: np.array([float(_get(j, k, default=np.nan)) for j in joints])
        return [JointStateMsg(name=[str(j.name) for j in joints], position=col("position"), velocity=col("velocity"),
                              effort=col("effort"), stamp_ns=stamp)]

    def _twist(self, topic, m, where):
        stamp, frame = _header(m)
        tw = _get(m, "twist", default=m)
        values = np.concatenate([_xyz(tw.linear), _xyz(tw.angular)])
        return [VectorMsg(values=values, names=list(TWIST_NAMES), kind="twist", frame_id=frame, stamp_ns=stamp)]

    def _pose(self, topic, m, where):
        stamp, frame = _header(m)
        pose = _get(m, "pose", default=m)
        values = np.concatenate([_xyz(pose.position), _xyzw(pose.orientation)])
        return [VectorMsg(values=values, names=list(POSE_NAMES), kind="pose", frame_id=frame, stamp_ns=stamp)]

    def _multiarray(self, topic, m, where):
        values = _floats(m.data)
        names: list[str] = []
        dims = list(_get(_get(m, "layout"), "dim", default=[]) or [])
        if len(dims) == 1 and _get(dims[0], "label"):
            labels = str(dims[0].label).split(",")
            names = labels if len(labels) == len(values) else []
        return [VectorMsg(values=values, names=names, kind="vector")]

    def _string(self, topic, m, where):
        return [TextMsg(text=str(m.data))]

    # transforms
    def _tf(self, topic, m, where):
        out = []
        for ts in m.transforms:
            stamp, parent = _header(ts)
            tr = ts.transform
            out.append(TransformMsg(parent=parent, child=str(ts.child_frame_id), translation=_xyz(tr.translation),
                                    rotation_xyzw=_xyzw(tr.rotation), stamp_ns=stamp))
        return out

    def _fox_tf(self, topic, m, where):
        return [TransformMsg(parent=str(m.parent_frame_id), child=str(m.child_frame_id),
                             translation=_xyz(_get(m, "translation")), rotation_xyzw=_xyzw(_get(m, "rotation")),
                             stamp_ns=stamp_ns(_get(m, "timestamp")))]

    def _fox_tfs(self, topic, m, where):
        return [x for t in m.transforms for x in self._fox_tf(topic, t, where)]

    # audio
    def _audio_info(self, topic, m, where):
        info = AudioInfoMsg(sample_rate=int(m.sample_rate), channels=int(m.channels),
                            sample_format=str(_get(m, "sample_format", default="S16LE")),
                            coding_format=str(_get(m, "coding_format", default="wave")))
        self.audio_info[audio_namespace(topic)] = info
        return [info]

    def _audio(self, topic, m, where):
        stamp, _ = _header(m)
        data = _bytes(_get(_get(m, "audio", default=m), "data"))
        info = self.audio_info.get(audio_namespace(topic))
        if info is None:
            if topic not in self._warned:
                log.warning("%s: %s: no AudioInfo before the first AudioData; assuming %d Hz mono S16LE",
                            self.file, topic, DEFAULT_AUDIO_RATE)
                self._warned.add(topic)
            info = AudioInfoMsg(sample_rate=DEFAULT_AUDIO_RATE, channels=1)
        if info.sample_format.upper() != "S16LE" or info.coding_format.lower() not in ("wave", "wav", "pcm", "raw"):
            raise DataError(f"audio format {info.sample_format}/{info.coding_format} is not supported "
                            "(only S16LE PCM)", **where)
        if len(data) % (2 * info.channels):
            raise DataError(f"AudioData of {len(data)} bytes is not whole {info.channels}-channel int16 frames", **where)
        return [AudioMsg(samples=np.frombuffer(data, "<i2").reshape(-1, info.channels).astype(np.int16),
                         sample_rate=info.sample_rate, stamp_ns=stamp)]

    def _raw_audio(self, topic, m, where):
        stamp, _ = _header(m)
        if str(m.format) != "pcm-s16":
            raise DataError(f"RawAudio format {m.format!r} is not supported (only pcm-s16)", **where)
        ch = int(m.number_of_channels) or 1
        data = _bytes(m.data)
        return [AudioMsg(samples=np.frombuffer(data, "<i2").reshape(-1, ch).astype(np.int16),
                         sample_rate=int(m.sample_rate), stamp_ns=stamp)]
