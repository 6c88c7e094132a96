"""`any2policy recipe PATH`: a first recipe (``docs/contracts.md`` §2) made by classifying topics by type.

The user edits the result; the rules are the ones a person would apply first:

* colour images (Image, CompressedImage, CompressedVideo, RawImage) -> ``observation.images.<name>``,
  ``nearest``; depth (an Image in 16UC1/32FC1 or compressedDepth, decided by peeking at the first
  message) -> ``observation.images.<name>_depth`` with the CameraInfo topic of the same namespace;
* PointCloud2 / foxglove.PointCloud -> ``pointcloud: {from: <topic>}``; otherwise a depth camera
  with intrinsics -> ``pointcloud: {from: <depth feature>}``;
* JointState and poses -> ``observation.state``, ``interpolate``;
* command topics (Twist, Float64MultiArray, or a name with cmd/command/action) -> ``action``, ``hold``;
  without one, ``action: {from: observation.state, shift: 1}`` (next state as the target, as for
  position-controlled arms);
* String -> ``instruction.text`` (hold), audio -> ``instruction.audio``;
* any other type whose first message has numeric fields (``turtlesim/Pose``, ``sensor_msgs/Imu``, a
  custom ROS / protobuf / JSON message) -> ``observation.state`` (``action`` when the topic is named
  like a command), entries named by field path (``readers/normalize.py: numeric_fields``); logging,
  diagnostics and parameter topics are left out;
* ``fps`` = the slowest camera's rate, rounded (30 without cameras).

Before any of it the recording's bytes are checked (``rec.check()``, :mod:`.readers.integrity`): a
damaged file gets a warning naming the byte offset and the reason (stderr and the YAML), and when the
readable part holds no observation the error is that damage, not an empty recipe. A topic left out
because its first message cannot be decoded (a malformed Image, a cut JPEG) is warned about with the
decoder's own error (file, topic, time, sizes: the one an explicit recipe gives), and when that leaves
no observation, that error is raised.

``<name>`` comes from the topic: generic parts (``camera``, ``image_raw``, ``compressed``, ...) are
dropped, e.g. ``/camera/scene/image_raw`` -> ``scene``, ``/img_node/range_image`` -> ``img_node_range``.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from any2policy.common.errors import DataError, TruncatedRecording
from any2policy.data.messages import DepthMsg, ImageMsg, UnknownMsg, VectorMsg
from any2policy.data.readers import open_recording
from any2policy.data.readers.base import Recording, StreamInfo
from any2policy.data.readers.normalize import canonical_type

IMAGE_TYPES = {"sensor_msgs/Image", "sensor_msgs/CompressedImage", "foxglove.RawImage", "foxglove.CompressedImage",
               "foxglove.CompressedVideo"}
INFO_TYPES = {"sensor_msgs/CameraInfo", "foxglove.CameraCalibration"}
CLOUD_TYPES = {"sensor_msgs/PointCloud2", "foxglove.PointCloud"}
STATE_TYPES = {"sensor_msgs/JointState", "foxglove.JointStates", "geometry_msgs/Pose", "geometry_msgs/PoseStamped",
               "foxglove.PoseInFrame"}
COMMAND_TYPES = {"geometry_msgs/Twist", "geometry_msgs/TwistStamped", "std_msgs/Float64MultiArray",
                 "std_msgs/Float32MultiArray"}
TEXT_TYPES = {"std_msgs/String"}
AUDIO_TYPES = {"audio_common_msgs/AudioData", "audio_common_msgs/AudioDataStamped", "foxglove.RawAudio"}
COMMAND_WORDS = re.compile(r"(^|[/_])(cmd|command|commands|action|actions)($|[/_])")
# What is never a robot's state, whatever its fields: logging, diagnostics, parameters, clocks, bonds.
INFRA_TYPES = re.compile(r"^(rosgraph_msgs/|rcl_interfaces/|diagnostic_msgs/|lifecycle_msgs/|bond/|"
                         r"actionlib_msgs/|action_msgs/|std_msgs/(Header|Empty)$|type_description_interfaces/)")
INFRA_TOPICS = re.compile(r"(^|/)(rosout(_agg)?|parameter_events|diagnostics(_agg|_toplevel_state)?|clock|"
                          r"bond|events/.*|_action/status)$")
POSITION_TYPES = {"sensor_msgs/JointState", "foxglove.JointStates", "geometry_msgs/Pose", "geometry_msgs/PoseStamped",
                  "foxglove.PoseInFrame"}
log = logging.getLogger(__name__)
# Topic parts that name no camera, dropped tier by tier until something is left.
TRANSPORT_PARTS = {"image", "image_raw", "image_rect", "image_rect_raw", "image_color", "image_rect_color",
                   "compressed", "compresseddepth", "raw", "video", "h264", "theora"}
CAMERA_PARTS = {"camera", "cameras", "cam", "sensor", "sensors"}
CONTENT_PARTS = {"color", "rgb", "depth", "aligned_depth_to_color"}
DEFAULT_FPS = 30


@dataclass
class _Plan:
    """The recipe being built plus a comment per topic (rendered by :func:`auto_recipe_yaml`)."""

    recipe: dict
    comments: dict[str, str] = field(default_factory=dict)   # topic -> why it maps as it does
    unmapped: list[str] = field(default_factory=list)        # "topic (type): reason"
    notes: list[str] = field(default_factory=list)           # recipe-level remarks
    warnings: list[str] = field(default_factory=list)        # what a user must know (also logged)


def feature_name(topic: str) -> str:
    """A feature-friendly camera name from a topic or folder stream name."""
    parts = [p for p in re.split(r"/+", topic.strip("/")) if p]
    parts = [re.sub(r"^(cam|depth)_", "", p) for p in parts]
    parts = [re.sub(r"_(image|image_raw|image_rect|compressed|raw)$", "", p) for p in parts]
    name = "camera"
    for drop in (TRANSPORT_PARTS | CAMERA_PARTS | CONTENT_PARTS, TRANSPORT_PARTS | CAMERA_PARTS, TRANSPORT_PARTS):
        kept = [p for p in parts if p.lower() not in drop]
        if kept:
            name = "_".join(kept)
            break
    return re.sub(r"[^a-z0-9_]+", "_", name.lower()).strip("_") or "camera"


def depth_feature_name(topic: str) -> str:
    """``<camera>_depth``: the contract's suffix for depth features (``/camera/depth`` -> ``camera_depth``)."""
    base = re.sub(r"_?depth$", "", feature_name(topic)) or "camera"
    return f"{base}_depth"


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0] if "/" in topic.strip("/") else ""


def _pair_info(topic: str, infos: list[str]) -> str | None:
    """The CameraInfo topic of `topic`'s namespace (longest shared prefix); the only one if just one."""
    def shared(a: str, b: str) -> int:
        n = 0
        for x, y in zip(a.split("/"), b.split("/")):
            if x != y:
                break
            n += 1
        return n

    same_ns = [i for i in infos if _namespace(i) in (_namespace(topic), topic)]
    if same_ns:
        return max(same_ns, key=lambda i: shared(i, topic))
    return infos[0] if len(infos) == 1 else None


def _peek(rec: Recording, topic: str) -> tuple[int | None, object, DataError | None]:
    """(log time, message, None) of the first message of `topic`; (None, None, why) if it cannot be
    read: the decoder's DataError (file, topic, time, what is wrong) or the damage before it."""
    try:
        for _, t, msg in rec.messages([topic]):
            return t, msg, None
    except DataError as e:
        return None, None, e
    return None, None, DataError("no message could be read", file=str(rec.path), topic=topic)


def _is_infra(topic: str, type_name: str) -> bool:
    return bool(INFRA_TYPES.search(type_name) or INFRA_TOPICS.search(topic))


_KNOWN = IMAGE_TYPES | INFO_TYPES | CLOUD_TYPES | STATE_TYPES | COMMAND_TYPES | TEXT_TYPES | AUDIO_TYPES


def _plan(path: Path) -> _Plan:
    with open_recording(path) as rec:
        damage = rec.check()  # before anything is read: a damaged file says so, not "no topic"
        try:
            streams = rec.streams()
        except TruncatedRecording as e:
            raise (damage.error("; nothing before it is readable") if damage is not None else e) from None
        by_topic: dict[str, StreamInfo] = {}
        for s in streams:  # several channels of one topic: keep the one with the most messages
            if s.name not in by_topic or s.count > by_topic[s.name].count:
                by_topic[s.name] = s
        types = {t: canonical_type(s.type_name) for t, s in by_topic.items()}
        infos = sorted(t for t, ty in types.items() if ty in INFO_TYPES)
        # types without a mapping (neither ours nor the normaliser's): their numeric fields may be state
        generic = {t for t, ty in types.items() if ty not in _KNOWN and not _is_infra(t, ty)
                   and by_topic[t].extra.get("decodable", True) and not by_topic[t].extra.get("known_type")}
        peeked = {t: _peek(rec, t) for t, ty in types.items()
                  if (ty in IMAGE_TYPES | CLOUD_TYPES | STATE_TYPES | COMMAND_TYPES or t in generic)
                  and by_topic[t].count > 0}
        # the reader's own account after reading (it adds what it salvaged from a cut chunk)
        damage_text = (getattr(rec, "damaged", None) or damage.text()) if damage is not None else None
    first = {t: m for t, (_, m, _) in peeked.items()}
    failed = {t: e for t, (_, _, e) in peeked.items() if e is not None}
    # Header stamps far from log times (a replayed bag, a sensor on its own clock) make `time_base:
    # header` fail the skew check: use log times then.
    skews = {t: (m.stamp_ns - lt) / 1e9 for t, (lt, m, _) in peeked.items()
             if lt is not None and getattr(m, "stamp_ns", None) is not None}

    stem = re.sub(r"[^A-Za-z0-9_-]+", "-", path.stem if path.is_file() else path.name).strip("-") or "dataset"
    plan = _Plan({"name": stem, "fps": DEFAULT_FPS, "time_base": "header", "max_stamp_skew_s": 0.5,
                  "episodes": {"split": "file"}, "timestamps": "repair", "streams": {}})
    streams_out: dict = plan.recipe["streams"]
    if damage is not None:
        plan.warnings.append(f"{path}: {damage_text}; the recipe is made from what is readable before the damage")
    left_out: list[DataError] = []  # observations dropped because their first message cannot be read

    def undecodable(topic: str, s: StreamInfo) -> None:
        e = failed.get(topic)
        if isinstance(e, TruncatedRecording):
            plan.unmapped.append(f"{topic} ({s.type_name}): no message before the damage")
            left_out.append(e)
            return
        why = str(e) if e is not None else f"{path}: {topic}: the first message could not be decoded"
        plan.unmapped.append(f"{topic} ({s.type_name}): left out, its first message cannot be decoded: {why}")
        plan.warnings.append(f"auto recipe leaves {topic} ({s.type_name}) out: {why}")
        if e is not None:
            left_out.append(e)

    worst = max(skews.items(), key=lambda kv: abs(kv[1]), default=None)
    if worst is not None and abs(worst[1]) > plan.recipe["max_stamp_skew_s"]:
        plan.recipe["time_base"] = "log"
        plan.notes.append(f"time_base: log because header stamps are up to {worst[1]:+.3f} s from the log "
                          f"times ({worst[0]}): a replayed recording or a sensor on its own clock")
    cam_rates: list[float] = []
    used_names: set[str] = set()
    depth_features: list[tuple[str, str, tuple]] = []  # (feature, camera_info topic, shape)
    rgb_features: dict[str, tuple] = {}  # feature -> shape
    clouds: list[str] = []
    has_command = False
    text_done = audio_done = False

    def unique(name: str) -> str:
        base, k = name, 2
        while name in used_names:
            name, k = f"{base}_{k}", k + 1
        used_names.add(name)
        return name

    for topic in sorted(by_topic):
        s, ty = by_topic[topic], types[topic]
        if s.count == 0:
            plan.unmapped.append(f"{topic} ({s.type_name}): no messages")
            continue
        if topic in failed and (ty in IMAGE_TYPES | CLOUD_TYPES | STATE_TYPES | COMMAND_TYPES):
            if ty == "foxglove.CompressedVideo" and not isinstance(failed[topic], TruncatedRecording):
                pass  # a video stream may open on packets before its first keyframe: mapped by type
            else:
                undecodable(topic, s)
                continue
        if ty in IMAGE_TYPES:
            msg = first.get(topic)
            is_depth = isinstance(msg, DepthMsg)
            if msg is None and ty != "foxglove.CompressedVideo":
                undecodable(topic, s)
                continue
            name = unique(depth_feature_name(topic) if is_depth else feature_name(topic))
            feat = f"observation.images.{name}"
            tol = round(min(0.05, 0.5 / s.rate_hz) if s.rate_hz else 0.05, 4)
            spec = {"feature": feat, "sync": "nearest", "tolerance_s": tol}
            info = _pair_info(topic, infos)
            if info is not None:
                spec["camera_info"] = info
            streams_out[topic] = spec
            if s.rate_hz:
                cam_rates.append(s.rate_hz)
            shape = getattr(msg, "depth_m", getattr(msg, "pixels", None))
            shape = tuple(shape.shape[:2]) if shape is not None else None
            kind = (f"depth ({msg.encoding})" if is_depth
                    else f"{msg.encoding} image" if isinstance(msg, ImageMsg) else "video")
            plan.comments[topic] = f"{kind}" + (f" {shape[1]}x{shape[0]}" if shape else "") + \
                (f" @ {s.rate_hz:.1f} Hz" if s.rate_hz else "") + (f", intrinsics from {info}" if info else "")
            if is_depth:
                if info is not None:
                    depth_features.append((feat, info, shape))
                else:
                    plan.comments[topic] += "; no CameraInfo found: add camera_info for point clouds"
            else:
                rgb_features[feat] = shape
        elif ty in CLOUD_TYPES:
            clouds.append(topic)
        elif ty in STATE_TYPES and not COMMAND_WORDS.search(topic):
            streams_out[topic] = {"feature": "observation.state", "sync": "interpolate"}
            plan.comments[topic] = f"{ty} @ {s.rate_hz:.1f} Hz" if s.rate_hz else ty
        elif ty in COMMAND_TYPES or (COMMAND_WORDS.search(topic) and (ty in STATE_TYPES or ty in COMMAND_TYPES)):
            age = round(max(0.2, 2.0 / s.rate_hz), 3) if s.rate_hz else 0.2
            streams_out[topic] = {"feature": "action", "sync": "hold", "max_age_s": age}
            plan.comments[topic] = f"command stream ({ty}); held, never taken from the future"
            has_command = True
        elif ty in TEXT_TYPES:
            if text_done:
                plan.unmapped.append(f"{topic} ({s.type_name}): a second text stream (instruction.text is fed by one)")
                continue
            streams_out[topic] = {"feature": "instruction.text", "sync": "hold", "required": False}
            plan.comments[topic] = "text instruction, held until the next one"
            text_done = True
        elif ty in AUDIO_TYPES:
            if audio_done:
                plan.unmapped.append(f"{topic} ({s.type_name}): a second audio stream")
                continue
            streams_out[topic] = {"feature": "instruction.audio"}
            plan.comments[topic] = "spoken instruction: an episode-level asset, not per frame"
            audio_done = True
        elif ty in INFO_TYPES:
            continue  # paired with its camera above
        elif topic in generic:
            msg = first.get(topic)
            if topic in failed:
                e = failed[topic]
                plan.unmapped.append(f"{topic} ({s.type_name}): " + ("no message before the damage"
                                     if isinstance(e, TruncatedRecording) else f"cannot be decoded: {e}"))
                if not isinstance(e, TruncatedRecording):
                    plan.warnings.append(f"auto recipe leaves {topic} ({s.type_name}) out: {e}")
            elif isinstance(msg, VectorMsg) and msg.kind == "numeric":
                names = ", ".join(msg.names[:8]) + (f", ... ({len(msg.names)} in all)" if len(msg.names) > 8 else "")
                rate = f" @ {s.rate_hz:.1f} Hz" if s.rate_hz else ""
                if COMMAND_WORDS.search(topic):
                    age = round(max(0.2, 2.0 / s.rate_hz), 3) if s.rate_hz else 0.2
                    streams_out[topic] = {"feature": "action", "sync": "hold", "max_age_s": age}
                    plan.comments[topic] = f"numeric fields of {s.type_name}{rate}, as a command: {names}"
                    has_command = True
                else:
                    streams_out[topic] = {"feature": "observation.state", "sync": "interpolate"}
                    plan.comments[topic] = f"numeric fields of {s.type_name}{rate}: {names}"
            else:
                why = msg.reason if isinstance(msg, UnknownMsg) and msg.reason else "no feature for this type"
                plan.unmapped.append(f"{topic} ({s.type_name}): {why}")
        elif _is_infra(topic, ty):
            plan.unmapped.append(f"{topic} ({s.type_name}): logging / diagnostics / parameters, not robot state")
        else:
            why = "its messages cannot be decoded (no decoder for this encoding)" \
                if not s.extra.get("decodable", True) else "no feature for this type"
            plan.unmapped.append(f"{topic} ({s.type_name}): {why}")

    if cam_rates:
        plan.recipe["fps"] = max(1, round(min(cam_rates)))
        plan.notes.append(f"fps = the slowest camera ({min(cam_rates):.2f} Hz), rounded")
    else:
        plan.notes.append(f"fps = {DEFAULT_FPS}: no camera to take the rate from")
    if clouds:
        plan.recipe["pointcloud"] = {"from": clouds[0], "num_points": 1024, "voxel_size": 0.005}
        plan.notes.append(f"point clouds from the PointCloud2 topic {clouds[0]}")
        plan.unmapped += [f"{c} (point cloud): only one point cloud source is used" for c in clouds[1:]]
    elif depth_features:
        feat, _, shape = depth_features[0]
        pc = {"from": feat, "num_points": 1024, "voxel_size": 0.005}
        rgb = next((f for f, sh in rgb_features.items() if sh == shape and f + "_depth" == feat), None) or \
            next((f for f, sh in rgb_features.items() if sh == shape), None)
        if rgb is not None:
            pc["rgb_from"] = rgb
        plan.recipe["pointcloud"] = pc
        plan.notes.append(f"point clouds unprojected from {feat} with its CameraInfo")
    has_state = any(v["feature"] == "observation.state" for v in streams_out.values())
    # the next state is a position target only for positions (joints, poses), not for an IMU's readings
    positions = any(v["feature"] == "observation.state" and types[t] in POSITION_TYPES for t, v in streams_out.items())
    if not has_command and positions:
        plan.recipe["action"] = {"from": "observation.state", "shift": 1}
        plan.notes.append("no command topic: action = the next frame's state (position control); "
                          "replace with your command topic if you have one")
    elif not has_command and has_state:
        plan.notes.append("no command topic, and the state holds no joint or pose position to take the next one "
                          "of as the action: this recipe has no action")
    elif not has_command:
        plan.notes.append("no command topic and no state: this recipe has no action")
    observes = any(v["feature"].startswith("observation.") for v in streams_out.values()) or "pointcloud" in plan.recipe
    if not observes and (damage is not None or left_out):
        raise _no_observation(path, damage, left_out, plan)
    if not any(v["feature"] != "instruction.audio" for v in streams_out.values()):
        # say which topics there are and why none maps (else: "streams: no per-frame stream")
        raise DataError("the auto recipe maps no topic to a per-frame feature ("
                        + ("; ".join(plan.unmapped) or "the recording has no topic") + ")", file=str(path))
    for w in plan.warnings:
        log.warning("%s", w)
    return plan


def _no_observation(path: Path, damage, left_out: list[DataError], plan: _Plan) -> DataError:
    """Why an auto recipe has no observation: the damage, else the decoder's error of the first topic
    left out (the error an explicit recipe gives), naming the others."""
    others = [u for u in plan.unmapped if "left out" in u or "before the damage" in u]
    if damage is not None:
        return damage.error("; the readable part holds no observation topic for a recipe"
                            + (f" ({'; '.join(others)})" if others else ""))
    e = left_out[0]
    rest = [str(x) for x in left_out[1:]]
    err = DataError(f"{e.message}; the auto recipe leaves {e.topic} out, and no other observation topic is left"
                    + (f" (also left out: {' | '.join(rest)})" if rest else ""), file=e.file or str(path),
                    topic=e.topic, t_ns=e.t_ns)
    return err


def auto_recipe(path: Path) -> dict:
    """The recipe as a dict, ready for :meth:`any2policy.data.recipe.Recipe.from_dict`."""
    return _plan(Path(path)).recipe


def auto_recipe_with_warnings(path: Path) -> tuple[dict, list[str]]:
    """The recipe and what the user must know about it (damage, topics left out), one line each."""
    plan = _plan(Path(path))
    return plan.recipe, list(plan.warnings)


def auto_recipe_yaml(path: Path) -> str:
    """The same recipe as commented YAML for the user to edit (``yaml.safe_load`` gives :func:`auto_recipe`)."""
    path = Path(path)
    plan = _plan(path)
    r = plan.recipe

    def flow(value) -> str:
        if isinstance(value, (dict, list)):
            return yaml.safe_dump(value, default_flow_style=True, sort_keys=False, width=10_000).strip()
        return yaml.safe_dump([value], default_flow_style=True, width=10_000).strip()[1:-1]

    def line(text: str, comment: str = "") -> str:
        return f"{text:<28}# {comment}" if comment else text

    out = [f"# Auto-generated recipe for {path} (`any2policy recipe`): edit, then",
           f"#   any2policy convert {path} --out DIR --recipe THIS_FILE",
           "# Format: docs/contracts.md section 2."]
    out += [f"# WARNING: {w}" for w in plan.warnings]
    out += [f"# {n}" for n in plan.notes]
    out.append(line(f"name: {flow(r['name'])}", "dataset name (repo_id local/<name>)"))
    out.append(line(f"fps: {r['fps']}", "output grid (Hz)"))
    out.append(line(f"time_base: {r['time_base']}", "header (stamps; 0 -> log time) | log (recording times)"))
    out.append(line(f"max_stamp_skew_s: {r['max_stamp_skew_s']}", "|header stamp - log time| allowed"))
    out.append(line(f"episodes: {flow(r['episodes'])}", "one recording = one episode"))
    out.append(line(f"timestamps: {r['timestamps']}", "sort, drop duplicates and report | reject"))
    out.append("streams:")
    if not r["streams"]:
        out[-1] = "streams: {}"
    for topic, spec in r["streams"].items():
        out.append(f"  # {plan.comments.get(topic, '')}".rstrip())
        out.append(f"  {flow(topic)}: {flow(spec)}")
    if plan.unmapped:
        out.append("# not mapped (add them under streams: if you need them):")
        out += [f"#   {u}" for u in plan.unmapped]
    if "action" in r:
        out.append("# actions = the next state: no command topic was found")
        out.append(f"action: {flow(r['action'])}")
    if "pointcloud" in r:
        out.append("# xyz + rgb, cropped (add crop: {min: [x, y, z], max: [x, y, z]}), voxelised, sampled to N")
        out.append(f"pointcloud: {flow(r['pointcloud'])}")
    return "\n".join(out) + "\n"
