"""`SuiteEnv`: one suite task as a robot rig sees it — the one observation path of recorder and evaluator.

    env = make_env("push-blue", seed=3, cfg=SimConfig(), split="test")
    obs = env.reset()                      # Observation: RGB per camera, scene depth (m), K, state
    while True:
        obs, success, done = env.step(env.expert_action(obs))
        if done: break

Timing. Meta-World steps physics 5 x 2.5 ms = 12.5 ms per `env.step` (80 Hz). A control step here is
`action_repeat` = 4 Meta-World steps = 50 ms (20 Hz, the camera and command rate); during it the
physics is stepped substep by substep and the joint state is sampled every 10 ms (100 Hz, as a
robot driver publishes it) into ``env.joint_samples``.

The state vector (``Observation.state``, the order of the recipe's ``observation.state``) is the 9
joint positions (``JOINT_NAMES``) followed by the end-effector pose (x, y, z, qx, qy, qz, qw) of the
Sawyer hand in the world frame: what a real arm reports, never object or goal positions. The scripted
expert alone reads Meta-World's 39-d privileged observation (``Observation.privileged``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from any2policy.common.errors import ConfigError
from any2policy.common.mujoco_setup import setup_mujoco
from any2policy.envs.families import build_metaworld_env
from any2policy.envs.operators import OPERATORS, SMOOTH_OPERATORS
from any2policy.envs.positions import PositionSampler, stable_hash
from any2policy.envs.render import RenderConfig, RGBDRenderer, aim_camera, intrinsics, make_cameras_upright
from any2policy.envs.tasks import TASKS_YAML, TaskSpec, get_task, load_task_texts

setup_mujoco()  # must run before mujoco / metaworld are imported (MUJOCO_GL, torch._dynamo order)
import mujoco
from metaworld.policies import ENV_POLICY_MAP

# Logical camera name -> Meta-World camera. "scene": a fixed view of the workspace (Meta-World's corner3,
# placed by SCENE_VIEWS); "gripper": the wrist view that moves with the hand (behindGripper).
CAMERAS: dict[str, str] = {"scene": "corner3", "gripper": "behindGripper"}
# Where the scene camera stands (SimConfig.scene_view): eye (m), the point it looks at, vertical field of
# view (deg). "workspace": across the table from the robot, framing where the targets, the puck, the
# drawer, the button and the window are (a family's targets ~15 px across at 128 px, ~2 grid cells apart
# in the encoders' 9x9 grid). "corner3": Meta-World's own corner view of the whole table (rolled upright),
# what recordings before scene_view showed: targets ~5 px, often two in one grid cell.
SCENE_VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float] | None] = {
    "workspace": ((0.55, 1.35, 0.75), (0.0, 0.75, 0.08), 45.0),
    "corner3": None,
}
JOINT_NAMES: tuple[str, ...] = ("right_j0", "right_j1", "right_j2", "right_j3", "right_j4", "right_j5",
                                "right_j6", "r_close", "l_close")
EE_POSE_NAMES: tuple[str, ...] = ("ee_x", "ee_y", "ee_z", "ee_qx", "ee_qy", "ee_qz", "ee_qw")
STATE_NAMES: tuple[str, ...] = JOINT_NAMES + EE_POSE_NAMES
SIM_STEP_S = 0.0125  # one Meta-World env.step: frame_skip 5 x timestep 2.5 ms


@dataclass
class SimConfig:
    """How the suite is simulated and sensed (the recorder and the evaluator use the same one)."""

    cameras: tuple[str, ...] = ("scene", "gripper")  # logical cameras (keys of CAMERAS), first = scene
    width: int = 128  # image width (pixels)
    height: int = 128  # image height (pixels)
    depth_cameras: tuple[str, ...] = ("scene",)  # cameras that also give metric depth
    # Triangles per mesh the renderer draws (envs.render.simplify_render_meshes): 3.5x faster frames on
    # CPU, physics untouched. 0 = the full meshes (what recordings made before this option show).
    mesh_faces: int = 800
    action_repeat: int = 4  # Meta-World steps per control step: 4 x 12.5 ms = 50 ms = 20 Hz
    joint_state_hz: int = 100  # joint-state sampling rate during a control step
    max_steps: int = 100  # control steps (5 s) before an episode ends as failed
    post_success_steps: int = 6  # control steps kept after the first success (0.3 s), then done
    tasks_yaml: str = str(TASKS_YAML)  # paraphrases / voices of the tasks
    # Where a family's *training* layouts come from (see layout_key): "family" = one stream per family, so
    # training episode i shows the same scene for every goal of the family (the recording protocol: one
    # reset, then each instruction in turn); "task" = each goal's own stream.
    train_layouts: str = "family"
    # The scripted operator: "metaworld" = Meta-World's policies (reach aimed at the fingertips, see
    # AIM_FINGERTIPS); "smooth" = the same, but push by the funnel approach of envs/operators.py.
    operator: str = "metaworld"
    scene_view: str = "workspace"  # where the scene camera stands (SCENE_VIEWS)

    @property
    def control_hz(self) -> float:
        return 1.0 / (self.action_repeat * SIM_STEP_S)

    def __post_init__(self):
        unknown = [c for c in (*self.cameras, *self.depth_cameras) if c not in CAMERAS]
        if unknown:
            raise ConfigError(f"unknown camera(s) {unknown}; choose from {list(CAMERAS)}")
        if not set(self.depth_cameras) <= set(self.cameras):
            raise ConfigError(f"depth_cameras {list(self.depth_cameras)} must be among cameras {list(self.cameras)}")
        substep_ns = 2_500_000
        if self.mesh_faces < 0:
            raise ConfigError(f"mesh_faces must be >= 0 (0 = full meshes), got {self.mesh_faces}")
        if self.train_layouts not in ("task", "family"):
            raise ConfigError(f"train_layouts must be 'task' or 'family', got {self.train_layouts!r}")
        if self.scene_view not in SCENE_VIEWS:
            raise ConfigError(f"scene_view must be one of {', '.join(SCENE_VIEWS)}, got {self.scene_view!r}")
        if self.operator not in OPERATORS:
            raise ConfigError(f"operator must be one of {', '.join(OPERATORS)}, got {self.operator!r}")
        if (1_000_000_000 // self.joint_state_hz) % substep_ns:
            raise ConfigError(f"joint_state_hz={self.joint_state_hz} must divide the 400 Hz physics rate")


@dataclass
class Observation:
    """What the rig's sensors report at one control step (the recorder writes exactly this)."""

    t_ns: int  # time since reset (ns)
    images: dict[str, np.ndarray]  # camera -> RGB [H, W, 3] uint8, upright
    depth: dict[str, np.ndarray]  # depth camera -> [H, W] float32 metres along the optical axis, 0 = no return
    K: dict[str, np.ndarray]  # camera -> pinhole intrinsics [3, 3] float64
    state: np.ndarray  # [16] float32 in STATE_NAMES order (joint positions, then end-effector pose)
    privileged: np.ndarray = field(repr=False)  # [39] float64 Meta-World observation, goal included (expert only)

    @property
    def joint_position(self) -> np.ndarray:
        return self.state[: len(JOINT_NAMES)]

    @property
    def ee_pose(self) -> np.ndarray:
        return self.state[len(JOINT_NAMES):]


def layout_key(task: TaskSpec, split: str, train_layouts: str = "family") -> str:
    """Which stream a reset's positions are drawn from: the task's own, or its family's.

    Evaluation episodes (val / test) of a family share one layout per seed whichever goal is asked, so
    the same first frame differs only in the instruction. Training episodes do too by default
    (`train_layouts="family"`): each training scene is demonstrated once per goal from the same reset,
    pairs of demos that only the instruction tells apart. With `train_layouts="task"` each goal draws its
    own training scenes; a policy can then fit the demos by recognising the scene and never read the
    instruction (swapping the instruction moved its reach actions by 0.003, benchmarks/instruction_use.py).
    """
    fam = task.family_spec
    shared = split != "train" or train_layouts == "family"
    return fam.name if fam is not None and shared else task.name


def instruction_for(task: str, split: str, seed: int, tasks_yaml: str | Path = TASKS_YAML) -> str:
    """The paraphrase an episode's operator reads: a training text, or a held-out one for test episodes."""
    texts, _ = _texts(str(tasks_yaml))
    if task not in texts:
        raise ConfigError(f"{tasks_yaml}: no entry for task {task!r}")
    pool = texts[task].for_split(split)
    return pool[stable_hash(task, seed) % len(pool)]


@lru_cache(maxsize=4)
def _texts(path: str):
    return load_task_texts(path)


# Meta-World's reach expert steers the hand body (its observation's first 3 values) onto the goal, while
# success is measured at the fingertips (`tcp_center`), 4.5 cm lower: every demo ended on the rim of the
# 5 cm success ball (4.6-5.0 cm at the first success, and stayed there), so a policy 1 cm short of its demos
# failed. The operator aims the fingertips at the goal instead, as a person told "put the gripper on the
# marker" would; the success test is Meta-World's, unchanged.
AIM_FINGERTIPS = frozenset({"reach-v3"})
# family base -> the distance (m) to the target within which Meta-World's success test passes
SUCCESS_RADIUS = {"reach": 0.05, "push": 0.05, "pick-place": 0.07}


class SuiteEnv:
    """One suite task with its cameras; see the module docstring."""

    def __init__(self, task: TaskSpec, seed: int, cfg: SimConfig, split: str = "train", render: bool = True):
        self.task, self.seed, self.cfg, self.split = task, int(seed), cfg, split
        self.mw = build_metaworld_env(task)
        # Meta-World raises past its 500-step horizon; the suite's own limit is max_steps control steps.
        self.mw.max_path_length = max(self.mw.max_path_length, cfg.max_steps * cfg.action_repeat)
        self.model, self.data = self.mw.model, self.mw.data
        mujoco.mj_forward(self.model, self.data)
        # every suite camera, rendered or not, so extrinsics never depend on which cameras a config records
        view = SCENE_VIEWS[cfg.scene_view]
        if view is not None:
            aim_camera(self.model, self.data, CAMERAS["scene"], *view)
        self.upright_fixed = make_cameras_upright(self.model, self.data, list(CAMERAS.values()))
        self.renderer = (RGBDRenderer(self.model, RenderConfig(cfg.width, cfg.height, mesh_faces=cfg.mesh_faces))
                         if render and cfg.cameras else None)
        self.K = {c: intrinsics(self.model, CAMERAS[c], cfg.width, cfg.height) for c in cfg.cameras}
        self._expert = ENV_POLICY_MAP[task.metaworld]()
        self._qadr = np.array([self.model.jnt_qposadr[self.model.joint(j).id] for j in JOINT_NAMES])
        self._hand = self.model.body("hand").id
        self.joint_samples: list[tuple[int, np.ndarray]] = []  # (t_ns, state [16]) at joint_state_hz
        self.steps = 0
        self.last_reward = 0.0  # Meta-World reward of the latest control step (summed over its substeps)
        self._success_at: int | None = None

    # -- sensing ---------------------------------------------------------------------------------
    def _t_ns(self) -> int:
        return round((self.data.time - self._t0) * 1e9)

    def robot_state(self) -> np.ndarray:
        """[16] float32: joint positions then hand pose (x, y, z, qx, qy, qz, qw)."""
        w, x, y, z = self.data.xquat[self._hand]
        return np.concatenate([self.data.qpos[self._qadr], self.data.xpos[self._hand], [x, y, z, w]]).astype(np.float32)

    def _observe(self, privileged: np.ndarray) -> Observation:
        images, depth = {}, {}
        if self.renderer is not None:
            for cam in self.cfg.cameras:
                rgb, d = self.renderer.render(self.data, CAMERAS[cam], depth=cam in self.cfg.depth_cameras)
                images[cam] = rgb
                if d is not None:
                    depth[cam] = d
        return Observation(self._t_ns(), images, depth, dict(self.K), self.robot_state(), np.asarray(privileged, np.float64))

    def _on_substep(self) -> None:
        t = self._t_ns()
        if t % self._joint_period_ns == 0:
            self.joint_samples.append((t, self.robot_state()))

    # -- episode ---------------------------------------------------------------------------------
    @property
    def instruction_text(self) -> str:
        """The paraphrase this episode's operator reads (held-out texts for test episodes)."""
        return instruction_for(self.task.name, self.split, self.seed, self.cfg.tasks_yaml)

    @property
    def scene_id(self) -> str:
        """Which reset this episode starts from: `<layout stream>:<split>:<seed>`. Episodes with the same
        scene id start from the same layout (a family's goals demonstrated in one scene share it)."""
        return f"{layout_key(self.task, self.split, self.cfg.train_layouts)}:{self.split}:{self.seed}"

    def reset(self, seed: int | None = None, split: str | None = None) -> Observation:
        """Start the episode of (task, split, seed): fresh positions from the split's cells.

        One environment serves many episodes (building a scene costs ~1 s): pass the next `seed`
        (and `split`), or set ``env.seed`` before calling; the episode is the same as in a fresh env.
        """
        if seed is not None:
            self.seed = int(seed)
        if split is not None:
            self.split = split
        low, high = self.mw.reset_space()
        key = layout_key(self.task, self.split, self.cfg.train_layouts)
        self.mw.set_sampler(PositionSampler(low, high, self.split, key, self.seed))
        self.mw.substep_hook = None
        obs, _ = self.mw.reset()
        self._t0 = self.data.time
        self._joint_period_ns = 1_000_000_000 // self.cfg.joint_state_hz
        self.joint_samples = [(0, self.robot_state())]
        self.steps, self._success_at = 0, None
        self._last = self._observe(obs)
        return self._last

    def step(self, action: np.ndarray) -> tuple[Observation, bool, bool]:
        """Apply action [4] (xyz hand velocity in [-1, 1] = up to 1 cm per 12.5 ms, gripper) for one control step.

        Returns (observation, success, done). `success` is Meta-World's success test on the asked
        goal now; `done` is True `post_success_steps` after the first success, or at `max_steps`.
        ``joint_samples`` then holds the joint states sampled during this step.
        """
        action = np.clip(np.asarray(action, np.float64).reshape(4), -1.0, 1.0)
        self.joint_samples = []
        self.mw.substep_hook = self._on_substep
        success, self.last_reward = False, 0.0
        for _ in range(self.cfg.action_repeat):
            obs, reward, _, _, info = self.mw.step(action)
            success = success or bool(info["success"])
            self.last_reward += float(reward)  # Meta-World's shaped reward, summed over the substeps
        self.mw.substep_hook = None
        self.steps += 1
        if success and self._success_at is None:
            self._success_at = self.steps
        done = (self.steps >= self.cfg.max_steps or
                (self._success_at is not None and self.steps - self._success_at >= self.cfg.post_success_steps))
        self._last = self._observe(obs)
        return self._last, success, done

    @property
    def expert_name(self) -> str:
        """What :meth:`expert_action` runs, as each recorded episode's metadata names it."""
        if self.cfg.operator == "smooth" and self.task.metaworld in SMOOTH_OPERATORS:
            return f"any2policy.envs.operators.{SMOOTH_OPERATORS[self.task.metaworld].__name__}"
        name = f"metaworld.policies.{type(self._expert).__name__}"
        return f"{name} (goal moved to aim the fingertips)" if self.task.metaworld in AIM_FINGERTIPS else name

    def expert_action(self, obs: Observation | None = None, goal_index: int | None = None) -> np.ndarray:
        """The scripted expert's action [4] for `obs` (default: the latest observation).

        `goal_index` (family tasks): steer to that target of the scene instead of the asked one, as an
        operator told another goal would (the success test stays the asked goal's); None or the asked
        index: the expert of the recordings, unchanged.
        """
        obs = self._last if obs is None else obs
        privileged = obs.privileged
        if goal_index is not None and goal_index != self.task.goal_index:
            privileged = privileged.copy()
            privileged[-3:] = self.goal_point(goal_index)  # the goal slot every scripted expert steers to
        if self.cfg.operator == "smooth" and self.task.metaworld in SMOOTH_OPERATORS:
            return SMOOTH_OPERATORS[self.task.metaworld](privileged)
        if self.task.metaworld in AIM_FINGERTIPS:
            privileged = privileged.copy()
            privileged[-3:] += self.mw.get_endeff_pos() - self.mw.tcp_center  # goal for the hand body
        return np.asarray(self._expert.get_action(privileged), np.float32)

    @property
    def succeeded(self) -> bool:
        """Whether the episode has reached success at some step."""
        return self._success_at is not None

    @property
    def success_step(self) -> int | None:
        return self._success_at

    @property
    def target_radius(self) -> float:
        """Distance (m) to its target within which a family task succeeds (Meta-World's own tests)."""
        fam = self.task.family_spec
        return SUCCESS_RADIUS.get(fam.base, 0.05) if fam is not None else 0.05

    def goal_point(self, index: int) -> np.ndarray:
        """Family tasks: the goal point [3] (m) of target `index` as Meta-World's success test would use it
        were that target asked: its centre, at the object's height for a pad on the table, as in
        `target_distances` (the asked target's is the env's own goal, `mw._target_pos`)."""
        fam = self.task.family_spec
        if fam is None or not 0 <= index < len(fam.targets):
            raise ConfigError(f"task {self.task.name}: no target {index} (a family task has 0..{len(fam.targets) - 1})"
                              if fam is not None else f"task {self.task.name} is a stock task: it has one goal")
        point = self.mw.target_positions()[index]
        if fam.on_table:
            point[2] = self.mw._target_pos[2]
        return point

    def target_distances(self) -> tuple[np.ndarray, int] | None:
        """Family tasks: (distance [G] in metres from the point that must reach the goal - the fingertips
        for reach, the object for push and pick-place - to each of the scene's G targets, index of the
        asked target); None for a stock single-scene task."""
        fam = self.task.family_spec
        if fam is None:
            return None
        point = self.mw.tcp_center if fam.base == "reach" else self.mw._get_pos_objects()[:3]
        targets = self.mw.target_positions()
        if fam.on_table:  # a pad lies on the table; Meta-World's goal point is at the object's height above it
            targets[:, 2] = self.mw._target_pos[2]
        return np.linalg.norm(targets - np.asarray(point), axis=1), self.task.goal_index

    def init_positions(self) -> dict[str, list[float]]:
        """Where things started this episode (world frame, metres), for the recording's metadata."""
        out = {"reset_vector": [float(v) for v in self.mw._last_rand_vec],
               "object": [float(v) for v in self.mw.obj_init_pos],
               "goal": [float(v) for v in self.mw._target_pos]}
        if self.task.family_spec is not None:
            for t, p in zip(self.task.family_spec.targets, self.mw.target_positions()):
                out[f"target_{t.colour}"] = [float(v) for v in p]
        return out

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.mw.close()


def make_env(task: str, seed: int, cfg: SimConfig | None = None, split: str = "train", render: bool = True) -> SuiteEnv:
    """A suite task's environment for one episode seed; ``reset()`` starts that episode."""
    return SuiteEnv(get_task(task), seed, cfg or SimConfig(), split=split, render=render)


def sample_positions(task: str, split: str, seed: int) -> dict[str, list[float]]:
    """The initial positions episode (task, split, seed) starts from; cells of different splits never overlap."""
    env = make_env(task, seed, SimConfig(), split=split, render=False)
    try:
        env.reset()
        return env.init_positions()
    finally:
        env.close()
