"""A trained Any2Policy run behind the evaluation protocol, restricted to one pairing's modalities.

`Any2PolicyAgent` (contract §6) reads every observation modality its policy was trained on that is in
the observation dict. A pairing such as text -> video must hide the current image *as an image* while
the agent still needs the frame to extend its video window, so per step this adapter narrows the
agent's observation keys to the pairing's modalities (+ state). Instructions need no narrowing: the
harness only passes the pairing's instruction modalities to `reset`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from any2policy.policy.modeling_any2policy import MASK_KEY


class Any2PolicyPolicy:
    def __init__(self, run: str | Path, name: str | None = None, device: str = "cpu",
                 temporal_ensemble: float | None = None, goal_filter: str | None = None):
        from any2policy.policy.control import load_agent

        self.name = name or Path(run).name
        self.agent = load_agent(run, device=device, temporal_ensemble=temporal_ensemble, goal_filter=goal_filter)
        self.trained_observations = tuple(self.agent.policy.cfg.observations)
        self.trained_instructions = tuple(self.agent.policy.cfg.instructions)
        self._all_keys = frozenset(self.agent._obs_keys)
        self.given_goal: np.ndarray | None = None  # set per episode by the harness (`eval --goal-given`)
        # the goal labels the policy was trained on, in its goal vector's order, and each value's state index
        # (`rollout.give_expert_goal` reads them)
        self.goal_labels = (self.agent.sample.goal_keys, tuple(self.agent.policy.cfg.goal_state_index))

    def reset(self, instruction: dict[str, Any]) -> None:
        self.agent.reset(instruction)
        if self.given_goal is not None:
            self.agent.give_goal(self.given_goal)

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        mods = tuple(observation.get("modalities", self.trained_observations)) + ("state",)
        keys = {f"obs.{m}" for m in mods} | {MASK_KEY[m] for m in mods if m in MASK_KEY}
        self.agent._obs_keys = self._all_keys & keys  # the pairing's view (see the module docstring)
        return self.agent.act(observation)
