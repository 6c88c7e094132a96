"""Multimodal task instructions: text paraphrases, their speech, goal images and demo videos per task.

The Any2Policy paper conditions one policy on an instruction given in any modality: text, speech,
an image of the goal, or a video demonstration. For each task the dataset therefore stores k text
paraphrases (paper: k = 5), each spoken in several voices (espeak-ng, 16 kHz mono), k goal images
(the last frame of designated episodes of the task) and k demo videos (clips of designated episodes).
Some assets are marked ``test`` (held out) so an evaluation can ask for an unseen paraphrase, voice,
goal or demo.

    spec = load_tasks_yaml("datasets/metaworld-any/tasks.yaml")
    build_instruction_assets(root, spec, episodes)        # after the LeRobot dataset is finalised
    InstructionAssets(root).for_task(3, split="test")     # {"texts", "audio", "goal_images", ...}

Files (``docs/dataset_layout.md`` is the reference):
``meta/any2policy/instructions.json`` and ``meta/any2policy/instructions/<task_index:03d>/`` with
``text.json``, ``audio/<k>_<voice>.wav``, ``goal_<k>.png``, ``demo_<k>.mp4``. Any frame reaches its
task's assets through its ``task_index``.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import yaml

from any2policy.common.errors import ConfigError, DataError
from any2policy.common.io import atomic_dir, atomic_path, atomic_write_json, clean_stale_tmp
from any2policy.common.log import get_logger, progress
from any2policy.data import tts

log = get_logger(__name__)

ASSETS_DIR = Path("meta/any2policy/instructions")
INDEX_FILE = Path("meta/any2policy/instructions.json")
DEFAULT_VOICES = ("en-us", "en-gb+f3")
SPLITS = ("train", "test")


# ------------------------------------------------------------------------------------------------
# tasks.yaml

@dataclass
class GoalImageSpec:
    """Which episodes of a task give its goal images, and which of their frames."""

    episodes: list[int]                 # ordinals among this task's episodes (0 = its first episode)
    frame: int | str = "last"           # "last" | "first" | a frame index (negative counts from the end)
    camera: str | None = None           # image feature; None = the demo camera, else the first camera


@dataclass
class DemoVideoSpec:
    """Which episodes of a task give its demo videos, from which camera, how long."""

    episodes: list[int]                 # ordinals among this task's episodes
    camera: str | None = None           # image feature, e.g. observation.images.scene; None = first camera
    max_frames: int = 64                # longer episodes are subsampled evenly to this many frames


@dataclass
class HeldOutSpec:
    """Assets kept for testing only (indices into the lists above; voices by name)."""

    texts: list[int] = field(default_factory=list)
    voices: list[str] = field(default_factory=list)
    goal_images: list[int] = field(default_factory=list)
    demo_videos: list[int] = field(default_factory=list)


@dataclass
class TaskAssetsSpec:
    """The instruction assets of one task (a key of ``tasks:``)."""

    name: str                                       # task name, e.g. "drawer-open"
    texts: list[str]                                # k paraphrases; texts[0] becomes lerobot's `task`
    voices: list[str] | None = None                 # overrides the file-level voices
    goal_images: GoalImageSpec | None = None
    demo_videos: DemoVideoSpec | None = None
    held_out: HeldOutSpec = field(default_factory=HeldOutSpec)


@dataclass
class TasksSpec:
    """A parsed ``tasks.yaml``."""

    voices: list[str]                               # default espeak-ng voices for every text
    tasks: dict[str, TaskAssetsSpec]
    path: Path | None = None                        # where it was read from (for messages)


def _fail(path: Path | str | None, key: str, msg: str) -> ConfigError:
    return ConfigError(f"{path or 'tasks.yaml'}: {key}: {msg}")


def _int_list(value: Any, path, key: str) -> list[int]:
    """Non-negative, distinct integers (ordinals or indices)."""
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise _fail(path, key, f"must be a list of integers, got {value!r}")
    if any(v < 0 for v in value) or len(set(value)) != len(value):
        raise _fail(path, key, f"must be distinct integers >= 0, got {value}")
    return list(value)


def _str_list(value: Any, path, key: str, nonempty: bool = True) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v.strip() for v in value):
        raise _fail(path, key, f"must be a list of non-empty strings, got {value!r}")
    if nonempty and not value:
        raise _fail(path, key, "must not be empty")
    out = [v.strip() for v in value]
    if len(set(out)) != len(out):
        raise _fail(path, key, f"has repeated entries: {sorted({v for v in out if out.count(v) > 1})}")
    return out


def _mapping(value: Any, path, key: str, allowed: set[str]) -> dict:
    if not isinstance(value, dict):
        raise _fail(path, key, f"must be a mapping, got {type(value).__name__}")
    unknown = set(value) - allowed
    if unknown:
        raise _fail(path, key, f"unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    return value


def _check_voice(voice: str, path, key: str) -> str:
    try:
        tts._canonical_voice(voice)
    except ConfigError as e:
        raise _fail(path, key, str(e)) from None
    return voice


def parse_tasks(data: Any, path: Path | str | None = None) -> TasksSpec:
    """Validate a loaded tasks.yaml mapping; every error names the file and the key."""
    data = _mapping(data if data is not None else {}, path, "<top level>", {"voices", "tasks"})
    voices = [_check_voice(v, path, f"voices[{i}]")
              for i, v in enumerate(_str_list(data.get("voices", list(DEFAULT_VOICES)), path, "voices"))]
    tasks_raw = data.get("tasks") or {}
    if not isinstance(tasks_raw, dict):
        raise _fail(path, "tasks", f"must be a mapping of task name -> assets, got {type(tasks_raw).__name__}")
    tasks: dict[str, TaskAssetsSpec] = {}
    for name, raw in tasks_raw.items():
        k = f"tasks.{name}"
        raw = _mapping(raw, path, k, {"texts", "voices", "goal_images", "demo_videos", "held_out"})
        if "texts" not in raw:
            raise _fail(path, k, "missing key 'texts' (the task's paraphrases)")
        texts = _str_list(raw["texts"], path, f"{k}.texts")
        task_voices = None
        if "voices" in raw:
            task_voices = [_check_voice(v, path, f"{k}.voices[{i}]")
                           for i, v in enumerate(_str_list(raw["voices"], path, f"{k}.voices"))]
        goal = demo = None
        if "goal_images" in raw:
            g = _mapping(raw["goal_images"], path, f"{k}.goal_images", {"episodes", "frame", "camera"})
            frame = g.get("frame", "last")
            if not (frame in ("last", "first") or (isinstance(frame, int) and not isinstance(frame, bool))):
                raise _fail(path, f"{k}.goal_images.frame", f"must be 'last', 'first' or an integer, got {frame!r}")
            goal = GoalImageSpec(_int_list(g.get("episodes"), path, f"{k}.goal_images.episodes"), frame,
                                 g.get("camera"))
        if "demo_videos" in raw:
            d = _mapping(raw["demo_videos"], path, f"{k}.demo_videos", {"episodes", "camera", "max_frames"})
            max_frames = d.get("max_frames", 64)
            if not isinstance(max_frames, int) or max_frames < 2:
                raise _fail(path, f"{k}.demo_videos.max_frames", f"must be an integer >= 2, got {max_frames!r}")
            demo = DemoVideoSpec(_int_list(d.get("episodes"), path, f"{k}.demo_videos.episodes"),
                                 d.get("camera"), max_frames)
        held = HeldOutSpec()
        if "held_out" in raw:
            h = _mapping(raw["held_out"], path, f"{k}.held_out", {"texts", "voices", "goal_images", "demo_videos"})
            held = HeldOutSpec(
                texts=_int_list(h.get("texts", []), path, f"{k}.held_out.texts"),
                voices=_str_list(h.get("voices", []), path, f"{k}.held_out.voices", nonempty=False),
                goal_images=_int_list(h.get("goal_images", []), path, f"{k}.held_out.goal_images"),
                demo_videos=_int_list(h.get("demo_videos", []), path, f"{k}.held_out.demo_videos"))
            for kind, n in (("texts", len(texts)), ("goal_images", len(goal.episodes) if goal else 0),
                            ("demo_videos", len(demo.episodes) if demo else 0)):
                for i in getattr(held, kind):
                    if not 0 <= i < n:
                        raise _fail(path, f"{k}.held_out.{kind}", f"index {i} is out of range (the task has {n})")
            for v in held.voices:
                if v not in (task_voices or voices):
                    raise _fail(path, f"{k}.held_out.voices", f"{v!r} is not one of the task's voices")
        tasks[str(name)] = TaskAssetsSpec(str(name), texts, task_voices, goal, demo, held)
    return TasksSpec(voices, tasks, Path(path) if path else None)


def load_tasks_yaml(path: str | Path) -> TasksSpec:
    """Read and validate a ``tasks.yaml`` (schema in ``docs/dataset_layout.md``)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: tasks file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {str(e).splitlines()[0]}") from None
    return parse_tasks(data, path)


# ------------------------------------------------------------------------------------------------
# frame access

class FrameSource(Protocol):
    """Frames of one episode. ``frames(camera, indices)`` -> uint8 ``[T, H, W, 3]``."""

    length: int                     # number of frames in the episode
    fps: float                      # frame rate of the episode

    def cameras(self) -> list[str]: ...

    def frames(self, camera: str, indices: Sequence[int]) -> np.ndarray: ...


class LeRobotFrames:
    """Frames of an episode of a finished LeRobot dataset at `root` (video or image features)."""

    def __init__(self, root: Path, episode_index: int, meta=None):
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        self.root = Path(root)
        self.meta = meta or LeRobotDatasetMetadata(f"local/{self.root.name}", root=self.root)
        self.episode_index = episode_index
        self.ep = self.meta.episodes[episode_index]
        self.length = int(self.ep["length"])
        self.fps = float(self.meta.fps)

    def cameras(self) -> list[str]:
        return [k for k in self.meta.camera_keys if k not in self.meta.depth_keys]

    def frames(self, camera: str, indices: Sequence[int]) -> np.ndarray:
        if camera not in self.cameras():
            raise DataError(f"no colour camera feature {camera!r} (have {self.cameras()})", file=str(self.root))
        indices = [int(i) % self.length for i in indices]
        if camera in self.meta.video_keys:
            from lerobot.datasets.video_utils import decode_video_frames

            start = float(self.ep[f"videos/{camera}/from_timestamp"])
            path = self.root / self.meta.get_video_file_path(self.episode_index, camera)
            # one decode pass over the requested span; tolerance as lerobot's own reader uses
            frames = decode_video_frames(path, [start + i / self.fps for i in indices], 1e-4,
                                         backend="pyav", return_uint8=True)
            return frames.permute(0, 2, 3, 1).numpy()
        # an `image` feature: PNG bytes in the episode's parquet rows
        import io

        import pyarrow.parquet as pq
        from PIL import Image

        table = pq.read_table(self.root / self.meta.get_data_file_path(self.episode_index),
                              columns=["episode_index", "frame_index", camera],
                              filters=[("episode_index", "==", self.episode_index)])
        by_frame = dict(zip(table.column("frame_index").to_pylist(), table.column(camera).to_pylist()))
        return np.stack([np.asarray(Image.open(io.BytesIO(by_frame[i]["bytes"])).convert("RGB")) for i in indices])


# ------------------------------------------------------------------------------------------------
# writing

def _voice_tag(voice: str) -> str:
    """File-name-safe voice label: en-gb+f3 -> en-gb_f3."""
    return voice.replace("+", "_").replace("/", "-")


def _write_png(path: Path, img: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8), "RGB").save(tmp, format="PNG")


def write_mp4(path: Path, frames: np.ndarray, fps: float, crf: int = 18) -> None:
    """Encode uint8 ``[T, H, W, 3]`` as H.264 (yuv420p) mp4 with PyAV; odd sizes are edge-padded."""
    from fractions import Fraction

    import av

    _, h, w, _ = frames.shape
    pad_h, pad_w = h % 2, w % 2  # yuv420p needs even sizes
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    from any2policy.common.log import quiet_libav

    quiet_libav()  # libx264 would print its statistics to stderr on close
    with atomic_path(path) as tmp, av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height = w + pad_w, h + pad_h
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(crf), "preset": "veryfast", "x264-params": "log-level=error"}
        for img in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")))
        container.mux(stream.encode())


def read_mp4(path: str | Path) -> np.ndarray:
    """Decode an mp4 to uint8 ``[T, H, W, 3]``."""
    import av

    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def _episode_frames(row: dict, root: Path, meta) -> FrameSource:
    reader = row.get("frames_reader")
    if reader is not None:
        return reader
    return LeRobotFrames(root, int(row["episode_index"]), meta)


def _recorded_audio(row: dict, root: Path, sidecar: dict) -> np.ndarray | None:
    """The episode's own spoken instruction as 16 kHz mono int16 ``[S]``, or None.

    From the row's ``audio`` (an AudioMsg, ``{samples, sample_rate}`` or a wav path), else from the
    converter's ``meta/any2policy/episodes.json`` entry (``audio: {feature: {file}}``, file relative
    to the dataset root).
    """
    audio = row.get("audio")
    if audio is None:
        files = (sidecar.get(str(row["episode_index"])) or {}).get("audio") or {}
        if not files:
            return None
        audio = root / files[min(files)]["file"]
    if isinstance(audio, (str, Path)):
        samples, sr = tts.read_wav(audio)
    elif isinstance(audio, dict):
        samples, sr = np.asarray(audio["samples"]), int(audio["sample_rate"])
    else:
        samples, sr = np.asarray(audio.samples), int(audio.sample_rate)
    if samples.ndim == 2:  # [S, C] -> mono by averaging channels
        samples = samples.astype(np.int32).mean(axis=1).round().astype(np.int16)
    if samples.size == 0 or sr <= 0:
        return None
    return tts.resample(samples.astype(np.int16), sr, tts.SAMPLE_RATE)


def _pick(ordinals: list[int], task_episodes: list[dict], task: str, kind: str) -> list[tuple[int, dict]]:
    """(k, episode row) for each designated ordinal that exists; missing ones are skipped, loudly."""
    out = []
    for k, o in enumerate(ordinals):
        if 0 <= o < len(task_episodes):
            out.append((k, task_episodes[o]))
        else:
            log.warning("task %s: %s episode #%d does not exist (the task has %d converted episodes); skipped",
                        task, kind, o, len(task_episodes))
    return out


def _held_out_from_test(picks: list[tuple[int, dict]], held: set[int], task_rows: list[dict]) -> list[tuple[int, dict]]:
    """Held-out goal images / demo videos come from the task's test-split episodes: the card's ordinals
    count all episodes, and at `small` its episode 4 is a training episode (an image the policy had
    imitated, presented as an unseen goal). Each held-out pick whose episode is not a test episode
    takes the next test episode instead (kept as it is when the task has none)."""
    tests = [r for r in task_rows if r.get("split") == "test"]
    used = {id(r) for _, r in picks}
    spare = iter([r for r in tests if id(r) not in used])
    out = []
    for k, row in picks:
        if k in held and row.get("split") != "test":
            row = next(spare, row)
        out.append((k, row))
    return out


def _default_camera(src: FrameSource, wanted: str | None) -> str:
    if wanted:
        return wanted
    cams = src.cameras()
    scene = [c for c in cams if c.endswith(".scene")]
    if not (scene or cams):
        raise DataError("the dataset has no colour camera to take goal images or demo videos from")
    return (scene or cams)[0]


def build_dataset_assets(root: Path, tasks: TasksSpec | str | Path | None = None) -> dict:
    """:func:`build_instruction_assets` for a converted dataset, one row per episode of its sidecar
    (``meta/any2policy/episodes.json``: task, task_name, split) and ``meta/tasks.parquet`` (task_index)."""
    import pandas as pd

    root = Path(root)
    episodes = json.loads((root / "meta" / "any2policy" / "episodes.json").read_text())
    table = pd.read_parquet(root / "meta" / "tasks.parquet")
    task_index = {t: int(i) for t, i in zip(table.index, table["task_index"])}
    rows = [{"episode_index": int(i), "task_index": task_index[e["task"]], "task_name": e.get("task_name"),
             "task": e["task"], "split": e.get("split", "train")} for i, e in sorted(episodes.items(), key=lambda x: int(x[0]))]
    return build_instruction_assets(root, tasks, rows)


def build_instruction_assets(root: Path, tasks: TasksSpec | str | Path | None, episodes: list[dict],
                             rate_wpm: int = 160) -> dict:
    """Write every task's instruction assets under `root` and return the ``instructions.json`` index.

    episodes: one row per converted episode, ``{episode_index, task_index, task, task_name, split}``
    (``split`` train|val|test), optionally ``frames_reader`` (a :class:`FrameSource`; default: read the
    finished LeRobot dataset at `root`) and ``audio`` (the episode's recorded spoken instruction; default:
    the wav that ``meta/any2policy/episodes.json`` lists for the episode, if any).
    Tasks without a tasks.yaml entry get their recorded text and its speech.
    The assets folder is written as a whole (atomic), then the index; a kill leaves the old set.
    """
    root = Path(root)
    spec = tasks if isinstance(tasks, TasksSpec) or tasks is None else load_tasks_yaml(tasks)
    spec = spec or TasksSpec(list(DEFAULT_VOICES), {})
    rows = sorted(episodes, key=lambda r: int(r["episode_index"]))
    by_task: dict[int, list[dict]] = {}
    for r in rows:
        by_task.setdefault(int(r["task_index"]), []).append(r)
    unused = set(spec.tasks) - {r.get("task_name") for r in rows}
    if unused:
        log.warning("tasks.yaml names task(s) with no converted episode: %s", ", ".join(sorted(unused)))

    meta = None
    if any(r.get("frames_reader") is None for r in rows) and any(
            t.goal_images or t.demo_videos for t in spec.tasks.values()):
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        from any2policy.data.writers.lerobot import episode_index_loader

        with episode_index_loader():  # the episode rows without their stats: all LeRobotFrames reads
            meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)

    names_of: dict[int, str | None] = {}
    for task_index, task_rows in sorted(by_task.items()):
        names = {r.get("task_name") for r in task_rows} - {None}
        names_of[task_index] = min(names) if names else None
        if len(names) > 1:
            log.warning("task_index %d has episodes of several task names %s; using %s's assets",
                        task_index, sorted(names), names_of[task_index])
    speech = _speak_all({(text, voice) for task_index, task_rows in by_task.items()
                         for text, voice in _spoken(names_of[task_index], task_rows, spec)}, rate_wpm)

    sidecar_path = root / ASSETS_DIR.parent / "episodes.json"
    sidecar = json.loads(sidecar_path.read_text()) if sidecar_path.is_file() else {}
    index: dict[str, dict] = {}
    clean_stale_tmp(root / ASSETS_DIR.parent)
    with atomic_dir(root / ASSETS_DIR) as tmp_dir, _torch_threads(1):
        for task_index, task_rows in progress(sorted(by_task.items()), desc="instruction assets", unit="task"):
            entry = _build_task(tmp_dir, task_index, names_of[task_index], task_rows, spec, root, meta, rate_wpm,
                                sidecar, speech)
            index[str(task_index)] = entry
    atomic_write_json(root / INDEX_FILE, index)
    return index


def _texts_voices(name: str | None, task_rows: list[dict], spec: TasksSpec) -> tuple[list[str], list[str]]:
    """A task's paraphrases (tasks.yaml, else its recorded text) and the voices that speak each."""
    ts = spec.tasks.get(name) if name else None
    texts = ts.texts if ts else [task_rows[0].get("task") or ""]
    return texts, (ts.voices if ts and ts.voices else spec.voices)


def _spoken(name: str | None, task_rows: list[dict], spec: TasksSpec) -> list[tuple[str, str]]:
    texts, voices = _texts_voices(name, task_rows, spec)
    return [(text, voice) for text in texts for voice in voices]


def _speak_all(jobs: set[tuple[str, str]], rate_wpm: int) -> dict[tuple[str, str], np.ndarray]:
    """``tts.speak`` of every (text, voice), a few at a time: each is an espeak-ng process (~70 ms of
    wall on 2 cores, mostly waiting), and the demo's tasks need ~60 of them. Deterministic, so the
    samples are those of one call after another; an error is raised as ``speak`` raises it."""
    from concurrent.futures import ThreadPoolExecutor

    jobs = sorted(jobs)
    if len(jobs) <= 1:
        return {job: tts.speak(job[0], voice=job[1], rate_wpm=rate_wpm) for job in jobs}
    with ThreadPoolExecutor(max_workers=min(4, len(jobs))) as pool:
        pcm = list(pool.map(lambda job: tts.speak(job[0], voice=job[1], rate_wpm=rate_wpm), jobs))
    return dict(zip(jobs, pcm))


@contextlib.contextmanager
def _torch_threads(n: int):
    """torch's intra-op threads set to `n` inside the block (restored after), if torch is loaded.

    lerobot's video decoder copies each decoded frame with torch; on a busy 2-core machine torch's
    default thread pool made that ~13x slower (0.76 s instead of 0.06 s for a 27-frame clip)."""
    import sys

    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def split_of(held_out: bool) -> str:
    return "test" if held_out else "train"


def _build_task(tmp_dir: Path, task_index: int, name: str | None, task_rows: list[dict], spec: TasksSpec,
                root: Path, meta, rate_wpm: int, sidecar: dict, speech: dict | None = None) -> dict:
    ts = spec.tasks.get(name) if name else None
    recorded = task_rows[0].get("task") or ""
    texts, voices = _texts_voices(name, task_rows, spec)
    held = ts.held_out if ts else HeldOutSpec()
    speech = speech or {}
    folder = tmp_dir / f"{task_index:03d}"
    rel = ASSETS_DIR / f"{task_index:03d}"
    text_splits = [split_of(k in held.texts) for k in range(len(texts))]

    entry: dict[str, Any] = {"name": name, "task": recorded, "texts": texts, "text_splits": text_splits,
                             "audio": [], "goal_images": [], "demo_videos": []}
    for k, text in enumerate(texts):
        for voice in voices:
            fname = f"audio/{k}_{_voice_tag(voice)}.wav"
            pcm = speech.get((text, voice))
            tts.write_wav(folder / fname, pcm if pcm is not None else tts.speak(text, voice=voice, rate_wpm=rate_wpm))
            entry["audio"].append({"path": str(rel / fname), "voice": voice, "text_index": k,
                                   "split": split_of(k in held.texts or voice in held.voices)})
    for r in task_rows:  # speech recorded with the episode itself (e.g. an /instruction_audio topic)
        pcm = _recorded_audio(r, root, sidecar)
        if pcm is not None:
            e = int(r["episode_index"])
            fname = f"audio/recorded_ep{e:06d}.wav"
            tts.write_wav(folder / fname, pcm)
            text = r.get("task") or recorded
            entry["audio"].append({"path": str(rel / fname), "voice": "recorded", "episode_index": e,
                                   "text_index": texts.index(text) if text in texts else None,
                                   "split": "test" if r.get("split") == "test" else "train"})

    if ts and ts.goal_images:
        for k, row in _held_out_from_test(_pick(ts.goal_images.episodes, task_rows, name, "goal image"),
                                          set(held.goal_images), task_rows):
            src = _episode_frames(row, root, meta)
            cam = _default_camera(src, ts.goal_images.camera or (ts.demo_videos.camera if ts.demo_videos else None))
            frame = {"last": src.length - 1, "first": 0}.get(ts.goal_images.frame, ts.goal_images.frame)
            if not -src.length <= int(frame) < src.length:
                raise DataError(f"goal image frame {frame} is outside episode {row['episode_index']} "
                                f"({src.length} frames)", topic=cam)
            img = src.frames(cam, [int(frame)])[0]
            _write_png(folder / f"goal_{k}.png", img)
            entry["goal_images"].append({"path": str(rel / f"goal_{k}.png"), "episode_index": int(row["episode_index"]),
                                         "frame_index": int(frame) % src.length, "camera": cam,
                                         "split": split_of(k in held.goal_images)})
    if ts and ts.demo_videos:
        for k, row in _held_out_from_test(_pick(ts.demo_videos.episodes, task_rows, name, "demo video"),
                                          set(held.demo_videos), task_rows):
            src = _episode_frames(row, root, meta)
            cam = _default_camera(src, ts.demo_videos.camera)
            n = min(src.length, ts.demo_videos.max_frames)
            idx = np.unique(np.round(np.linspace(0, src.length - 1, n)).astype(int)).tolist()
            fps = src.fps * (len(idx) - 1) / max(src.length - 1, 1) if len(idx) > 1 else src.fps
            clip = src.frames(cam, idx)
            write_mp4(folder / f"demo_{k}.mp4", clip, fps)
            entry["demo_videos"].append({"path": str(rel / f"demo_{k}.mp4"), "episode_index": int(row["episode_index"]),
                                         "fps": round(fps, 6), "num_frames": len(idx), "camera": cam,
                                         "height": int(clip.shape[1]), "width": int(clip.shape[2]),
                                         "split": split_of(k in held.demo_videos)})
    text_json = {"name": name, "task": recorded, "texts": texts, "text_splits": text_splits, "voices": voices}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "text.json").write_text(json.dumps(text_json, indent=2) + "\n")  # inside the atomic dir
    entry["text_json"] = str(rel / "text.json")
    return entry


# ------------------------------------------------------------------------------------------------
# reading

class InstructionAssets:
    """Read a dataset's instruction assets: ``InstructionAssets(root).for_task(task_index, split)``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / INDEX_FILE
        if not path.is_file():
            raise DataError(f"no instruction assets ({INDEX_FILE} missing); convert with instructions",
                            file=str(self.root))
        self.index: dict[str, dict] = json.loads(path.read_text())

    @property
    def task_indices(self) -> list[int]:
        return sorted(int(k) for k in self.index)

    def entry(self, task_index: int) -> dict:
        try:
            return self.index[str(int(task_index))]
        except KeyError:
            raise DataError(f"task_index {task_index} has no instruction assets (have {self.task_indices})",
                            file=str(self.root / INDEX_FILE)) from None

    def for_task(self, task_index: int, split: str | None = "train") -> dict[str, list]:
        """Assets of one task, filtered to `split` ("train" | "test" | None = all).

        Returns ``{"texts": [str], "audio": [int16 [S]], "voices": [str], "goal_images": [uint8 [H, W, 3]],
        "demo_videos": [uint8 [T, H, W, 3]]}``.
        """
        if split is not None and split not in SPLITS:
            raise ConfigError(f"instruction split must be one of {SPLITS} or None, got {split!r}")
        e = self.entry(task_index)
        keep = lambda s: split is None or s == split
        splits = e.get("text_splits", ["train"] * len(e["texts"]))
        audio = [a for a in e["audio"] if keep(a["split"])]
        goals = [g for g in e["goal_images"] if keep(g["split"])]
        demos = [d for d in e["demo_videos"] if keep(d["split"])]
        return {
            "texts": [t for t, s in zip(e["texts"], splits) if keep(s)],
            "audio": [tts.read_wav(self.root / a["path"])[0] for a in audio],
            "voices": [a["voice"] for a in audio],
            "goal_images": [_read_png(self.root / g["path"]) for g in goals],
            # crop the one-pixel padding an odd-sized clip got for yuv420p
            "demo_videos": [read_mp4(self.root / d["path"])[:, :d.get("height"), :d.get("width")] for d in demos],
        }


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))
