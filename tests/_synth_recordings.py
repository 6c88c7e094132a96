"""Tiny synthetic recordings in every format the readers accept, written with the real writers.

* ROS 2 MCAP: :class:`Ros2McapWriter` (the project's writer, as ``ros2 bag record -s mcap``);
* ROS 2 bag folders: the same typed helpers routed into ``rosbags.rosbag2.Writer`` (sqlite3 / mcap);
* ROS 1 bags: ``rosbags.rosbag1.Writer`` with Noetic types (none / bz2 / lz4 chunks);
* Foxglove protobuf MCAP: ``mcap_protobuf.writer.Writer`` + ``foxglove_schemas_protobuf``;
* JSON MCAP: ``mcap.writer.Writer`` with ``jsonschema`` schemas (bytes as base64, like Foxglove);
* the plain episode folder of ``docs/formats.md``.

Each writer returns the values it wrote so tests compare the normalised output against them.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np

from any2policy.data.writers.ros2_mcap import Ros2McapWriter, encode_image

T0 = 1_700_000_000_000_000_000  # a realistic epoch time (2023-11-14), ns
RNG = np.random.default_rng(7)
RGB = RNG.integers(0, 256, (6, 8, 3), dtype=np.uint8)           # [H, W, 3]
DEPTH_MM = RNG.integers(300, 3000, (6, 8), dtype=np.uint16)     # [H, W] millimetres
K = np.array([[50.0, 0, 4.0], [0, 50.0, 3.0], [0, 0, 1]])
JOINTS = ["j1", "j2", "j3"]
AUDIO = (np.sin(np.arange(1600) / 8.0) * 8000).astype(np.int16)  # 0.1 s at 16 kHz


def smooth_rgb(h: int = 32, w: int = 32) -> np.ndarray:
    """A smooth gradient image: lossy codecs keep it close (random noise would not survive JPEG)."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), (x + y) * 255 // (h + w - 2)], -1).astype(np.uint8)


def cloud(n: int = 12, nan_every: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xyz [n, 3] float32 with NaN rows every `nan_every`, rgb [n, 3] uint8, intensity [n] float32."""
    xyz = RNG.normal(size=(n, 3)).astype(np.float32)
    xyz[::nan_every] = np.nan
    return xyz, RNG.integers(0, 256, (n, 3), dtype=np.uint8), RNG.random(n).astype(np.float32)


def padded_pointcloud2(w: Ros2McapWriter, topic: str, t_ns: int, xyz, intensity, *, bigendian: bool,
                       height: int, width: int, row_pad: int = 8):
    """A PointCloud2 the writer would not produce: padding between fields, a float64 field, padded rows,
    optional big-endian, organised (height x width). Layout: x,y,z f32 @0,4,8, pad, intensity f64 @16,
    ring u16 @24, point_step 32."""
    o = ">" if bigendian else "<"
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                   "formats": [o + "f4", o + "f4", o + "f4", o + "f8", o + "u2"],
                   "offsets": [0, 4, 8, 16, 24], "itemsize": 32})
    rec = np.zeros(height * width, dt)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["intensity"], rec["ring"] = intensity, np.arange(height * width) // width
    rows = rec.view(np.uint8).reshape(height, width * 32)
    rows = np.concatenate([rows, np.full((height, row_pad), 0xAB, np.uint8)], axis=1)
    PF = w.typestore.types["sensor_msgs/msg/PointField"]
    fields = [PF(name="x", offset=0, datatype=7, count=1), PF(name="y", offset=4, datatype=7, count=1),
              PF(name="z", offset=8, datatype=7, count=1), PF(name="intensity", offset=16, datatype=8, count=1),
              PF(name="ring", offset=24, datatype=4, count=1)]
    msg = w.typestore.types["sensor_msgs/msg/PointCloud2"](
        header=w.header(t_ns, "lidar"), height=height, width=width, fields=fields, is_bigendian=bigendian,
        point_step=32, row_step=width * 32 + row_pad, data=rows.reshape(-1), is_dense=False)
    w.write(topic, t_ns, msg)


def write_ros2_everything(w: Ros2McapWriter) -> dict:
    """One message of every ROS 2 type the normaliser maps, 1 ms apart. Returns what was written."""
    t = iter(range(T0, T0 + 10**9, 1_000_000))
    bgr = np.ascontiguousarray(RGB[..., ::-1])
    alpha = np.full(RGB.shape[:2] + (1,), 200, np.uint8)
    mono16 = (DEPTH_MM * 7).astype(np.uint16)
    w.image("/cam/rgb8", next(t), RGB, frame_id="cam", row_padding=5)   # step = 8*3 + 5
    w.image("/cam/bgr8", next(t), bgr, "bgr8")
    w.image("/cam/rgba8", next(t), np.concatenate([RGB, alpha], -1), "rgba8")
    w.image("/cam/bgra8", next(t), np.concatenate([bgr, alpha], -1), "bgra8")
    w.image("/cam/mono8", next(t), RGB[..., 0])
    w.image("/cam/mono16", next(t), mono16, "mono16")
    w.image("/cam/depth16", next(t), DEPTH_MM, frame_id="cam", row_padding=4)
    w.image("/cam/depth32", next(t), DEPTH_MM.astype(np.float32) / 1000)
    w.compressed_image("/cam/jpeg", next(t), smooth_rgb(), "jpeg")
    w.compressed_image("/cam/png", next(t), RGB, "png")
    w.compressed_depth("/cam/compressed_depth", next(t), DEPTH_MM)
    w.camera_info("/cam/camera_info", next(t), K, 8, 6, D=[0.1, -0.2, 0, 0, 0.01], frame_id="cam")
    xyz, rgb, inten = cloud()
    w.pointcloud2("/points", next(t), xyz, rgb, "lidar", fields={"intensity": inten}, organized_hw=(3, 4))
    pxyz, _, pint = cloud(6, nan_every=5)
    padded_pointcloud2(w, "/points_padded_le", next(t), pxyz, pint, bigendian=False, height=2, width=3)
    padded_pointcloud2(w, "/points_padded_be", next(t), pxyz, pint, bigendian=True, height=2, width=3)
    w.joint_state("/joint_states", next(t), JOINTS, [0.1, 0.2, 0.3], [1.0, 2.0, 3.0])
    w.pose("/ee_pose", next(t), [0.1, 0.2, 0.3], [0, 0, 0.70710678, 0.70710678], "world")
    w.pose("/ee_pose_bare", next(t), [1, 2, 3], [0, 0, 0, 1], stamped=False)
    w.twist("/cmd_vel", next(t), [0.5, 0, 0], [0, 0, 0.25])
    w.twist("/cmd_vel_stamped", next(t), [0.5, 0, 0], [0, 0, 0.25], "base", stamped=True)
    w.float_array("/cmd", next(t), [0.1, -0.2, 0.3, 1.0], labels=["dx", "dy", "dz", "grip"])
    w.float_array("/cmd32", next(t), [0.5, 0.25], float32=True)
    w.string("/instruction", next(t), "open the drawer")
    w.transform("/tf", next(t), "world", "cam", [1, 2, 3], [0, 0, 0, 1])
    w.audio_info("/mic/audio_info", next(t), 16000, 1)
    w.audio("/mic/audio", next(t), AUDIO)
    return {"rgb": RGB, "depth_mm": DEPTH_MM, "mono16": mono16, "cloud": (xyz, rgb, inten),
            "padded": (pxyz, pint)}


class Rosbag2Writer(Ros2McapWriter):
    """The typed helpers of :class:`Ros2McapWriter`, written into a ROS 2 bag folder by rosbags."""

    def __init__(self, path: Path, storage: str = "sqlite3"):
        super().__init__(path)
        self.storage = storage

    def open(self):
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[self.storage]
        self._bag = Writer(self.path, version=9, storage_plugin=plugin)
        self._bag.open()
        self._bag.set_custom_data("episode_task", "drawer-open")
        self._conns = {}
        return self

    def close(self):
        self._bag.close()

    def __exit__(self, *exc):
        self.close()

    def write(self, topic, t_ns, msg):
        if topic not in self._conns:
            self._conns[topic] = self._bag.add_connection(topic, msg.__msgtype__, typestore=self.typestore)
        self._bag.write(self._conns[topic], int(t_ns), self.typestore.serialize_cdr(msg, msg.__msgtype__))


def write_ros1_bag(path: Path, compression: str | None = None, n: int = 20, chunk_bytes: int = 1 << 20) -> dict:
    """A ROS 1 bag (Noetic types): 100 Hz joint states, 10 Hz rgb8 + CameraInfo (upper-case K/D), a String.
    `chunk_bytes` is the writer's chunk threshold (small values give many chunks, as a long bag has)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    hdr = lambda t, seq, frame="": Header(seq=seq, stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id=frame)
    w = Writer(path)
    w.chunk_threshold = chunk_bytes
    if compression:
        w.set_compression({"bz2": Writer.CompressionFormat.BZ2, "lz4": Writer.CompressionFormat.LZ4}[compression])
    w.open()
    c_js = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
    c_img = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=ts)
    c_info = w.add_connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
    c_txt = w.add_connection("/instruction", "std_msgs/msg/String", typestore=ts)
    positions = []
    w.write(c_txt, T0, ts.serialize_ros1(T["std_msgs/msg/String"](data="pick the cube"), "std_msgs/msg/String"))
    for i in range(n):
        t = T0 + i * 10_000_000
        pos = np.array([0.01 * i, -0.02 * i, 0.5])
        positions.append(pos)
        js = T["sensor_msgs/msg/JointState"](header=hdr(t, i), name=JOINTS, position=pos,
                                             velocity=np.zeros(3), effort=np.ones(3))
        w.write(c_js, t, ts.serialize_ros1(js, "sensor_msgs/msg/JointState"))
        if i % 10 == 0:
            img = T["sensor_msgs/msg/Image"](header=hdr(t, i, "cam"), height=6, width=8, encoding="rgb8",
                                             is_bigendian=0, step=24, data=RGB.reshape(-1))
            w.write(c_img, t, ts.serialize_ros1(img, "sensor_msgs/msg/Image"))
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            info = T["sensor_msgs/msg/CameraInfo"](header=hdr(t, i, "cam"), height=6, width=8,
                                                   distortion_model="plumb_bob", D=np.zeros(5), K=K.reshape(-1),
                                                   R=np.eye(3).reshape(-1), P=np.zeros(12), binning_x=0,
                                                   binning_y=0, roi=roi)
            w.write(c_info, t, ts.serialize_ros1(info, "sensor_msgs/msg/CameraInfo"))
    w.close()
    return {"positions": np.stack(positions)}


# Encoders writing what Foxglove's CompressedVideo expects: no B-frames, one frame per packet.
VIDEO_ENCODERS = {
    "h264": ("libx264", {"bf": "0", "tune": "zerolatency", "preset": "ultrafast", "g": "10", "crf": "12"}),
    "h265": ("libx265", {"x265-params": "bframes=0:log-level=none", "preset": "ultrafast", "crf": "12"}),
    "av1": ("libsvtav1", {"preset": "12", "crf": "20"}),
}


def encode_video(fmt: str, n: int = 5, size: int = 32) -> tuple[list[np.ndarray], list[bytes]]:
    """n moving gradient frames [size, size, 3] and their packets (Annex B / low-overhead OBUs)."""
    from fractions import Fraction

    import av

    codec, options = VIDEO_ENCODERS[fmt]
    enc = av.CodecContext.create(codec, "w")
    enc.width = enc.height = size
    enc.pix_fmt, enc.time_base, enc.options = "yuv420p", Fraction(1, 30), options
    frames = [np.roll(smooth_rgb(size, size), 3 * i, axis=1) for i in range(n)]
    packets = []
    for i, f in enumerate(frames):
        vf = av.VideoFrame.from_ndarray(f, format="rgb24")
        vf.pts = i
        packets += [bytes(p) for p in enc.encode(vf)]
    packets += [bytes(p) for p in enc.encode(None)]
    assert len(packets) == n, (fmt, len(packets))
    return frames, packets


def write_foxglove_video(path: Path, fmt: str, n: int = 5) -> list[np.ndarray]:
    """Only a foxglove.CompressedVideo topic in `fmt`; returns the frames that were encoded."""
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    frames, packets = encode_video(fmt, n, size=64)
    with open(path, "wb") as f, Writer(f) as w:
        for i, pkt in enumerate(packets):
            t = T0 + i * 33_000_000
            w.write_message("/video", CompressedVideo(timestamp=Timestamp(seconds=t // 10**9, nanos=t % 10**9),
                                                      frame_id="cam", format=fmt, data=pkt), log_time=t, publish_time=t)
    return frames


def write_foxglove_protobuf(path: Path, n_video: int = 5) -> dict:
    """Foxglove well-known schemas in protobuf: RawImage, CompressedImage, CompressedVideo (h264),
    PointCloud, CameraCalibration, RawAudio, FrameTransform."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.RawAudio_pb2 import RawAudio
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    def ts(t):
        return Timestamp(seconds=t // 10**9, nanos=t % 10**9)

    frames, packets = encode_video("h264", n_video)

    xyz = RNG.normal(size=(10, 3)).astype(np.float32)
    rgba = RNG.integers(0, 256, (10, 4), dtype=np.uint8)
    rec = np.zeros(10, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                 ("blue", "u1"), ("alpha", "u1")]))
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["red"], rec["green"], rec["blue"], rec["alpha"] = rgba.T
    F = PackedElementField
    fields = [F(name="x", offset=0, type=F.FLOAT32), F(name="y", offset=4, type=F.FLOAT32),
              F(name="z", offset=8, type=F.FLOAT32), F(name="red", offset=12, type=F.UINT8),
              F(name="green", offset=13, type=F.UINT8), F(name="blue", offset=14, type=F.UINT8),
              F(name="alpha", offset=15, type=F.UINT8)]
    with open(path, "wb") as f, Writer(f) as w:
        t = T0
        w.write_message("/cam/raw", RawImage(timestamp=ts(t), frame_id="cam", width=8, height=6, encoding="rgb8",
                                             step=24, data=RGB.tobytes()), log_time=t, publish_time=t)
        w.write_message("/cam/depth", RawImage(timestamp=ts(t), frame_id="cam", width=8, height=6, encoding="16UC1",
                                               step=16, data=DEPTH_MM.astype("<u2").tobytes()), log_time=t, publish_time=t)
        w.write_message("/cam/jpeg", CompressedImage(timestamp=ts(t), frame_id="cam", format="jpeg",
                                                     data=encode_image(smooth_rgb())), log_time=t, publish_time=t)
        w.write_message("/cam/calibration", CameraCalibration(timestamp=ts(t), frame_id="cam", width=8, height=6,
                                                              distortion_model="plumb_bob", D=[0.0] * 5,
                                                              K=K.reshape(-1).tolist(), R=np.eye(3).reshape(-1).tolist(),
                                                              P=[0.0] * 12), log_time=t, publish_time=t)
        w.write_message("/points", PointCloud(timestamp=ts(t), frame_id="lidar", point_stride=16, fields=fields,
                                              data=rec.tobytes()), log_time=t, publish_time=t)
        w.write_message("/mic", RawAudio(timestamp=ts(t), data=AUDIO.astype("<i2").tobytes(), format="pcm-s16",
                                         sample_rate=16000, number_of_channels=1), log_time=t, publish_time=t)
        w.write_message("/tf", FrameTransform(timestamp=ts(t), parent_frame_id="world", child_frame_id="cam"),
                        log_time=t, publish_time=t)
        for i, pkt in enumerate(packets):
            tv = T0 + (i + 1) * 33_000_000
            w.write_message("/cam/video", CompressedVideo(timestamp=ts(tv), frame_id="cam", format="h264", data=pkt),
                            log_time=tv, publish_time=tv)
    return {"video_frames": frames, "xyz": xyz, "rgba": rgba}


def write_json_mcap(path: Path, unknown_encoding: bool = True) -> None:
    """Foxglove JSON: RawImage (base64 data) and FrameTransform; plus a channel in an encoding nobody decodes."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        raw = w.register_schema("foxglove.RawImage", "jsonschema", b'{"type": "object"}')
        tf = w.register_schema("foxglove.FrameTransform", "jsonschema", b'{"type": "object"}')
        c_raw = w.register_channel("/cam", "json", raw)
        c_tf = w.register_channel("/tf", "json", tf)
        msg = {"timestamp": {"sec": T0 // 10**9, "nsec": 5}, "frame_id": "cam", "width": 8, "height": 6,
               "encoding": "bgr8", "step": 24, "data": base64.b64encode(RGB[..., ::-1].tobytes()).decode()}
        w.add_message(c_raw, log_time=T0, data=json.dumps(msg).encode(), publish_time=T0)
        tfm = {"timestamp": {"sec": 0, "nsec": 0}, "parent_frame_id": "world", "child_frame_id": "cam",
               "translation": {"x": 1, "y": 2, "z": 3}, "rotation": {"x": 0, "y": 0, "z": 0, "w": 1}}
        w.add_message(c_tf, log_time=T0 + 1, data=json.dumps(tfm).encode(), publish_time=T0 + 1)
        if unknown_encoding:
            s = w.register_schema("my.Packet", "flatbuffer", b"\x00\x01")
            c = w.register_channel("/packets", "flatbuffer", s)
            w.add_message(c, log_time=T0 + 2, data=b"\x01\x02\x03", publish_time=T0 + 2)
        w.finish()


def write_folder(path: Path, n: int = 4, video: bool = True) -> dict:
    """An episode folder (docs/formats.md): PNG frames, an mp4 camera, depth + camera_info, audio, state
    jsonl, action csv, instruction."""
    import cv2
    import soundfile as sf
    import yaml

    path.mkdir(parents=True)
    times = [T0 + i * 50_000_000 for i in range(n)]  # 20 Hz
    (path / "cam_front").mkdir()
    (path / "depth_front").mkdir()
    for i, t in enumerate(times):
        cv2.imwrite(str(path / "cam_front" / f"{i:06d}_{t}.png"), np.roll(RGB, i, axis=1)[..., ::-1])
        cv2.imwrite(str(path / "depth_front" / f"{i:06d}_{t}.png"), DEPTH_MM + i)
    info = {"width": 8, "height": 6, "K": K.reshape(-1).tolist(), "D": [0.0] * 5, "distortion_model": "plumb_bob"}
    (path / "depth_front" / "camera_info.yaml").write_text(yaml.safe_dump(info))
    if video:
        import av

        with av.open(str(path / "cam_wrist.mp4"), "w") as c:
            s = c.add_stream("libx264", rate=20)
            s.width, s.height, s.pix_fmt = 32, 32, "yuv420p"
            s.options = {"crf": "0", "bf": "0"}
            for i in range(n):
                for p in s.encode(av.VideoFrame.from_ndarray(np.roll(smooth_rgb(), 2 * i, axis=0), format="rgb24")):
                    c.mux(p)
            for p in s.encode(None):
                c.mux(p)
        (path / "cam_wrist.timestamps.csv").write_text("t_ns\n" + "".join(f"{t}\n" for t in times))
    with open(path / "state.jsonl", "w") as f:
        for i, t in enumerate(times):
            f.write(json.dumps({"t_ns": t, "name": JOINTS, "position": [0.1 * i, 0.2, 0.3]}) + "\n")
    with open(path / "action.csv", "w") as f:
        f.write("t_ns,dx,dy,grip\n")
        for i, t in enumerate(reversed(times)):  # written out of order on purpose
            f.write(f"{t},{0.01 * (n - 1 - i)},0.0,1.0\n")
    sf.write(str(path / "audio.wav"), AUDIO.repeat(3), 16000, subtype="PCM_16")
    (path / "instruction.txt").write_text("pick up the red cube\n")
    (path / "meta.yaml").write_text(yaml.safe_dump({"metadata": {"task": "pick", "seed": 3}}))
    return {"times": times}


# -- messages of types the normaliser has no mapping for (numeric fields -> state) -----------------------
TURTLE_POSE_MSG = "float32 x\nfloat32 y\nfloat32 theta\n\nfloat32 linear_velocity\nfloat32 angular_velocity\n"
TURTLE_NAMES = ["x", "y", "theta", "linear_velocity", "angular_velocity"]


def turtle_pose(t_s: float) -> np.ndarray:
    """The turtle's pose at `t_s` seconds after the start: linear in time, so interpolation is exact."""
    return np.array([5.5 + 0.5 * t_s, 5.5 - 0.25 * t_s, 0.1 * t_s, 0.5, 0.1])


def write_turtlesim_bag(path: Path, seconds: float = 2.0, pose_hz: float = 62.5, cmd_hz: float = 10.0,
                        compression: str | None = None, chunk_bytes: int = 1 << 20, turtles: int = 1) -> dict:
    """A ROS 1 bag as `rosbag record` of turtlesim teleop writes it: ``turtlesim/Pose`` (a custom type,
    no header) on /turtle1/pose, ``geometry_msgs/Twist`` on /turtle1/cmd_vel, a rosgraph_msgs/Log on /rosout
    (and /turtle2/..., ... for `turtles` > 1: turtle k's pose is turtle 1's + k - 1, its command k times)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(TURTLE_POSE_MSG, "turtlesim/msg/Pose"))
    T = ts.types
    w = Writer(path)
    w.chunk_threshold = chunk_bytes
    if compression:
        w.set_compression({"bz2": Writer.CompressionFormat.BZ2, "lz4": Writer.CompressionFormat.LZ4}[compression])
    w.open()
    c_pose = [w.add_connection(f"/turtle{k}/pose", "turtlesim/msg/Pose", typestore=ts) for k in range(1, turtles + 1)]
    c_cmd = [w.add_connection(f"/turtle{k}/cmd_vel", "geometry_msgs/msg/Twist", typestore=ts) for k in range(1, turtles + 1)]
    c_log = w.add_connection("/rosout", "rosgraph_msgs/msg/Log", typestore=ts)
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    log = T["rosgraph_msgs/msg/Log"](header=Header(seq=0, stamp=Time(sec=T0 // 10**9, nanosec=0), frame_id=""),
                                     level=2, name="/teleop_turtle", msg="Reading from keyboard", file="teleop.cpp",
                                     function="main", line=42, topics=["/turtle1/cmd_vel"])
    w.write(c_log, T0, ts.serialize_ros1(log, "rosgraph_msgs/msg/Log"))
    events = [(T0 + round(i * 1e9 / pose_hz), "pose") for i in range(round(seconds * pose_hz))]
    events += [(T0 + round(i * 1e9 / cmd_hz) + 1_000_000, "cmd") for i in range(round(seconds * cmd_hz))]
    V3 = T["geometry_msgs/msg/Vector3"]
    for t, kind in sorted(events):
        for k in range(turtles):
            if kind == "pose":
                p = (turtle_pose((t - T0) / 1e9) + k).astype(np.float32)
                msg = T["turtlesim/msg/Pose"](x=p[0], y=p[1], theta=p[2], linear_velocity=p[3], angular_velocity=p[4])
                w.write(c_pose[k], t, ts.serialize_ros1(msg, "turtlesim/msg/Pose"))
            else:
                tw = T["geometry_msgs/msg/Twist"](linear=V3(x=0.5 * (k + 1), y=0.0, z=0.0),
                                                  angular=V3(x=0.0, y=0.0, z=0.1 * (k + 1)))
                w.write(c_cmd[k], t, ts.serialize_ros1(tw, "geometry_msgs/msg/Twist"))
    w.close()
    return {"pose_times": [t for t, k in sorted(events) if k == "pose"]}


ARM_STATE_MSG = """std_msgs/Header header
geometry_msgs/Point tip
float64[3] joint_temps
bool gripper_closed
string mode
uint8[] blob
int32 error_code
float64[36] tip_covariance
"""
ARM_NAMES = ["tip.x", "tip.y", "tip.z", "joint_temps.0", "joint_temps.1", "joint_temps.2", "gripper_closed",
             "error_code"]


def arm_state(i: int) -> np.ndarray:
    """The values of ARM_NAMES in the i-th custom ArmState message."""
    return np.array([0.1 * i, 0.2, -0.05 * i, 30.0 + i, 31.0, 32.0, float(i % 2), 0.0])


def write_custom_ros2_mcap(path: Path, n: int = 30, hz: float = 30.0, stamp_offset_ns: int = 2_000_000) -> dict:
    """A ROS 2 MCAP with a custom ``my_robot_msgs/msg/ArmState`` (header, nested Point, a fixed array, a
    bool, a string, a byte blob, an int, a covariance) on /arm/state, and a Twist on /cmd_vel."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)  # its own store: the shared one must not learn this type
    ts.register(get_types_from_msg(ARM_STATE_MSG, "my_robot_msgs/msg/ArmState"))
    times = [T0 + round(i * 1e9 / hz) for i in range(n)]
    with Ros2McapWriter(path) as w:
        w.typestore = ts
        Point = ts.types["geometry_msgs/msg/Point"]
        for i, t in enumerate(times):
            v = arm_state(i)
            msg = ts.types["my_robot_msgs/msg/ArmState"](
                header=w.header(t, "base", header_stamp_ns=t - stamp_offset_ns), tip=Point(x=v[0], y=v[1], z=v[2]),
                joint_temps=v[3:6].copy(), gripper_closed=bool(v[6]), mode="teleop",
                blob=np.arange(100, dtype=np.uint8), error_code=0, tip_covariance=np.eye(6).reshape(-1))
            w.write("/arm/state", t, msg)
            w.twist("/cmd_vel", t + 1_000_000, [0.1 * i, 0, 0], [0, 0, 0])
    return {"times": times, "stamps": [t - stamp_offset_ns for t in times]}


def write_numeric_protobuf_mcap(path: Path, n: int = 20, hz: float = 10.0) -> list[tuple[float, float, float]]:
    """foxglove.LocationFix (protobuf; no mapping of its own) on /gps. Returns (lat, lon, alt) per message."""
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    out = []
    with open(path, "wb") as f, Writer(f) as w:
        for i in range(n):
            t = T0 + round(i * 1e9 / hz)
            fix = (48.1 + 1e-4 * i, 11.5 - 2e-4 * i, 520.0 + i)
            out.append(fix)
            w.write_message("/gps", LocationFix(timestamp=Timestamp(seconds=t // 10**9, nanos=t % 10**9), frame_id="gps",
                                                latitude=fix[0], longitude=fix[1], altitude=fix[2],
                                                position_covariance=[1.0] * 9, position_covariance_type=2),
                            log_time=t, publish_time=t)
    return out


def write_numeric_json_mcap(path: Path, n: int = 20, hz: float = 10.0) -> list[dict]:
    """A JSON channel of an unknown schema ``my.Battery`` (nested object, list, bool, string) on /battery."""
    from mcap.writer import Writer

    msgs = []
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        sid = w.register_schema("my.Battery", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/battery", "json", sid)
        for i in range(n):
            t = T0 + round(i * 1e9 / hz)
            m = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "voltage": 12.0 - 0.01 * i,
                 "cells": [3.0, 3.01, 3.02, 2.99 - 0.001 * i], "ok": True, "label": "main",
                 "pack": {"temperature": 25.0 + 0.1 * i, "current": -1.5}}
            msgs.append(m)
            w.add_message(cid, log_time=t, data=json.dumps(m).encode(), publish_time=t)
        w.finish()
    return msgs
