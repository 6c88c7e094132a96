"""Environment runners (exact save/restore, shapes) and the replay buffer (n-step, windows, ring, state)."""

from __future__ import annotations

import numpy as np
import pytest

from any2policy.common.errors import ConfigError
from any2policy.rl.envs import EnvConfig, make_rl_env
from any2policy.rl.replay import ReplayBuffer, ReplayConfig


@pytest.mark.parametrize("name,kw,obs_shape", [
    ("dmc:cheetah-run", {}, (17,)),
    ("gym:Ant-v5", {"full_state": True}, (29,)),
    ("gym:HalfCheetah-v5", {"full_state": True}, (18,)),
    ("toy:pointmass", {}, (4,)),
])
def test_env_state_roundtrip_continues_bit_for_bit(name, kw, obs_shape):
    env = make_rl_env(name, **kw)
    assert env.reset(3).shape == obs_shape
    acts = np.random.default_rng(0).uniform(-1, 1, size=(30, env.action_dim))
    for a in acts[:10]:
        env.step(a)
    saved = env.get_state()
    first = [env.step(a) for a in acts[10:]]
    fresh = make_rl_env(name, **kw)  # a new process-like instance, reset to something else first
    fresh.reset(99)
    fresh.set_state(saved)
    again = [fresh.step(a) for a in acts[10:]]
    for (o1, r1, *_), (o2, r2, *_) in zip(first, again):
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


def test_full_state_puts_positions_first():
    ant = make_rl_env("gym:Ant-v5", full_state=True)
    obs = ant.reset(0)
    np.testing.assert_allclose(obs[:2], ant.true_state()[:2], atol=1e-6)  # x, y
    assert ant.coverage_dims == (0, 1) and make_rl_env("gym:HalfCheetah-v5", full_state=True).coverage_dims == (0,)


def test_dmc_pixels_stack_and_repeat():
    env = make_rl_env("dmc:cheetah-run", pixels=True, max_episode_steps=3)
    obs = env.reset(0)
    assert obs.shape == (9, 84, 84) and obs.dtype == np.uint8
    np.testing.assert_array_equal(obs[:3], obs[6:])  # first frame repeated to fill the stack
    assert env.max_episode_steps == 3 and env.cfg.action_repeat == 2
    done = [env.step(np.zeros(env.action_dim))[3] for _ in range(3)]
    assert done == [False, False, True]
    assert int(env._env.physics.model.light_castshadow.sum()) == 0  # CPU-friendly visuals


def test_bad_env_names_are_config_errors():
    with pytest.raises(ConfigError, match="dmc:<domain>"):
        EnvConfig(name="cheetah")
    with pytest.raises(ConfigError, match="unknown dm_control task"):
        make_rl_env("dmc:cheetah-fly")
    with pytest.raises(ConfigError, match="pixel"):
        EnvConfig(name="gym:Ant-v5", pixels=True)


def _fill(buf: ReplayBuffer, lengths: list[int], terminal_last: bool = False) -> None:
    """Episodes whose obs is [episode, t] and reward 10·episode + t."""
    for e, n in enumerate(lengths):
        buf.start_episode(np.array([e, 0], np.float32))
        for t in range(n):
            buf.add(np.array([t], np.float32), 10 * e + t, np.array([e, t + 1], np.float32),
                    terminated=terminal_last and t == n - 1)


def test_nstep_returns_and_episode_ends():
    buf = ReplayBuffer((2,), np.float32, 1, ReplayConfig(capacity=100, n_step=3, gamma=0.5))
    _fill(buf, [5], terminal_last=True)
    b = buf.sample(np.random.default_rng(0), 200)
    for o, r, d, o2 in zip(b["obs"], b["reward"], b["discount"], b["next_obs"]):
        t = int(o[1])
        k = min(3, 5 - t)
        assert o2[1] == t + k
        assert r == pytest.approx(sum(0.5 ** i * (t + i) for i in range(k)))
        assert d == pytest.approx(0.0 if t + k == 5 else 0.5 ** k)  # terminated at t = 5
    assert len(buf) == 5 and set(b["obs"][:, 1].astype(int)) == set(range(5))  # never starts at the final obs


def test_sequences_stay_inside_episodes_and_ring_wraps():
    buf = ReplayBuffer((2,), np.float32, 1, ReplayConfig(capacity=20, n_step=1, gamma=0.99))
    _fill(buf, [6, 4, 9, 7])  # 7 + 5 + 10 + 8 = 30 records > capacity 20: the first episode is overwritten
    assert buf.size == 20
    s = buf.sample_sequences(np.random.default_rng(1), 100, 4)
    assert s["obs"].shape == (100, 5, 2) and s["action"].shape == (100, 4, 1) and s["reward"].shape == (100, 4)
    ep = s["obs"][:, :, 0]
    assert (ep == ep[:, :1]).all()  # one episode per window
    assert set(ep[:, 0].astype(int)) <= {2, 3}  # episode 1 (4 steps, partly overwritten) and 0 are gone or too short
    np.testing.assert_array_equal(np.diff(s["obs"][:, :, 1], axis=1), 1)
    np.testing.assert_array_equal(s["reward"], 10 * ep[:, :4] + s["obs"][:, :4, 1])
    with pytest.raises(ValueError, match="no window"):
        buf.sample_sequences(np.random.default_rng(0), 1, 12)


def test_replay_state_dict_roundtrip_and_open_episode():
    a = ReplayBuffer((2,), np.float32, 1, ReplayConfig(capacity=50, n_step=2), extras={"z": ((3,), np.float32)})
    for e in range(3):
        a.start_episode(np.array([e, 0], np.float32), z=np.full(3, e, np.float32))
        for t in range(4 if e < 2 else 2):  # the last episode is still open
            a.add(np.array([t], np.float32), float(t), np.array([e, t + 1], np.float32), False, z=np.full(3, e, np.float32))
    b = ReplayBuffer((2,), np.float32, 1, ReplayConfig(capacity=50, n_step=2), extras={"z": ((3,), np.float32)})
    b.load_state_dict(a.state_dict())
    x, y = a.sample(np.random.default_rng(5), 64), b.sample(np.random.default_rng(5), 64)
    for k in x:
        np.testing.assert_array_equal(x[k], y[k])
    np.testing.assert_array_equal(x["z"][:, 0], x["obs"][:, 0])  # the skill travels with its episode
    assert (x["next_obs"][:, 0] == x["obs"][:, 0]).all()


def test_a_wrapped_ring_restored_into_a_larger_one_keeps_every_transition_in_its_episode():
    """A run resumed with a larger --steps builds a larger ring; the saved one had wrapped. Copied as it
    was, 14 % of sampled transitions paired a record with an unrelated slot; restored oldest first,
    every next_obs is its own episode's next step, and the open episode goes on."""
    small = ReplayBuffer((2,), np.float32, 1, ReplayConfig(capacity=11, n_step=2))
    for e in range(4):  # 4 x 6 records > 11: wrapped; the last episode stays open
        small.start_episode(np.array([e, 0], np.float32))
        for t in range(5 if e < 3 else 3):
            small.add(np.array([t], np.float32), 1.0, np.array([e, t + 1], np.float32), False)
    assert small.ptr < small.size == 11
    big = ReplayBuffer((2,), np.float32, 1, ReplayConfig(capacity=30, n_step=2))
    big.load_state_dict(small.state_dict())
    big.add(np.array([3], np.float32), 1.0, np.array([3, 4], np.float32), False)  # the open episode continues
    b = big.sample(np.random.default_rng(0), 500)
    assert (b["next_obs"][:, 0] == b["obs"][:, 0]).all()
    np.testing.assert_array_equal(b["next_obs"][:, 1] - b["obs"][:, 1], np.round(np.log(b["discount"]) / np.log(0.99)))
    assert {3.0, 4.0} <= set(b["next_obs"][b["obs"][:, 0] == 3, 1])


def test_a_dm_control_terminal_state_is_a_termination_not_a_truncation():
    """dm_control ends most tasks by the time limit (discount 1: bootstrapped), some in a terminal state
    with discount 0 (lqr): that one is a termination."""
    env = make_rl_env("dmc:cheetah-run", max_episode_steps=10)
    env.reset(seed=0)
    inner = env._env
    real = inner.step

    def ends(discount):
        def step(a):
            ts = real(a)
            return ts._replace(step_type=2, discount=discount)  # StepType.LAST
        return step

    inner.step = ends(0.0)
    _, _, terminated, truncated = env.step(np.zeros(env.action_dim, np.float32))
    assert terminated and not truncated
    env.reset(seed=0)
    inner.step = ends(1.0)
    _, _, terminated, truncated = env.step(np.zeros(env.action_dim, np.float32))
    assert truncated and not terminated
