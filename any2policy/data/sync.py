"""Time alignment: recording messages -> episodes on one fixed-fps grid (:class:`AlignedEpisode`).

One time-ordered pass over the recording, with bounded buffers:

* each stream keeps only the samples around the grid point being filled (the latest sample at or
  before it and the ones after), so peak memory does not grow with the recording's length;
* with ``time_base: header``, header stamps may disagree with the log order by up to
  ``max_stamp_skew_s``; a per-stream reorder heap holds a sample until the log time has passed its
  stamp by that much, after which no later message can carry an earlier stamp (the skew check
  guarantees it). The *horizon* ``H`` is the time before which every stream's samples are final.

Grid: ``t_k = t0 + k / fps`` from ``t0`` = the latest first sample of the per-frame streams to the
earliest last sample of the non-`hold` streams (the span where every stream has data). A grid
point is filled once every stream is *ready* for it:

* ``nearest``: a sample at/after ``t_k`` has arrived (or the stream has been silent for ``STALE_S`` past
  ``t_k``); the closer of the two bracketing samples is used if ``|Δt| <= tolerance``, else the frame is
  dropped. A stream's last sample is never repeated into the grid points after it (one image is one
  frame), but the grid point just after the span's end is kept when each stream that ended before it
  has a sample within tolerance that the frame before did not use (a last sample is not lost to rounding);
* ``interpolate``: linear between the bracketing samples (quaternions of poses/transforms: slerp),
  each within ``tolerance`` of ``t_k``; an exact hit needs no partner; never extrapolates;
* ``hold``: the latest sample ``<= t_k`` (never a future one), dropped if older than ``max_age_s``.

Frames that cannot be filled are dropped and counted (the dataset's timestamps are regenerated as
``frame_index / fps``, so a drop shortens the episode; ``sync.json`` says how many).
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from any2policy.common.errors import DataError
from any2policy.common.log import get_logger
from any2policy.data.episode import AlignedEpisode, SpillArray
from any2policy.data.messages import (
    AudioInfoMsg,
    AudioMsg,
    CameraInfoMsg,
    DepthMsg,
    ImageMsg,
    JointStateMsg,
    PointCloudMsg,
    TextMsg,
    TransformMsg,
    UnknownMsg,
    VectorMsg,
)
from any2policy.data.recipe import AUDIO_FEATURES, TEXT_FEATURES, Recipe, StreamSpec

log = get_logger(__name__)

FrameHook = Callable[[dict, int, dict], dict]
"""``hook(frame, t_ns, camera_info) -> extra features`` called on every filled frame (point clouds)."""

FrameListener = Callable[["_EpisodeAligner"], None]
"""``on_frame(episode)`` called after every stored frame with the episode in progress, which a writer
may read while the aligner goes on (``episode.index``, ``.ready``, ``.frame(k)``, ``.names``)."""

# Per-frame values at least this large go to a SpillArray on disk. 16 KiB sends the point cloud
# ([1024, 6] float32 = 24 KiB) there too: kept in lists it was the aligner's memory growth per frame.
SPILL_MIN_BYTES = 16 * 1024


# ---------------------------------------------------------------------------------------------
# message -> feature value
# ---------------------------------------------------------------------------------------------
def is_depth_feature(feature: str) -> bool:
    return feature.startswith("observation.images.") and feature.endswith("_depth")


def is_image_feature(feature: str) -> bool:
    return feature.startswith("observation.images.") and not feature.endswith("_depth")


@dataclass
class _Value:
    """A decoded sample: `data` is an array (image/depth/vector/points) or a str; `names` label vectors."""

    data: object
    names: list[str] = field(default_factory=list)
    quat_slice: slice | None = None  # where a quaternion sits in a vector (slerp on interpolation)


def to_value(spec: StreamSpec, msg, file: str, t_ns: int) -> _Value:
    """Turn a normalised message into the value of `spec.feature`; raises DataError on bad content."""
    where = {"file": file, "topic": spec.topic, "t_ns": t_ns}
    feat = spec.feature
    if feat in TEXT_FEATURES:
        if not isinstance(msg, TextMsg):
            raise DataError(f"{type(msg).__name__} cannot feed the text feature {feat}", **where)
        return _Value(msg.text)
    if is_depth_feature(feat):
        if not isinstance(msg, DepthMsg):
            raise DataError(f"{feat} needs a depth image (16UC1 / 32FC1), got {_describe(msg)}", **where)
        d = np.asarray(msg.depth_m, dtype=np.float32)
        if not np.isfinite(d).all():  # one pass for the common all-finite frame (16UC1 always is)
            if np.isinf(d).any():
                raise DataError("depth contains inf values", **where)
            d = np.nan_to_num(d, nan=0.0)  # NaN = no return = 0, the ROS convention
        return _Value(d)
    if is_image_feature(feat):
        if not isinstance(msg, ImageMsg):
            raise DataError(f"{feat} needs a colour/mono image, got {_describe(msg)}", **where)
        return _Value(_as_rgb(msg.pixels))
    if feat == "observation.pointcloud":
        if not isinstance(msg, PointCloudMsg):
            raise DataError(f"{feat} needs a PointCloud2 / PointCloud, got {_describe(msg)}", **where)
        return _Value((np.asarray(msg.xyz, np.float32), msg.rgb))
    # vector features: state, action, other observation.* vectors
    if isinstance(msg, JointStateMsg):
        arr = {"position": msg.position, "velocity": msg.velocity, "effort": msg.effort}[spec.field]
        arr = np.asarray(arr, dtype=np.float64)
        names = list(msg.name)
        if len(arr) != len(names):
            raise DataError(f"JointState has {len(names)} names but {len(arr)} {spec.field} values", **where)
        if spec.joints is not None:
            missing = [j for j in spec.joints if j not in names]
            if missing:
                raise DataError(f"joint(s) {missing} not in JointState names {names}", **where)
            idx = [names.index(j) for j in spec.joints]
            arr, names = arr[idx], list(spec.joints)
        values, names = arr, [f"{n}.{spec.field}" if spec.field != "position" else n for n in names]
        q = None
    elif isinstance(msg, VectorMsg):
        values = np.asarray(msg.values, dtype=np.float64)
        names = list(msg.names) or [f"{spec.topic.strip('/').replace('/', '_')}_{i}" for i in range(len(values))]
        q = slice(3, 7) if msg.kind == "pose" and len(values) == 7 else None
        if spec.fields is not None:
            values, names = _pick_fields(spec, values, names, where)
            q = slice(3, 7) if q is not None and names == list(msg.names) else None
    elif isinstance(msg, TransformMsg):
        values = np.concatenate([np.asarray(msg.translation, float), np.asarray(msg.rotation_xyzw, float)])
        names = [f"{msg.child}.{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
        q = slice(3, 7)
    else:
        raise DataError(f"{_describe(msg)} cannot feed the vector feature {feat}", **where)
    if not np.isfinite(values).all():
        bad = [names[i] if i < len(names) else str(i) for i in np.flatnonzero(~np.isfinite(values))[:3]]
        raise DataError(f"NaN/inf value in {feat} ({', '.join(bad)})", **where)
    return _Value(values, [n.replace("/", "_") for n in names], q)


def gap_starts(grid_index: list[int]) -> list[int]:
    """Frame indices k whose grid point does not follow frame k - 1's: frames were dropped between them
    (a stream had no sample in tolerance, or a held one went stale). Converting splits the episode there,
    so its timestamps (`frame_index / fps`) never run over hidden time."""
    return [k for k in range(1, len(grid_index)) if grid_index[k] != grid_index[k - 1] + 1]


def unique_names(parts: list[tuple[str, list[str]]]) -> list[str]:
    """The names of a vector concatenated from several topics, each unique: a name more than one topic gives
    is prefixed by its topic (`/turtle1/cmd_vel` + `vx` -> `turtle1_cmd_vel.vx`), and one still repeated
    (a topic twice, or a message naming two fields alike) gets `_0`, `_1`, ... in order."""
    flat = [n for _, names in parts for n in names]
    clash = {n for n in flat if flat.count(n) > 1}
    out = [f"{topic.strip('/').replace('/', '_')}.{n}" if n in clash else n for topic, names in parts for n in names]
    repeated = {n for n in out if out.count(n) > 1}
    seen: dict[str, int] = {}
    for i, n in enumerate(out):
        if n in repeated:
            seen[n] = seen.get(n, -1) + 1
            out[i] = f"{n}_{seen[n]}"
    return out


def _pick_fields(spec: StreamSpec, values: np.ndarray, names: list[str], where: dict):
    """The recipe's ``fields:``: entries by name, or every entry under a field path (``pose.position``)."""
    idx: list[int] = []
    for f in spec.fields:
        hits = [i for i, n in enumerate(names) if n == f or n.startswith(f + ".")]
        if not hits:
            shown = ", ".join(names[:24]) + (" ..." if len(names) > 24 else "")
            raise DataError(f"field {f!r} is not in the message (its fields: {shown})", **where)
        idx += hits
    return values[idx], [names[i] for i in idx]


def _describe(msg) -> str:
    if isinstance(msg, UnknownMsg):
        return f"an undecoded {msg.type_name} message" + (f" ({msg.reason})" if msg.reason else "")
    return type(msg).__name__


def _as_rgb(pixels: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 for lerobot's video features; mono images are repeated to 3 channels."""
    p = np.asarray(pixels)
    if p.ndim == 2:
        if p.dtype == np.uint16:
            p = (p >> 8).astype(np.uint8)  # keep the top 8 bits: video features are 8-bit
        p = np.repeat(p[:, :, None], 3, axis=2)
    return np.ascontiguousarray(p, dtype=np.uint8)


def _signature(value: _Value) -> tuple:
    """What must stay constant within a stream: shape (and dtype) of arrays, vector length."""
    d = value.data
    if isinstance(d, np.ndarray):
        # a vector's labels too: two publishers on one topic (or a reordered name list) would otherwise
        # interleave different joints or frames under the first message's names
        return (d.shape, d.dtype.str, tuple(value.names)) if value.names and d.ndim == 1 else (d.shape, d.dtype.str)
    if isinstance(d, tuple):
        return ("points",)
    return ("text",)


def slerp(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (x, y, z, w), shortest arc."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: lerp is exact enough and avoids dividing by sin(0)
        q = q0 + w * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    return (math.sin((1 - w) * theta) * q0 + math.sin(w * theta) * q1) / math.sin(theta)


# ---------------------------------------------------------------------------------------------
# per-stream state
# ---------------------------------------------------------------------------------------------
# A nearest stream with no sample at or after a grid point is waited for this long (in horizon time)
# before the point is given up on: a stream that merely lags gets its next sample used, one that ended
# (or stalled) never has its last sample repeated into the points after it.
STALE_S = 1.0


class _Stream:
    """Released samples of one topic inside one episode (sorted, bounded) plus its counters."""

    def __init__(self, spec: StreamSpec):
        self.spec = spec
        self.samples: deque[tuple[int, _Value]] = deque()  # released, strictly increasing t
        self.first_t: int | None = None
        self.last_t: int | None = None
        self.count = 0
        self.used_t: int | None = None  # time of the sample the latest filled frame took from this stream
        self.signature: tuple | None = None
        self.encoding: str | None = None
        # diagnostics
        self.abs_dt_s: list[float] = []
        self.n = {"exact": 0, "nearest": 0, "interpolated": 0, "held": 0, "dropped": 0}

    def release(self, t: int, value: _Value) -> None:
        self.samples.append((t, value))
        self.first_t = t if self.first_t is None else self.first_t
        self.last_t = t
        self.count += 1

    def prune(self, t_keep: int) -> None:
        """Drop samples no future grid point (all >= t_keep) can use: keep the latest <= t_keep."""
        s = self.samples
        while len(s) >= 2 and s[1][0] <= t_keep:
            s.popleft()

    def has_at_or_after(self, t: int) -> bool:
        return bool(self.samples) and self.samples[-1][0] >= t

    def bracket(self, t: int) -> tuple[tuple[int, _Value] | None, tuple[int, _Value] | None]:
        """(latest sample <= t, earliest sample > t) among the released samples."""
        lo = hi = None
        for sample in self.samples:
            if sample[0] <= t:
                lo = sample
            else:
                hi = sample
                break
        return lo, hi


@dataclass
class _TimeRepair:
    """Per-stream timestamp bookkeeping before release (reorder heap, duplicates, out-of-order)."""

    heap: list = field(default_factory=list)
    seq: int = 0
    max_pushed: int | None = None
    last_released: int | None = None
    duplicates: int = 0
    out_of_order: int = 0
    stamp_fallback: int = 0


# ---------------------------------------------------------------------------------------------
# one episode
# ---------------------------------------------------------------------------------------------
class _EpisodeAligner:
    """Fills the grid of one episode from released samples; frames go straight to the frame store."""

    def __init__(self, recipe: Recipe, specs: list[StreamSpec], file: str, index: int,
                 spill_dir: Path | None, hook: FrameHook | None, camera_info: dict[str, CameraInfoMsg],
                 missing_text: list[str], action_from=None, on_frame: FrameListener | None = None):
        self.recipe, self.file, self.index = recipe, file, index
        self.action_from, self.on_frame = action_from, on_frame
        # Frames waiting for the grid point `action_from.shift` ahead (at most shift + 1 of them): a
        # frame is stored only once it is final, so a writer may read it while alignment goes on.
        self.pending: deque[tuple[int, dict]] = deque()
        self.dt = round(1e9 / recipe.fps)
        self.streams = {s.topic: _Stream(s) for s in specs if s.per_frame}
        self.grid_streams = list(self.streams.values())
        self.spill_dir, self.hook = spill_dir, hook
        self.camera_info = camera_info  # shared, updated by the caller as CameraInfo arrives
        self.cloud_frame = ""           # the native cloud's frame_id (the first message's header)
        self.other_cloud_frames: set[str] = set()  # later frame_ids seen on it (reported once each)
        self.missing_text = missing_text
        self.t0: int | None = None
        self.k = 0                      # next grid index to fill
        self.grid_idx: list[int] = []   # grid index of every stored frame
        self.lacking: dict[int, str] = {}  # dropped grid index -> the topic that had no sample for it
        self.store: dict[str, list | SpillArray] = {}
        self.texts: dict[str, list[str]] = {f: [] for f in missing_text}
        self._text_scan: dict[str, int] = {}  # first_text: frames already looked at
        self.names: dict[str, list[str]] = {}
        self.audio: dict[str, list[np.ndarray]] = {}
        self.audio_rate: dict[str, int] = {}
        self.grid_points = 0

    # -- input -----------------------------------------------------------------------------
    def release(self, topic: str, t: int, value: _Value) -> None:
        self.streams[topic].release(t, value)

    def start_time_bound(self, horizon: int) -> int | None:
        """t0 once every stream has data; else a lower bound used for pruning."""
        firsts = [s.first_t for s in self.grid_streams]
        if all(f is not None for f in firsts):
            return max(firsts)
        return None

    # -- grid ------------------------------------------------------------------------------
    def advance(self, horizon: int, final: bool = False) -> None:
        """Fill every grid point that all streams are ready for, given samples final before `horizon`."""
        if self.t0 is None:
            self.t0 = self.start_time_bound(horizon)
            if self.t0 is None:
                known = [s.first_t for s in self.grid_streams if s.first_t is not None]
                if known:  # t0 >= every first sample seen so far: older samples are useless
                    bound = max(known)
                    for s in self.grid_streams:
                        s.prune(bound)
                return
        end = None
        if final:
            lasts = [s.last_t for s in self.grid_streams if s.spec.sync != "hold"]
            end = min(lasts) if lasts else max(s.last_t for s in self.grid_streams)
        while True:
            t = self.t0 + self.k * self.dt
            if end is not None and t > end:
                if self._past_end_fillable(t):
                    self._fill(t)
                    self.k += 1
                break
            if not final and not all(self._ready(s, t, horizon) for s in self.grid_streams):
                break
            self._fill(t)
            self.k += 1
            for s in self.grid_streams:
                s.prune(self.t0 + self.k * self.dt)

    def _past_end_fillable(self, t: int) -> bool:
        """Whether grid point `t`, just past the span's end, keeps the streams' last samples from being lost
        to rounding: only nearest streams have ended before it, and each offers a sample within tolerance
        that the frame before did not take (so no sample appears twice)."""
        for s in self.grid_streams:
            if s.spec.sync == "hold" or s.last_t >= t:
                continue
            if s.spec.sync != "nearest" or s.last_t == s.used_t or (t - s.last_t) > s.spec.tolerance_s * 1e9:
                return False
        return True

    def _ready(self, s: _Stream, t: int, horizon: int) -> bool:
        sync = s.spec.sync
        if sync == "hold":
            return horizon > t or (bool(s.samples) and s.samples[-1][0] > t)
        if sync == "nearest":  # wait for the next sample: the last one is not repeated past the stream's end
            return s.has_at_or_after(t) or horizon > t + int(max(s.spec.tolerance_s, STALE_S) * 1e9)
        return s.has_at_or_after(t) or horizon > t + int(s.spec.tolerance_s * 1e9)

    def _fill(self, t: int) -> None:
        self.grid_points += 1
        values: dict[str, list[_Value]] = {}
        topics: dict[str, list[str]] = {}  # feature -> the topic of each of its values, in recipe order
        picks: list[tuple[_Stream, str, float, int]] = []
        for s in self.grid_streams:
            got = self._sample(s, t)
            if got is None:
                s.n["dropped"] += 1  # the frame simply does not exist; counted on the stream that lacked data
                self.lacking.setdefault(self.k, s.spec.topic)  # named in the warning if the episode splits here
                return
            value, how, dt_s, t_used = got
            values.setdefault(s.spec.feature, []).append(value)
            topics.setdefault(s.spec.feature, []).append(s.spec.topic)
            picks.append((s, how, dt_s, t_used))
        for s, how, dt_s, t_used in picks:
            s.n[how] += 1
            s.abs_dt_s.append(dt_s)
            s.used_t = t_used

        frame: dict[str, object] = {}
        for feat, vs in values.items():
            if feat in TEXT_FEATURES:
                frame[feat] = vs[0].data
            elif len(vs) == 1:
                frame[feat] = vs[0].data
                if vs[0].names and feat not in self.names:  # named once, from the first frame
                    self.names[feat] = unique_names([(topics[feat][0], vs[0].names)])
            else:  # several topics feed one vector feature: concatenate in recipe order
                frame[feat] = np.concatenate([np.asarray(v.data, np.float64) for v in vs])
                if feat not in self.names:
                    self.names[feat] = unique_names(list(zip(topics[feat], (v.names for v in vs))))
        for feat in self.missing_text:
            frame[feat] = ""
        if self.hook is not None:
            frame.update(self.hook(frame, t, self.camera_info))
        if self.action_from is None:
            self._store_final(self.k, frame)
            return
        # action[k] = source at grid point k + shift; a frame whose target grid point was dropped goes
        self.pending.append((self.k, frame))
        shift, src = self.action_from.shift, self.action_from.source
        while self.pending and self.pending[0][0] + shift <= self.k:
            g, head = self.pending.popleft()
            target = next((f for gf, f in self.pending if gf == g + shift), None)
            if target is not None:
                head["action"] = np.asarray(target[src], np.float32)
                self._store_final(g, head)

    def _store_final(self, grid_k: int, frame: dict) -> None:
        self._store(frame)
        if "action" not in self.names and self.action_from is not None and "action" in frame:
            self.names["action"] = list(self.names.get(self.action_from.source, []))
        self.grid_idx.append(grid_k)
        if self.on_frame is not None:
            self.on_frame(self)

    # -- the episode in progress, read by a writer in another thread ------------------------
    @property
    def ready(self) -> int:
        """Frames stored so far; frames ``0 .. ready - 1`` never change again."""
        return len(self.grid_idx)

    def frame(self, k: int) -> dict[str, object]:
        """Stored frame `k` (< ready): feature -> array (dataset dtype) or str."""
        out: dict[str, object] = {feat: slot[k] for feat, slot in self.store.items()}
        out.update({feat: texts[k] for feat, texts in self.texts.items()})
        return out

    def first_text(self, feature: str) -> str | None:
        """The first non-empty `feature` text of the stored frames; "" when none can come any more (the
        episode does not record that feature); None while a later frame may still bring one."""
        if feature not in self.texts or feature in self.missing_text:
            return ""
        texts, start = self.texts[feature], self._text_scan.get(feature, 0)
        for j in range(start, min(len(texts), self.ready)):
            if texts[j]:
                return texts[j]
        self._text_scan[feature] = min(len(texts), self.ready)
        return None

    def _sample(self, s: _Stream, t: int) -> tuple[_Value, str, float, int] | None:
        """(value, how, |Δt| s, time of the sample taken: the nearer one when interpolated) for grid point t."""
        lo, hi = s.bracket(t)
        spec = s.spec
        if spec.sync == "hold":
            if lo is None:
                return None
            age = (t - lo[0]) / 1e9
            if spec.max_age_s is not None and age > spec.max_age_s:
                return None
            return lo[1], ("exact" if lo[0] == t else "held"), age, lo[0]
        tol = spec.tolerance_s
        if spec.sync == "nearest":
            best = min((x for x in (lo, hi) if x is not None), key=lambda x: abs(x[0] - t), default=None)
            if best is None or abs(best[0] - t) / 1e9 > tol:
                return None
            return best[1], ("exact" if best[0] == t else "nearest"), abs(best[0] - t) / 1e9, best[0]
        # interpolate
        if lo is not None and lo[0] == t:
            return lo[1], "exact", 0.0, t
        if lo is None or hi is None:
            return None  # never extrapolate
        d_lo, d_hi = (t - lo[0]) / 1e9, (hi[0] - t) / 1e9
        if max(d_lo, d_hi) > tol:
            return None
        w = (t - lo[0]) / (hi[0] - lo[0])
        a, b = np.asarray(lo[1].data, np.float64), np.asarray(hi[1].data, np.float64)
        if a.shape != b.shape or not np.issubdtype(a.dtype, np.number):
            return None
        out = a + w * (b - a)
        q = lo[1].quat_slice
        if q is not None:
            out[q] = slerp(a[q], b[q], w)
        return _Value(out, lo[1].names, q), "interpolated", min(d_lo, d_hi), lo[0] if d_lo <= d_hi else hi[0]

    def _store(self, frame: dict) -> None:
        for feat, v in frame.items():
            if isinstance(v, str):
                self.texts.setdefault(feat, []).append(v)
                continue
            arr = np.asarray(v)
            if arr.ndim == 1 and arr.dtype == np.float64:
                arr = arr.astype(np.float32)  # vectors (state, action) are float32 in the dataset
            slot = self.store.get(feat)
            if slot is None:
                if self.spill_dir is not None and arr.nbytes >= SPILL_MIN_BYTES:
                    safe = feat.replace("/", "_")
                    slot = SpillArray(self.spill_dir / f"ep{self.index:04d}.{safe}.raw", arr.shape, arr.dtype)
                else:
                    slot = []
                self.store[feat] = slot
            elif isinstance(slot, SpillArray) and arr.shape != slot.frame_shape:
                raise DataError(f"{feat} changed shape from {slot.frame_shape} to {arr.shape}", file=self.file)
            slot.append(arr)

    # -- output ----------------------------------------------------------------------------
    def finish(self, source: Path, repairs: dict[str, _TimeRepair], metadata: dict) -> AlignedEpisode | None:
        self.advance(horizon=2**62, final=True)
        self.pending.clear()  # their action's grid point never came: dropped (counted in dropped_frames)
        if not self.grid_idx:
            return None
        frames: dict[str, np.ndarray | SpillArray] = {}
        for feat, slot in self.store.items():
            frames[feat] = slot if isinstance(slot, SpillArray) else np.stack(slot)
        texts = {f: list(v) for f, v in self.texts.items()}
        names = dict(self.names)
        audio = {f: AudioMsg(np.concatenate(chunks), self.audio_rate.get(f, 16000))
                 for f, chunks in self.audio.items() if chunks}
        ep = AlignedEpisode(
            source=source, index_in_source=self.index, fps=self.recipe.fps,
            t0_ns=int(self.t0 + self.grid_idx[0] * self.dt),
            frames=frames, texts=texts, feature_names=names, audio=audio, metadata=metadata,
            grid_index=[g - self.grid_idx[0] for g in self.grid_idx],
        )
        ep.gaps = [{"before_frame": k, "from_s": round(self.grid_idx[k - 1] / self.recipe.fps, 4),
                    "to_s": round(self.grid_idx[k] / self.recipe.fps, 4),
                    "missing_frames": self.grid_idx[k] - self.grid_idx[k - 1] - 1,
                    "topics": sorted({self.lacking[g] for g in range(self.grid_idx[k - 1] + 1, self.grid_idx[k])
                                      if g in self.lacking} or {"the derived action's grid point"})}
                   for k in gap_starts(self.grid_idx)]
        ep.diagnostics = self._diagnostics(repairs)
        return ep

    def why_empty(self) -> str:
        """Why no frame came out, naming the streams: the ones without a sample, else the ones whose
        data ends before the span where every stream has data begins (times in s from the first sample)."""
        silent = [f"{t} ({s.spec.feature}): no message" for t, s in self.streams.items() if s.first_t is None]
        if silent:
            return "; ".join(silent)
        t0 = max(s.first_t for s in self.streams.values())
        origin = min(s.first_t for s in self.streams.values())
        ended = [f"{t} ({s.spec.feature}): data {(s.first_t - origin) / 1e9:.3f}-{(s.last_t - origin) / 1e9:.3f} s"
                 for t, s in self.streams.items() if s.spec.sync != "hold" and s.last_t < t0]
        late = next(t for t, s in self.streams.items() if s.first_t == t0)
        return (f"{late} starts at {(t0 - origin) / 1e9:.3f} s, after " + "; ".join(ended)) if ended \
            else "the streams never overlap on a grid point"

    def _diagnostics(self, repairs: dict[str, _TimeRepair]) -> dict:
        topics = {}
        for topic, s in self.streams.items():
            span = ((s.last_t or 0) - (s.first_t or 0)) / 1e9
            q = np.quantile(s.abs_dt_s, [0.5, 0.9, 0.99]).tolist() if s.abs_dt_s else [0.0, 0.0, 0.0]
            r = repairs.get(topic, _TimeRepair())
            topics[topic] = {
                "feature": s.spec.feature, "sync": s.spec.sync, "count": s.count,
                "rate_hz": round((s.count - 1) / span, 3) if s.count > 1 and span > 0 else None,
                "abs_dt_s": {"p50": q[0], "p90": q[1], "p99": q[2], "max": max(s.abs_dt_s, default=0.0)},
                **s.n, "duplicates": r.duplicates, "out_of_order": r.out_of_order,
                "stamp_fallback": r.stamp_fallback,
            }
        dropped_frames = self.grid_points - sum(1 for _ in self.grid_idx)
        return {"fps": self.recipe.fps, "grid_points": self.grid_points, "frames": len(self.grid_idx),
                "dropped_frames": max(dropped_frames, 0), "t0_ns": self.t0, "topics": topics}


# ---------------------------------------------------------------------------------------------
# the recording pass
# ---------------------------------------------------------------------------------------------
class Aligner:
    """Align one recording into episodes per the recipe. ``for ep in Aligner(...).episodes(messages)``.

    messages: ``(stream, log_time_ns, msg)`` in log-time order (the reader contract).
    spill_dir: where large per-frame features are spilled (None = keep in memory: tests, tiny data).
    hook: called on each filled frame to derive features (point clouds).
    """

    def __init__(self, recipe: Recipe, file: str | Path, *, available_topics: Iterable[str] | None = None,
                 spill_dir: Path | None = None, hook: FrameHook | None = None, metadata: dict | None = None,
                 on_frame: FrameListener | None = None):
        self.recipe, self.file = recipe, Path(file)
        self.spill_dir, self.hook, self.on_frame = spill_dir, hook, on_frame
        self.metadata = metadata or {}
        self.warnings: list[str] = []
        self.specs = list(recipe.streams)
        if available_topics is not None:
            self.specs = self._check_topics(set(available_topics))
        self.by_topic: dict[str, StreamSpec] = {s.topic: s for s in self.specs}
        # CameraInfo topic -> every feature it calibrates (a registered RGB + depth pair shares one topic)
        self.info_topics: dict[str, list[str]] = {}
        for s in self.specs:
            if s.camera_info:
                self.info_topics.setdefault(s.camera_info, []).append(s.feature)
        self.skew_ns = int(recipe.max_stamp_skew_s * 1e9) if recipe.time_base == "header" else 0
        self.missing_text = [f for f in TEXT_FEATURES if f in recipe.features()
                             and not any(s.feature == f for s in self.specs)]
        self.has_action = any(s.feature == "action" for s in self.specs) or recipe.action is not None
        # a command stream wins over `action: {from: ...}`
        self.action_from = recipe.action if not any(s.feature == "action" for s in self.specs) else None
        if not self.has_action:
            self.warnings.append("no command stream and no `action: {from: ...}`: converting state only "
                                 "(the dataset has no `action` feature)")

    def _check_topics(self, available: set[str]) -> list[StreamSpec]:
        specs = []
        for s in self.recipe.streams:
            if s.topic in available:
                specs.append(s)
            elif s.required:
                raise DataError(f"required topic missing (recording has: {', '.join(sorted(available)) or 'none'})",
                                file=str(self.file), topic=s.topic)
            elif s.feature in TEXT_FEATURES or s.feature in AUDIO_FEATURES:
                self.warnings.append(f"{s.topic}: optional topic absent; {s.feature} left empty")
            elif any(o.feature == s.feature and o.topic in available for o in self.recipe.streams if o is not s):
                raise DataError(f"optional topic missing but {s.feature} is concatenated from several topics; "
                                "its size would change", file=str(self.file), topic=s.topic)
            else:
                raise DataError(f"optional topic missing and {s.feature} has no default value",
                                file=str(self.file), topic=s.topic)
        for s in specs:
            if s.camera_info and s.camera_info not in available:
                raise DataError(f"depth without CameraInfo: the recipe names {s.camera_info}, which the "
                                "recording lacks" if is_depth_feature(s.feature) else
                                f"{s.feature} names camera_info {s.camera_info}, which the recording lacks",
                                file=str(self.file), topic=s.topic)
        if not any(s.per_frame and s.feature not in TEXT_FEATURES for s in specs):
            raise DataError("no observation stream of the recipe is in this recording "
                            f"(it has: {', '.join(sorted(available)) or 'none'})", file=str(self.file))
        return specs

    def topics(self) -> set[str]:
        t = set(self.by_topic) | set(self.info_topics)
        if self.recipe.episodes.marker:
            t.add(self.recipe.episodes.marker)
        return t

    # -- main loop -------------------------------------------------------------------------
    def episodes(self, messages: Iterator[tuple[str, int, object]]) -> Iterator[AlignedEpisode]:
        split = self.recipe.episodes
        camera_info: dict[str, CameraInfoMsg] = {}   # image feature -> latest intrinsics
        repairs = {s.topic: _TimeRepair() for s in self.specs}
        signatures: dict[str, tuple] = {}
        lacking: dict[str, int] = {}  # topic -> JointStates skipped for not having the recipe's joints
        # topic -> its latest text: an instruction published once (latched) holds into every later episode
        # of a gap- or marker-split recording, and one published before the first start marker counts
        held_text: dict[str, tuple[int, _Value]] = {}
        encodings: dict[str, str] = {}
        index = 0
        ep = self._new_episode(index, camera_info) if split.mode != "marker" else None
        last_log: int | None = None
        file = str(self.file)
        for topic, log_t, msg in messages:
            if split.mode == "gap" and last_log is not None and log_t - last_log > split.gap_s * 1e9:
                done = self._close(ep, repairs)
                if done is not None:
                    yield done
                    index += 1
                repairs = {s.topic: _TimeRepair() for s in self.specs}
                ep = self._new_episode(index, camera_info, held_text)
            last_log = log_t
            if split.mode == "marker" and topic == split.marker:
                if ep is not None:
                    done = self._close(ep, repairs)
                    if done is not None:
                        yield done
                        index += 1
                repairs = {s.topic: _TimeRepair() for s in self.specs}
                ep = None if isinstance(msg, TextMsg) and msg.text.strip().lower() in ("end", "stop") else \
                    self._new_episode(index, camera_info, held_text)
                continue
            if topic in self.info_topics and isinstance(msg, CameraInfoMsg):
                for feature in self.info_topics[topic]:
                    camera_info[feature] = msg
            spec = self.by_topic.get(topic)
            if spec is not None and spec.joints and isinstance(msg, JointStateMsg) and \
                    not set(spec.joints) <= set(msg.name):  # another publisher on the topic (a gripper beside
                lacking[topic] = lacking.get(topic, 0) + 1  # the arm): not this feature's, and not a duplicate
                spec = None
            if spec is not None and ep is None and spec.feature in TEXT_FEATURES and isinstance(msg, TextMsg):
                held_text[topic] = (log_t, _Value(msg.text))
            if spec is not None and ep is not None:
                t = self._time(spec, log_t, msg, repairs[topic])
                if isinstance(msg, PointCloudMsg) and msg.frame_id:
                    self._cloud_frame(ep, spec, msg.frame_id, t)
                if spec.feature in AUDIO_FEATURES:
                    self._audio(ep, spec, msg)
                elif not isinstance(msg, (CameraInfoMsg, AudioInfoMsg)):
                    value = to_value(spec, msg, file, t)
                    sig = _signature(value)
                    enc = getattr(msg, "encoding", None)
                    if topic in signatures and sig != signatures[topic]:
                        before = signatures[topic]
                        if len(sig) == len(before) == 3 and sig[:2] == before[:2]:
                            raise DataError(f"names changed from {list(before[2])} to {list(sig[2])} mid-stream (two "
                                            "publishers on one topic? pick the joints with the recipe's `joints:`)",
                                            file=file, topic=topic, t_ns=t)
                        raise DataError(f"{_sig_text(before)} changed to {_sig_text(sig)} mid-stream",
                                        file=file, topic=topic, t_ns=t)
                    if enc is not None and topic in encodings and enc != encodings[topic]:
                        raise DataError(f"encoding changed from {encodings[topic]} to {enc} mid-stream",
                                        file=file, topic=topic, t_ns=t)
                    signatures[topic], encodings[topic] = sig, enc
                    self._push(ep, topic, t, value, repairs[topic])
                    if spec.feature in TEXT_FEATURES:
                        held_text[topic] = (t, value)
            if ep is not None:
                horizon = log_t - self.skew_ns
                self._release_until(ep, repairs, horizon)
                ep.advance(horizon)
        for topic, n in lacking.items():
            self.warnings.append(f"{topic}: {n} JointState message(s) without the recipe's joints "
                                 f"{self.by_topic[topic].joints} skipped (another publisher on the topic)")
        if ep is not None:
            done = self._close(ep, repairs)
            if done is not None:
                yield done

    def _new_episode(self, index: int, camera_info: dict,
                     held_text: dict[str, tuple[int, _Value]] | None = None) -> _EpisodeAligner:
        ep = _EpisodeAligner(self.recipe, self.specs, str(self.file), index, self.spill_dir, self.hook,
                             camera_info, self.missing_text, self.action_from, self.on_frame)
        for topic, (t, value) in (held_text or {}).items():  # the instruction still in force
            if topic in ep.streams:
                ep.release(topic, t, value)
        return ep

    def _close(self, ep: _EpisodeAligner, repairs: dict[str, _TimeRepair]) -> AlignedEpisode | None:
        self._release_until(ep, repairs, 2**62)
        for s in self.specs:
            if is_depth_feature(s.feature) and s.feature not in ep.camera_info:
                raise DataError("depth without CameraInfo: " + (f"no message on {s.camera_info}" if s.camera_info
                                else "the recipe names no `camera_info` topic for it"),
                                file=str(self.file), topic=s.topic)
        done = ep.finish(self.file, repairs, dict(self.metadata))
        if done is None:
            self.warnings.append(f"episode {ep.index}: empty (no span where every stream has data: {ep.why_empty()})")
            return None
        done.camera_info = {f: ci for f, ci in ep.camera_info.items()}
        done.pointcloud_frame = ep.cloud_frame
        for w in self.warnings:
            done.diagnostics.setdefault("warnings", []).append(w)
        return done

    def _cloud_frame(self, ep: _EpisodeAligner, spec: StreamSpec, frame_id: str, t: int) -> None:
        """Keep the native cloud's frame for the episode MCAP (Foxglove places the points by it). One that
        changes mid-episode (two lidars on one topic) is reported once per episode and the first kept:
        the points are data either way, the frame only their label in the episode MCAP."""
        if not ep.cloud_frame:
            ep.cloud_frame = frame_id
        elif frame_id != ep.cloud_frame and frame_id not in ep.other_cloud_frames:
            ep.other_cloud_frames.add(frame_id)
            self.warnings.append(f"episode {ep.index}: {spec.topic} frame_id changed from {ep.cloud_frame!r} to "
                                 f"{frame_id!r} at {t / 1e9:.3f} s (two publishers?); the episode MCAP labels "
                                 f"its cloud {ep.cloud_frame!r}")

    def _time(self, spec: StreamSpec, log_t: int, msg, rep: _TimeRepair) -> int:
        if self.recipe.time_base == "log":
            return log_t
        stamp = getattr(msg, "stamp_ns", None)
        if not stamp:  # missing or 0 -> log time (drivers that never fill the header)
            rep.stamp_fallback += 1
            return log_t
        if abs(stamp - log_t) > self.skew_ns:
            raise DataError(f"header stamp is {(stamp - log_t) / 1e9:+.3f} s from the log time "
                            f"(max_stamp_skew_s = {self.recipe.max_stamp_skew_s}); use time_base: log "
                            "or raise the limit", file=str(self.file), topic=spec.topic, t_ns=stamp)
        return int(stamp)

    def _push(self, ep: _EpisodeAligner, topic: str, t: int, value: _Value, rep: _TimeRepair) -> None:
        reject = self.recipe.timestamps == "reject"
        if rep.max_pushed is not None and t <= rep.max_pushed:
            kind = "duplicated" if t == rep.max_pushed or any(x[0] == t for x in rep.heap) else "out of order"
            if reject:
                raise DataError(f"timestamp {kind} (previous {rep.max_pushed / 1e9:.9f} s); "
                                "set `timestamps: repair` to sort and drop duplicates",
                                file=str(self.file), topic=topic, t_ns=t)
            if kind == "duplicated" or (rep.last_released is not None and t <= rep.last_released):
                rep.duplicates += kind == "duplicated"
                rep.out_of_order += kind != "duplicated"
                return  # a duplicate, or too late to insert in order: dropped and reported
            rep.out_of_order += 1
        rep.max_pushed = t if rep.max_pushed is None else max(rep.max_pushed, t)
        heapq.heappush(rep.heap, (t, rep.seq, value))
        rep.seq += 1

    def _release_until(self, ep: _EpisodeAligner, repairs: dict[str, _TimeRepair], horizon: int) -> None:
        for topic, rep in repairs.items():
            while rep.heap and rep.heap[0][0] < horizon:
                t, _, value = heapq.heappop(rep.heap)
                if topic in ep.streams:
                    ep.release(topic, t, value)
                rep.last_released = t

    def _audio(self, ep: _EpisodeAligner, spec: StreamSpec, msg) -> None:
        if isinstance(msg, AudioInfoMsg):
            ep.audio_rate[spec.feature] = msg.sample_rate
        elif isinstance(msg, AudioMsg):
            ep.audio.setdefault(spec.feature, []).append(np.asarray(msg.samples, np.int16))
            ep.audio_rate.setdefault(spec.feature, msg.sample_rate)


def _sig_text(sig: tuple) -> str:
    if sig and isinstance(sig[0], tuple):
        shape = sig[0]
        return "x".join(str(s) for s in shape[:2][::-1]) + (f"x{shape[2]}" if len(shape) > 2 else "") \
            if len(shape) >= 2 else f"length {shape[0]}"
    return str(sig[0])


def align_recording(recipe: Recipe, path: str | Path, messages, **kwargs) -> list[AlignedEpisode]:
    """Convenience for tests and small recordings: every episode of `messages`, frames in memory."""
    return list(Aligner(recipe, path, **kwargs).episodes(iter(messages)))
