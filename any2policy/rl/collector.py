"""The online data source of the shared trainer: it steps an environment and samples the replay.

One trainer step = one agent step. ``batches(start_step)`` yields, per step: act (random during the
``seed_steps`` warm-up, then the agent's policy with the parameters of the previous update), step the
environment, store the transition, and hand back a replay batch every ``update_every`` steps (``None``
otherwise, and during warm-up). Episodes are reset with seed ``seed · 10⁶ + episode index``.

Everything that decides the future is in :meth:`state_dict` — the replay, the environment's simulator
state mid-episode, the open observation, counters and this collector's numpy generator (torch's RNG
is restored by the trainer) — so a run resumed from a checkpoint steps the same episodes and samples
the same batches as one that was never stopped.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from any2policy.rl.envs import Env
from any2policy.rl.replay import ReplayBuffer


@dataclass
class CollectorConfig:
    seed_steps: int = 4000  # uniformly random actions before the first update
    update_every: int = 1  # agent steps per gradient update (DrQ-v2: 2; CSF: 32 transitions / update)
    batch_size: int = 256  # transitions per update
    seq_len: int = 0  # also sample windows of this many steps (TSAR's K; 0 = none)
    seq_batch_size: int = 256  # windows per update
    skill_dim: int = 0  # sample a skill z ~ Unif(S^{d-1}) per episode (skill discovery; 0 = none)


def sample_skills(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """``[n, dim]`` float32 uniform on the unit sphere (normalised Gaussians)."""
    z = rng.normal(size=(n, dim))
    return (z / np.linalg.norm(z, axis=1, keepdims=True)).astype(np.float32)


class OnlineCollector:
    """Data source for :class:`any2policy.train.trainer.Trainer`; ``policy(obs [1, *O], z | None, step)
    -> a [A]`` is called with the agent's current parameters."""

    def __init__(self, env: Env, replay: ReplayBuffer, policy: Callable[[np.ndarray, np.ndarray | None, int], np.ndarray],
                 cfg: CollectorConfig, seed: int = 0):
        self.env, self.replay, self.policy, self.cfg, self.seed = env, replay, policy, cfg, seed
        self.rng = np.random.default_rng(seed)
        self.step = 0  # agent steps taken
        self.episode = 0  # episodes started
        self.obs: np.ndarray | None = None  # current observation (None = reset next)
        self.z: np.ndarray | None = None  # current skill
        self.ep_return, self.ep_len = 0.0, 0
        self.finished: list[tuple[int, float, int]] = []  # (step, return, length) since last drained

    def _reset(self) -> None:
        self.obs = self.env.reset(self.seed * 1_000_000 + self.episode)
        extras = {}
        if self.cfg.skill_dim:
            self.z = sample_skills(self.rng, 1, self.cfg.skill_dim)[0]
            extras["z"] = self.z
        self.replay.start_episode(self.obs, **extras)
        self.episode += 1
        self.ep_return, self.ep_len = 0.0, 0

    def _batch(self) -> dict[str, Any]:
        out = {"transitions": _to_torch(self.replay.sample(self.rng, self.cfg.batch_size))}
        if self.cfg.seq_len:
            out["sequences"] = _to_torch(self.replay.sample_sequences(self.rng, self.cfg.seq_batch_size, self.cfg.seq_len))
        return out

    def batches(self, start_step: int) -> Iterator[dict[str, Any] | None]:
        if start_step != self.step:
            raise RuntimeError(f"collector is at step {self.step}, the trainer asks for {start_step}")
        while True:
            if self.obs is None:
                self._reset()
            if self.step < self.cfg.seed_steps:
                action = self.rng.uniform(-1.0, 1.0, size=self.env.action_dim).astype(np.float32)
            else:
                action = np.asarray(self.policy(self.obs, self.z, self.step), dtype=np.float32)
            next_obs, reward, terminated, truncated = self.env.step(action)
            extras = {"z": self.z} if self.cfg.skill_dim else {}
            self.replay.add(action, reward, next_obs, terminated, **extras)
            self.ep_return += reward
            self.ep_len += 1
            self.step += 1
            self.obs = next_obs
            if terminated or truncated:
                self.finished.append((self.step, self.ep_return, self.ep_len))
                self.obs = None
            ready = self.step > self.cfg.seed_steps and self.step % self.cfg.update_every == 0
            ready = ready and (not self.cfg.seq_len or self._has_windows())  # a transition exists: just added
            yield self._batch() if ready else None

    def _has_windows(self) -> bool:
        return self.replay._valid_starts(self.cfg.seq_len).size > 0

    def drain_episodes(self) -> list[tuple[int, float, int]]:
        out, self.finished = self.finished, []
        return out

    # -- checkpointing -----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {f"replay.{k}": v for k, v in self.replay.state_dict().items()}
        if self.obs is not None:
            out.update({f"env.{k}": v for k, v in self.env.get_state().items()})
            out["obs"] = self.obs
        if self.z is not None:
            out["z"] = self.z
        out["collector"] = {"step": self.step, "episode": self.episode, "ep_return": self.ep_return,
                            "ep_len": self.ep_len, "rng": self.rng.bit_generator.state,
                            "finished": self.finished, "open": self.obs is not None}
        return out

    def load_state_dict(self, d: dict[str, Any]) -> None:
        meta = d["collector"]
        self.step, self.episode = int(meta["step"]), int(meta["episode"])
        self.ep_return, self.ep_len = float(meta["ep_return"]), int(meta["ep_len"])
        self.rng.bit_generator.state = meta["rng"]
        self.finished = [tuple(x) for x in meta["finished"]]
        self.replay.load_state_dict({k[7:]: _np(v) for k, v in d.items() if k.startswith("replay.")})
        self.z = _np(d["z"]) if "z" in d else None
        if meta["open"]:
            self.env.set_state({k[4:]: _np(v) for k, v in d.items() if k.startswith("env.")})
            self.obs = _np(d["obs"])
        else:
            self.obs = None


def _np(x: Any) -> np.ndarray:
    return x.numpy() if torch.is_tensor(x) else np.asarray(x)


def _to_torch(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
