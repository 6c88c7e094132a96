"""The one policy protocol every evaluated policy goes through, and the policies that need no training.

    policy.reset(instruction)      # once per episode: {modality: raw}; text str, audio int16 [S] @ 16 kHz,
                                   #   image_goal uint8 [H, W, 3], video_demo uint8 [T, H, W, 3]
    action = policy.act(observation)  # every step: {image uint8 [H, W, 3], pointcloud f32 [N, 6],
                                   #   pointcloud_mask bool [N], state f32 [S]} -> float [A]

The scripted expert, a random policy, the controls, Any2Policy and LeRobot's ACT all take exactly
this path through the harness (contract §6). Two optional hooks, which learning policies do not define:
``seed(int)`` (called at every episode start so a stochastic policy is reproducible per episode
regardless of worker scheduling) and ``privileged(env, env_obs)`` (called before each ``act``; only the
scripted expert uses it - it is the one policy allowed to read the simulator's true state). A policy
with ``reads_text = True`` (the scripted expert, which finds its goal in the text) is given the episode's
text instruction in every pairing, beside the pairing's own modalities.
"""

from __future__ import annotations

from collections import defaultdict
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from any2policy.common.log import get_logger
from any2policy.envs.tasks import TASKS_YAML

log = get_logger(__name__)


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


def normalise_text(text: str) -> str:
    """Case and spacing folded: how a paraphrase is looked up."""
    return " ".join(text.lower().split())


@lru_cache(maxsize=4)
def paraphrase_index(tasks_yaml: str = str(TASKS_YAML)) -> dict[str, tuple[str, ...]]:
    """normalised paraphrase -> the tasks whose tasks.yaml texts (every split) include it."""
    from any2policy.envs.tasks import load_task_texts

    texts, _ = load_task_texts(tasks_yaml)
    index: dict[str, list[str]] = defaultdict(list)
    for task, tt in texts.items():
        for key in sorted(set(map(normalise_text, tt.texts))):
            index[key].append(task)
    return {k: tuple(v) for k, v in index.items()}


class ExpertPolicy:
    """The suite's scripted expert (the teleoperator of the recordings), without recording noise.

    It reads the simulator's true state through the `privileged` hook; everything else - instruction
    assets, observation building, stepping, logging - is the same path as for a learned policy, so an
    expert score >= 90 % checks the harness itself.

    It goes where its text instruction says: `reset` looks the text up among the paraphrases of every
    task in tasks.yaml, and on a family scene the expert steers to that task's target
    (`SuiteEnv.expert_action(goal_index=...)`). Given a sibling goal's instruction (the swap control) it
    therefore fails the asked goal: the swap gap of a policy that follows its instruction. A text that
    names no task, or a task of another scene, leaves it steering to the asked goal, with a warning.
    """

    reads_text = True  # the harness gives it the episode's text instruction whatever the pairing

    def __init__(self, name: str = "expert", tasks_yaml: str | Path = TASKS_YAML):
        self.name = name
        self.tasks_yaml = str(tasks_yaml)
        self._env = self._env_obs = None
        self._named: str | None = None  # the task the instruction names (None: not found)
        self._text = ""
        self._goal: int | None = None  # target index to steer to on this episode's scene (None: the asked one)
        self._resolved = False
        self._warned: set[str] = set()

    def _warn(self, text: str, why: str) -> None:
        if text not in self._warned:  # once per text, not once per episode
            self._warned.add(text)
            log.warning("expert: instruction %r %s; steering to the asked goal", text, why)

    def reset(self, instruction: dict[str, Any]) -> None:
        self._env = self._env_obs = None
        self._text = str(instruction.get("text") or "")
        self._named, self._goal, self._resolved = None, None, False
        if not self._text:
            return  # no text given (a caller outside the harness): the asked goal, as before
        tasks = paraphrase_index(self.tasks_yaml).get(normalise_text(self._text), ())
        if len(tasks) == 1:
            self._named = tasks[0]
        else:
            self._warn(self._text, f"is a paraphrase of {' and '.join(tasks)}" if tasks
                       else f"is no paraphrase of a task in {self.tasks_yaml}")

    def privileged(self, env, env_obs) -> None:
        self._env, self._env_obs = env, env_obs
        if not self._resolved:  # the scene is known from the first step on
            self._resolved = True
            self._goal = self._goal_on(env.task)

    def _goal_on(self, asked) -> int | None:
        """The target index of the named task on the scene of task `asked` (None: the asked goal)."""
        if self._named is None or self._named == asked.name:
            return None
        from any2policy.envs.tasks import get_task

        named = get_task(self._named)
        if asked.family_spec is None or named.family != asked.family:
            self._warn(self._text, f"names {named.name}, not a goal of the {asked.name} scene")
            return None
        return named.goal_index

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        if self._env is None:
            raise RuntimeError("ExpertPolicy.act before privileged(): the harness must pass the env")
        return np.asarray(self._env.expert_action(self._env_obs, goal_index=self._goal), dtype=np.float32)
