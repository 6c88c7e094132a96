"""One evaluation episode: env observation -> policy observation -> action, until success or timeout.

The policy observation is built by :class:`ObservationBuilder` with the dataset's own functions
(`any2policy.data.pointcloud.depth_to_points` with the recipe's point-cloud settings; images as the
recorder wrote them), so a policy sees at test time exactly what the converter gave it in training.
Only the modalities of the pairing are passed; `state` always is (the robot's proprioception).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from any2policy.common.errors import ConfigError
from any2policy.eval.pairings import Pairing
from any2policy.eval.policies import Policy


class ObservationBuilder:
    """Turns a simulator observation into the raw policy observation of contract §6.

    `image` / `video` come from the scene camera (a video policy keeps its own window of past frames,
    contract §6). `pointcloud` is made by the converter's own frame hook
    (`any2policy.data.convert.pointcloud_hook(recipe)`: the recipe's crop, voxel size, number of points,
    camera -> world extrinsics and rate), fed the simulator's depth and intrinsics exactly as the
    converter is fed the recorded ones - one code path, so no train/test skew.
    """

    def __init__(self, recipe=None, camera: str = "scene"):
        self.recipe = recipe  # any2policy.data.recipe.Recipe the dataset was converted with (None: no clouds)
        self.camera = camera  # camera whose RGB is `image` (dataset feature observation.images.<camera>)
        self._hook = None

    def start_episode(self) -> None:
        """A fresh converter hook per episode (its held-rate state must not leak across episodes)."""
        from any2policy.data.convert import pointcloud_hook

        self._hook = pointcloud_hook(self.recipe) if self.recipe is not None else None

    def _pointcloud(self, env_obs) -> tuple[np.ndarray, np.ndarray]:
        from any2policy.data.messages import CameraInfoMsg

        if self._hook is None:
            self.start_episode()
        if self._hook is None:
            raise ConfigError("a point-cloud pairing needs the dataset's recipe (it defines the cloud)")
        pc = self.recipe.pointcloud
        cam = pc.source.removeprefix("observation.images.").removesuffix("_depth")
        rgb_cam = pc.rgb_from.removeprefix("observation.images.") if pc.rgb_from else None
        frame = {pc.source: env_obs.depth[cam]}
        if rgb_cam:
            frame[pc.rgb_from] = env_obs.images[rgb_cam]
        h, w = env_obs.depth[cam].shape[:2]
        info = {pc.source: CameraInfoMsg(width=w, height=h, K=np.asarray(env_obs.K[cam], np.float64))}
        out = self._hook(frame, int(env_obs.t_ns), info)
        return out["observation.pointcloud"], out["observation.pointcloud_mask"]

    def __call__(self, env_obs, pairing: Pairing) -> dict[str, Any]:
        obs: dict[str, Any] = {"state": np.asarray(env_obs.state, dtype=np.float32)}
        if "image" in pairing.observations or "video" in pairing.observations:
            obs["image"] = env_obs.images[self.camera]
        # Every camera, under its dataset feature name, for policies trained on several (LeRobot ACT).
        obs["images"] = {f"observation.images.{cam}": img for cam, img in env_obs.images.items()}
        if "pointcloud" in pairing.observations:
            obs["pointcloud"], obs["pointcloud_mask"] = self._pointcloud(env_obs)
        obs["modalities"] = pairing.observations
        return obs


class FirstTarget:
    """Which target of a multi-goal scene an episode's moved point (fingertips or object) comes within
    `radius` of first: "named" (the one the instruction names), "asked" (the goal success is measured on,
    where the instruction names another: the swap control), "another" or "none"; "" for a stock task.

    Every goal of a family is tested on the same scenes, so a policy that ignores the instruction goes to
    the same target whichever goal is asked: its first target is the named one in about 1 of 3 episodes.
    A policy that follows the instruction goes to the named one, whether or not it then succeeds.
    """

    def __init__(self, env, radius: float | None = None, named: int | None = None):
        self._measure = getattr(env, "target_distances", None)
        # the family's own success radius (Meta-World: 5 cm for reach and push, 7 cm for pick-place)
        self.radius = radius if radius is not None else getattr(env, "target_radius", 0.05)
        self.named = named  # index of the target the instruction names (None: the asked one)
        self.value = "none" if self._measure is not None and self._measure() is not None else ""

    def update(self, success: bool = False) -> None:
        """Call after every control step, with the step's success flag."""
        if self.value != "none":
            return
        dist, asked = self._measure()
        named = asked if self.named is None else self.named
        if success:  # success is the asked target reached; within the control step's substeps, before
            self.value = "named" if named == asked else "asked"  # the end-of-step position may have left it
            return
        inside = np.flatnonzero(dist < self.radius)
        if inside.size:
            self.value = "named" if named in inside else "asked" if asked in inside else "another"


@dataclass
class EpisodeOutcome:
    success: bool  # success flag raised at some step
    steps: int  # control steps taken
    ret: float  # summed reward
    wall_s: float  # seconds
    frames: list[np.ndarray] = field(default_factory=list)  # scene RGB per step when recording a video
    first_observation: dict[str, Any] | None = None  # the policy observation at t = 0 (for skew tests)
    first_target: str = ""  # multi-goal scenes: FirstTarget.value ("named" / "asked" / "another" / "none"); "" stock


def run_episode(env, policy: Policy, instruction: dict[str, Any], pairing: Pairing, builder: ObservationBuilder,
                seed: int, max_steps: int, record_video: bool = False, keep_first: bool = False,
                named_goal: int | None = None) -> EpisodeOutcome:
    """Roll `policy` out in `env` (already made for this seed) for at most `max_steps` control steps.

    `named_goal`: on a family scene, the target the instruction names when it is not the asked one (the
    swap control), for the first-target outcome; success is the asked goal's either way."""
    t0 = time.perf_counter()
    env_obs = env.reset()
    builder.start_episode()
    if hasattr(policy, "seed"):
        policy.seed(seed)
    policy.reset(instruction)
    success, ret, steps = False, 0.0, 0
    frames: list[np.ndarray] = []
    first = None
    target = FirstTarget(env, named=named_goal)
    for steps in range(1, max_steps + 1):
        obs = builder(env_obs, pairing)
        if keep_first and first is None:
            first = obs
        if record_video:
            frames.append(env_obs.images[builder.camera])
        if hasattr(policy, "privileged"):
            policy.privileged(env, env_obs)
        action = np.asarray(policy.act(obs), dtype=np.float32)
        env_obs, ok, done = env.step(action)
        ret += float(getattr(env, "last_reward", 0.0) or 0.0)  # the env's reward for this control step
        target.update(ok)
        if ok:
            success = True
            break
        if done:
            break
    if record_video:
        frames.append(env_obs.images[builder.camera])
    return EpisodeOutcome(success, steps, ret, time.perf_counter() - t0, frames, first, target.value)


def expert_hindsight(env, kinds: tuple[str, ...], state_index: tuple[int, ...], max_steps: int,
                     gripper: int = 3) -> np.ndarray:
    """The hindsight goal labels `[G]` of the scripted expert's own episode on `env`'s scene (its current
    seed), read as training reads them from a demonstration (`encoders.dataset.hindsight_frame`: the last
    frame, or where the gripper command first passes its midpoint): the goal a demonstration of this same
    scene would carry. `state_index` gives, per goal value, its index in the robot state (the policy's
    `goal_state_index`: G = len(kinds) x the points' size); `gripper` is the action's gripper index.
    The evaluation's "goal given" row; the episode that follows resets the environment again."""
    from any2policy.encoders.dataset import HINDSIGHT, hindsight_frame

    bad = [k for k in kinds if k not in HINDSIGHT]
    if bad or not kinds or len(state_index) % len(kinds):
        raise ConfigError(f"a given goal is made of hindsight labels ({', '.join(HINDSIGHT)}) with one state index "
                          f"per value; got labels {list(kinds)} and state indices {list(state_index)}")
    per = len(state_index) // len(kinds)
    obs = env.reset()
    states, grips = [], []
    for _ in range(max_steps):
        action = np.asarray(env.expert_action(obs), np.float32)
        states.append(np.asarray(obs.state, np.float32))  # frame t: the state the action at t was chosen in
        grips.append(float(action[gripper]))
        obs, _, done = env.step(action)
        if done:
            break
    parts = [states[hindsight_frame(k, np.asarray(grips))][list(state_index[i * per:(i + 1) * per])]
             for i, k in enumerate(kinds)]
    return np.concatenate(parts).astype(np.float32)


def give_expert_goal(policy, env, max_steps: int) -> None:
    """`eval --goal-given`: the coming episode of `policy` (an Any2Policy adapter, `goal_labels`) reads the
    goal the scripted expert's own episode of `env`'s scene gives in hindsight (`expert_hindsight`)."""
    kinds, index = policy.goal_labels
    policy.given_goal = expert_hindsight(env, kinds, index, max_steps)


def write_video(path, frames: list[np.ndarray], fps: int = 20) -> None:
    """A rollout mp4 (h264, yuv420p) of uint8 [H, W, 3] frames: the same writer as the demo-video assets."""
    from any2policy.data.instructions import write_mp4

    write_mp4(Path(path), np.stack(frames), fps=fps)
