"""Write ROS 2 MCAP files byte-for-byte the way ``ros2 bag record -s mcap`` does, without ROS.

Schemas are the ``.msg`` text (encoding ``ros2msg``), messages are CDR (encoding ``cdr``), chunks are
zstd-compressed and indexed, and the header profile is ``ros2``: Foxglove, ``ros2 bag play`` and our
own readers open the files. The simulated suite records every episode with this writer and the
converter tests synthesise their inputs with it, so its helpers are a stable API:

    with Ros2McapWriter("episode.mcap") as w:
        w.metadata("episode", {"task": "drawer-open", "seed": "3"})
        w.camera_info("/camera/scene/camera_info", t, K, width=128, height=128)
        w.image("/camera/scene/image_raw", t, rgb)                     # [H, W, 3] uint8 -> rgb8
        w.image("/camera/scene/depth", t, depth_mm)                    # [H, W] uint16 -> 16UC1
        w.joint_state("/joint_states", t, ["j1", "j2"], [0.1, 0.2])
        w.float_array("/cmd", t, [0.0, 0.1, 0.0, 1.0])

Every helper takes ``t_ns`` (the MCAP log time) and ``header_stamp_ns`` (the ``header.stamp``
written into stamped messages; default ``t_ns``) so tests can produce skewed or zero stamps.
The file is written under a temporary name and renamed on a clean exit, so a crash never leaves a
half-written recording under the final name.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any, Self

import numpy as np
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from any2policy.common.io import atomic_path

# audio_common_msgs (ROS 2 `audio_common` package) is not in rosbags' Humble store: define it here.
AUDIO_DATA_MSG = "uint8[] data\n"
AUDIO_INFO_MSG = """\
uint8 channels
uint32 sample_rate
string sample_format
uint32 bitrate
string coding_format
"""

# PointField datatype codes (sensor_msgs/PointField) <-> numpy dtypes, shared with the PointCloud2 reader.
POINTFIELD_DTYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8), 2: np.dtype(np.uint8), 3: np.dtype(np.int16), 4: np.dtype(np.uint16),
    5: np.dtype(np.int32), 6: np.dtype(np.uint32), 7: np.dtype(np.float32), 8: np.dtype(np.float64),
}
_DTYPE_TO_POINTFIELD = {v: k for k, v in POINTFIELD_DTYPES.items()}

# compressedDepth header (image_transport_plugins): int32 format enum + float32 depthQuantA, depthQuantB.
COMPRESSED_DEPTH_HEADER_BYTES = 12


@lru_cache(maxsize=1)
def ros2_typestore():
    """The ROS 2 Humble type store plus audio_common_msgs (AudioData, AudioInfo)."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    types.update(get_types_from_msg(AUDIO_DATA_MSG, "audio_common_msgs/msg/AudioData"))
    types.update(get_types_from_msg(AUDIO_INFO_MSG, "audio_common_msgs/msg/AudioInfo"))
    ts.register(types)
    return ts


def pack_pointcloud2_data(xyz: np.ndarray, rgb: np.ndarray | None = None,
                          fields: dict[str, np.ndarray] | None = None) -> tuple[list[tuple[str, int, int]], int, bytes]:
    """Pack points into PointCloud2 bytes: x, y, z float32, optional packed ``rgb`` float32, extras.

    xyz: [N, 3]; rgb: [N, 3] uint8 (packed as 0x00RRGGBB into a float32, the PCL convention);
    fields: name -> [N] array of any PointField dtype. Returns ([(name, offset, datatype)], point_step, data).
    """
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    cols: list[tuple[str, np.ndarray]] = [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])]
    if rgb is not None:
        rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3).astype(np.uint32)
        packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
        cols.append(("rgb", packed.view(np.float32)))
    for name, values in (fields or {}).items():
        cols.append((name, np.asarray(values).reshape(-1)))
    dtype = np.dtype([(name, col.dtype) for name, col in cols])
    rec = np.empty(len(xyz), dtype=dtype)
    for name, col in cols:
        rec[name] = col
    layout = [(name, dtype.fields[name][1], _DTYPE_TO_POINTFIELD[col.dtype]) for name, col in cols]
    return layout, dtype.itemsize, rec.tobytes()


class Ros2McapWriter:
    """A context manager writing one ROS 2 (CDR) MCAP file. See the module docstring."""

    def __init__(self, path: str | Path, profile: str = "ros2", *, chunk_size: int = 1 << 20,
                 compression: str = "zstd"):
        self.path = Path(path)
        self.profile = profile
        self.chunk_size = chunk_size  # bytes of uncompressed messages per chunk (1 MiB, like rosbag2)
        self.compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                            "none": CompressionType.NONE}[compression]
        self.typestore = ros2_typestore()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, type name)
        self._stack: contextlib.ExitStack | None = None
        self._writer: Writer | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def open(self) -> Self:
        self._stack = contextlib.ExitStack()
        tmp = self._stack.enter_context(atomic_path(self.path))
        self._file = self._stack.enter_context(open(tmp, "wb"))  # noqa: SIM115  (closed by the stack)
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=self.compression)
        self._writer.start(profile=self.profile, library="any2policy ros2_mcap")
        return self

    def close(self) -> None:
        """Write the summary and footer, then move the file into place."""
        if self._writer is not None:
            self._writer.finish()
            self._file.flush()
            self._writer = None
            self._stack.close()

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self._stack is not None:
            # Leave nothing under the final name: atomic_path deletes the temporary file.
            self._writer = None
            self._stack.__exit__(exc_type, exc, tb)

    # -- generic ---------------------------------------------------------------------------------
    def channel(self, topic: str, type_name: str) -> int:
        """The channel id of `topic` (registered on first use, with the schema of `type_name`)."""
        if topic in self._channels:
            cid, registered = self._channels[topic]
            if registered != type_name:
                raise ValueError(f"{topic}: already registered as {registered}, not {type_name}")
            return cid
        if self._writer is None:
            raise RuntimeError("Ros2McapWriter is not open: use it as a context manager")
        if type_name not in self._schemas:
            text, _ = self.typestore.generate_msgdef(type_name, ros_version=2)
            self._schemas[type_name] = self._writer.register_schema(type_name, "ros2msg", text.encode())
        cid = self._writer.register_channel(topic, "cdr", self._schemas[type_name],
                                            metadata={"offered_qos_profiles": ""})
        self._channels[topic] = (cid, type_name)
        return cid

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        """Serialise any rosbags message object (``writer.typestore.types[...]``) at log time `t_ns`."""
        type_name = msg.__msgtype__
        cid = self.channel(topic, type_name)
        data = self.typestore.serialize_cdr(msg, type_name)
        self._writer.add_message(cid, log_time=int(t_ns), data=bytes(data), publish_time=int(t_ns))

    def write_raw(self, topic: str, type_name: str, t_ns: int, data: bytes) -> None:
        """Write already-serialised CDR bytes (for fault tests and pass-through)."""
        cid = self.channel(topic, type_name)
        self._writer.add_message(cid, log_time=int(t_ns), data=data, publish_time=int(t_ns))

    def metadata(self, name: str, values: dict[str, str]) -> None:
        """An MCAP metadata record (e.g. ``episode``); values are stringified."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def _t(self, name: str):
        return self.typestore.types[name]

    def header(self, t_ns: int, frame_id: str = "", header_stamp_ns: int | None = None):
        stamp = int(t_ns if header_stamp_ns is None else header_stamp_ns)
        Time = self._t("builtin_interfaces/msg/Time")
        return self._t("std_msgs/msg/Header")(stamp=Time(sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000),
                                              frame_id=frame_id)

    # -- sensor_msgs -----------------------------------------------------------------------------
    def image(self, topic: str, t_ns: int, pixels: np.ndarray, encoding: str | None = None,
              frame_id: str = "", *, header_stamp_ns: int | None = None, row_padding: int = 0) -> None:
        """sensor_msgs/Image. pixels: [H, W, C] or [H, W]; encoding defaults from dtype/channels:
        uint8 x3 -> rgb8, x4 -> rgba8, uint8 [H, W] -> mono8, uint16 [H, W] -> 16UC1 (depth, mm),
        float32 [H, W] -> 32FC1 (depth, m). ``row_padding`` adds bytes to each row (``step`` > width*bpp)."""
        pixels = np.ascontiguousarray(pixels)
        if encoding is None:
            encoding = _default_encoding(pixels)
        h, w = pixels.shape[:2]
        rows = pixels.reshape(h, -1).view(np.uint8).reshape(h, -1)
        if row_padding:
            rows = np.concatenate([rows, np.zeros((h, row_padding), np.uint8)], axis=1)
        msg = self._t("sensor_msgs/msg/Image")(
            header=self.header(t_ns, frame_id, header_stamp_ns), height=h, width=w, encoding=encoding,
            is_bigendian=0, step=rows.shape[1], data=np.ascontiguousarray(rows).reshape(-1))
        self.write(topic, t_ns, msg)

    def compressed_image(self, topic: str, t_ns: int, image: np.ndarray | bytes, format: str = "jpeg",
                         frame_id: str = "", *, header_stamp_ns: int | None = None, quality: int = 90) -> None:
        """sensor_msgs/CompressedImage. image: [H, W, 3] uint8 RGB (or [H, W] mono) encoded with OpenCV,
        or already-encoded bytes. format: "jpeg" | "png" (ROS writes e.g. "rgb8; jpeg compressed bgr8")."""
        if isinstance(image, (bytes, bytearray)):
            data = bytes(image)
        else:
            data = encode_image(np.asarray(image), format, quality)
        msg = self._t("sensor_msgs/msg/CompressedImage")(
            header=self.header(t_ns, frame_id, header_stamp_ns), format=format,
            data=np.frombuffer(data, np.uint8))
        self.write(topic, t_ns, msg)

    def compressed_depth(self, topic: str, t_ns: int, depth_mm: np.ndarray, frame_id: str = "", *,
                         header_stamp_ns: int | None = None) -> None:
        """sensor_msgs/CompressedImage in the ``compressedDepth`` transport: 12-byte header + 16-bit PNG.
        depth_mm: [H, W] uint16 millimetres (format "16UC1; compressedDepth png")."""
        import cv2

        ok, png = cv2.imencode(".png", np.ascontiguousarray(depth_mm, dtype=np.uint16))
        if not ok:
            raise ValueError("PNG encoding of the depth image failed")
        # format enum 0 (INV_DEPTH is only used for 32FC1); quantisation params unused for 16UC1.
        header = np.array([0], "<i4").tobytes() + np.array([0.0, 0.0], "<f4").tobytes()
        self.compressed_image(topic, t_ns, header + png.tobytes(), format="16UC1; compressedDepth png",
                              frame_id=frame_id, header_stamp_ns=header_stamp_ns)

    def camera_info(self, topic: str, t_ns: int, K: np.ndarray, width: int, height: int,
                    D: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0), frame_id: str = "", *,
                    distortion_model: str = "plumb_bob", header_stamp_ns: int | None = None) -> None:
        """sensor_msgs/CameraInfo from a 3x3 K (P = [K | 0], R = I)."""
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        roi = self._t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = self._t("sensor_msgs/msg/CameraInfo")(
            header=self.header(t_ns, frame_id, header_stamp_ns), height=int(height), width=int(width),
            distortion_model=distortion_model, d=np.asarray(D, np.float64), k=K.reshape(-1),
            r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0, roi=roi)
        self.write(topic, t_ns, msg)

    def joint_state(self, topic: str, t_ns: int, names: Sequence[str], position: Sequence[float],
                    velocity: Sequence[float] | None = None, effort: Sequence[float] | None = None, *,
                    header_stamp_ns: int | None = None) -> None:
        """sensor_msgs/JointState (velocity/effort empty when not given, as drivers do)."""
        arr = lambda v: np.asarray([] if v is None else v, dtype=np.float64)
        msg = self._t("sensor_msgs/msg/JointState")(
            header=self.header(t_ns, "", header_stamp_ns), name=list(names), position=arr(position),
            velocity=arr(velocity), effort=arr(effort))
        self.write(topic, t_ns, msg)

    def pointcloud2(self, topic: str, t_ns: int, xyz: np.ndarray, rgb: np.ndarray | None = None,
                    frame_id: str = "", *, fields: dict[str, np.ndarray] | None = None,
                    organized_hw: tuple[int, int] | None = None, header_stamp_ns: int | None = None) -> None:
        """sensor_msgs/PointCloud2: xyz [N, 3] (m), rgb [N, 3] uint8 packed into a float32 ``rgb`` field,
        extra `fields` ([N] each). ``organized_hw=(H, W)`` writes an organised cloud (H*W == N)."""
        layout, point_step, data = pack_pointcloud2_data(xyz, rgb, fields)
        n = len(data) // point_step
        h, w = organized_hw if organized_hw else (1, n)
        PointField = self._t("sensor_msgs/msg/PointField")
        msg = self._t("sensor_msgs/msg/PointCloud2")(
            header=self.header(t_ns, frame_id, header_stamp_ns), height=h, width=w,
            fields=[PointField(name=name, offset=off, datatype=dt, count=1) for name, off, dt in layout],
            is_bigendian=False, point_step=point_step, row_step=point_step * w,
            data=np.frombuffer(data, np.uint8), is_dense=not np.isnan(np.asarray(xyz, np.float32)).any())
        self.write(topic, t_ns, msg)

    # -- geometry_msgs ---------------------------------------------------------------------------
    def _pose_obj(self, xyz, quat_xyzw):
        P, Q = self._t("geometry_msgs/msg/Point"), self._t("geometry_msgs/msg/Quaternion")
        x, y, z = (float(v) for v in xyz)
        qx, qy, qz, qw = (float(v) for v in quat_xyzw)
        return self._t("geometry_msgs/msg/Pose")(position=P(x=x, y=y, z=z), orientation=Q(x=qx, y=qy, z=qz, w=qw))

    def _twist_obj(self, linear, angular):
        V = self._t("geometry_msgs/msg/Vector3")
        return self._t("geometry_msgs/msg/Twist")(linear=V(*(float(v) for v in linear)),
                                                  angular=V(*(float(v) for v in angular)))

    def pose(self, topic: str, t_ns: int, xyz: Sequence[float], quat_xyzw: Sequence[float], frame_id: str = "",
             *, stamped: bool = True, header_stamp_ns: int | None = None) -> None:
        """geometry_msgs/PoseStamped (or bare Pose with ``stamped=False``)."""
        pose = self._pose_obj(xyz, quat_xyzw)
        if stamped:
            pose = self._t("geometry_msgs/msg/PoseStamped")(header=self.header(t_ns, frame_id, header_stamp_ns), pose=pose)
        self.write(topic, t_ns, pose)

    def twist(self, topic: str, t_ns: int, linear: Sequence[float], angular: Sequence[float] = (0.0, 0.0, 0.0),
              frame_id: str = "", *, stamped: bool = False, header_stamp_ns: int | None = None) -> None:
        """geometry_msgs/Twist (or TwistStamped with ``stamped=True``)."""
        twist = self._twist_obj(linear, angular)
        if stamped:
            twist = self._t("geometry_msgs/msg/TwistStamped")(header=self.header(t_ns, frame_id, header_stamp_ns), twist=twist)
        self.write(topic, t_ns, twist)

    def transform(self, topic: str, t_ns: int, parent: str, child: str, translation: Sequence[float],
                  rotation_xyzw: Sequence[float], *, header_stamp_ns: int | None = None) -> None:
        """tf2_msgs/TFMessage with one transform (use topic "/tf" or "/tf_static")."""
        V, Q = self._t("geometry_msgs/msg/Vector3"), self._t("geometry_msgs/msg/Quaternion")
        tr = self._t("geometry_msgs/msg/Transform")(translation=V(*(float(v) for v in translation)),
                                                    rotation=Q(*(float(v) for v in rotation_xyzw)))
        ts = self._t("geometry_msgs/msg/TransformStamped")(header=self.header(t_ns, parent, header_stamp_ns),
                                                           child_frame_id=child, transform=tr)
        self.write(topic, t_ns, self._t("tf2_msgs/msg/TFMessage")(transforms=[ts]))

    # -- std_msgs --------------------------------------------------------------------------------
    def float_array(self, topic: str, t_ns: int, values: Sequence[float], *, float32: bool = False,
                    labels: Sequence[str] | None = None) -> None:
        """std_msgs/Float64MultiArray (Float32MultiArray with ``float32=True``), one dimension.
        ``labels`` go into ``layout.dim[0].label`` joined by ',' (read back as VectorMsg.names)."""
        dtype, name = (np.float32, "std_msgs/msg/Float32MultiArray") if float32 else (np.float64, "std_msgs/msg/Float64MultiArray")
        data = np.asarray(values, dtype=dtype).reshape(-1)
        Dim = self._t("std_msgs/msg/MultiArrayDimension")
        layout = self._t("std_msgs/msg/MultiArrayLayout")(
            dim=[Dim(label=",".join(labels) if labels else "", size=len(data), stride=len(data))], data_offset=0)
        self.write(topic, t_ns, self._t(name)(layout=layout, data=data))

    def string(self, topic: str, t_ns: int, text: str) -> None:
        """std_msgs/String."""
        self.write(topic, t_ns, self._t("std_msgs/msg/String")(data=text))

    # -- audio_common_msgs -----------------------------------------------------------------------
    def audio(self, topic: str, t_ns: int, samples: np.ndarray) -> None:
        """audio_common_msgs/AudioData: int16 PCM samples ([S] or [S, C] interleaved), little endian."""
        data = np.ascontiguousarray(samples, dtype="<i2").reshape(-1).view(np.uint8)
        self.write(topic, t_ns, self._t("audio_common_msgs/msg/AudioData")(data=data))

    def audio_info(self, topic: str, t_ns: int, sample_rate: int, channels: int = 1,
                   sample_format: str = "S16LE", coding_format: str = "wave") -> None:
        """audio_common_msgs/AudioInfo (publish once, before the AudioData stream; latched in ROS)."""
        self.write(topic, t_ns, self._t("audio_common_msgs/msg/AudioInfo")(
            channels=int(channels), sample_rate=int(sample_rate), sample_format=sample_format,
            bitrate=int(sample_rate) * int(channels) * 16, coding_format=coding_format))


def _default_encoding(pixels: np.ndarray) -> str:
    if pixels.ndim == 3 and pixels.dtype == np.uint8:
        return {3: "rgb8", 4: "rgba8", 1: "mono8"}[pixels.shape[2]]
    if pixels.ndim == 2:
        return {np.dtype(np.uint8): "mono8", np.dtype(np.uint16): "16UC1", np.dtype(np.float32): "32FC1"}[pixels.dtype]
    raise ValueError(f"no default encoding for an image of shape {pixels.shape} and dtype {pixels.dtype}")


def encode_image(image: np.ndarray, format: str = "jpeg", quality: int = 90) -> bytes:
    """Encode [H, W, 3] uint8 RGB (or [H, W] mono) as JPEG/PNG bytes with OpenCV (which wants BGR)."""
    import cv2

    img = image[..., ::-1] if image.ndim == 3 and image.shape[2] == 3 else image
    ext = ".jpg" if format.lower() in ("jpeg", "jpg") else "." + format.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(img), params)
    if not ok:
        raise ValueError(f"{format} encoding failed")
    return buf.tobytes()
