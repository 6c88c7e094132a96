"""The one policy protocol every evaluated policy goes through, and the policies that need no training.

    policy.reset(instruction)      # once per episode: {modality: raw}; text str, audio int16 [S] @ 16 kHz,
                                   #   image_goal uint8 [H, W, 3], video_demo uint8 [T, H, W, 3]
    action = policy.act(observation)  # every step: {image uint8 [H, W, 3], pointcloud f32 [N, 6],
                                   #   pointcloud_mask bool [N], state f32 [S]} -> float [A]

The scripted expert, a random policy, the controls, Any2Policy and LeRobot's ACT all take exactly
this path through the harness (contract §6). Two optional hooks, which learning policies do not define:
``seed(int)`` (called at every episode start so a stochastic policy is reproducible per episode
regardless of worker scheduling) and ``privileged(env, env_obs)`` (called before each ``act``; only the
scripted expert uses it - it is the one policy allowed to read the simulator's true state).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    name: str  # the label under which its episodes are logged and reported

    def reset(self, instruction: dict[str, Any]) -> None: ...

    def act(self, observation: dict[str, Any]) -> np.ndarray: ...


class RandomPolicy:
    """Uniform actions in [-1, 1]^A (Meta-World's action box): the floor any result must clear."""

    def __init__(self, action_dim: int = 4, name: str = "random"):
        self.name, self.action_dim = name, action_dim
        self._rng = np.random.default_rng(0)

    def seed(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self, instruction: dict[str, Any]) -> None:
        pass

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)


class ExpertPolicy:
    """The suite's scripted expert (the teleoperator of the recordings), without recording noise.

    It reads the simulator's true state through the `privileged` hook; everything else - instruction
    assets, observation building, stepping, logging - is the same path as for a learned policy, so an
    expert score >= 90 % checks the harness itself.
    """

    def __init__(self, name: str = "expert"):
        self.name = name
        self._env = self._env_obs = None

    def reset(self, instruction: dict[str, Any]) -> None:
        self._env = self._env_obs = None

    def privileged(self, env, env_obs) -> None:
        self._env, self._env_obs = env, env_obs

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        if self._env is None:
            raise RuntimeError("ExpertPolicy.act before privileged(): the harness must pass the env")
        return np.asarray(self._env.expert_action(self._env_obs), dtype=np.float32)
