"""One episode as an MCAP file with Foxglove's well-known schemas, so it opens in Foxglove as-is.

The LeRobot dataset is what trains; this file is what a person looks at: the same aligned frames
(cameras, depth, point cloud, state, action, instruction text and speech) on the episode's own time
line, in the viewer roboticists already use. Topics, one per feature:

| feature                              | topic                                  | schema                          |
|--------------------------------------|----------------------------------------|---------------------------------|
| ``observation.images.<cam>``         | ``/observation/images/<cam>``          | ``foxglove.CompressedImage`` jpeg (or ``CompressedVideo`` h264) |
| ``observation.images.<cam>_depth``   | ``/observation/images/<cam>_depth``    | ``foxglove.RawImage`` 16UC1 (mm)|
| camera intrinsics                    | ``/observation/images/<cam>/calibration`` | ``foxglove.CameraCalibration`` |
| ``observation.pointcloud`` (+ mask)  | ``/observation/pointcloud``            | ``foxglove.PointCloud`` x,y,z f32 (+ r,g,b,a u8) |
| ``observation.state``                | ``/observation/state`` (+ ``/joint_states``) | JSON ``any2policy.Vector`` (+ ``foxglove.JointStates``) |
| ``action`` and other vectors         | ``/action``                            | JSON ``any2policy.Vector``      |
| ``instruction.text`` (on change)     | ``/instruction/text``                  | JSON ``any2policy.Text``        |
| episode audio (spoken instruction)   | ``/instruction/audio``                 | ``foxglove.RawAudio`` pcm-s16   |
| known transforms                     | ``/tf``                                | ``foxglove.FrameTransform``     |

Frame k is logged at ``t0_ns + round(k * 1e9 / fps)``; the episode's task, source and recording
metadata go into an MCAP metadata record ``episode``. Chunks are zstd-compressed and indexed; the
file is written to a temporary sibling and renamed, so a kill never leaves a half file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from any2policy.common.errors import ConfigError, DataError
from any2policy.common.io import atomic_path
from any2policy.common.log import get_logger, quiet_libav
from any2policy.data.episode import AlignedEpisode

log = get_logger(__name__)

IMAGE_FORMATS = ("jpeg", "h264")
COMPRESSIONS = ("zstd", "lz4", "none")

VECTOR_SCHEMA = {
    "title": "any2policy.Vector", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_index": {"type": "integer"},
        "values": {"type": "array", "items": {"type": "number"}},
        "names": {"type": "array", "items": {"type": "string"}},
    },
}
TEXT_SCHEMA = {
    "title": "any2policy.Text", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_index": {"type": "integer"},
        "text": {"type": "string"},
    },
}


@dataclass
class McapEpisodeConfig:
    """How the episode MCAP encodes its streams."""

    image_format: str = "jpeg"            # "jpeg" (CompressedImage) | "h264" (CompressedVideo, smaller)
    jpeg_quality: int = 90                # JPEG quality 1..100
    h264_crf: int = 23                    # H.264 constant rate factor (lower = better)
    keyframe_interval_s: float = 1.0      # h264: seconds between keyframes (seek granularity in Foxglove)
    audio_chunk_s: float = 0.1            # RawAudio message length; Foxglove plays messages back to back
    chunk_size: int = 1 << 20             # MCAP chunk size in bytes (1 MiB measured fastest with zstd)
    compression: str = "zstd"             # chunk compression: "zstd" | "lz4" (faster, larger) | "none"
    pointcloud_frame: str | None = None   # frame_id of the cloud; None = its depth camera's frame
    pointcloud_depth: str | None = None   # the depth feature the cloud is made from (None: the first one)

    def __post_init__(self) -> None:
        if self.image_format not in IMAGE_FORMATS:
            raise ConfigError(f"mcap image_format must be one of {IMAGE_FORMATS}, got {self.image_format!r}")
        if self.compression not in COMPRESSIONS:
            raise ConfigError(f"mcap compression must be one of {COMPRESSIONS}, got {self.compression!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"mcap jpeg_quality must be in 1..100, got {self.jpeg_quality}")


def topic_of(feature: str) -> str:
    """``observation.images.scene`` -> ``/observation/images/scene``."""
    return "/" + feature.replace(".", "/")


def _stamp(t_ns: int):
    from google.protobuf.timestamp_pb2 import Timestamp

    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _json_stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


class _Channels:
    """Registers schemas/channels lazily on an ``mcap.writer.Writer``; protobuf and JSON side by side."""

    def __init__(self, writer):
        self.writer = writer
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                 message_encoding: str) -> int:
        if topic not in self.channels:
            if schema_name not in self.schemas:
                self.schemas[schema_name] = self.writer.register_schema(schema_name, schema_encoding, schema_data)
            self.channels[topic] = self.writer.register_channel(topic, message_encoding, self.schemas[schema_name])
        return self.channels[topic]

    def proto(self, topic: str, msg, t_ns: int) -> None:
        from mcap_protobuf.schema import build_file_descriptor_set

        name = type(msg).DESCRIPTOR.full_name
        cid = self.channels.get(topic)
        if cid is None:
            data = build_file_descriptor_set(type(msg)).SerializeToString()
            cid = self._channel(topic, name, "protobuf", data, "protobuf")
        self.writer.add_message(cid, log_time=t_ns, publish_time=t_ns, data=msg.SerializeToString())

    def json(self, topic: str, schema: dict, obj: dict, t_ns: int) -> None:
        cid = self.channels.get(topic)
        if cid is None:
            cid = self._channel(topic, schema["title"], "jsonschema", json.dumps(schema).encode(), "json")
        self.writer.add_message(cid, log_time=t_ns, publish_time=t_ns,
                                data=json.dumps(obj, separators=(",", ":")).encode())


class _H264Stream:
    """Annex-B H.264 for ``foxglove.CompressedVideo``: no B-frames, one packet per frame, SPS/PPS on keyframes."""

    def __init__(self, width: int, height: int, fps: float, cfg: McapEpisodeConfig):
        import av

        quiet_libav()
        self.codec = av.CodecContext.create("libx264", "w")
        self.codec.width, self.codec.height = width + width % 2, height + height % 2  # yuv420p: even sizes
        self.codec.pix_fmt = "yuv420p"
        rate = Fraction(fps).limit_denominator(1000)
        self.codec.framerate = rate
        self.codec.time_base = 1 / rate
        gop = max(1, round(cfg.keyframe_interval_s * fps))
        # zerolatency = no lookahead/frame threads: every frame comes out as its own packet at once;
        # repeat-headers puts SPS/PPS before each keyframe so Foxglove can start decoding at any seek.
        self.codec.options = {"bf": "0", "tune": "zerolatency", "preset": "veryfast", "crf": str(cfg.h264_crf),
                              "g": str(gop), "x264-params": "repeat-headers=1:log-level=error"}
        self.pad = (height % 2, width % 2)
        self.k = 0

    def encode(self, img: np.ndarray) -> bytes:
        import av

        if any(self.pad):
            img = np.pad(img, ((0, self.pad[0]), (0, self.pad[1]), (0, 0)), mode="edge")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24").reformat(format="yuv420p")
        frame.pts = self.k
        self.k += 1
        packets = self.codec.encode(frame)
        if len(packets) != 1:
            raise DataError(f"h264 encoder returned {len(packets)} packets for frame {self.k - 1}, expected 1")
        return bytes(packets[0])


def _jpeg(img: np.ndarray, quality: int) -> bytes:
    import cv2

    bgr = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)  # ~10x cheaper than a reversed copy
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise DataError("JPEG encoding failed")
    return buf.tobytes()


def _calibration(camera_info, frame_id: str, t_ns: int):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    K = np.asarray(camera_info.K, dtype=np.float64).reshape(3, 3)
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(timestamp=_stamp(t_ns), frame_id=frame_id, width=int(camera_info.width),
                             height=int(camera_info.height),
                             distortion_model=camera_info.distortion_model or "plumb_bob",
                             D=[float(x) for x in np.asarray(camera_info.D).ravel()],
                             K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())


def _pointcloud(points: np.ndarray, mask: np.ndarray | None, frame_id: str, t_ns: int):
    """``[N, 6]`` xyz + rgb01 or ``[N, 3]`` xyz (masked rows only) -> foxglove.PointCloud: x, y, z f32, then
    r, g, b, a u8 when the cloud has colour (16-byte stride; 12 without colour, so Foxglove colours by axis)."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    pts = points if mask is None else points[np.asarray(mask, bool)]
    coloured = pts.shape[1] >= 6
    layout = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if coloured:
        layout += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
    packed = np.zeros(len(pts), dtype=layout)
    packed["x"], packed["y"], packed["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if coloured:
        rgb = np.clip(np.round(pts[:, 3:6] * 255), 0, 255).astype(np.uint8)
        packed["red"], packed["green"], packed["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        packed["alpha"] = 255
    F, U8 = PackedElementField.FLOAT32, PackedElementField.UINT8
    fields = [PackedElementField(name=n, offset=o, type=t) for n, o, t in
              (("x", 0, F), ("y", 4, F), ("z", 8, F), ("red", 12, U8), ("green", 13, U8), ("blue", 14, U8),
               ("alpha", 15, U8))[:7 if coloured else 3]]
    return PointCloud(timestamp=_stamp(t_ns), frame_id=frame_id, point_stride=packed.itemsize, fields=fields,
                      data=packed.tobytes())


def _frame_id(episode: AlignedEpisode, feature: str) -> str:
    info = episode.camera_info.get(feature)
    if info is not None and info.frame_id:
        return info.frame_id
    return feature.rsplit(".", 1)[-1]


def _cloud_source_frame(episode: AlignedEpisode, cfg: McapEpisodeConfig, depths: list[str]) -> str:
    """The frame the cloud's points are in: the depth camera it was made from (the named one: with two
    depth cameras the first one's frame was used), else the native PointCloud2's header frame (it was
    labelled with a depth camera's, or "camera"), else the first depth camera's."""
    if cfg.pointcloud_depth in depths:
        return _frame_id(episode, cfg.pointcloud_depth)
    if episode.pointcloud_frame:
        return episode.pointcloud_frame
    return _frame_id(episode, depths[0]) if depths else "camera"


def _transforms(episode: AlignedEpisode) -> list[dict]:
    """Static transforms the recording metadata carries: ``metadata["transforms"]`` =
    ``[{parent, child, translation [3], rotation_xyzw [4]}]`` (e.g. a camera's extrinsics)."""
    out = []
    for i, tf in enumerate(episode.metadata.get("transforms", []) or []):
        try:
            out.append({"parent": str(tf["parent"]), "child": str(tf["child"]),
                        "translation": [float(x) for x in tf["translation"]][:3],
                        "rotation_xyzw": [float(x) for x in tf["rotation_xyzw"]][:4]})
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"episode metadata transforms[{i}] is malformed ({e})", file=str(episode.source)) from None
    return out


def write_episode_mcap(path: str | Path, episode: AlignedEpisode, cfg: McapEpisodeConfig | None = None) -> dict:
    """Write `episode` to `path` (atomically). Returns ``{topic: message count}``.

    Per-frame arrays may be numpy arrays or the aligner's ``SpillArray`` (read one frame at a time).
    """
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.JointState_pb2 import JointState
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.RawAudio_pb2 import RawAudio
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from mcap.writer import CompressionType, Writer

    cfg = cfg or McapEpisodeConfig()
    path = Path(path)
    T = episode.num_frames
    if T == 0:
        raise DataError("episode has no frames; nothing to write", file=str(episode.source))
    times = [episode.t0_ns + round(k * 1e9 / episode.fps) for k in range(T)]

    images, depths, vectors, cloud = [], [], [], None
    for key, arr in episode.frames.items():
        if len(arr) != T:
            raise DataError(f"feature {key} has {len(arr)} frames, the episode has {T}", file=str(episode.source))
        if key.endswith("_mask"):
            continue
        if key == "observation.pointcloud":
            cloud = key
        elif key.startswith("observation.images.") and key.endswith("_depth"):
            depths.append(key)
        elif key.startswith("observation.images.") or (np.dtype(arr.dtype) == np.uint8 and arr.ndim == 4):
            images.append(key)
        elif arr.ndim == 2:
            vectors.append(key)
        else:
            log.debug("episode MCAP: no Foxglove mapping for feature %s %s; left out", key, tuple(arr.shape))

    counts: dict[str, int] = {}

    def count(topic: str) -> None:
        counts[topic] = counts.get(topic, 0) + 1

    cloud_frame = cfg.pointcloud_frame or _cloud_source_frame(episode, cfg, depths)
    with atomic_path(path) as tmp, open(tmp, "wb") as stream:
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}[cfg.compression]
        writer = Writer(stream, chunk_size=cfg.chunk_size, compression=compression)
        writer.start(profile="", library="any2policy")
        ch = _Channels(writer)
        meta = {"task": episode.task, "task_name": episode.task_name or "", "source": str(episode.source),
                "index_in_source": str(episode.index_in_source), "fps": repr(float(episode.fps)),
                "num_frames": str(T), "t0_ns": str(episode.t0_ns)}
        meta.update({f"metadata.{k}": v if isinstance(v, str) else json.dumps(v, default=str)
                     for k, v in episode.metadata.items()})
        writer.add_metadata("episode", meta)

        for tf in _transforms(episode):
            msg = FrameTransform(timestamp=_stamp(times[0]), parent_frame_id=tf["parent"], child_frame_id=tf["child"],
                                 translation=Vector3(x=tf["translation"][0], y=tf["translation"][1], z=tf["translation"][2]),
                                 rotation=Quaternion(x=tf["rotation_xyzw"][0], y=tf["rotation_xyzw"][1],
                                                     z=tf["rotation_xyzw"][2], w=tf["rotation_xyzw"][3]))
            ch.proto("/tf", msg, times[0])
            count("/tf")

        # The spoken instruction: consecutive RawAudio chunks from its own start stamp (or t0).
        for key, audio in episode.audio.items():
            pcm = np.asarray(audio.samples)
            pcm = pcm[:, None] if pcm.ndim == 1 else pcm
            if pcm.dtype != np.int16:
                raise DataError(f"audio {key} must be int16 PCM, got {pcm.dtype}", file=str(episode.source))
            start = audio.stamp_ns if audio.stamp_ns is not None else times[0]
            step = max(1, round(cfg.audio_chunk_s * audio.sample_rate))
            topic = "/instruction/audio" if len(episode.audio) == 1 else topic_of(key)
            for s in range(0, len(pcm), step):
                t = start + round(s * 1e9 / audio.sample_rate)
                ch.proto(topic, RawAudio(timestamp=_stamp(t), data=pcm[s:s + step].astype("<i2").tobytes(),
                                         format="pcm-s16", sample_rate=int(audio.sample_rate),
                                         number_of_channels=int(pcm.shape[1])), t)
                count(topic)

        h264 = {}
        last_text: dict[str, str] = {}
        state_names = episode.feature_names.get("observation.state", [])
        for k, t in enumerate(times):
            stamp = _stamp(t)
            for key in images:
                img = np.asarray(episode.frames[key][k])
                if img.ndim == 2:
                    img = np.repeat(img[..., None], 3, axis=2)
                frame_id = _frame_id(episode, key)
                if cfg.image_format == "jpeg":
                    msg = CompressedImage(timestamp=stamp, frame_id=frame_id, data=_jpeg(img, cfg.jpeg_quality),
                                          format="jpeg")
                else:
                    if key not in h264:
                        h264[key] = _H264Stream(img.shape[1], img.shape[0], episode.fps, cfg)
                    msg = CompressedVideo(timestamp=stamp, frame_id=frame_id, data=h264[key].encode(img), format="h264")
                ch.proto(topic_of(key), msg, t)
                count(topic_of(key))
            for key in depths:
                d = np.asarray(episode.frames[key][k], dtype=np.float32)
                d = d[..., 0] if d.ndim == 3 else d
                mm = np.clip(np.round(np.nan_to_num(d, nan=0.0) * 1000.0), 0, 65535).astype("<u2")
                ch.proto(topic_of(key), RawImage(timestamp=stamp, frame_id=_frame_id(episode, key), width=mm.shape[1],
                                                 height=mm.shape[0], encoding="16UC1", step=2 * mm.shape[1],
                                                 data=mm.tobytes()), t)
                count(topic_of(key))
            for key in images + depths:
                info = episode.camera_info.get(key)
                if info is not None:  # every frame: Foxglove uses the latest calibration at any seek
                    topic = topic_of(key) + "/calibration"
                    ch.proto(topic, _calibration(info, _frame_id(episode, key), t), t)
                    count(topic)
            if cloud is not None:
                mask_arr = episode.frames.get(cloud + "_mask")
                mask = None if mask_arr is None else np.asarray(mask_arr[k])
                ch.proto(topic_of(cloud), _pointcloud(np.asarray(episode.frames[cloud][k]), mask, cloud_frame, t), t)
                count(topic_of(cloud))
            for key in vectors:
                values = np.asarray(episode.frames[key][k], dtype=np.float64)
                names = episode.feature_names.get(key, [])
                ch.json(topic_of(key), VECTOR_SCHEMA, {"timestamp": _json_stamp(t), "frame_index": k,
                                                       "values": values.tolist(), "names": names}, t)
                count(topic_of(key))
                if key == "observation.state" and len(state_names) == len(values):
                    joints = [JointState(name=n, position=float(v)) for n, v in zip(state_names, values)]
                    ch.proto("/joint_states", JointStates(timestamp=stamp, joints=joints), t)
                    count("/joint_states")
            for key, texts in episode.texts.items():
                if len(texts) != T:
                    raise DataError(f"text feature {key} has {len(texts)} entries, the episode has {T} frames",
                                    file=str(episode.source))
                if last_text.get(key) != texts[k]:  # text is held over many frames: log changes only
                    last_text[key] = texts[k]
                    ch.json(topic_of(key), TEXT_SCHEMA, {"timestamp": _json_stamp(t), "frame_index": k,
                                                         "text": texts[k]}, t)
                    count(topic_of(key))
        writer.finish()
    return counts


class _JsonDecoderFactory:
    """mcap decoder factory for ``json`` channels (the protobuf one ignores them)."""

    def decoder_for(self, message_encoding: str, schema):
        return (lambda data: json.loads(data)) if message_encoding == "json" else None


def read_episode_mcap(path: str | Path) -> tuple[dict[str, list[tuple[int, Any]]], dict[str, str]]:
    """Decode an episode MCAP back: ``({topic: [(log_time_ns, message)]}, episode metadata)``.

    Protobuf messages come back as protobuf objects, JSON ones as dicts (for tests and tools).
    """
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out: dict[str, list[tuple[int, Any]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), _JsonDecoderFactory()])
        meta = next((dict(r.metadata) for r in reader.iter_metadata() if r.name == "episode"), {})
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out, meta
