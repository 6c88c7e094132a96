"""Environment runners for online RL: one small interface over dm_control, Gymnasium MuJoCo and a toy.

Names (the ``--env`` flag):

* ``dmc:<domain>-<task>`` — dm_control suite, e.g. ``dmc:cheetah-run``, ``dmc:ball_in_cup-catch``.
  States: the suite's observation dict flattened to ``float32 [S]``. Pixels (``pixels=True``): 84×84
  RGB from camera 0 (2 for quadruped, as DrQ-v2), channels-first, the last ``frame_stack`` frames
  stacked: ``uint8 [3·frame_stack, 84, 84]``.
* ``gym:<Name>-v5`` — Gymnasium MuJoCo v5, e.g. ``gym:Ant-v5``, ``gym:HalfCheetah-v5``. With
  ``full_state=True`` (skill discovery) the positions stay in the observation (Ant additionally drops
  the contact forces and never terminates), so x, y come first, as CSF expects.
* ``toy:pointmass`` — a 2-D point mass, ``s' = clip(s + 0.1·a)``, observed through a fixed random
  linear map ``o = M s`` (``M [4, 2]``). Its state is linearly identifiable by construction, which
  makes it the unit-test environment for skill discovery.

Every runner has the same surface: actions in ``[-1, 1]^A`` (rescaled to the simulator's bounds),
``reset(seed) -> obs``, ``step(a) -> (obs, reward, terminated, truncated)``, ``true_state()`` (the
simulator's ``qpos ‖ qvel``, ground truth for identifiability), ``coverage_dims`` (which entries of
``true_state()`` are the planar position used for state coverage) and ``get_state()/set_state()``: the
complete simulator state (MuJoCo ``mjSTATE_INTEGRATION``, which includes the solver warm start, plus
RNGs, step counters and the frame stack) as a dict of numpy arrays, so a resumed run continues the
interrupted episode bit for bit.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass

import numpy as np

from any2policy.common.errors import ConfigError
from any2policy.common.mujoco_setup import fast_cpu_visuals, setup_mujoco


@dataclass
class EnvConfig:
    name: str = "dmc:cheetah-run"  # dmc:<domain>-<task> | gym:<Name>-v5 | toy:pointmass
    pixels: bool = False  # 84x84 RGB observations (dm_control only)
    image_size: int = 84  # rendered height = width
    frame_stack: int = 3  # frames stacked in a pixel observation
    action_repeat: int = 0  # simulator steps per agent step; 0 = 2 for pixels, 1 for states
    max_episode_steps: int = 0  # agent steps per episode; 0 = the environment's own limit
    full_state: bool = False  # keep positions in gym observations (CSF / identifiability)

    def __post_init__(self) -> None:
        kind = self.name.split(":", 1)[0]
        if kind not in ("dmc", "gym", "toy") or ":" not in self.name:
            raise ConfigError(f"env {self.name!r}: expected dmc:<domain>-<task>, gym:<Name>-v5 or toy:pointmass")
        if self.pixels and kind != "dmc":
            raise ConfigError(f"env {self.name!r}: pixel observations are supported for dmc:* environments only")
        if self.action_repeat == 0:
            self.action_repeat = 2 if self.pixels else 1


def _json_array(obj) -> np.ndarray:
    """Non-array state (RNG states, counters) travels inside safetensors as JSON bytes."""
    return np.frombuffer(json.dumps(obj, default=_to_list).encode(), dtype=np.uint8).copy()


def _from_json_array(arr: np.ndarray):
    return json.loads(bytes(np.asarray(arr, dtype=np.uint8)).decode())


def _to_list(x):
    return x.tolist() if isinstance(x, np.ndarray) else int(x)


def _get_mj_state(model, data) -> np.ndarray:
    import mujoco

    spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
    state = np.empty(mujoco.mj_stateSize(model, spec), dtype=np.float64)
    mujoco.mj_getState(model, data, state, spec)
    return state


def _set_mj_state(model, data, state: np.ndarray) -> None:
    import mujoco

    mujoco.mj_setState(model, data, np.asarray(state, dtype=np.float64), int(mujoco.mjtState.mjSTATE_INTEGRATION))


class Env:
    """The runner interface; see the module docstring."""

    obs_shape: tuple[int, ...]
    action_dim: int
    max_episode_steps: int
    coverage_dims: tuple[int, ...] = ()

    def reset(self, seed: int) -> np.ndarray: ...
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]: ...
    def true_state(self) -> np.ndarray: ...
    def get_state(self) -> dict[str, np.ndarray]: ...
    def set_state(self, state: dict[str, np.ndarray]) -> None: ...
    def close(self) -> None: ...


class DMCEnv(Env):
    """dm_control suite task; time limit from the suite (1000 simulator steps) unless overridden."""

    def __init__(self, cfg: EnvConfig):
        setup_mujoco()
        from dm_control import suite

        domain, _, task = cfg.name.split(":", 1)[1].partition("-")
        if (domain, task) not in suite.ALL_TASKS:
            raise ConfigError(f"env {cfg.name!r}: unknown dm_control task (e.g. dmc:cheetah-run, dmc:walker-walk)")
        self.cfg = cfg
        self._env = suite.load(domain, task, task_kwargs={"random": 0})
        fast_cpu_visuals(self._env.physics.model)
        spec = self._env.action_spec()
        self._low, self._high = spec.minimum.astype(np.float64), spec.maximum.astype(np.float64)
        self.action_dim = int(spec.shape[0])
        self._camera = 2 if domain == "quadruped" else 0
        limit = int(self._env._step_limit) // cfg.action_repeat
        self.max_episode_steps = cfg.max_episode_steps or limit
        self._frames: deque[np.ndarray] = deque(maxlen=cfg.frame_stack)
        self._t = 0
        if domain in ("quadruped", "walker", "cheetah", "hopper", "humanoid"):
            self.coverage_dims = (0, 1) if domain == "quadruped" else (0,)
        obs = self._observe(self._env.reset())
        self.obs_shape = tuple(obs.shape)

    def _render(self) -> np.ndarray:
        s = self.cfg.image_size
        return self._env.physics.render(height=s, width=s, camera_id=self._camera).transpose(2, 0, 1).copy()

    def _observe(self, time_step, first: bool = False) -> np.ndarray:
        if not self.cfg.pixels:
            return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in time_step.observation.values()])
        frame = self._render()
        if first or not self._frames:
            self._frames.extend([frame] * self.cfg.frame_stack)
        else:
            self._frames.append(frame)
        return np.concatenate(list(self._frames), axis=0)

    def reset(self, seed: int) -> np.ndarray:
        self._env.task.random.seed(seed)
        self._t = 0
        return self._observe(self._env.reset(), first=True)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        a = self._low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)
        reward, ts = 0.0, None
        for _ in range(self.cfg.action_repeat):
            ts = self._env.step(a)
            reward += float(ts.reward or 0.0)
            if ts.last():
                break
        self._t += 1
        # dm_control episodes end by the time limit (discount stays 1: a truncation, bootstrapped), except
        # tasks that end in a terminal state with discount 0 (e.g. lqr): a termination.
        terminated = bool(ts.last()) and ts.discount is not None and float(ts.discount) == 0.0
        truncated = not terminated and (bool(ts.last()) or self._t >= self.max_episode_steps)
        return self._observe(ts), reward, terminated, truncated

    def true_state(self) -> np.ndarray:
        p = self._env.physics
        return np.concatenate([p.data.qpos, p.data.qvel]).astype(np.float64)

    def get_state(self) -> dict[str, np.ndarray]:
        p = self._env.physics
        name, keys, pos, has_gauss, gauss = self._env.task.random.get_state()
        meta = {"t": self._t, "env_steps": self._env._step_count, "reset_next": self._env._reset_next_step,
                "rng": [name, pos, has_gauss, gauss]}
        out = {"mj": _get_mj_state(p.model.ptr, p.data.ptr), "rng_keys": keys, "meta": _json_array(meta)}
        if self.cfg.pixels:
            out["frames"] = np.stack(list(self._frames))
        return out

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        import mujoco

        p = self._env.physics
        _set_mj_state(p.model.ptr, p.data.ptr, state["mj"])
        # dm_control's step ends with mj_step1 (positions, velocities, their sensors); recomputing exactly
        # that — not a full mj_forward — leaves the data as an uninterrupted run has it, bit for bit.
        mujoco.mj_step1(p.model.ptr, p.data.ptr)
        meta = _from_json_array(state["meta"])
        name, pos, has_gauss, gauss = meta["rng"]
        self._env.task.random.set_state((name, np.asarray(state["rng_keys"], dtype=np.uint32), pos, has_gauss, gauss))
        self._t, self._env._step_count, self._env._reset_next_step = meta["t"], meta["env_steps"], meta["reset_next"]
        if self.cfg.pixels:
            self._frames.clear()
            self._frames.extend(list(state["frames"]))

    def close(self) -> None:
        self._env.close()


# Gymnasium's own position-excluding defaults drop x (and y): skill discovery needs them in the state.
_FULL_STATE_KWARGS = {
    "Ant-v5": {"exclude_current_positions_from_observation": False, "include_cfrc_ext_in_observation": False,
               "terminate_when_unhealthy": False},
    "HalfCheetah-v5": {"exclude_current_positions_from_observation": False},
}
_COVERAGE_DIMS = {"Ant-v5": (0, 1), "HalfCheetah-v5": (0,), "Humanoid-v5": (0, 1), "Hopper-v5": (0,),
                  "Walker2d-v5": (0,), "Swimmer-v5": (0, 1)}


class GymEnv(Env):
    """Gymnasium MuJoCo v5 environment (unwrapped: this runner owns the time limit and seeding)."""

    def __init__(self, cfg: EnvConfig):
        setup_mujoco()
        import gymnasium as gym

        name = cfg.name.split(":", 1)[1]
        kwargs = dict(_FULL_STATE_KWARGS.get(name, {})) if cfg.full_state else {}
        try:
            env = gym.make(name, **kwargs)
        except gym.error.Error as e:
            raise ConfigError(f"env {cfg.name!r}: {e}") from None
        self.cfg = cfg
        self.max_episode_steps = cfg.max_episode_steps or int(env.spec.max_episode_steps or 1000)
        self._env = env.unwrapped
        self._low = self._env.action_space.low.astype(np.float64)
        self._high = self._env.action_space.high.astype(np.float64)
        self.action_dim = int(self._env.action_space.shape[0])
        self.obs_shape = tuple(self._env.observation_space.shape)
        self.coverage_dims = _COVERAGE_DIMS.get(name, ())
        self._t = 0
        self._env.reset(seed=0)

    def reset(self, seed: int) -> np.ndarray:
        self._t = 0
        obs, _ = self._env.reset(seed=seed)
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        a = self._low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)
        reward = 0.0
        for _ in range(self.cfg.action_repeat):
            obs, r, terminated, _, _ = self._env.step(a.astype(np.float32))
            reward += float(r)
            if terminated:
                break
        self._t += 1
        return obs.astype(np.float32), reward, bool(terminated), self._t >= self.max_episode_steps

    def true_state(self) -> np.ndarray:
        d = self._env.data
        return np.concatenate([d.qpos, d.qvel]).astype(np.float64)

    def get_state(self) -> dict[str, np.ndarray]:
        meta = {"t": self._t, "rng": self._env.np_random.bit_generator.state}
        d = self._env.data
        # Gymnasium reads body positions before stepping (Ant's forward reward); after an mj_step they
        # are one step stale, so they are part of the state a bit-identical continuation needs.
        return {"mj": _get_mj_state(self._env.model, d), "xpos": d.xpos.copy(), "xipos": d.xipos.copy(),
                "meta": _json_array(meta)}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        d = self._env.data
        _set_mj_state(self._env.model, d, state["mj"])  # no mj_forward: gymnasium steps from qpos/qvel
        d.xpos[:], d.xipos[:] = state["xpos"], state["xipos"]
        meta = _from_json_array(state["meta"])
        self._t = meta["t"]
        self._env.np_random.bit_generator.state = meta["rng"]

    def close(self) -> None:
        self._env.close()


class PointMassEnv(Env):
    """A linear 2-D point mass seen through a fixed linear map; the reward is the x velocity.

    ``s ∈ [-10, 10]^2``, ``s' = clip(s + 0.1·a)``, ``o = M s`` with ``M [4, 2]`` drawn once (seed 0).
    """

    coverage_dims = (0, 1)

    def __init__(self, cfg: EnvConfig):
        self.cfg = cfg
        self.max_episode_steps = cfg.max_episode_steps or 50
        self.action_dim = 2
        self._mix = np.random.default_rng(0).normal(size=(4, 2))
        self.obs_shape = (4,)
        self._rng = np.random.default_rng(0)
        self._s = np.zeros(2)
        self._t = 0

    def _obs(self) -> np.ndarray:
        return (self._mix @ self._s).astype(np.float32)

    def reset(self, seed: int) -> np.ndarray:
        self._rng = np.random.default_rng(seed)
        self._s = self._rng.uniform(-0.1, 0.1, size=2)
        self._t = 0
        return self._obs()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        x0 = self._s[0]
        for _ in range(self.cfg.action_repeat):
            self._s = np.clip(self._s + 0.1 * np.clip(action, -1.0, 1.0), -10.0, 10.0)
        self._t += 1
        return self._obs(), float(self._s[0] - x0), False, self._t >= self.max_episode_steps

    def true_state(self) -> np.ndarray:
        return self._s.copy()

    def get_state(self) -> dict[str, np.ndarray]:
        return {"s": self._s.copy(), "meta": _json_array({"t": self._t, "rng": self._rng.bit_generator.state})}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        self._s = np.asarray(state["s"], dtype=np.float64).copy()
        meta = _from_json_array(state["meta"])
        self._t = meta["t"]
        self._rng.bit_generator.state = meta["rng"]

    def close(self) -> None:
        pass


def make_rl_env(cfg: EnvConfig | str, **overrides) -> Env:
    """Build a runner from an :class:`EnvConfig` (or its name plus field overrides)."""
    if isinstance(cfg, str):
        cfg = EnvConfig(name=cfg, **overrides)
    kind = cfg.name.split(":", 1)[0]
    if kind == "dmc":
        return DMCEnv(cfg)
    if kind == "gym":
        return GymEnv(cfg)
    if cfg.name != "toy:pointmass":
        raise ConfigError(f"env {cfg.name!r}: the only toy environment is toy:pointmass")
    return PointMassEnv(cfg)
