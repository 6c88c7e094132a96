"""Replay buffer: a ring of time steps with episode bookkeeping, n-step returns and K-step windows.

Layout. An episode of T transitions occupies T + 1 consecutive records: record t holds ``obs_t``
and — once the step happened — ``action_t``, ``reward_t``, ``discount_t`` (0 after a termination, 1
after a truncation, so time limits are bootstrapped through, as DrQ-v2 does); record T holds the final
observation only. Storing each observation once (not as ``(obs, next_obs)`` pairs) halves memory.
``extras`` are per-record fields the caller adds (e.g. the skill ``z`` of a CSF rollout).

Validity. Record j starts a transition when its step happened (``t[j] < closed_steps[episode]``).
An n-step sample from j uses ``k = min(n, closed - t[j])`` steps — short near the end of an episode
still in progress or a finished one — with ``R = Σ_{i<k} γ^i r_{j+i}`` and discount
``γ^k Π discount``. A window of K (TSAR) needs ``closed - t[j] >= K``. When the ring wraps, the
oldest records are overwritten first, so every record after a surviving record j of the same
episode survives too: looking forward is always safe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ReplayConfig:
    capacity: int = 1_000_000  # records kept (one per time step); the oldest are overwritten
    n_step: int = 1  # n of the n-step return (DrQ-v2: 3)
    gamma: float = 0.99  # discount used for the n-step return


class ReplayBuffer:
    """Ring buffer of time steps; see the module docstring.

    ``sample(B)`` -> dict of numpy arrays: ``obs [B, *O]``, ``action [B, A]``, ``reward [B]`` (n-step
    sum), ``discount [B]`` (γ^k Π d), ``next_obs [B, *O]`` and every extra at the start record.
    ``sample_sequences(B, K)`` -> ``obs [B, K+1, *O]``, ``action [B, K, A]``, ``reward [B, K]``,
    ``discount [B, K]`` (and extras ``[B, K+1, ...]``).
    """

    def __init__(self, obs_shape: tuple[int, ...], obs_dtype, action_dim: int, cfg: ReplayConfig,
                 extras: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None):
        self.cfg = cfg
        n = cfg.capacity
        self.obs = np.zeros((n, *obs_shape), dtype=obs_dtype)
        self.action = np.zeros((n, action_dim), dtype=np.float32)
        self.reward = np.zeros(n, dtype=np.float32)
        self.discount = np.ones(n, dtype=np.float32)
        self.episode = np.full(n, -1, dtype=np.int64)  # episode id of each record (-1 = empty)
        self.t = np.zeros(n, dtype=np.int64)  # time index of the record within its episode
        self.extras = {k: np.zeros((n, *shape), dtype=dt) for k, (shape, dt) in (extras or {}).items()}
        self.closed = np.zeros(0, dtype=np.int64)  # per episode id: steps whose action/reward are stored
        self.ptr = 0  # next record to write
        self.size = 0  # records filled
        self._open = -1  # record of the current observation awaiting its action (-1 = none)

    def __len__(self) -> int:
        """Transitions available (records whose step happened)."""
        return int(self._valid_starts(1).size)

    def _write_obs(self, obs: np.ndarray, episode: int, t: int, extras: dict[str, np.ndarray]) -> None:
        j = self.ptr
        self.obs[j], self.episode[j], self.t[j] = obs, episode, t
        self.action[j], self.reward[j], self.discount[j] = 0.0, 0.0, 1.0
        for k, v in extras.items():
            self.extras[k][j] = v
        self._open = j
        self.ptr = (j + 1) % self.cfg.capacity
        self.size = min(self.size + 1, self.cfg.capacity)

    def start_episode(self, obs: np.ndarray, **extras: np.ndarray) -> None:
        """Begin a new episode with its first observation."""
        self.closed = np.append(self.closed, 0)
        self._write_obs(obs, len(self.closed) - 1, 0, extras)

    def add(self, action: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool,
            **extras: np.ndarray) -> None:
        """Record the step from the open observation and the observation it led to."""
        if self._open < 0:
            raise RuntimeError("ReplayBuffer.add before start_episode")
        j, ep = self._open, int(self.episode[self._open])
        self.action[j], self.reward[j], self.discount[j] = action, reward, 0.0 if terminated else 1.0
        self.closed[ep] += 1
        self._write_obs(next_obs, ep, int(self.t[j]) + 1, extras)

    def _valid_starts(self, min_steps: int) -> np.ndarray:
        idx = np.flatnonzero(self.episode[: self.size] >= 0)
        left = self.closed[self.episode[idx]] - self.t[idx]  # steps stored from this record on
        return idx[left >= min_steps]

    def _sample_starts(self, rng: np.random.Generator, batch: int, min_steps: int) -> np.ndarray:
        starts = self._valid_starts(min_steps)
        if starts.size == 0:
            raise ValueError(f"replay holds no window of {min_steps} step(s) yet")
        return starts[rng.integers(0, starts.size, size=batch)]

    def sample(self, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
        n, gamma, cap = self.cfg.n_step, self.cfg.gamma, self.cfg.capacity
        j = self._sample_starts(rng, batch, 1)
        k = np.minimum(n, self.closed[self.episode[j]] - self.t[j])  # [B] steps actually used
        reward = np.zeros(batch, dtype=np.float32)
        discount = np.ones(batch, dtype=np.float32)
        for i in range(n):
            live = i < k
            ji = (j + i) % cap
            reward += np.where(live, discount * self.reward[ji], 0.0).astype(np.float32)
            discount *= np.where(live, gamma * self.discount[ji], 1.0).astype(np.float32)
        out = {"obs": self.obs[j], "action": self.action[j], "reward": reward, "discount": discount,
               "next_obs": self.obs[(j + k) % cap]}
        out.update({name: v[j] for name, v in self.extras.items()})
        return out

    def sample_sequences(self, rng: np.random.Generator, batch: int, length: int) -> dict[str, np.ndarray]:
        j = self._sample_starts(rng, batch, length)
        steps = (j[:, None] + np.arange(length + 1)[None, :]) % self.cfg.capacity  # [B, K+1]
        out = {"obs": self.obs[steps], "action": self.action[steps[:, :-1]], "reward": self.reward[steps[:, :-1]],
               "discount": self.discount[steps[:, :-1]]}
        out.update({name: v[steps] for name, v in self.extras.items()})
        return out

    # -- checkpointing (arrays go into the safetensors checkpoint as they are) ----------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        s = self.size
        out = {"obs": self.obs[:s], "action": self.action[:s], "reward": self.reward[:s],
               "discount": self.discount[:s], "episode": self.episode[:s], "t": self.t[:s],
               "closed": self.closed, "cursor": np.array([self.ptr, self.size, self._open], dtype=np.int64)}
        out.update({f"extra.{k}": v[:s] for k, v in self.extras.items()})
        return out

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore into this buffer, oldest record first: a run resumed with a larger --steps has a larger
        ring, and a saved ring that had wrapped, copied as it was, would pair the records on both sides of
        its old wrap point with unrelated slots of the new one."""
        ptr, s, open_ = (int(x) for x in np.asarray(d["cursor"]))
        if s > self.cfg.capacity:
            raise ValueError(f"the checkpoint's replay holds {s} records, more than this buffer's {self.cfg.capacity}")
        # A saved ring that wrapped was full (its capacity was s) and has its oldest record at ptr. Into a
        # ring of the same size it goes back as it was (a resumed run samples exactly the same records);
        # into another size, oldest first.
        unroll = ptr < s and s != self.cfg.capacity
        order = (np.arange(s) + ptr) % s if unroll else np.arange(s)
        for name in ("obs", "action", "reward", "discount", "episode", "t"):
            getattr(self, name)[:s] = np.asarray(d[name])[order]
        self.closed = np.asarray(d["closed"], dtype=np.int64).copy()
        for k, v in self.extras.items():
            v[:s] = np.asarray(d[f"extra.{k}"])[order]
        self.size, self.ptr = s, (s % self.cfg.capacity if unroll else ptr)
        self._open = (open_ - ptr) % s if unroll and open_ >= 0 else open_
