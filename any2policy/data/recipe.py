"""The conversion recipe (`docs/contracts.md` §2): which topic feeds which feature, and how to align it.

    recipe = Recipe.load("datasets/metaworld-any/recipe.yaml")
    recipe = Recipe.from_auto("run_01.mcap")       # classify topics by type (readers' auto_recipe)

Every validation error is a :class:`ConfigError` naming the recipe file and the offending key, e.g.
``recipe.yaml: streams./cmd.sync: 'closest' is not one of nearest, interpolate, hold``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from any2policy.common.errors import ConfigError

SYNC_POLICIES = ("nearest", "interpolate", "hold")
TIME_BASES = ("header", "log")
TIMESTAMP_POLICIES = ("repair", "reject")
DEPTH_CODECS = ("hevc", "image")
TEXT_FEATURES = ("instruction.text",)   # per-frame string features (no `observation.` prefix, see contract)
AUDIO_FEATURES = ("instruction.audio",)  # episode-level assets, never per frame


@dataclass
class StreamSpec:
    """How one topic becomes (part of) one feature."""

    topic: str                         # topic / stream name in the recording
    feature: str                       # dataset feature, e.g. observation.images.scene, observation.state
    sync: str = "nearest"              # nearest | interpolate | hold
    tolerance_s: float = 0.05          # nearest: max |Δt|; interpolate: max |Δt| to each of the two samples
    max_age_s: float | None = None     # hold: oldest sample still valid (None = any age)
    required: bool = True              # a recording without this topic is an error (else: warning + default)
    field: str = "position"            # JointState: position | velocity | effort
    joints: list[str] | None = None    # JointState: pick joints by name, in this order (None = as recorded)
    fields: list[str] | None = None    # vectors (Twist, Pose, any numeric message): pick entries by name or
    #                                    field path prefix (`pose.position` = its x, y, z), in this order
    camera_info: str | None = None     # depth/image: the CameraInfo topic with its intrinsics

    @property
    def per_frame(self) -> bool:
        return self.feature not in AUDIO_FEATURES


@dataclass
class EpisodeSplit:
    """How a recording is cut into episodes."""

    mode: str = "file"                 # file (one recording = one episode) | marker | gap
    marker: str | None = None          # marker: every message on this topic starts an episode
    gap_s: float = 1.0                 # gap: a silence longer than this (all topics) starts an episode
    # Where the recording's metadata names the scene (the reset) an episode started from, as a dotted
    # path into it (MCAP metadata record `episode`, key `scene_id`, by default). Episodes of one scene
    # demonstrated for several goals share it; training relabels goals only among them. Absent: no scene.
    scene_id: str = "episode.scene_id"


@dataclass
class ActionFrom:
    """Actions derived from another feature: ``action[k] = source[k + shift]`` (last `shift` frames dropped)."""

    source: str = "observation.state"  # feature to take actions from
    shift: int = 1                     # frames ahead (1 = next state, the usual position-control target)


@dataclass
class PointCloudSpec:
    """Point clouds derived from depth + CameraInfo, or taken from a PointCloud2 topic."""

    source: str                        # a depth feature (observation.images.X_depth) or a PointCloud2 topic
    rgb_from: str | None = None        # RGB feature that colours the points (same resolution as depth)
    num_points: int = 1024             # N, fixed per frame (padding masked)
    crop_min: list[float] | None = None  # workspace crop in metres (in `frame`), None = no crop
    crop_max: list[float] | None = None
    frame: str = "camera"              # camera | world
    extrinsics: list[list[float]] | None = None  # 4x4 camera->world, required when frame == world
    voxel_size: float = 0.005          # metres, 0 = no voxel downsampling
    rate_hz: float | None = None       # compute at this rate and hold in between (None = every frame)
    seed: int = 0                      # farthest-point sampling seed (deterministic output)


@dataclass
class Recipe:
    """A parsed, validated recipe. `source` is the file it came from (for error messages)."""

    name: str                          # dataset name; repo_id = local/<name>
    fps: float                         # output grid rate
    streams: list[StreamSpec]          # in recipe order (several topics may feed one vector feature)
    robot_type: str | None = None      # lerobot robot_type
    time_base: str = "header"          # header | log (stamp 0 / missing -> log time)
    max_stamp_skew_s: float = 0.5      # |stamp - log time| beyond this is an error
    episodes: EpisodeSplit = field(default_factory=EpisodeSplit)
    timestamps: str = "repair"         # repair (sort, drop duplicates, report) | reject
    action: ActionFrom | None = None   # derive actions when no command stream
    # What the action means, in words a dataset's reader needs (units, frame, absolute or delta), e.g.
    # "hand position change per step (m, world), gripper effort": written into meta/info.json and the card.
    action_meaning: str | None = None
    pointcloud: PointCloudSpec | None = None
    instructions: Path | None = None   # tasks.yaml, resolved relative to the recipe
    depth_codec: str = "hevc"          # hevc (lerobot depth video, 12-bit log lossless) | image (uint16 mm TIFF in parquet)
    video_codec: str = "libsvtav1"     # RGB codec handed to lerobot (libsvtav1 | h264 | hevc)
    video_causal: bool = True          # encode so no decoded frame depends on a later one (writers/lerobot.py)
    source: str = "<recipe>"           # where it was read from
    warnings: list[str] = field(default_factory=list)  # an auto recipe's: damage, topics it left out
    raw: dict = field(default_factory=dict, repr=False)  # the mapping it was parsed from (instructions absolute)

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> Recipe:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: recipe file not found")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
        return cls.from_dict(data, source=str(path), base_dir=path.parent)

    @classmethod
    def from_auto(cls, recording: str | Path) -> Recipe:
        """The readers' auto recipe for `recording` (topics classified by type); `warnings` says what it
        left out and why (damage, undecodable topics)."""
        from any2policy.data.autorecipe import auto_recipe_with_warnings

        data, warnings = auto_recipe_with_warnings(Path(recording))
        recipe = cls.from_dict(data, source=f"auto recipe of {recording}")
        recipe.warnings = warnings
        return recipe

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "<recipe>", base_dir: Path | None = None) -> Recipe:
        v = _Validator(source)
        if not isinstance(data, dict):
            raise v.err("", "the recipe must be a mapping")
        known = {"name", "fps", "robot_type", "time_base", "max_stamp_skew_s", "episodes", "timestamps",
                 "streams", "action", "action_meaning", "pointcloud", "instructions", "depth_codec", "video_codec", "video_causal"}
        v.no_unknown("", data, known)
        streams_raw = v.get(data, "streams", dict, required=True)
        streams = [cls._stream(v, topic, spec) for topic, spec in streams_raw.items()]
        if not any(s.per_frame for s in streams):
            raise v.err("streams", "no per-frame stream (need at least one observation topic)")
        instructions = data.get("instructions")
        if instructions is not None:
            instructions = Path(v.get(data, "instructions", str))
            if not instructions.is_absolute() and base_dir is not None:
                instructions = base_dir / instructions
        recipe = cls(
            name=v.get(data, "name", str, required=True),
            fps=cls._fps(v, data),
            streams=streams,
            robot_type=v.get(data, "robot_type", str),
            time_base=v.choice(data, "time_base", TIME_BASES, "header"),
            max_stamp_skew_s=v.positive(data, "max_stamp_skew_s", default=0.5),
            episodes=cls._episodes(v, data.get("episodes", {"split": "file"})),
            timestamps=v.choice(data, "timestamps", TIMESTAMP_POLICIES, "repair"),
            action=cls._action(v, data.get("action")),
            action_meaning=v.get(data, "action_meaning", str),
            pointcloud=cls._pointcloud(v, data.get("pointcloud")),
            instructions=instructions,
            depth_codec=v.choice(data, "depth_codec", DEPTH_CODECS, "hevc"),
            video_codec=v.choice(data, "video_codec", ("libsvtav1", "h264", "hevc"), "libsvtav1"),
            video_causal=v.get(data, "video_causal", bool, default=True),
            source=source,
            raw={**data, **({"instructions": str(instructions)} if instructions is not None else {})},
        )
        recipe._add_pointcloud_topic()
        recipe._check_features(v)
        return recipe

    def _add_pointcloud_topic(self) -> None:
        """`pointcloud.from: /lidar/points` (a topic, not a feature): the topic feeds observation.pointcloud."""
        pc = self.pointcloud
        if pc is None or pc.source in self.features() or any(s.topic == pc.source for s in self.streams):
            return
        self.streams.append(StreamSpec(topic=pc.source, feature="observation.pointcloud", sync="nearest",
                                       tolerance_s=max(0.05, 0.5 / self.fps)))

    @staticmethod
    def _stream(v: _Validator, topic: str, spec: Any) -> StreamSpec:
        key = f"streams.{topic}"
        if not isinstance(spec, dict):
            raise v.err(key, "must be a mapping like {feature: observation.state, sync: interpolate}")
        v.no_unknown(key, spec, {"feature", "sync", "tolerance_s", "max_age_s", "required", "field",
                                 "joints", "fields", "camera_info"})
        feature = v.get(spec, "feature", str, required=True, key=key)
        if not (feature.startswith("observation.") or feature in ("action", *TEXT_FEATURES, *AUDIO_FEATURES)):
            raise v.err(f"{key}.feature", f"{feature!r} is not observation.*, action, "
                                          f"{', '.join(TEXT_FEATURES + AUDIO_FEATURES)}")
        if feature.startswith("observation.") and any(feature.endswith(t) for t in (".text", ".instruction")):
            raise v.err(f"{key}.feature", "text features must not start with `observation.` "
                                          "(lerobot would treat them as state): use instruction.text")
        default_sync = "hold" if feature in ("action", *TEXT_FEATURES) else "nearest"
        joints = spec.get("joints")
        if joints is not None and not (isinstance(joints, list) and all(isinstance(j, str) for j in joints)):
            raise v.err(f"{key}.joints", "must be a list of joint names")
        fields = spec.get("fields")
        if fields is not None and not (isinstance(fields, list) and fields and all(isinstance(f, str) for f in fields)):
            raise v.err(f"{key}.fields", "must be a non-empty list of field names / paths (e.g. [x, y, theta])")
        if fields is not None and (feature.startswith("observation.images.") or "pointcloud" in feature
                                   or feature in (*TEXT_FEATURES, *AUDIO_FEATURES)):
            raise v.err(f"{key}.fields", f"picks entries of a vector; {feature} is no vector feature")
        sync = v.choice(spec, "sync", SYNC_POLICIES, default_sync, key=key)
        # only a vector can be blended: an image would come out as float64, a text never, and two point
        # clouds of different sizes not at all
        if sync == "interpolate" and (feature.startswith("observation.images.") or "pointcloud" in feature
                                      or feature in (*TEXT_FEATURES, *AUDIO_FEATURES)):
            raise v.err(f"{key}.sync", f"interpolate blends vectors (state, action, poses); {feature} takes "
                                       "nearest or hold")
        return StreamSpec(
            topic=topic, feature=feature,
            sync=sync,
            tolerance_s=v.positive(spec, "tolerance_s", default=0.05, key=key),
            max_age_s=v.positive(spec, "max_age_s", default=None, key=key),
            required=bool(v.get(spec, "required", bool, key=key, default=feature not in TEXT_FEATURES)),
            field=v.choice(spec, "field", ("position", "velocity", "effort"), "position", key=key),
            joints=joints,
            fields=fields,
            camera_info=v.get(spec, "camera_info", str, key=key),
        )

    @staticmethod
    def _fps(v: _Validator, data: dict) -> float:
        fps = v.positive(data, "fps", required=True)
        if float(fps) != int(fps):  # refused here, once, not by every recording at its first frame
            raise v.err("fps", f"{fps} is not a whole number: LeRobot stores an integer fps")
        return fps

    @staticmethod
    def _episodes(v: _Validator, raw: Any) -> EpisodeSplit:
        if not isinstance(raw, dict) or "split" not in raw:
            raise v.err("episodes", "must be {split: file} | {split: {marker: /topic}} | {split: {gap_s: 1.0}}"
                        " (+ optional scene_id: metadata.path)")
        v.no_unknown("episodes", raw, {"split", "scene_id"})
        scene = v.get(raw, "scene_id", str, key="episodes") or EpisodeSplit.scene_id
        split = raw["split"]
        if split == "file":
            return EpisodeSplit("file", scene_id=scene)
        if isinstance(split, dict) and "marker" in split:
            return EpisodeSplit("marker", marker=v.get(split, "marker", str, key="episodes.split"), scene_id=scene)
        if isinstance(split, dict) and "gap_s" in split:
            return EpisodeSplit("gap", gap_s=v.positive(split, "gap_s", key="episodes.split"), scene_id=scene)
        raise v.err("episodes.split", f"{split!r}: expected file, {{marker: /topic}} or {{gap_s: seconds}}")

    @staticmethod
    def _action(v: _Validator, raw: Any) -> ActionFrom | None:
        if raw is None:
            return None
        if not isinstance(raw, dict) or "from" not in raw:
            raise v.err("action", "must be {from: observation.state, shift: 1}")
        v.no_unknown("action", raw, {"from", "shift"})
        shift = raw.get("shift", 1)
        if not isinstance(shift, int) or shift < 1:
            raise v.err("action.shift", f"{shift!r} must be an integer >= 1")
        return ActionFrom(source=v.get(raw, "from", str, key="action"), shift=shift)

    @staticmethod
    def _pointcloud(v: _Validator, raw: Any) -> PointCloudSpec | None:
        if raw is None:
            return None
        key = "pointcloud"
        if not isinstance(raw, dict) or "from" not in raw:
            raise v.err(key, "must be a mapping with `from:` (a depth feature or a PointCloud2 topic)")
        v.no_unknown(key, raw, {"from", "rgb_from", "num_points", "crop", "frame", "voxel_size", "extrinsics",
                                "rate_hz", "seed"})
        crop = raw.get("crop")
        crop_min = crop_max = None
        if crop is not None:
            if not (isinstance(crop, dict) and all(isinstance(crop.get(k), list) and len(crop[k]) == 3
                                                   for k in ("min", "max"))):
                raise v.err(f"{key}.crop", "must be {min: [x, y, z], max: [x, y, z]} in metres")
            crop_min, crop_max = [float(x) for x in crop["min"]], [float(x) for x in crop["max"]]
        frame = v.choice(raw, "frame", ("camera", "world"), "camera", key=key)
        extrinsics = raw.get("extrinsics")
        if frame == "world" and extrinsics is None:
            raise v.err(f"{key}.extrinsics", "frame: world needs a 4x4 camera->world `extrinsics` matrix")
        if extrinsics is not None and not (len(extrinsics) == 4 and all(len(r) == 4 for r in extrinsics)):
            raise v.err(f"{key}.extrinsics", "must be a 4x4 matrix (list of 4 rows)")
        n = raw.get("num_points", 1024)
        if not isinstance(n, int) or n < 1:
            raise v.err(f"{key}.num_points", f"{n!r} must be a positive integer")
        return PointCloudSpec(
            source=v.get(raw, "from", str, key=key), rgb_from=v.get(raw, "rgb_from", str, key=key),
            num_points=n, crop_min=crop_min, crop_max=crop_max, frame=frame, extrinsics=extrinsics,
            voxel_size=float(raw.get("voxel_size", 0.005)), rate_hz=v.positive(raw, "rate_hz", default=None, key=key),
            seed=int(raw.get("seed", 0)),
        )

    def _check_features(self, v: _Validator) -> None:
        by_feature: dict[str, list[StreamSpec]] = {}
        for s in self.streams:
            by_feature.setdefault(s.feature, []).append(s)
        for feat, specs in by_feature.items():
            if len(specs) > 1 and (feat.startswith("observation.images.") or feat in TEXT_FEATURES + AUDIO_FEATURES):
                raise v.err(f"streams.{specs[1].topic}.feature", f"{feat} is already fed by {specs[0].topic} "
                                                                 "(only vector features may be concatenated)")
        if self.action is not None:
            if "action" in by_feature:
                raise v.err("action", "a command stream already feeds `action`; drop `action: {from: ...}`")
            if self.action.source not in by_feature:
                raise v.err("action.from", f"{self.action.source!r} is not a feature of this recipe")
        if self.pointcloud is not None:
            pc = self.pointcloud
            is_feature = pc.source in by_feature
            if not is_feature and not any(s.topic == pc.source and s.feature == "observation.pointcloud"
                                          for s in self.streams):
                raise v.err("pointcloud.from", f"{pc.source!r} feeds another feature; name a depth feature or "
                                               "a PointCloud2 topic")
            if is_feature and not pc.source.endswith("_depth"):
                raise v.err("pointcloud.from", f"{pc.source!r} must be a depth feature (..._depth) or a topic")
            if is_feature and not by_feature[pc.source][0].camera_info:
                raise v.err(f"streams.{by_feature[pc.source][0].topic}.camera_info",
                            "a depth stream used for point clouds needs its CameraInfo topic")
            if pc.rgb_from is not None and pc.rgb_from not in by_feature:
                raise v.err("pointcloud.rgb_from", f"{pc.rgb_from!r} is not a feature of this recipe")
        if self.episodes.mode == "marker" and any(s.topic == self.episodes.marker for s in self.streams):
            raise v.err("episodes.split.marker", "the marker topic must not also feed a feature")

    def to_yaml(self) -> str:
        """The recipe as YAML that `Recipe.load` reads back to the same recipe (the converter keeps it beside
        the dataset, `meta/any2policy/recipe.yaml`, where evaluation finds the point-cloud settings)."""
        head = f"# the recipe this dataset was converted with ({self.source})\n"
        return head + yaml.safe_dump(self.raw, sort_keys=False)

    # ---- queries --------------------------------------------------------------------------
    @property
    def repo_id(self) -> str:
        return f"local/{self.name}"

    def features(self) -> list[str]:
        """Per-frame features in recipe order (first appearance)."""
        out: list[str] = []
        for s in self.streams:
            if s.per_frame and s.feature not in out:
                out.append(s.feature)
        return out

    def action_info(self) -> dict | None:
        """Where `action` comes from and what it means, for its entry in meta/info.json (``features.action.info``):
        ``{"kind": "command", "source": [topics], "meaning": ...}`` for a recorded command stream, or
        ``{"kind": "future_state", "source": feature, "shift": k, "meaning": ...}`` for ``action: {from: ...}``.
        None when the recipe makes no action."""
        topics = [s.topic for s in self.streams if s.feature == "action"]
        if topics:
            return {"kind": "command", "source": topics,
                    "meaning": self.action_meaning or f"the command recorded on {', '.join(topics)}, as sent"}
        if self.action is not None:
            a = self.action
            return {"kind": "future_state", "source": a.source, "shift": a.shift,
                    "meaning": self.action_meaning or f"{a.source} {a.shift} frame(s) later (a target to move to, "
                    f"not a command; the last {a.shift} frame(s) of each episode are dropped)"}
        return None

    def streams_for(self, feature: str) -> list[StreamSpec]:
        return [s for s in self.streams if s.feature == feature]

    def topics(self) -> set[str]:
        """Every topic the converter reads (features, CameraInfo, marker, point-cloud topic)."""
        t = {s.topic for s in self.streams} | {s.camera_info for s in self.streams if s.camera_info}
        if self.episodes.marker:
            t.add(self.episodes.marker)
        if self.pointcloud is not None and self.pointcloud.source not in self.features():
            t.add(self.pointcloud.source)
        return t

    def fingerprint(self) -> str:
        """Hash of everything that changes the output: shards made with another recipe are not reused."""
        d = asdict(self)
        d.pop("source")
        d.pop("warnings")
        d.pop("raw")  # the parsed fields above are what changes the output
        d["instructions"] = str(d["instructions"]) if d["instructions"] else None
        # the task card's content, not only its path: shards bake its first paraphrase in as the task text
        card = Path(self.instructions) if self.instructions else None
        d["instructions_sha1"] = hashlib.sha1(card.read_bytes()).hexdigest() if card and card.is_file() else None
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


class _Validator:
    """Typed look-ups that raise ConfigError('<file>: <key>: <problem>')."""

    def __init__(self, source: str):
        self.source = source

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.source}: {key + ': ' if key else ''}{msg}")

    def no_unknown(self, key: str, d: dict, known: set[str]) -> None:
        for k in d:
            if k not in known:
                raise self.err(f"{key}.{k}" if key else str(k), f"unknown key (expected one of {', '.join(sorted(known))})")

    def get(self, d: dict, name: str, typ: type, *, required: bool = False, key: str = "", default=None):
        full = f"{key}.{name}" if key else name
        if name not in d or d[name] is None:
            if required:
                raise self.err(full, "missing")
            return default
        value = d[name]
        if not isinstance(value, typ) or (typ is not bool and isinstance(value, bool)):
            raise self.err(full, f"{value!r} should be a {typ.__name__}")
        return value

    def positive(self, d: dict, name: str, *, required: bool = False, default=None, key: str = ""):
        full = f"{key}.{name}" if key else name
        if name not in d or d[name] is None:
            if required:
                raise self.err(full, "missing")
            return default
        value = d[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
            raise self.err(full, f"{value!r} should be a positive number")
        return float(value)

    def choice(self, d: dict, name: str, options: tuple[str, ...], default: str, *, key: str = "") -> str:
        full = f"{key}.{name}" if key else name
        value = d.get(name, default)
        if value is None:
            return default
        if value not in options:
            raise self.err(full, f"{value!r} is not one of {', '.join(options)}")
        return value
