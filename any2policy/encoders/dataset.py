"""`CachedBCDataset`: behaviour-cloning samples (docs/contracts.md §5) read from the feature cache.

Per frame t of episode e it returns tensors that view the cache's memory maps (no copy for single
frames; video windows and chunks are gathered):

```
obs.image [81, D_img]   obs.video [t, 81, D_img] + obs.video_mask [t]   (oldest first, current last;
                                                                          frames before the episode start are zeros, mask False)
obs.pointcloud [256, D_pc] + obs.pointcloud_mask [256]      obs.state [S]
ins.text [1, D_txt]  ins.audio [1, D_aud]  ins.image_goal [81, D_img]  ins.video_demo [t_d, 81, D_img] + mask [t_d]
ins.<m>_present bool                        False when the episode's task has no asset of that modality (zeros)
prev_action [A] + prev_action_valid        (False at t = 0, zeros)
action [A], or [H, A] with chunk_size H > 1; action_is_pad [H]   (past the episode end: last action repeated, pad True)
task_index, episode_index, frame_index     int64 scalars
goal [G]                                   (goal_key set) the episode's goal vector
goal_relabelled bool                       (goal_relabel > 0) True: instruction and goal are a sibling goal's
```

Goal labels (`goal_key`, then each of `goal_context`, concatenated) come from the robot's own log or
from recorded metadata:

* `hindsight:final` - the end effector where the demonstration ends (`goal_state`, e.g. the state's
  x, y, z, at the episode's last frame): where the operator took the hand for this instruction;
* `hindsight:grasp` - the end effector where the gripper first acts (the first frame whose gripper
  command passes the midpoint of its range; the last frame when it never moves): where the object was;
* any other string - a dotted path into the episode's recorded metadata (e.g. `init_positions.goal`,
  the simulated suite's target position, which no real rig records).

Goal relabelling (`goal_relabel` p > 0): episodes with the same `scene_id` (episodes.json) started from
one reset, demonstrated for different goals. A sample of such an episode is, with probability p, asked
for a sibling episode's goal instead: its instruction assets are drawn from the sibling's task and
`goal` is the sibling's goal vector. The frame and the demonstrated action stay its own, so the sample
is flagged `goal_relabelled` and the action loss leaves it out. The scene cannot tell the label; only
the instruction can. Relabelling never crosses scenes.

Instruction assets are drawn per sample from the task's assets of `instruction_split` (train:
paraphrases / voices / goals / demos seen in training; test: the held-out ones), with a generator
seeded by (seed, epoch, index), so a run is reproducible and `set_epoch` varies the draw.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from any2policy.common.errors import ConfigError
from any2policy.common.log import get_logger
from any2policy.encoders.assets import MODALITIES
from any2policy.encoders.cache import POINTCLOUD, CacheIndex
from any2policy.encoders.dataset_io import load_meta, read_columns

log = get_logger(__name__)
OBSERVATIONS = ("image", "video", "pointcloud", "state")


@dataclass
class SampleConfig:
    camera: str | None = None  # image feature for obs.image / obs.video; None -> ...images.scene, else the first camera
    observations: tuple[str, ...] = OBSERVATIONS  # obs.* keys to emit (those the dataset lacks are skipped)
    instructions: tuple[str, ...] = MODALITIES  # ins.* keys to emit (those no task has are skipped)
    video_frames: int = 4  # t: frames in obs.video, current one included
    video_stride: int = 1  # frames between consecutive video frames
    demo_frames: int = 8  # t_d: demo frames, sampled uniformly over the demo
    chunk_size: int = 1  # H: future actions per target (1 = no chunking, action is [A])
    split: str | None = "train"  # episodes of this split (meta/any2policy/episodes.json); None = all
    instruction_split: str = "train"  # which instruction assets to draw: train | test (held out)
    seed: int = 0  # instruction draw seed
    skip_failed: bool = False  # leave out episodes flagged `success: false` in episodes.json (failed demos)
    # An episode-level target emitted as `goal` [G] (the auxiliary goal head's label): `hindsight:final`,
    # `hindsight:grasp` (from the robot's own state and gripper command) or a dotted path into the episode's
    # recorded metadata (module docstring); None = no goal.
    goal_key: str | None = None
    # Probability that a sample is asked for the goal of a sibling episode of its scene (instruction +
    # `goal` label swapped, `goal_relabelled` True; module docstring). 0 = off.
    goal_relabel: float = 0.0
    # Further goal parts appended to `goal` (the same kinds as goal_key), e.g. "hindsight:grasp" (where
    # the gripper acted: the puck), so the goal head (and a goal token) also says where the object is.
    goal_context: tuple[str, ...] = ()
    goal_state: tuple[str, ...] = ("x", "y", "z")  # observation.state names a hindsight label reads
    goal_gripper: str = "gripper"  # the action name whose command says when the gripper acts

    def __post_init__(self):
        self.observations, self.instructions = tuple(self.observations), tuple(self.instructions)
        bad = [m for m in self.observations if m not in OBSERVATIONS] + [m for m in self.instructions if m not in MODALITIES]
        if bad:
            raise ConfigError(f"unknown modality {bad[0]!r} (observations: {OBSERVATIONS}, instructions: {MODALITIES})")
        if self.video_frames < 1 or self.demo_frames < 1 or self.chunk_size < 1 or self.video_stride < 1:
            raise ConfigError("video_frames, video_stride, demo_frames and chunk_size must be >= 1")
        self.goal_context, self.goal_state = tuple(self.goal_context), tuple(self.goal_state)
        if self.goal_context and not self.goal_key:
            raise ConfigError(f"goal_context {list(self.goal_context)} needs a goal_key")
        if not 0.0 <= self.goal_relabel < 1.0 or (self.goal_relabel and not self.goal_key):
            raise ConfigError(f"goal_relabel must be in [0, 1) and needs a goal_key (got {self.goal_relabel}, "
                              f"goal_key {self.goal_key!r})")

    @property
    def goal_keys(self) -> tuple[str, ...]:
        """The parts of the `goal` vector, in order: `goal_key`, then each `goal_context` (() = no goal)."""
        return (self.goal_key, *self.goal_context) if self.goal_key else ()


def episode_rows(root: str | Path) -> dict[int, dict]:
    """episode_index -> its row of meta/any2policy/episodes.json ({} when the dataset has none)."""
    p = Path(root) / "meta" / "any2policy" / "episodes.json"
    if not p.is_file():
        return {}
    data = json.loads(p.read_text())
    # The converter writes a dict keyed by episode index (docs/contracts.md §3); a list of rows that
    # carry `episode_index` is accepted too.
    if isinstance(data, dict):
        return {int(k): r for k, r in data.items()}
    return {int(r["episode_index"]): r for r in data}


def episode_splits(root: Path) -> dict[int, str]:
    """episode_index -> split from meta/any2policy/episodes.json ({} when the dataset has none)."""
    return {e: str(r.get("split", "train")) for e, r in episode_rows(root).items()}


def failed_episodes(root: Path) -> set[int]:
    """Episodes flagged `success: false` in meta/any2policy/episodes.json (no flag: not failed)."""
    return {e for e, r in episode_rows(root).items() if r.get("success") is False}


def _parsed(value):
    """A JSON string parsed (the recorder's MCAP metadata stores every value as a string), else itself."""
    if isinstance(value, str):
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value


def episode_node(row: dict, key: str):
    """The value at a dotted path of an episodes.json row, e.g. "init_positions.goal" (JSON strings parsed
    on the way): in the row's recorded metadata (``metadata.episode``) first, then in the row itself;
    None where neither has it."""
    for node in (row.get("metadata", {}).get("episode", {}), row):
        for part in key.split("."):
            node = _parsed(node)
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None:
            return _parsed(node)
    return None


def episode_vector(row: dict, key: str) -> np.ndarray:
    """A float vector `[G]` from an episodes.json row by a dotted path (`episode_node`).

    Raises KeyError naming the path when neither has it or the value is not a finite vector.
    """
    node = episode_node(row, key)
    if node is None:
        raise KeyError(f"no {key} in the episode's metadata")
    try:
        vec = np.asarray(node, np.float32).ravel()
    except (TypeError, ValueError):
        vec = np.zeros(0, np.float32)
    if not vec.size or not np.isfinite(vec).all():
        raise KeyError(f"{key} is {node!r}, not a finite vector")
    return vec


HINDSIGHT = ("hindsight:final", "hindsight:grasp")  # goal labels read from the robot's own log


def hindsight_frame(kind: str, gripper: np.ndarray) -> int:
    """The frame a hindsight label is read at: the last (`hindsight:final`), or the first frame whose
    gripper command `[T]` passes the midpoint of its range (`hindsight:grasp`; the last frame when the
    gripper never acts, e.g. a reach demo, so its grasp point is where it ended)."""
    last = len(gripper) - 1
    if kind == "hindsight:final":
        return last
    lo, hi = float(np.min(gripper)), float(np.max(gripper))
    if hi - lo < 0.1:
        return last
    return int(np.argmax(gripper > (lo + hi) / 2))


def subsample_demo(tokens: np.ndarray, t_d: int) -> tuple[np.ndarray, np.ndarray]:
    """A demo's per-frame tokens `[L, 81, D]` -> `[t_d, 81, D]` uniformly over time + mask `[t_d]`.

    Shorter demos keep every frame and are zero-padded at the end (mask False). Shared by the cache
    dataset and :class:`~any2policy.encoders.online.OnlineEncoder`, so training and evaluation agree.
    """
    n = len(tokens)
    if n >= t_d:
        idx = np.round(np.linspace(0, n - 1, t_d)).astype(int)
        return tokens[idx], np.ones(t_d, bool)
    out = np.zeros((t_d, *tokens.shape[1:]), tokens.dtype)
    out[:n] = tokens
    mask = np.zeros(t_d, bool)
    mask[:n] = True
    return out, mask


class CachedBCDataset(torch.utils.data.Dataset):
    """§5 samples over (LeRobot dataset at `dataset_root`, its :class:`CacheIndex` `cache`)."""

    def __init__(self, dataset_root: str | Path, cache: CacheIndex, cfg: SampleConfig | None = None):
        self.root, self.cfg = Path(dataset_root), cfg or SampleConfig()
        self.cache = cache.check(self.root)  # refuse tokens of another dataset version
        meta = load_meta(self.root)
        self.fps = meta.fps
        cams = cache.cameras
        cam = self.cfg.camera or ("observation.images.scene" if "observation.images.scene" in cams else (cams[0] if cams else None))
        if self.cfg.camera and self.cfg.camera not in cams:
            raise ConfigError(f"camera {self.cfg.camera!r} is not in the cache (cached cameras: {', '.join(cams) or 'none'})")
        self.camera = cam
        have = {"image": cam is not None, "video": cam is not None, "pointcloud": cache.has_pointcloud,
                "state": "observation.state" in meta.features}
        self.observations = tuple(m for m in self.cfg.observations if have[m])
        tasks = [int(t) for t in cache.manifest["tasks"]]
        self.instructions = tuple(m for m in self.cfg.instructions if any(cache.items(t, m) for t in tasks))

        splits = episode_splits(self.root)
        eps = [int(r["episode_index"]) for r in meta.episodes]
        if self.cfg.split is not None:
            eps = [e for e in eps if splits.get(e, "train") == self.cfg.split]
        if self.cfg.skip_failed:
            failed = failed_episodes(self.root)
            eps = [e for e in eps if e not in failed]
        if not eps:
            raise ConfigError(f"{self.root}: no episodes in split {self.cfg.split!r}"
                              + (" that succeeded (skip_failed)" if self.cfg.skip_failed else ""))
        # Per-frame arrays in memory (small): state, action, task, episode/frame index.
        cols = ["action", "task_index"] + (["observation.state"] if "observation.state" in meta.features else [])
        per_ep = {e: read_columns(meta, e, cols) for e in eps}
        self.episodes = eps
        self.lengths = {e: len(per_ep[e]["action"]) for e in eps}
        self.actions = {e: per_ep[e]["action"].astype(np.float32) for e in eps}
        self.states = {e: per_ep[e]["observation.state"].astype(np.float32) for e in eps} if have["state"] else {}
        self.task_of = {e: int(per_ep[e]["task_index"][0]) for e in eps}
        rows = episode_rows(self.root) if self.cfg.goal_key else {}
        self.goal_keys = self.cfg.goal_keys
        self.goal_state_index = self._state_index(meta) if any(k in HINDSIGHT for k in self.goal_keys) else ()
        self.goals = self._goals(eps, rows, meta) if self.cfg.goal_key else {}  # goal_key's vector + goal_context's
        self.siblings = self._siblings(eps, rows) if self.cfg.goal_relabel > 0 else {}
        self.frames = np.array([(e, t) for e in eps for t in range(self.lengths[e])], np.int64).reshape(-1, 2)
        # every task of the dataset, not only this split's: a relabelled sample may ask for a sibling task
        # that has no episode here, and must still get its instruction
        tasks = set(self.task_of.values()) | {int(t) for t in self.cache.manifest.get("tasks", {})}
        self._choices = {(t, m): self._split_items(t, m) for t in tasks for m in self.instructions}
        self.epoch = 0

    def _state_index(self, meta) -> tuple[int, ...]:
        """Indices of `goal_state` in observation.state (what a hindsight label reads)."""
        names = list((meta.features.get("observation.state") or {}).get("names") or [])
        missing = [n for n in self.cfg.goal_state if n not in names]
        if missing or not self.states:
            raise ConfigError(f"{self.root}/meta/info.json: hindsight goal labels read observation.state "
                              f"{list(self.cfg.goal_state)}, but {'it lacks ' + ', '.join(missing) if missing else 'there is no state'}"
                              f" (names: {names}); set goal_state to the end-effector position's names")
        return tuple(names.index(n) for n in self.cfg.goal_state)

    def _goals(self, eps: list[int], rows: dict[int, dict], meta) -> dict[int, np.ndarray]:
        """episode -> its `goal_key` vector followed by its `goal_context` vectors: hindsight points from its
        state and gripper command, or vectors from its episodes.json row (every episode must have them)."""
        where = self.root / "meta" / "any2policy" / "episodes.json"
        grip = None
        if "hindsight:grasp" in self.goal_keys:
            names = list((meta.features.get("action") or {}).get("names") or [])
            if self.cfg.goal_gripper not in names:
                raise ConfigError(f"{self.root}/meta/info.json: hindsight:grasp reads the action "
                                  f"{self.cfg.goal_gripper!r}, not among its names {names}")
            grip = names.index(self.cfg.goal_gripper)
        goals = {}
        for e in eps:
            parts = []
            for key in self.goal_keys:
                if key in HINDSIGHT:
                    acts = self.actions[e]
                    t = hindsight_frame(key, acts[:, grip] if grip is not None else np.zeros(len(acts)))
                    parts.append(self.states[e][t, list(self.goal_state_index)])
                    continue
                try:
                    parts.append(episode_vector(rows.get(e, {}), key))
                except (KeyError, ValueError, TypeError) as err:
                    raise ConfigError(f"{where}: episode {e}: goal {key!r}: {err}") from None
            goals[e] = np.concatenate(parts).astype(np.float32)
        if len({g.shape for g in goals.values()}) > 1:
            raise ConfigError(f"{where}: goal keys {', '.join(self.goal_keys)} have different lengths across episodes")
        return goals

    @property
    def goal_parts(self) -> int:
        """Parts of the goal vector (goal_key + goal_context), when they have one size each (else 1)."""
        if not self.goals:
            return 0
        n, dim = len(self.goal_keys), len(next(iter(self.goals.values())))
        return n if dim % n == 0 else 1

    def _siblings(self, eps: list[int], rows: dict[int, dict]) -> dict[int, list[tuple[int, np.ndarray]]]:
        """episode -> [(sibling's task, sibling's goal vector)] for relabelling: the episodes of this split
        with the same `scene_id` (episodes.json) and another task. Episodes without a scene id have none."""
        by_scene: dict[str, list[int]] = {}
        for e in eps:
            scene = rows.get(e, {}).get("scene_id") or episode_node(rows.get(e, {}), "scene_id")
            if scene:
                by_scene.setdefault(str(scene), []).append(e)
        out = {}
        for members in by_scene.values():
            for e in members:
                alts = [(self.task_of[o], self.goals[o]) for o in members if self.task_of[o] != self.task_of[e]]
                if alts:
                    out[e] = alts
        return out

    def _split_items(self, task: int, modality: str) -> list[dict]:
        items = self.cache.items(task, modality)
        chosen = [i for i in items if i["split"] == self.cfg.instruction_split]
        if items and not chosen:
            if self.cfg.instruction_split == "train":  # held-out assets never become training data
                log.warning("task %d has no %s assets in the train split (%d held out): trained without that "
                            "modality", task, modality, len(items))
                return []
            log.warning("task %d has no %s assets in split %r; using all %d (seen in training)", task, modality,
                        self.cfg.instruction_split, len(items))
            return items
        return chosen

    def set_epoch(self, epoch: int) -> None:
        """Vary the instruction draw per epoch (call from the training loop)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        ep, t = (int(x) for x in self.frames[index])
        cfg, cache = self.cfg, self.cache
        s: dict[str, torch.Tensor] = {}
        if "image" in self.observations:
            s["obs.image"] = torch.from_numpy(cache.obs(self.camera, ep)[t])
        if "video" in self.observations:
            s["obs.video"], s["obs.video_mask"] = self._video(cache.obs(self.camera, ep), t)
        if "pointcloud" in self.observations:
            s["obs.pointcloud"] = torch.from_numpy(cache.obs(POINTCLOUD, ep)[t])
            s["obs.pointcloud_mask"] = torch.from_numpy(cache.obs_mask(ep)[t])
        if "state" in self.observations:
            s["obs.state"] = torch.from_numpy(self.states[ep][t])

        task = self.task_of[ep]
        rng = np.random.default_rng([cfg.seed, self.epoch, index])
        asked, goal = task, self.goals.get(ep)  # the task whose instruction the sample carries, its goal
        relabelled = ep in self.siblings and rng.random() < cfg.goal_relabel
        if relabelled:  # ask for a sibling goal in this very scene (module docstring)
            asked, goal = self.siblings[ep][int(rng.integers(len(self.siblings[ep])))]
        for m in self.instructions:
            s.update(self._instruction(asked, m, rng))

        acts = self.actions[ep]
        s["prev_action"] = torch.from_numpy(acts[t - 1] if t > 0 else np.zeros_like(acts[0]))
        s["prev_action_valid"] = torch.tensor(t > 0)
        h = cfg.chunk_size
        idx = np.arange(t, t + h)
        s["action_is_pad"] = torch.from_numpy(idx >= len(acts))
        chunk = acts[np.minimum(idx, len(acts) - 1)]
        s["action"] = torch.from_numpy(chunk[0].copy() if h == 1 else chunk)
        if self.goals:
            s["goal"] = torch.from_numpy(goal)
        if cfg.goal_relabel > 0:
            s["goal_relabelled"] = torch.tensor(relabelled)
        s["task_index"], s["episode_index"], s["frame_index"] = (torch.tensor(v, dtype=torch.int64) for v in (task, ep, t))
        if cache.manifest["dtype"] != "float32":  # float16 storage: the policy always sees float32
            s = {k: v.float() if v.dtype == torch.float16 else v for k, v in s.items()}
        return s

    def _video(self, tokens: np.ndarray, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        n, stride = self.cfg.video_frames, self.cfg.video_stride
        idx = t - stride * np.arange(n - 1, -1, -1)  # oldest first, current last
        valid = idx >= 0
        if valid.all() and stride == 1:
            return torch.from_numpy(tokens[idx[0]:t + 1]), torch.from_numpy(valid)
        out = np.zeros((n, *tokens.shape[1:]), tokens.dtype)
        out[valid] = tokens[idx[valid]]
        return torch.from_numpy(out), torch.from_numpy(valid)

    def _instruction(self, task: int, m: str, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        items = self._choices.get((task, m), [])
        key = f"ins.{m}"
        k = int(rng.integers(len(items))) if items else -1
        d = self.cache.dims["text" if m == "text" else "audio" if m == "audio" else "image"]
        if not items:  # this task lacks the modality: fixed-shape zeros, flagged absent
            shape = {"text": (1, d), "audio": (1, d), "image_goal": (81, d), "video_demo": (self.cfg.demo_frames, 81, d)}[m]
            out = {key: torch.zeros(shape), f"{key}_present": torch.tensor(False)}
            if m == "video_demo":
                out["ins.video_demo_mask"] = torch.zeros(self.cfg.demo_frames, dtype=torch.bool)
            return out
        it = items[k]
        arr = self.cache.ins(task, m)
        if m == "video_demo":
            tok, mask = subsample_demo(arr[it["offset"]:it["offset"] + it["length"]], self.cfg.demo_frames)
            return {key: torch.from_numpy(tok), "ins.video_demo_mask": torch.from_numpy(mask),
                    f"{key}_present": torch.tensor(True)}
        tok = arr[it["offset"]]
        return {key: torch.from_numpy(tok if m == "image_goal" else tok.reshape(1, -1)), f"{key}_present": torch.tensor(True)}
