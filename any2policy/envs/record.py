"""Record suite episodes as ROS 2 MCAP files, the way a real teleoperation rig logs them.

One episode = one MCAP (``Ros2McapWriter``: CDR, zstd chunks), with the topics the suite's recipe
(``datasets/metaworld-any/recipe.yaml``) maps to features:

==============================  ==============================  ==================================
topic                           type                            rate
==============================  ==============================  ==================================
/camera/<cam>/image_raw         sensor_msgs/Image rgb8          control rate (20 Hz), per camera
/camera/<cam>/camera_info       sensor_msgs/CameraInfo          with every image (true MuJoCo fovy)
/camera/scene/depth             sensor_msgs/Image 32FC1 (m)     20 Hz, aligned to the scene camera
/joint_states                   sensor_msgs/JointState          100 Hz (sampled between control steps)
/ee_pose                        geometry_msgs/PoseStamped       100 Hz, Sawyer hand in the world frame
/cmd                            std_msgs/Float64MultiArray      20 Hz: the operator's command [dx, dy, dz, grip]
/instruction                    std_msgs/String                 once, at the episode start
/instruction_audio/audio_info   audio_common_msgs/AudioInfo     once, before the audio
/instruction_audio/audio        audio_common_msgs/AudioData     once: the spoken instruction (16 kHz s16)
==============================  ==============================  ==================================

and MCAP metadata ``episode`` (task, family, goal, seed, split, success, instruction, initial positions,
Meta-World version, operator noise, ...; nested values as JSON). The observation at control step k
and the command chosen from it share the stamp t_k, so the converter's ``hold`` (latest command
<= t_k) pairs each frame with the action taken from it.

The recording ends `post_success_steps` after the first success, or fails at `max_steps` and says so
(``success: false``): failed demos are flagged, never silently kept. Same seed -> byte-identical file.
"""

from __future__ import annotations

import importlib.metadata
import json
import struct
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from any2policy.common.dicts import nested_differences, with_defaults
from any2policy.common.errors import ConfigError
from any2policy.common.io import atomic_write_json, clean_stale_tmp
from any2policy.common.log import get_logger, progress
from any2policy.envs.families import LAYOUT_RULE
from any2policy.envs.positions import SPLIT_FRACTIONS, SPLIT_RULE
from any2policy.envs.suite import JOINT_NAMES, SimConfig, SuiteEnv, make_env
from any2policy.envs.tasks import FAMILIES, MT10, TASKS, family_tasks, get_task
from any2policy.envs.teleop import TeleopConfig, Teleoperator

log = get_logger(__name__)

SUITE = "metaworld-any"
T0_NS = 1_700_000_000 * 1_000_000_000  # episode start stamp: a fixed wall-clock origin keeps files reproducible
SEED_BLOCK = 1_000_000  # recorded seeds are (1 + base seed) * 1e6 + index: never an evaluator's small seed
ACTION_NAMES = ("dx", "dy", "dz", "gripper")


def topic_image(cam: str) -> str:
    return f"/camera/{cam}/image_raw"


def topic_camera_info(cam: str) -> str:
    return f"/camera/{cam}/camera_info"


def topic_depth(cam: str) -> str:
    return f"/camera/{cam}/depth"


# -- suite sizes ------------------------------------------------------------------------------------
# size -> (tasks, episodes per stock task, episodes per goal of a family). tiny: CI, seconds. small:
# `make demo`, a few minutes on 2 cores: two families (6 goal tasks) plus three stock scenes. A family
# scene is demonstrated once per goal from the same reset, and 60 episodes per goal give 42 training
# scenes (the 7/1/2 split), each shown with all three instructions. paper: every task, 30 episodes each
# (RoboAny's 30 trajectories per task).
SIZES: dict[str, tuple[tuple[str, ...], int, int]] = {
    "tiny": (("drawer-open", *family_tasks("reach-colors")), 2, 2),
    "small": (("drawer-open", "button-press-topdown", "window-open", *family_tasks("reach-colors"),
               *family_tasks("push-colors")), 20, 60),
    "paper": (tuple(TASKS), 30, 30),
}
DEFAULT_TASKS = MT10 + tuple(t for f in FAMILIES for t in family_tasks(f))


def episode_split(index: int, n: int) -> str:
    """Episode `index` of `n` per task -> split: 70 % train, then 10 % val, then 20 % test (the paper's 7/1/2).

    Rounded so that any task with >= 2 episodes keeps a test episode (a tiny suite can still be evaluated).
    """
    if n <= 1:
        return "train"
    n_test = max(1, round(SPLIT_FRACTIONS[2] * n))
    n_val = round(SPLIT_FRACTIONS[1] * n)
    if n - n_test - n_val < 1:
        n_val = 0
    n_train = n - n_test - n_val
    return "train" if index < n_train else "val" if index < n_train + n_val else "test"


def episode_seed(base_seed: int, index: int) -> int:
    return (1 + int(base_seed)) * SEED_BLOCK + int(index)


@dataclass
class RecordConfig:
    """What `record-sim` records."""

    sim: SimConfig = field(default_factory=SimConfig)  # cameras, resolution, rates
    teleop: TeleopConfig = field(default_factory=TeleopConfig)  # operator imperfection (clean() = none)
    voice: str = "en-us"  # espeak-ng voice of the recorded spoken instruction
    audio: bool = True  # record the spoken instruction (espeak-ng)

    def fingerprint(self) -> str:
        """Everything that shapes a recorded episode besides its task and seed, as canonical JSON: written
        into every episode, and compared before `--resume` keeps an episode."""
        return json.dumps({"sim": asdict(self.sim), "teleop": self.teleop.as_metadata(),
                           "voice": self.voice, "audio": self.audio, "split_rule": SPLIT_RULE,
                           "layout_rule": LAYOUT_RULE}, sort_keys=True)


@dataclass
class EpisodeResult:
    """Summary of one recorded episode (also in the suite manifest)."""

    path: str  # the MCAP file, relative to the output folder
    task: str
    index: int  # episode index within the task
    seed: int
    split: str
    success: bool
    steps: int  # control steps recorded
    success_step: int | None  # control step of the first success
    wall_s: float  # recording time


def episode_metadata(env: SuiteEnv, index: int, cfg: RecordConfig, success: bool, steps: int,
                     events: list) -> dict[str, str]:
    task = env.task
    meta = {
        "suite": SUITE, "task": task.name, "family": task.family, "goal": task.goal,
        "episode_index": index, "seed": env.seed, "split": env.split, "scene_id": env.scene_id,
        "success": str(bool(success)).lower(),
        "success_step": "" if env.success_step is None else env.success_step, "steps": steps,
        "instruction": env.instruction_text, "voice": cfg.voice if cfg.audio else "",
        "init_positions": json.dumps(env.init_positions()),
        "metaworld_env": task.metaworld, "metaworld_version": importlib.metadata.version("metaworld"),
        "mujoco_version": importlib.metadata.version("mujoco"),
        "expert": env.expert_name,
        "teleop": json.dumps(cfg.teleop.as_metadata()), "teleop_events": json.dumps(events),
        "record_config": cfg.fingerprint(),
        "control_hz": env.cfg.control_hz, "joint_state_hz": env.cfg.joint_state_hz,
        "cameras": json.dumps({c: f"{env.cfg.width}x{env.cfg.height}" for c in env.cfg.cameras}),
        "state_names": json.dumps(list(JOINT_NAMES) + ["ee_x", "ee_y", "ee_z", "ee_qx", "ee_qy", "ee_qz", "ee_qw"]),
        "action_names": json.dumps(list(ACTION_NAMES)),
    }
    return {k: str(v) for k, v in meta.items()}


class EpisodeRecorder:
    """Records episodes of any task; keeps one environment per task (a scene costs ~1 s to build)."""

    def __init__(self, cfg: RecordConfig):
        self.cfg = cfg
        self._envs: dict[str, SuiteEnv] = {}
        self._speech: dict[tuple[str, str], np.ndarray] = {}

    def env(self, task: str) -> SuiteEnv:
        if task not in self._envs:
            self._envs[task] = make_env(task, 0, self.cfg.sim)
        return self._envs[task]

    def _speak(self, text: str) -> np.ndarray:
        key = (text, self.cfg.voice)
        if key not in self._speech:
            from any2policy.data.tts import speak

            self._speech[key] = speak(text, self.cfg.voice)
        return self._speech[key]

    def record(self, task: str, index: int, seed: int, split: str, path: Path) -> EpisodeResult:
        from any2policy.data.writers.ros2_mcap import Ros2McapWriter

        start = time.perf_counter()
        env = self.env(task)
        obs = env.reset(seed=seed, split=split)
        operator = Teleoperator(env.expert_action, self.cfg.teleop, seed)
        sim = self.cfg.sim
        with Ros2McapWriter(path) as w:
            w.string("/instruction", T0_NS, env.instruction_text)
            if self.cfg.audio:
                w.audio_info("/instruction_audio/audio_info", T0_NS, sample_rate=16000, channels=1)
                w.audio("/instruction_audio/audio", T0_NS, self._speak(env.instruction_text))
            self._write_joints(w, env.joint_samples)
            steps = 0
            while True:
                t = T0_NS + obs.t_ns
                self._write_frame(w, t, obs)
                action = operator.act(obs)
                w.float_array("/cmd", t, operator.recorded.astype(np.float64), labels=ACTION_NAMES)
                if steps >= sim.max_steps or (env.success_step is not None
                                              and steps - env.success_step >= sim.post_success_steps):
                    break  # the last frame carries the command the operator was about to send
                obs, _, _ = env.step(action)
                steps += 1
                self._write_joints(w, env.joint_samples)
            w.metadata("episode", episode_metadata(env, index, self.cfg, env.succeeded, steps, operator.events))
        return EpisodeResult(path.name, task, index, seed, split, env.succeeded, steps, env.success_step,
                             round(time.perf_counter() - start, 3))

    def _write_frame(self, w, t: int, obs) -> None:
        for cam, rgb in obs.images.items():
            frame = f"{cam}_camera_optical_frame"
            w.camera_info(topic_camera_info(cam), t, obs.K[cam], width=rgb.shape[1], height=rgb.shape[0],
                          frame_id=frame)
            w.image(topic_image(cam), t, rgb, encoding="rgb8", frame_id=frame)
            if cam in obs.depth:
                w.image(topic_depth(cam), t, obs.depth[cam], encoding="32FC1", frame_id=frame)

    @staticmethod
    def _write_joints(w, samples) -> None:
        for t_rel, state in samples:
            t = T0_NS + t_rel
            n = len(JOINT_NAMES)
            w.joint_state("/joint_states", t, JOINT_NAMES, state[:n].astype(np.float64))
            w.pose("/ee_pose", t, state[n:n + 3], state[n + 3:n + 7], frame_id="world")

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


# -- a whole suite ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    task: str
    index: int
    seed: int
    split: str
    file: str


def plan(tasks: list[str], episodes: int | Mapping[str, int], base_seed: int) -> list[Job]:
    """Every (task, episode) of a suite, in a fixed order (task-major: a worker reuses its scene).

    `episodes`: one count for every task, or a count per task (`resolve_tasks`)."""
    jobs = []
    for task in tasks:
        n = episodes[task] if isinstance(episodes, Mapping) else episodes
        for i in range(n):
            jobs.append(Job(task, i, episode_seed(base_seed, i), episode_split(i, n), f"{task}_ep{i:03d}.mcap"))
    return jobs


_WORKER: dict = {}


def _init_worker(cfg: RecordConfig) -> None:
    _WORKER["recorder"] = EpisodeRecorder(cfg)


def _run(job_and_out: tuple[Job, str]) -> EpisodeResult:
    job, out = job_and_out
    return _WORKER["recorder"].record(job.task, job.index, job.seed, job.split, Path(out) / job.file)


def resolve_tasks(tasks: list[str] | None, size: str, episodes: int = 0) -> dict[str, int]:
    """task -> episodes to record: the size's tasks (or `tasks`; a family name stands for all of its goals)
    at the size's counts for stock tasks and family goals, or `episodes` for every task when > 0."""
    if size not in SIZES:
        raise ConfigError(f"--size must be one of {', '.join(SIZES)}, got {size!r}")
    size_tasks, stock_episodes, family_episodes = SIZES[size]
    names: list[str] = []
    for name in tasks or size_tasks:
        if name.removesuffix("-v3") in FAMILIES:
            names += family_tasks(name.removesuffix("-v3"))
        else:
            names.append(get_task(name).name)
    return {n: episodes or (family_episodes if get_task(n).family_spec is not None else stock_episodes)
            for n in dict.fromkeys(names)}


def kept_episode(path: Path, job: Job, cfg: RecordConfig) -> EpisodeResult | None:
    """The finished episode at `path` for `--resume`, or None when there is none to keep (missing, or
    unreadable: it is recorded again). An episode recorded with another seed or configuration is an
    error, never silently mixed with new ones."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    if not path.exists():
        return None
    try:
        with open(path, "rb") as f:
            meta = next((dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "episode"), None)
    except (McapError, OSError, struct.error, ValueError) as e:  # a damaged file costs only its own episode
        log.warning("%s: unreadable (%s); recording it again", path, e)
        return None
    if meta is None:
        log.warning("%s: no episode metadata; recording it again", path)
        return None
    if meta.get("task") != job.task or int(meta.get("seed", -1)) != job.seed:
        raise ConfigError(f"{path}: recorded as task {meta.get('task')!r} seed {meta.get('seed')}, this run plans "
                          f"{job.task!r} seed {job.seed} (another --seed?); record into a new folder or drop --resume")
    if meta.get("split", job.split) != job.split:  # the split of episode i depends on the episode count
        raise ConfigError(f"{path}: recorded in the {meta.get('split')!r} split, this run plans {job.split!r} for it "
                          "(another --episodes?); record into a new folder or drop --resume")
    if "record_config" not in meta:  # recorded before the fingerprint existed, so before the split rule too
        raise ConfigError(f"{path}: recorded before split rule {SPLIT_RULE!r}: its layout was split on the whole "
                          "reset vector, so a training layout may lie in a test cell now; record into a new folder "
                          "or drop --resume")
    new = json.loads(cfg.fingerprint())
    old = json.loads(meta["record_config"])
    old.setdefault("split_rule", "whole-vector")  # recordings that name no rule were split on the whole vector
    old.setdefault("layout_rule", "separation")  # ... and drew family layouts without the clear-path rule
    # a setting added since the file was written is read at its default, the behaviour it had then
    old = with_defaults(old, json.loads(RecordConfig().fingerprint()))
    if old != new:
        diff = nested_differences(old, new)
        raise ConfigError(f"{path}: recorded with another configuration than this run asks for "
                          f"({', '.join(k for k, _, _ in diff)}: {', '.join(f'{a!r} -> {b!r}' for _, a, b in diff[:3])}); "
                          "record into a new folder or drop --resume")
    step = meta.get("success_step", "")
    return EpisodeResult(path.name, job.task, job.index, job.seed, meta.get("split", job.split),
                         meta.get("success") == "true", int(meta.get("steps", 0)), int(step) if step else None, 0.0)


def record_suite(out: Path, tasks: list[str], episodes: int | Mapping[str, int], cfg: RecordConfig, seed: int = 0,
                 workers: int = 1, resume: bool = False) -> list[EpisodeResult]:
    """Record every episode into `out`; writes `out/suite.json` (the manifest, failed demos flagged)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    clean_stale_tmp(out)
    jobs = plan(tasks, episodes, seed)
    manifest_path = out / "suite.json"
    done: dict[str, EpisodeResult] = {}
    if resume:
        # From the files themselves, not the manifest: a run killed part-way wrote no manifest, and every
        # episode it finished (each MCAP is written atomically) is kept.
        planned = {j.file for j in jobs}
        others = sorted(str(p.relative_to(out)) for p in out.rglob("*.mcap") if str(p.relative_to(out)) not in planned)
        if others:  # convert reads every MCAP in the folder: they would join the dataset
            raise ConfigError(f"{out}: {len(others)} recording(s) this run does not plan, e.g. {others[0]} (another "
                              "--tasks or --episodes?); record into a new folder, or delete them, or drop --resume")
        done = {j.file: r for j in jobs if (r := kept_episode(out / j.file, j, cfg)) is not None}
        if done and manifest_path.exists():  # the recording times, where a finished run noted them
            walls = {e["path"]: e.get("wall_s", 0.0) for e in json.loads(manifest_path.read_text()).get("episodes", [])}
            done = {k: replace(r, wall_s=walls.get(k, 0.0)) for k, r in done.items()}
    todo = [j for j in jobs if j.file not in done]
    log.info("recording %d episodes of %d tasks into %s with %d worker(s)%s", len(todo), len(tasks),
             out, workers, f"; {len(done)} kept from an earlier run" if done else "")
    results: dict[str, EpisodeResult] = {}
    bar = progress(total=len(todo), desc="record-sim", unit="ep")
    if workers <= 1:
        _init_worker(cfg)
        try:
            for job in todo:
                r = _run((job, str(out)))
                results[r.path] = r
                bar.update()
        finally:
            _WORKER.pop("recorder").close()
    else:
        import multiprocessing as mp

        # spawn: a forked child would inherit the parent's GL / torch state (the osmesa import-order trap)
        with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(cfg,)) as pool:
            for r in pool.imap_unordered(_run, [(j, str(out)) for j in todo], chunksize=1):
                results[r.path] = r
                bar.update()
    bar.close()
    ordered = [results[j.file] if j.file in results else done[j.file] for j in jobs]
    atomic_write_json(manifest_path, {
        "suite": SUITE, "tasks": tasks,
        "episodes_per_task": dict(episodes) if isinstance(episodes, Mapping) else {t: episodes for t in tasks},
        "seed": seed,
        "config": {"sim": asdict(cfg.sim), "teleop": cfg.teleop.as_metadata(), "voice": cfg.voice},
        "metaworld_version": importlib.metadata.version("metaworld"),
        "episodes": [asdict(r) for r in ordered],
    })
    failed = [r for r in ordered if not r.success]
    log.info("recorded %d episodes, %d failed demos (flagged success=false): %s", len(ordered), len(failed),
             ", ".join(r.path for r in failed[:10]) or "none")
    return ordered
