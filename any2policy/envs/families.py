"""Meta-World environment classes for the suite: stock tasks and multi-goal families, by extension.

Nothing of Meta-World is forked. :func:`suite_env_class` subclasses the stock environment class with

* :class:`SuiteMixin` (every task): reset vectors come from a split-aware
  :class:`~any2policy.envs.positions.PositionSampler` instead of the 50 MT1 presets, and physics is
  stepped one substep at a time so a 100 Hz joint-state stream can be published between control steps;
* :class:`MultiGoalMixin` (family tasks): the stock model is loaded through ``mujoco.MjSpec`` and
  gets one visual-only geom per target; each reset draws a layout (object + every target) and hands
  the stock ``reset_model`` the object and the *asked* target as if Meta-World had drawn them, so the
  stock success test, reward and scripted expert all work on the asked target unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import numpy as np
from gymnasium.spaces import Box

from any2policy.common.mujoco_setup import setup_mujoco
from any2policy.envs.positions import PositionSampler
from any2policy.envs.tasks import VISIBLE_GOAL_TASKS, FamilySpec, TaskSpec

setup_mujoco()  # must run before mujoco / metaworld are imported (MUJOCO_GL, torch._dynamo order)
import mujoco
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

SubstepHook = Callable[[], None]
# The family layout rule recordings name (`record_config`): "clear-path" = separation + a clear straight
# path to every target (`clear_paths`); recordings that name none were drawn under "separation" alone.
LAYOUT_RULE = "clear-path"


class SuiteMixin:
    """Split-aware reset vectors and a per-substep hook, for any Meta-World SawyerXYZEnv."""

    _sampler: PositionSampler | None = None
    substep_hook: SubstepHook | None = None  # called after every physics substep (2.5 ms) of step()

    def reset_space(self) -> tuple[np.ndarray, np.ndarray]:
        """The box reset vectors are drawn from: Meta-World's own `_random_reset_space`."""
        space = self._random_reset_space
        return np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)

    def _get_state_rand_vec(self) -> np.ndarray:
        assert self._sampler is not None, "set_sampler() before reset()"
        vec = self._sampler.draw()
        self._last_rand_vec = vec
        return vec

    def set_sampler(self, sampler: PositionSampler) -> None:
        self._sampler = sampler

    def _step_mujoco_simulation(self, ctrl, n_frames):
        # Same physics as gymnasium's mj_step(nstep=n_frames), one substep at a time for the hook.
        self.data.ctrl[:] = ctrl
        for _ in range(n_frames):
            mujoco.mj_step(self.model, self.data)
            if self.substep_hook is not None:
                self.substep_hook()
        mujoco.mj_rnePostConstraint(self.model, self.data)


class MultiGoalMixin:
    """A family scene: every target visible at a random place, success measured on the asked one."""

    family: FamilySpec  # set on the generated class
    goal_index: int  # which target the task asks for

    def _initialize_simulation(self):
        spec = mujoco.MjSpec.from_file(self.fullpath)
        for i, t in enumerate(self.family.targets):
            g = spec.worldbody.add_geom()
            g.name = f"target_{t.colour}"
            g.type = getattr(mujoco.mjtGeom, f"mjGEOM_{t.geom.upper()}")
            g.size[: len(t.size)] = t.size
            g.rgba = t.rgba
            g.contype, g.conaffinity = 0, 0  # visual only: the object passes through, nothing is pushed
            g.mass = 0.0
            g.pos = [0.0, 0.0, -1.0]  # under the floor until the first reset places it
            half = np.deg2rad(t.yaw_deg) / 2
            g.quat = [np.cos(half), 0.0, 0.0, np.sin(half)]
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    def reset_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Layout vector [3 + 3 * n_targets]: the object's start, then each target's centre."""
        low, high = SuiteMixin.reset_space(self)  # stock [object(3), goal(3)]
        n = len(self.family.targets)
        return (np.concatenate([low[:3]] + [np.asarray(self.family.target_low)] * n),
                np.concatenate([high[:3]] + [np.asarray(self.family.target_high)] * n))

    def _layout_ok(self, layout: np.ndarray) -> bool:
        fam = self.family
        obj, targets = layout[:2], layout[3:].reshape(-1, 3)[:, :2]
        if np.any(np.linalg.norm(targets - obj, axis=1) < fam.min_object_distance):
            return False
        d = np.linalg.norm(targets[:, None] - targets[None], axis=-1)
        if not np.all(d[np.triu_indices(len(targets), 1)] >= fam.min_separation):
            return False
        start = obj if fam.on_table else np.asarray(self.hand_init_pos, np.float64)[:2]
        return clear_paths(start, targets, fam.clear_path)

    def _get_state_rand_vec(self) -> np.ndarray:
        assert self._sampler is not None, "set_sampler() before reset()"
        for _ in range(10_000):  # the family's own reset rule, like Meta-World's re-sampling loops
            layout = self._sampler.draw()
            if self._layout_ok(layout):
                break
        else:
            raise RuntimeError(f"{self.family.name}: no layout satisfies the separation rules; widen the target region")
        self.layout = layout
        g = 3 + 3 * self.goal_index
        vec = np.concatenate([layout[:3], layout[g:g + 3]])  # what the stock reset_model expects
        self._last_rand_vec = vec
        return vec

    def reset_model(self):
        obs = super().reset_model()
        table_z = self.obj_init_pos[2] if self.family.on_table else None
        for i, t in enumerate(self.family.targets):
            pos = self.layout[3 + 3 * i: 6 + 3 * i].copy()
            if table_z is not None:
                pos[2] = t.size[-1]  # a pad lies flat on the table top (z = 0)
            self.model.geom(f"target_{t.colour}").pos = pos
        # The stock goal marker sits on the asked target: hide it, or the first frame tells the task.
        self.model.site("goal").rgba[3] = 0.0
        mujoco.mj_forward(self.model, self.data)
        return obs

    def target_positions(self) -> np.ndarray:
        """[n_targets, 3] world positions of the target geoms (after reset)."""
        return np.stack([self.data.geom(f"target_{t.colour}").xpos.copy() for t in self.family.targets])


def clear_paths(start: np.ndarray, targets: np.ndarray, clearance: float) -> bool:
    """Whether the straight segment from `start` [2] to each of `targets` [n, 2] stays at least `clearance`
    from every other target (xy, metres)."""
    seg = targets - start  # [n, 2]
    for j, (a, v) in enumerate(zip(targets, seg)):
        t = np.clip((targets - start) @ v / max(float(v @ v), 1e-12), 0.0, 1.0)  # [n]: nearest point's fraction
        gap = np.linalg.norm(targets - (start + t[:, None] * v), axis=1)
        if np.any(np.delete(gap, j) < clearance):
            return False
    return True


@cache
def suite_env_class(task: TaskSpec) -> type:
    """The environment class of a suite task (a subclass of the stock Meta-World class)."""
    base = ALL_V3_ENVIRONMENTS[task.metaworld]
    fam = task.family_spec
    if fam is None:
        return type(f"Suite{base.__name__}", (SuiteMixin, base), {})
    return type(f"Suite{base.__name__}_{task.name.replace('-', '_')}", (MultiGoalMixin, SuiteMixin, base),
                {"family": fam, "goal_index": task.goal_index})


def build_metaworld_env(task: TaskSpec):
    """Instantiate a suite task's Meta-World env: goal observable (the expert needs it), no renderer."""
    env = suite_env_class(task)()
    fam = task.family_spec
    if fam is not None:
        # Observations are clipped to goal_space: widen it to the family's target region, or the
        # expert would be shown a goal stopped at the stock region's edge (x = +-0.1).
        low, high = env.goal_space.low, env.goal_space.high
        env.goal_space = Box(np.minimum(low, fam.target_low), np.maximum(high, fam.target_high), dtype=np.float64)
    env._partially_observable = False  # the scripted expert reads the goal from the 39-d observation
    del env.sawyer_observation_space  # cached with the old observability
    env._freeze_rand_vec = False
    env._set_task_called = True
    radius = VISIBLE_GOAL_TASKS.get(task.name)
    if radius is not None:  # stock scene whose goal is a point in space: draw it large enough to see
        sid = env.model.site("goal").id
        env.model.site_size[sid, 0] = radius
        env.model.site_rgba[sid, 3] = 1.0
    return env
