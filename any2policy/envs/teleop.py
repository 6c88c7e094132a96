"""A scripted expert playing a human teleoperator: noisy, sometimes hesitant, sometimes off course.

Meta-World's scripted policies are closed-loop P-controllers, so the operator model only perturbs the
*command* and lets the expert recover on the next step, the way a person corrects a drift they see:

* Gaussian noise on the xyz velocity command (`noise_std`, in action units, 1 = 1 cm per sim step);
* pauses: with probability `pause_prob` per control step the operator stops moving for
  `pause_steps` steps (gripper command held), like looking away or re-gripping a joystick;
* corrections: with probability `correction_prob` the operator drifts in a random direction for
  `correction_steps` steps (speed `correction_speed`) and the expert then brings the arm back.

The recorded action is what the operator commanded, as on a real rig (`label="command"`). With
`label="expert"` the arm still moves by the imperfect command, but the recorded action is the expert's own
for the state the arm is in (DART, Laskey et al. 2017): the perturbations put the arm off the expert's
path and the labels show the way back, instead of pauses and drifts no observation can predict.
``TeleopConfig.clean()`` turns everything off (the `--clean` flag). Randomness comes only from the
episode seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

LABELS = ("command", "expert")


@dataclass
class TeleopConfig:
    """Operator imperfection. All probabilities are per control step (20 Hz)."""

    noise_std: float = 0.1  # std of Gaussian noise added to the xyz command
    pause_prob: float = 0.03  # chance to start a pause
    pause_steps: tuple[int, int] = (2, 6)  # pause length range in control steps (inclusive)
    correction_prob: float = 0.02  # chance to start an off-course drift
    correction_steps: tuple[int, int] = (1, 3)  # drift length range in control steps (inclusive)
    correction_speed: float = 0.3  # drift command magnitude (action units: <= 3.6 cm off course per drift)
    label: str = "command"  # the recorded action: "command" (what the arm was sent) or "expert" (DART)

    def __post_init__(self):
        if self.label not in LABELS:
            raise ValueError(f"teleop label must be one of {LABELS} (got {self.label!r})")

    @classmethod
    def clean(cls) -> TeleopConfig:
        return cls(noise_std=0.0, pause_prob=0.0, correction_prob=0.0)

    @property
    def is_clean(self) -> bool:
        return self.noise_std == 0 and self.pause_prob == 0 and self.correction_prob == 0

    def as_metadata(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


class Teleoperator:
    """Wraps an expert ``obs -> action [4]`` into a noisy operator; one instance per episode."""

    def __init__(self, expert: Callable[[object], np.ndarray], cfg: TeleopConfig, seed: int):
        self.expert, self.cfg = expert, cfg
        self.rng = np.random.default_rng([0x7E1E0, int(seed)])
        self._mode, self._left, self._drift = "follow", 0, np.zeros(3)
        self._last = np.zeros(4)
        self._expert = np.zeros(4)
        self.events: list[tuple[int, str]] = []  # (control step, "pause" | "correction"), for metadata
        self._t = 0

    def act(self, obs) -> np.ndarray:
        """The commanded action [4] (xyz velocity, gripper) for this control step."""
        cfg, a = self.cfg, np.asarray(self.expert(obs), np.float64).copy()
        self._expert = np.clip(a, -1.0, 1.0).astype(np.float32)
        if self._left == 0:
            self._mode = "follow"
            u = self.rng.random()
            if u < cfg.pause_prob:
                self._mode, self._left = "pause", int(self.rng.integers(cfg.pause_steps[0], cfg.pause_steps[1] + 1))
            elif u < cfg.pause_prob + cfg.correction_prob:
                d = self.rng.normal(size=3)
                self._drift = cfg.correction_speed * d / max(np.linalg.norm(d), 1e-9)
                self._mode = "correction"
                self._left = int(self.rng.integers(cfg.correction_steps[0], cfg.correction_steps[1] + 1))
            if self._mode != "follow":
                self.events.append((self._t, self._mode))
        if self._mode == "pause":
            a[:3], a[3] = 0.0, self._last[3]
        elif self._mode == "correction":
            a[:3] = self._drift
        if cfg.noise_std > 0:
            a[:3] += self.rng.normal(0.0, cfg.noise_std, size=3)
        self._left = max(self._left - 1, 0)
        self._t += 1
        a = np.clip(a, -1.0, 1.0)
        self._last = a
        return a.astype(np.float32)

    @property
    def recorded(self) -> np.ndarray:
        """The action [4] the rig logs for the last `act`: the command sent, or (`label="expert"`) the
        expert's action for the same observation."""
        return self._last.astype(np.float32) if self.cfg.label == "command" else self._expert
