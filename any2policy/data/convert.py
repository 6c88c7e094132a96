"""`any2policy convert`: recordings -> one LeRobot v3 dataset + per-episode MCAP + instruction assets + card.

Design for crash safety and scale:

1. **Discover** the recordings (files, bag folders, plain folders, folders of them) in a fixed order.
2. **Shard**: each recording is converted on its own into ``OUT/.staging/<stable id>/`` (a complete
   one-recording lerobot dataset, its episode MCAPs, ``shard.json``), written through
   :func:`atomic_dir`, so a SIGKILL leaves either a finished shard or nothing. Shards run in
   parallel worker processes (``--workers``) or as Ray tasks (``--backend ray``).
3. **Merge**: the finished shards are aggregated in discovery order with lerobot's
   ``aggregate_datasets`` (stream copy of videos, parquet concatenation, stats merge) into
   ``OUT/.staging/merged``, which is then moved into ``OUT``. Episode indices therefore never depend on
   which worker finished first: ``--workers 2`` writes the same dataset as ``--workers 1``.
4. ``--resume`` keeps shards made with the same recipe (fingerprint) and recording (size, mtime), and
   converts only the rest; the merge is always redone from the shards (it is cheap).

Bad input is reported per recording as one line (file, topic, time); ``--on-error skip`` keeps going,
``fail`` stops with a non-zero exit. A truncated recording is salvaged (its readable prefix is
converted, with a warning) unless ``--on-error fail``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from any2policy.common.errors import Any2PolicyError, ConfigError, DataError, TruncatedRecording
from any2policy.common.io import atomic_dir, atomic_write_json, atomic_write_text, clean_stale_tmp
from any2policy.common.log import get_logger, progress
from any2policy.data.episode import AlignedEpisode
from any2policy.data.lerobot_v2 import V2_VERSIONS, lerobot_version, upgrade_v2
from any2policy.data.messages import TransformMsg
from any2policy.data.recipe import Recipe
from any2policy.data.writers.card import SIDECAR  # meta/any2policy: the converter's sidecar

log = get_logger(__name__)

STAGING = ".staging"
# Entries of OUT that a conversion owns (replaced when the merge is published).
PUBLISHED = ("meta", "data", "videos", "images", "mcap", "README.md")


@dataclass
class ConvertOptions:
    """What `any2policy convert` was asked to do."""

    inputs: list[Path]                  # recordings or folders of recordings
    out: Path                           # dataset root to write
    recipe: Path | Recipe | None = None  # recipe file / object; None = auto recipe of the first recording
    workers: int = 1                    # recordings converted in parallel
    resume: bool = False                # reuse finished shards of an earlier run
    on_error: str = "skip"              # skip | fail
    backend: str = "local"              # local | ray
    depth_codec: str | None = None      # override recipe.depth_codec (hevc | image)
    write_mcap: bool = True             # per-episode Foxglove MCAP in OUT/mcap/
    write_assets: bool = True           # instruction assets + dataset card (modalities' functions)


@dataclass
class ShardResult:
    """What one worker reports for one recording."""

    source: str                         # recording path
    shard: str | None = None            # shard folder name under .staging (None = failed)
    episodes: int = 0
    frames: int = 0
    error: str | None = None            # one-line reason when the recording was skipped
    warnings: list[str] = field(default_factory=list)
    reused: bool = False                # shard came from an earlier run (--resume)
    seconds: float = 0.0


@dataclass
class ConvertSummary:
    """The end-of-run report: counts, skipped recordings with reasons, warnings."""

    out: Path
    results: list[ShardResult]
    episodes: int = 0
    frames: int = 0
    seconds: float = 0.0
    fail: bool = False                  # --on-error fail and something failed
    warnings: list[str] = field(default_factory=list)  # run-level: the auto recipe's, the dataset's

    @property
    def skipped(self) -> list[ShardResult]:
        return [r for r in self.results if r.error]

    @property
    def exit_code(self) -> int:
        if self.fail:
            return 2
        return 0 if self.episodes > 0 or not self.results else 1

    def text(self) -> str:
        ok = [r for r in self.results if not r.error]
        lines = [(f"converted {len(ok)}/{len(self.results)} recordings -> {self.episodes} episodes, "
                 f"{self.frames} frames in {self.seconds:.1f} s -> {self.out}")]
        reused = sum(r.reused for r in ok)
        if reused:
            lines.append(f"  reused {reused} finished shard(s) (--resume)")
        for w in self.warnings:
            lines.append(f"  warning: {w}")
        for r in self.results:
            for w in r.warnings:
                lines.append(f"  warning: {w}")
        for r in self.skipped:
            # under --on-error fail the run stopped at this recording: it was not skipped
            lines.append(f"  {'failed (--on-error fail)' if self.fail else 'skipped'}: {r.error}")
        if self.episodes == 0 and self.results and not self.fail:
            lines.append("  no episode was written")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# discovery
# ---------------------------------------------------------------------------------------------
def discover(inputs: list[Path]) -> list[Path]:
    """Recordings in `inputs`, in a fixed order (inputs in order, folder contents sorted), no duplicates.

    What counts as a recording (MCAP, ROS 1 bag, ROS 2 bag folder, plain episode folder) is the
    readers' decision (:func:`discover_recordings`).
    """
    from any2policy.data.readers.registry import discover_recordings

    seen, unique = set(), []
    for inp in inputs:
        for p in discover_recordings(Path(inp)):
            key = p.resolve()
            if key not in seen:
                seen.add(key)
                unique.append(p)
    return unique


def stable_id(path: Path) -> str:
    """Shard name for a recording: readable stem + hash of its absolute path."""
    h = hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:10]
    stem = "".join(c if c.isalnum() or c in "-_" else "_" for c in path.stem)[:40]
    return f"{stem}-{h}"


def recording_stamp(path: Path) -> dict:
    """Size + mtime of a recording (all files of a folder): a changed recording invalidates its shard."""
    files = [path] if path.is_file() else sorted(f for f in path.rglob("*") if f.is_file())
    return {"bytes": sum(f.stat().st_size for f in files),
            "mtime_ns": max((f.stat().st_mtime_ns for f in files), default=0)}


# ---------------------------------------------------------------------------------------------
# one recording -> one shard (runs in a worker)
# ---------------------------------------------------------------------------------------------
def pointcloud_hook(recipe: Recipe):
    """The frame hook that adds observation.pointcloud [N, 6] + mask [N] (or None without point clouds)."""
    pc = recipe.pointcloud
    has_topic = any(s.feature == "observation.pointcloud" for s in recipe.streams)
    if pc is None and not has_topic:
        return None
    from any2policy.data.pointcloud import PointCloudConfig, depth_to_points, process_points

    if pc is not None:
        cfg = PointCloudConfig(num_points=pc.num_points, crop_min=pc.crop_min and tuple(pc.crop_min),
                               crop_max=pc.crop_max and tuple(pc.crop_max), voxel_size=pc.voxel_size, seed=pc.seed)
        extrinsics = np.asarray(pc.extrinsics, np.float64) if pc.frame == "world" else None
        period = int(1e9 / pc.rate_hz) if pc.rate_hz else None
    else:
        cfg, extrinsics, period = PointCloudConfig(), None, None
    last: dict = {"slot": None, "value": None}

    def hook(frame: dict, t_ns: int, camera_info: dict) -> dict:
        if period is not None:  # compute at rate_hz, hold in between (a cloud never comes from the future)
            slot = t_ns // period
            if slot == last["slot"]:
                return last["value"]
            last["slot"] = slot
        if pc is not None and pc.source in frame:
            info = camera_info.get(pc.source)
            if info is None:
                raise DataError(f"point clouds from {pc.source} need its CameraInfo", t_ns=t_ns)
            rgb = frame.get(pc.rgb_from) if pc.rgb_from else None
            depth = frame[pc.source]
            if info.width and info.height and (info.height, info.width) != depth.shape[:2]:
                topic = next((st.camera_info for st in recipe.streams if st.feature == pc.source), None)
                raise DataError(f"{pc.source} is {depth.shape[1]}x{depth.shape[0]} but its CameraInfo ({topic}) is for "
                                f"{info.width}x{info.height}: another camera's intrinsics would misplace every point",
                                t_ns=t_ns)
            if rgb is not None and rgb.shape[:2] != depth.shape[:2]:
                raise DataError(f"{pc.rgb_from} ({rgb.shape[1]}x{rgb.shape[0]}) is not registered to "
                                f"{pc.source} ({depth.shape[1]}x{depth.shape[0]}): drop pointcloud.rgb_from",
                                t_ns=t_ns)
            points, mask = depth_to_points(depth, info.K, rgb, cfg, extrinsics)
        else:
            xyz, rgb = frame["observation.pointcloud"]
            points, mask = process_points(xyz, rgb, cfg, extrinsics)
        last["value"] = {"observation.pointcloud": points, "observation.pointcloud_mask": mask}
        return last["value"]

    return hook


def resolve_task(ep: AlignedEpisode, recipe: Recipe, tasks: dict[str, list[str]]) -> tuple[str, str | None]:
    """(lerobot task text, task name): tasks.yaml texts[0] > recorded instruction > metadata task > name."""
    spoken = next((t for t in ep.texts.get("instruction.text", []) if t), "")
    return task_for(ep.metadata, spoken, recipe, tasks)


def early_task(live, metadata: dict, recipe: Recipe, tasks: dict[str, list[str]]) -> tuple[str, str | None] | None:
    """:func:`resolve_task` of the episode being aligned (`live`, sync's episode in progress) as soon as
    its frames so far decide it; None while a later recorded instruction could still change it."""
    spoken = live.first_text("instruction.text")
    if spoken is None and not tasks.get(_task_name(metadata) or ""):  # the rule still waits for the instruction
        return None
    return task_for(metadata, spoken or "", recipe, tasks)


def _task_name(metadata) -> str | None:
    meta = metadata.get("episode", metadata) if isinstance(metadata, dict) else {}
    return meta.get("task") if isinstance(meta, dict) else None


def task_for(metadata, spoken: str, recipe: Recipe, tasks: dict[str, list[str]]) -> tuple[str, str | None]:
    """The task rule of :func:`resolve_task`, given the episode's first recorded instruction (or "")."""
    name = _task_name(metadata)
    if name and name in tasks and tasks[name]:
        return tasks[name][0], name
    if spoken:
        return spoken, name
    if name:
        return str(name).replace("-", " ").replace("_", " "), name
    return recipe.name.replace("-", " ").replace("_", " "), None


_TASK_TEXTS: dict[tuple, dict[str, list[str]]] = {}


def recipe_task_texts(recipe: Recipe) -> dict[str, list[str]]:
    """Task name -> paraphrases from the recipe's tasks.yaml (the modalities' loader), {} without one.

    Parsed once per process and file version (path, size, mtime): every shard asks for it, and the
    parent parses it before forking the workers, which inherit the result."""
    if recipe.instructions is None:
        return {}
    from any2policy.data.instructions import load_tasks_yaml

    path = Path(recipe.instructions)
    try:
        st = path.stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    except OSError:
        key = None  # missing: load_tasks_yaml says so
    if key is None or key not in _TASK_TEXTS:
        spec = load_tasks_yaml(path)
        texts = {name: list(t.texts) for name, t in spec.tasks.items()}
        if key is None:
            return texts
        _TASK_TEXTS[key] = texts
    return {name: list(texts) for name, texts in _TASK_TEXTS[key].items()}


def is_static_tf_topic(topic: str) -> bool:
    """``/tf_static`` (also namespaced, ``/robot/tf_static``): transforms latched once, valid for the whole recording."""
    return topic.rstrip("/").endswith("tf_static")


class _StaticTransforms:
    """Wrap a message iterator: TransformMsg on tf_static topics are collected (child frame -> latest
    transform) and only the aligner's own topics are passed on (a recipe may also map /tf_static)."""

    def __init__(self, it, aligner_topics: set[str]):
        self.it, self.aligner_topics = it, aligner_topics
        self.by_child: dict[str, dict] = {}

    def __iter__(self):
        for topic, t, msg in self.it:
            if is_static_tf_topic(topic) and isinstance(msg, TransformMsg):
                self.by_child[msg.child] = transform_entry(msg.parent, msg.child, msg.translation, msg.rotation_xyzw)
            if topic in self.aligner_topics:
                yield topic, t, msg


def transform_entry(parent: str, child: str, translation, rotation_xyzw) -> dict:
    """One ``episode.metadata["transforms"]`` entry: the pose of `child` in `parent` (ROS tf convention)."""
    return {"parent": str(parent), "child": str(child),
            "translation": [float(x) for x in np.asarray(translation, float).ravel()[:3]],
            "rotation_xyzw": [float(x) for x in np.asarray(rotation_xyzw, float).ravel()[:4]]}


def camera_frame(ep: AlignedEpisode, feature: str) -> str:
    """The optical frame of an image feature: its CameraInfo frame_id, else the feature's last name part
    (the episode MCAP labels images the same way, so /tf and the images agree)."""
    info = ep.camera_info.get(feature)
    return info.frame_id if info is not None and info.frame_id else feature.rsplit(".", 1)[-1]


def recipe_transforms(ep: AlignedEpisode, recipe: Recipe) -> list[dict]:
    """The recipe's camera extrinsics (``pointcloud.extrinsics``, camera optical frame -> world) as a transform."""
    pc = recipe.pointcloud
    if pc is None or pc.extrinsics is None or pc.source not in ep.frames:
        return []
    from scipy.spatial.transform import Rotation

    T = np.asarray(pc.extrinsics, np.float64)
    return [transform_entry("world", camera_frame(ep, pc.source), T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat())]


def pair_camera_info(ep: AlignedEpisode, recipe: Recipe) -> None:
    """Give an RGB feature without intrinsics those of the depth camera it is registered to: the recipe's
    ``pointcloud.rgb_from`` pairing, or the same camera namespace (``/camera/scene/image_raw`` and
    ``/camera/scene/depth``). Only when both have the same resolution (else the intrinsics would be wrong)."""
    topic_of = {s.feature: s.topic for s in recipe.streams}
    depths = [f for f in ep.camera_info if f.startswith("observation.images.") and f.endswith("_depth")]
    pc = recipe.pointcloud
    for rgb in [f for f in ep.frames if f.startswith("observation.images.") and not f.endswith("_depth")]:
        if rgb in ep.camera_info:
            continue
        ns = topic_of.get(rgb, "").rsplit("/", 1)[0]
        partner = next((d for d in depths if (pc is not None and pc.rgb_from == rgb and pc.source == d)
                        or (ns and topic_of.get(d, "").rsplit("/", 1)[0] == ns)), None)
        if partner is not None and tuple(ep.frames[rgb].shape[1:3]) == tuple(ep.frames[partner].shape[1:3]):
            ep.camera_info[rgb] = ep.camera_info[partner]


def attach_calibration(ep: AlignedEpisode, recipe: Recipe, static_tf: dict[str, dict]) -> None:
    """What the episode MCAP needs beyond the frames: RGB intrinsics from the paired depth camera and
    ``metadata["transforms"]`` = the recording's tf_static + the recipe's extrinsics (the recipe wins for a
    frame both give: it is what the point clouds were computed with)."""
    pair_camera_info(ep, recipe)
    by_child = dict(static_tf)
    by_child.update({tf["child"]: tf for tf in recipe_transforms(ep, recipe)})
    if by_child:
        ep.metadata["transforms"] = list(by_child.values())


def mcap_config(recipe: Recipe):
    """Episode MCAP options from the recipe: world-frame clouds are labelled ``world``, not the camera's frame."""
    from any2policy.data.writers.mcap_episode import McapEpisodeConfig

    pc = recipe.pointcloud
    return McapEpisodeConfig(pointcloud_frame="world" if pc is not None and pc.frame == "world" else None,
                             pointcloud_depth=pc.source if pc is not None else None)


class _Salvage:
    """Wrap a message iterator: a TruncatedRecording ends it cleanly (prefix kept) and is remembered."""

    def __init__(self, it, fail: bool):
        self.it, self.fail, self.error = it, fail, None

    def __iter__(self):
        try:
            yield from self.it
        except TruncatedRecording as e:
            if self.fail:
                raise
            self.error = e


def convert_recording(path: str, recipe: Recipe, staging: str, on_error: str = "skip",
                      write_mcap: bool = True) -> ShardResult:
    """Convert one recording into ``staging/<stable id>/``. Never raises for bad input: errors go in the result."""
    t_start = time.time()
    path_p = Path(path)
    name = stable_id(path_p)
    result = ShardResult(source=str(path))
    try:
        result = _convert_recording(path_p, recipe, Path(staging), name, on_error, write_mcap, result)
    except Any2PolicyError as e:
        result.error = e.at(file=str(path)).__str__() if isinstance(e, DataError) else str(e)
    except Exception as e:  # noqa: BLE001 - a bug or library failure: still one line, traceback at debug level
        log.debug("converting %s failed:\n%s", path, traceback.format_exc())
        result.error = f"{path}: internal error while converting: {type(e).__name__}: {e}"
    result.seconds = time.time() - t_start
    return result


class _Stopped(Exception):
    """Raised inside the aligner thread when the writer gave up (its error is the one reported)."""


class _AlignThread:
    """Run the aligner -- align, point clouds, spill -- in a producer thread fed by a reader thread
    (MCAP chunks, CDR, JPEG decoding: :meth:`read_ahead`), so that both overlap lerobot's writer
    (``add_frame`` and its encoder threads) in the calling thread.

    ``events()`` yields, in order, ``("frame", live)`` after each stored frame (`live` = the episode in
    progress; its frames ``< live.ready`` are final) and ``("episode", AlignedEpisode)`` when an episode
    is complete, and re-raises the aligner's exception in the caller. The frames themselves stay in the
    aligner's spill, so a writer that lags behind (or waits for the episode's task) costs no memory.
    """

    def __init__(self):
        import queue
        import threading

        self._events: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def frame_ready(self, live) -> None:
        """The aligner's ``on_frame`` listener (runs in the producer thread)."""
        if self._stop.is_set():
            raise _Stopped
        self._events.put(("frame", live))

    def read_ahead(self, messages, maxsize: int = 16):
        """Iterate `messages` in a reader thread, at most `maxsize` messages ahead of the aligner (a
        bounded queue: ~20 MB of decoded 640x480 frames); the reader's exception (a truncated recording)
        is raised at its place in the stream. A stopped pipeline ends both at the next message."""
        import queue
        import threading

        q: queue.Queue = queue.Queue(maxsize=maxsize)

        def put(item) -> bool:
            while not self._stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def run():
            try:
                for m in messages:
                    if not put(("message", m)):
                        return
                put(("end", None))
            except BaseException as e:  # noqa: BLE001 - re-raised in the aligner thread
                put(("error", e))

        reader = threading.Thread(target=run, name="any2policy-read", daemon=True)
        self._threads.append(reader)
        reader.start()
        while True:
            try:
                kind, obj = q.get(timeout=0.1)
            except queue.Empty:
                if self._stop.is_set():
                    raise _Stopped from None
                continue
            if kind == "end":
                return
            if kind == "error":
                raise obj
            if self._stop.is_set():
                raise _Stopped
            yield obj

    def start(self, episodes) -> None:
        import threading

        def run():
            try:
                for ep in episodes:
                    self._events.put(("episode", ep))
                self._events.put(("end", None))
            except _Stopped:
                pass
            except BaseException as e:  # noqa: BLE001 - handed to the caller, which reports it
                self._events.put(("error", e))

        aligner = threading.Thread(target=run, name="any2policy-align", daemon=True)
        self._threads.append(aligner)
        aligner.start()

    def events(self):
        while True:
            kind, obj = self._events.get()
            if kind == "end":
                return
            if kind == "error":
                raise obj
            yield kind, obj

    def close(self) -> None:
        """Stop the reader and the aligner (if they still run) and wait for them: the recording is
        closed after this."""
        self._stop.set()
        for t in self._threads:
            t.join()


def _convert_recording(path: Path, recipe: Recipe, staging: Path, name: str, on_error: str,
                       write_mcap: bool, result: ShardResult) -> ShardResult:
    from any2policy.data.readers import open_recording
    from any2policy.data.sync import Aligner, gap_starts
    from any2policy.data.writers.lerobot import LeRobotWriter, LeRobotWriterConfig, frame_features

    tasks = recipe_task_texts(recipe)
    cfg = LeRobotWriterConfig(repo_id=recipe.repo_id, fps=recipe.fps, robot_type=recipe.robot_type,
                              depth_codec=recipe.depth_codec, video_codec=recipe.video_codec,
                              video_causal=recipe.video_causal)
    rows: list[dict] = []
    writer: LeRobotWriter | None = None
    pipe = _AlignThread()
    with atomic_dir(staging / name) as tmp, open_recording(path) as rec:
        available = {s.name for s in rec.streams()}
        metadata = rec.metadata()
        aligner = Aligner(recipe, path, available_topics=available, spill_dir=tmp / "spill",
                          hook=pointcloud_hook(recipe), metadata=metadata, on_frame=pipe.frame_ready)
        tf_topics = {t for t in available if is_static_tf_topic(t)}
        topics = sorted((aligner.topics() & available) | tf_topics)
        messages = _Salvage(pipe.read_ahead(rec.messages(streams=topics)), on_error == "fail")
        static_tf = _StaticTransforms(messages, aligner.topics())
        live, written, task = None, 0, None  # the episode being streamed into lerobot
        saved: list[int] = []  # frames of each part of `live` saved so far (a gap ends a part: see gap_starts)

        def write(upto: int, text: str) -> None:
            """Stream frames written..upto of `live` into lerobot, saving an episode at every gap."""
            nonlocal written
            grid = live.grid_idx
            for k in range(written, upto):
                if k > 0 and grid[k] != grid[k - 1] + 1:
                    saved.append(writer.save_episode(live.file))
                writer.add_frame(live.frame(k), text)
            written = upto

        try:
            pipe.start(aligner.episodes(iter(static_tf)))
            for kind, obj in pipe.events():
                if kind == "frame":
                    if obj is not live:  # an episode's first frame: the dataset's features are known now
                        live, written, task, saved = obj, 0, None, []
                        first = live.frame(0)
                        if writer is None:
                            features = frame_features(first, live.names, cfg)
                            if "action" in features and (meaning := recipe.action_info()) is not None:
                                features["action"]["info"] = meaning
                            writer = LeRobotWriter(tmp / "ds", cfg, features)
                        writer.check_features(first, path)
                    task = task or early_task(live, metadata, recipe, tasks)
                    if task is not None:  # else: wait in the spill until the recorded instruction says
                        write(live.ready, task[0])  # one snapshot: the aligner thread keeps adding frames
                    continue
                ep = obj
                attach_calibration(ep, recipe, static_tf.by_child)
                final = resolve_task(ep, recipe, tasks)
                if task is not None and task != final:
                    raise RuntimeError(f"episode {ep.index_in_source}: task {task} decided early, {final} at the end")
                task_text, task_name = final
                write(live.ready, task_text)
                saved.append(writer.save_episode(ep.source))
                if not len(saved) == len(ep.parts()) == len(gap_starts(live.grid_idx)) + 1:  # one rule, two views
                    raise RuntimeError(f"episode {ep.index_in_source}: {len(saved)} parts written, gaps {ep.gaps}")
                for gap in ep.gaps:
                    result.warnings.append(
                        f"{path}: episode {ep.index_in_source}: no frame from {gap['from_s']:.3f} s to "
                        f"{gap['to_s']:.3f} s after its start ({gap['missing_frames']} grid frame(s); no sample "
                        f"in tolerance or a stale hold on {', '.join(gap['topics'])}): split into two episodes "
                        "there, so that frame_index / fps stays true time")
                live = None
                parts = ep.parts()
                for (a, b), n in zip(parts, saved):
                    part = ep if len(parts) == 1 else ep.part(a, b, tmp / "spill")
                    rows.append(_episode_row(path, part, n, task_text, task_name, tmp, len(rows), write_mcap, recipe))
                if len(parts) > 1:
                    _episode_row_cleanup(ep)
        except BaseException:
            if writer is not None:
                with contextlib.suppress(Exception):  # the original error is the one to report
                    writer.abort()
            raise
        finally:
            pipe.close()
        result.warnings.extend(aligner.warnings)
        if messages.error is not None:
            if writer is None:  # nothing before the damage made a frame: the damage is the reason
                raise messages.error.__class__(
                    f"{messages.error.message}; nothing before the damage makes a frame", file=str(path),
                    t_ns=messages.error.t_ns, offset=messages.error.offset)
            result.warnings.append(f"{messages.error} -- salvaged the readable prefix "
                                   "(use --on-error fail to reject damaged recordings)")
        if writer is None:
            prefix = ": empty (no span where every stream has data: "
            why = [w.split(prefix, 1)[1].removesuffix(")") for w in aligner.warnings if prefix in w]
            raise DataError("empty episode: no span where every stream of the recipe has data"
                            + (f" ({' | '.join(why)})" if why else ""), file=str(path))
        writer.finalize()
        shutil.rmtree(tmp / "spill", ignore_errors=True)
        atomic_write_json(tmp / "shard.json", {
            "source": str(path), "recording": recording_stamp(path), "recipe": recipe.fingerprint(),
            "episodes": rows, "warnings": result.warnings, "features": _jsonable(features)})
    result.shard, result.episodes, result.frames = name, len(rows), sum(r["frames"] for r in rows)
    return result


def _episode_row(path: Path, ep: AlignedEpisode, n: int, task: str, task_name: str | None, tmp: Path, seg: int,
                 write_mcap: bool, recipe: Recipe) -> dict:
    """shard.json's row of a written episode; writes its recorded audio and (optionally) its MCAP."""
    row = {"source": str(path), "index_in_source": ep.index_in_source, "frames": n, "task": task,
           "task_name": task_name, "t0_ns": ep.t0_ns, "metadata": _jsonable(ep.metadata),
           "scene_id": scene_of(ep.metadata, recipe.episodes.scene_id),
           "diagnostics": ep.diagnostics,
           "camera_info": {f: _camera_info_json(ci) for f, ci in ep.camera_info.items()}}
    if ep.audio:
        row["audio"] = _write_audio(tmp / "audio", seg, ep)
    if "part" in ep.diagnostics:  # one stretch of a recording episode split at a gap (convert's warning)
        row["part"] = ep.diagnostics["part"]
    if write_mcap:
        from any2policy.data.writers.mcap_episode import write_episode_mcap

        ep.task = task
        ep.task_name = task_name
        write_episode_mcap(tmp / "mcap" / f"seg_{seg:04d}.mcap", ep, mcap_config(recipe))
    _episode_row_cleanup(ep)
    return row


def _episode_row_cleanup(ep: AlignedEpisode) -> None:
    """Delete the spill of an episode whose parts were written (each part has its own copy)."""
    for arr in ep.frames.values():
        if hasattr(arr, "close"):
            arr.close(delete=True)


def _write_audio(folder: Path, seg: int, ep: AlignedEpisode) -> dict:
    """The recorded spoken instruction of an episode as wav (16-bit PCM, its own rate)."""
    import soundfile as sf

    out = {}
    for feat, a in ep.audio.items():
        folder.mkdir(parents=True, exist_ok=True)
        p = folder / f"seg_{seg:04d}.{feat.split('.')[-1]}.wav"
        sf.write(p, np.asarray(a.samples, np.int16), int(a.sample_rate), subtype="PCM_16")
        out[feat] = {"file": p.name, "sample_rate": int(a.sample_rate), "samples": len(a.samples)}
    return out


def _camera_info_json(ci) -> dict:
    return {"width": int(ci.width), "height": int(ci.height), "K": np.asarray(ci.K, float).reshape(3, 3).tolist(),
            "D": np.asarray(ci.D, float).ravel().tolist(), "distortion_model": ci.distortion_model,
            "frame": ci.frame_id}


def scene_of(metadata, path: str) -> str | None:
    """The scene id at the dotted `path` of a recording's metadata (`episode.scene_id`), or None."""
    node = metadata
    for part in path.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return None if node in (None, "") else str(node)


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


# ---------------------------------------------------------------------------------------------
# orchestration
# ---------------------------------------------------------------------------------------------
def load_recipe(opts: ConvertOptions, recordings: list[Path]) -> Recipe:
    if isinstance(opts.recipe, Recipe):
        recipe = opts.recipe
    elif opts.recipe is not None:
        recipe = Recipe.load(opts.recipe)
    else:
        if not recordings:
            raise ConfigError("no recording found to build an auto recipe from")
        recipe = Recipe.from_auto(recordings[0])
        log.info("no --recipe: using the auto recipe of %s (`any2policy recipe %s` prints it)",
                 recordings[0], recordings[0])
    if opts.depth_codec:
        recipe.depth_codec = opts.depth_codec
    return recipe


def _reusable(shard: Path, recipe: Recipe, path: Path, write_mcap: bool) -> dict | None:
    meta_path = shard / "shard.json"
    if not meta_path.is_file():
        return None
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if meta.get("recipe") != recipe.fingerprint() or meta.get("recording") != recording_stamp(path):
        return None
    if write_mcap and not all((shard / "mcap" / f"seg_{i:04d}.mcap").is_file() for i in range(len(meta["episodes"]))):
        return None  # converted with --no-mcap: its episodes' MCAP files were never written
    return meta


def convert(opts: ConvertOptions) -> ConvertSummary:
    """Run a whole conversion (see the module docstring). Raises only for a bad command line / recipe."""
    t_start = time.time()
    out = Path(opts.out)
    if opts.on_error not in ("skip", "fail"):
        raise ConfigError(f"--on-error {opts.on_error!r}: expected skip or fail")
    if len(opts.inputs) == 1 and lerobot_version(opts.inputs[0]) is not None:
        return _upgrade_lerobot(opts)
    recordings = discover(opts.inputs)
    if not recordings:
        raise DataError("no recording found (.mcap, .bag, ROS 2 bag folder, plain folder)",
                        file=", ".join(map(str, opts.inputs)))
    recipe = load_recipe(opts, recordings)
    staging = out / STAGING
    check_out_folder(out, opts.resume, recover=True)
    staging.mkdir(parents=True, exist_ok=True)
    clean_stale_tmp(staging)

    results: dict[int, ShardResult] = {}
    todo: list[int] = []
    for i, path in enumerate(recordings):
        shard = staging / stable_id(path)
        meta = _reusable(shard, recipe, path, opts.write_mcap) if opts.resume else None
        if meta is not None:
            results[i] = ShardResult(source=str(path), shard=shard.name, episodes=len(meta["episodes"]),
                                     frames=sum(r["frames"] for r in meta["episodes"]),
                                     warnings=list(meta.get("warnings", [])), reused=True)
        else:
            shutil.rmtree(shard, ignore_errors=True)
            todo.append(i)
    log.info("converting %d recording(s) (%d reused) with %d worker(s) on %s", len(todo),
             len(recordings) - len(todo), max(1, opts.workers), opts.backend)
    fail = False
    for i, res in _run_shards([recordings[i] for i in todo], todo, recipe, staging, opts):
        results[i] = res
        if res.error:
            if opts.on_error == "fail":
                log.error("failed (--on-error fail): %s", res.error)
                fail = True
                break
            log.warning("skipped: %s", res.error)
    ordered = [results[i] for i in sorted(results)]
    summary = ConvertSummary(out=out, results=ordered, fail=fail, warnings=list(recipe.warnings))
    if fail:
        summary.seconds = time.time() - t_start
        return summary
    good = [r for r in ordered if r.shard]
    if good:
        good = merge_shards(staging, good, recipe, out, opts, warnings=summary.warnings)
        summary.episodes = sum(r.episodes for r in good)
        summary.frames = sum(r.frames for r in good)
        shutil.rmtree(staging, ignore_errors=True)
    summary.seconds = time.time() - t_start
    return summary


def _run_shards(paths: list[Path], indices: list[int], recipe: Recipe, staging: Path, opts: ConvertOptions):
    """Yield (index, ShardResult) as shards finish (any order), with a progress bar over recordings."""
    args = [(str(p), recipe, str(staging), opts.on_error, opts.write_mcap) for p in paths]
    if opts.backend == "ray":
        with progress(total=len(paths), desc="recordings", unit="rec") as bar:
            yield from _run_ray(args, indices, opts.workers, bar)
    elif opts.workers <= 1 or len(paths) <= 1:
        with progress(total=len(paths), desc="recordings", unit="rec") as bar:
            for i, a in zip(indices, args):
                yield i, convert_recording(*a)
                bar.update()
    else:
        import multiprocessing as mp

        # fork: workers inherit the already imported libraries (a cold lerobot/torch import costs
        # 9-20 s of CPU here, once per process), so import them first. The pool is created before the
        # progress bar, so no Python thread exists at fork time.
        preload(recipe)
        with ProcessPoolExecutor(max_workers=opts.workers, mp_context=mp.get_context("fork")) as pool:
            futures = {pool.submit(convert_recording, *a): i for i, a in zip(indices, args)}
            with progress(total=len(paths), desc="recordings", unit="rec") as bar:
                for fut in as_completed(futures):
                    bar.update()
                    yield futures[fut], fut.result()


# What a shard imports on first use, beyond this module: lerobot (with torch, HF datasets, PyAV), the
# readers, aligner, point clouds and writers. Not cv2: importing it starts OpenCV's thread pool, which a
# fork would not carry over (it costs ~30 ms in each worker instead).
PRELOAD = ("lerobot.datasets", "lerobot.datasets.aggregate", "lerobot.datasets.dataset_metadata",
           "any2policy.data.readers.registry", "any2policy.data.readers.mcap_reader",
           "any2policy.data.readers.rosbag_reader", "any2policy.data.sync", "any2policy.data.pointcloud",
           "any2policy.data.instructions", "any2policy.data.writers.lerobot",
           "any2policy.data.writers.mcap_episode", "fpsample", "soundfile")


def preload(recipe: Recipe | None = None) -> None:
    """Import what the shards (and the merge) use, and parse the recipe's tasks.yaml, in this process:
    worker processes forked afterwards inherit them instead of each paying the cold import (~9 CPU-s
    for lerobot + torch on this machine; the demo's conversion forks 2 shard and 2 merge workers)."""
    import importlib

    for name in PRELOAD:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)
    if recipe is not None:
        with contextlib.suppress(Any2PolicyError):  # a bad tasks.yaml is reported by each shard
            recipe_task_texts(recipe)


def _run_ray(args: list[tuple], indices: list[int], workers: int, bar):
    """The same shard task as a Ray remote function (``ray.init()`` locally when no cluster is attached)."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs the `ray` package") from None
    started = not ray.is_initialized()
    if started:
        # A local Ray node on a busy 2-core machine can take over a minute to register its raylet;
        # Ray's 60 s default then aborts the run ("node timed out during startup").
        os.environ.setdefault("RAY_raylet_start_wait_time_s", "300")
        ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                 ignore_reinit_error=True)
    try:
        task = ray.remote(num_cpus=1)(convert_recording)
        refs = {task.remote(*a): i for i, a in zip(indices, args)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                bar.update()
                yield refs[ref], ray.get(ref)
    finally:
        if started:
            ray.shutdown()


def check_out_folder(out: Path, resume: bool, recover: bool = False) -> None:
    """--out must be a folder, empty unless resuming; `recover` first finishes a publish a kill interrupted."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: --out is a file, not a folder")
    if recover and out.is_dir():
        _recover_publish(out)
    if out.exists() and not resume and any(out.iterdir()):
        raise ConfigError(f"{out}: output folder exists and is not empty; use --resume or another --out")


def _upgrade_lerobot(opts: ConvertOptions) -> ConvertSummary:
    """`convert` of a LeRobot dataset folder: v2.0 / v2.1 are upgraded to v3 (:mod:`.lerobot_v2`); a v3
    dataset needs nothing."""
    src, out = Path(opts.inputs[0]), Path(opts.out)
    version = lerobot_version(src)
    if version not in V2_VERSIONS:
        raise DataError(f"already a LeRobot {version} dataset: nothing to convert (train on it, or `any2policy "
                        "inspect` it)" if str(version).startswith("v3") else
                        f"a LeRobot dataset of codebase_version {version!r} (meta/info.json): only v2.0, v2.1 (upgraded) "
                        "and v3 datasets are read", file=src)
    if opts.recipe is not None:
        log.warning("%s: a LeRobot dataset needs no recipe; --recipe is not used", src)
    check_out_folder(out, opts.resume)
    up = upgrade_v2(src, out, write_assets=opts.write_assets)
    result = ShardResult(source=str(src), shard=out.name, episodes=up.episodes, frames=up.frames, warnings=up.left_out)
    return ConvertSummary(out, [result], episodes=up.episodes, frames=up.frames, seconds=up.seconds,
                          warnings=[f"{src}: LeRobot {version} dataset upgraded to v3.0 (lerobot's converter)", *up.health])


def merge_shards(staging: Path, shards: list[ShardResult], recipe: Recipe, out: Path,
                 opts: ConvertOptions, warnings: list[str] | None = None) -> list[ShardResult]:
    """Aggregate shards (in order) into OUT; writes the sidecar, MCAPs, instruction assets, card.

    Shards whose features differ from the first shard's are skipped (or fail the run) with one line.
    Returns the shards that made it into the dataset; what keeps it from being trainable (no action,
    episodes of <= 1 frame, dimensions that never change: :mod:`.health`) goes into `warnings`.
    """
    from any2policy.data.health import check_training_ready
    from any2policy.data.writers.lerobot import merge_datasets

    metas = [json.loads((staging / r.shard / "shard.json").read_text()) for r in shards]
    ref = metas[0]["features"]
    kept: list[tuple[ShardResult, dict]] = []
    for r, m in zip(shards, metas):
        if m["features"] != ref:
            diff = sorted(k for k in set(ref) | set(m["features"]) if ref.get(k) != m["features"].get(k))
            r.error = str(DataError(f"features differ from the first recording's ({', '.join(diff)}); "
                                    "convert it into another dataset", file=r.source))
            r.shard = None
            if opts.on_error == "fail":
                raise DataError(r.error)
            continue
        kept.append((r, m))
    with atomic_dir(staging / "merged") as tmp:
        root = tmp / "ds"
        merge_datasets([staging / r.shard / "ds" for r, _ in kept], recipe.repo_id, root, workers=opts.workers)
        _write_sidecar(root, staging, kept, opts)
        atomic_write_text(root / SIDECAR / "recipe.yaml", recipe.to_yaml())
        health = check_training_ready(root)
    for w in health:
        log.warning("%s: %s", out, w)
    if warnings is not None:
        warnings.extend(health)
    if opts.write_assets:  # inside the merged dataset: published together, or not at all
        _write_assets(staging / "merged" / "ds", recipe, out)
    _publish(staging / "merged" / "ds", out)
    return [r for r, _ in kept]


def _write_sidecar(root: Path, staging: Path, kept: list[tuple[ShardResult, dict]], opts: ConvertOptions) -> None:
    """meta/any2policy/{episodes,camera_info,sync}.json, recorded audio, and mcap/episode_XXXXXX.mcap."""
    episodes, sync, cameras = {}, {}, {}
    side = root / SIDECAR
    index = 0
    for r, meta in kept:
        shard = staging / r.shard
        for seg, row in enumerate(meta["episodes"]):
            md = row.get("metadata") or {}
            ep_md = md.get("episode", md) if isinstance(md, dict) else {}
            entry = {"source": row["source"], "index_in_source": row["index_in_source"], "frames": row["frames"],
                     "task": row["task"], "task_name": row["task_name"], "t0_ns": row["t0_ns"],
                     "seed": _maybe_int(ep_md.get("seed")), "success": _maybe_bool(ep_md.get("success")),
                     "split": ep_md.get("split", "train") if isinstance(ep_md, dict) else "train",
                     "scene_id": row.get("scene_id"), "metadata": md,
                     **({"part": row["part"]} if "part" in row else {})}
            for feat, a in (row.get("audio") or {}).items():
                dst = side / "audio" / f"episode_{index:06d}.{feat.split('.')[-1]}.wav"
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(shard / "audio" / a["file"], dst)
                entry.setdefault("audio", {})[feat] = {**a, "file": str(dst.relative_to(root))}
            src_mcap = shard / "mcap" / f"seg_{seg:04d}.mcap"
            if src_mcap.is_file():
                dst = root / "mcap" / f"episode_{index:06d}.mcap"
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src_mcap, dst)
                entry["mcap"] = str(dst.relative_to(root))
            episodes[str(index)] = entry
            sync[str(index)] = row["diagnostics"]
            for feat, ci in row["camera_info"].items():
                cameras.setdefault(feat, ci)
            index += 1
    atomic_write_json(side / "episodes.json", episodes)
    atomic_write_json(side / "sync.json", sync)
    atomic_write_json(side / "camera_info.json", cameras)


def _publish(merged: Path, out: Path) -> None:
    """Move the merged dataset's entries into OUT, replacing a previous conversion's.

    The previous entries are moved aside first (same file system: renames), and only deleted once every
    new one is in. A kill in between leaves the `publishing` marker, and the next conversion into OUT
    puts the previous dataset back (:func:`_recover_publish`) before anything else; the new one is
    merged again from its shards (`--resume`)."""
    previous, marker = out / STAGING / "previous", out / STAGING / "publishing"
    shutil.rmtree(previous, ignore_errors=True)
    previous.mkdir(parents=True)
    new = sorted(p.name for p in merged.iterdir())
    atomic_write_json(marker, {"phase": "aside", "new": new})
    for name in sorted(set(PUBLISHED) | set(new)):
        if (out / name).exists():
            os.replace(out / name, previous / name)
    atomic_write_json(marker, {"phase": "in", "new": new})  # from here OUT may hold new entries
    for name in new:
        os.replace(merged / name, out / name)
    marker.unlink()
    shutil.rmtree(previous)


def _recover_publish(out: Path) -> None:
    """Undo a publish a kill cut short: the previous dataset back in OUT, the new one's entries out."""
    previous, marker = out / STAGING / "previous", out / STAGING / "publishing"
    if marker.is_file():
        log.warning("%s: a conversion was killed while publishing; putting the previous dataset back", out)
        state = json.loads(marker.read_text())
        if state["phase"] == "in":  # some new entries are in: take them out (they come again from the shards)
            for name in state["new"]:
                dst = out / name
                if dst.is_dir():
                    shutil.rmtree(dst)
                elif dst.exists():
                    dst.unlink()
        for entry in sorted(previous.iterdir()) if previous.is_dir() else []:
            os.replace(entry, out / entry.name)
        marker.unlink()
    shutil.rmtree(previous, ignore_errors=True)


def _write_assets(out: Path, recipe: Recipe, final: Path) -> None:
    """Instruction assets (tasks.yaml texts / speech / goal images / demo videos) and the dataset card, in the
    staged dataset `out` that will be published at `final` (the card names the final place, not the staging)."""
    from any2policy.data.instructions import build_dataset_assets, load_tasks_yaml
    from any2policy.data.writers.card import write_dataset_card

    build_dataset_assets(out, load_tasks_yaml(recipe.instructions) if recipe.instructions else None)
    write_dataset_card(out, {"name": recipe.name, "repo_id": recipe.repo_id, "root_hint": str(final)})


def _maybe_int(v):
    try:
        return int(v)
    except (TypeError, ValueError):
        return None


def _maybe_bool(v):
    if isinstance(v, bool) or v is None:
        return v
    return str(v).strip().lower() in ("1", "true", "yes")
