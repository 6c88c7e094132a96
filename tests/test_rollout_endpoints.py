"""benchmarks/rollout_endpoints.py: where a multi-goal rollout ends, through the harness's own rollout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _bench import load_benchmark

pytestmark = pytest.mark.xdist_group("eval_mujoco")
REPO = Path(__file__).resolve().parents[1]


def _module():
    return load_benchmark("rollout_endpoints")


def test_classify_names_the_target_an_episode_ended_at():
    mod = _module()
    d = np.array([0.30, 0.04, 0.20])
    assert mod.classify(True, d, 0, 0.08) == "success"
    assert mod.classify(False, d, 1, 0.08) == "near the named target"
    assert mod.classify(False, d, 0, 0.08) == "near another target"
    assert mod.classify(False, d + 0.1, 0, 0.08) == "near no target"


def test_the_expert_ends_at_the_named_target_and_a_random_policy_does_not():
    from any2policy.common.mujoco_setup import setup_mujoco

    setup_mujoco()
    from any2policy.eval.harness import EvalConfig
    from any2policy.eval.loading import build_context

    mod = _module()
    tasks = ["reach-blue", "reach-green"]
    for policy, steps in (("expert", 80), ("random", 30)):
        ctx = build_context(EvalConfig(policy=policy, out="unused", tasks=tasks, max_steps=steps, seed=10000))
        traces = {}
        got = mod.tally(ctx, tasks, "text:image", range(10000, 10002), near=0.08, traces=traces)["reach"]
        for env in ctx.get("envs", {}).values():
            env.close()
        rows = mod.agreement(traces["reach"], range(0, 20, 2))
        assert rows[0][:2] == (0, 4)
        if policy == "expert":  # it is the expert: same action at every step, straight to the named target
            assert got["success"] == 4, got
            assert [t.first for t in traces["reach"]] == ["named"] * 4
            assert all(abs(cos - 1) < 1e-6 and abs(ratio - 1) < 1e-6 for _, _, cos, ratio in rows), rows
        else:
            assert got["success"] == 0 and sum(got.values()) == 4, got
            assert abs(np.mean([cos for _, _, cos, _ in rows])) < 0.5, rows
    # the expert's last step: the hand at the named target, away from the others
    ctx = build_context(EvalConfig(policy="expert", out="unused", tasks=["reach-green"], max_steps=80, seed=10000))
    mod.tally(ctx, ["reach-green"], "text:image", range(10000, 10001), near=0.08)
    dist, named = ctx["envs"]["reach-green"].target_distances()
    assert dist[named] < 0.05 and dist.argmin() == named


def test_goal_keys_are_the_runs_goal_key_then_its_context(tmp_path):
    (tmp_path / "config.yaml").write_text("aux:\n  goal_key: init_positions.goal\n  goal_context: [init_positions.object]\n")
    assert _module().goal_keys(tmp_path) == ("init_positions.goal", "init_positions.object")
    assert _module().goal_keys(tmp_path / "pretrained_model") == ("init_positions.goal", "init_positions.object")
    (tmp_path / "config.yaml").write_text("aux:\n  goal_weight: 1.0\n")
    assert _module().goal_keys(tmp_path) == ("hindsight:final", "hindsight:grasp")  # the defaults


def test_oracle_goal_feeds_the_episode_goal_to_the_goal_token():
    """`oracle_goal`: the model's goal (and so its goal token) is the current episode's true target,
    normalised with the model's goal stats; a model without the token is refused."""
    from types import SimpleNamespace

    import torch

    from any2policy.policy import Any2PolicyConfig
    from any2policy.policy.modeling_any2policy import Any2Policy

    def tiny(goal_token):
        torch.manual_seed(0)
        m = Any2Policy(Any2PolicyConfig(observations=("image", "state"), instructions=("text",),
                                        feature_dims={"image": 8, "text": 6}, state_dim=4, action_dim=3, d_model=16,
                                        n_head=2, n_layer=1, tokenlearner_hidden=8, dropout=0.0, goal_dim=3,
                                        goal_token=goal_token, goal_token_teacher=0.0)).eval()
        m.set_stats(torch.zeros(3), torch.ones(3), goal_mean=torch.full((3,), 0.5), goal_std=torch.full((3,), 2.0))
        return m

    g = torch.Generator().manual_seed(1)
    batch = {"obs.image": torch.randn(2, 81, 8, generator=g), "obs.state": torch.randn(2, 4, generator=g),
             "ins.text": torch.randn(2, 1, 6, generator=g)}
    start = {"goal": [0.1, 0.8, 0.15], "object": [0.0, 0.6, 0.02]}
    model, env = tiny(True), SimpleNamespace(init_positions=lambda: dict(start))
    own = model(batch)
    _module().oracle_goal(model, lambda: env)
    expect = (torch.tensor([0.1, 0.8, 0.15]) - 0.5) / 2.0
    torch.testing.assert_close(model.goal(batch), expect.expand(2, -1))
    told = model(batch)
    assert not torch.allclose(told, own)
    start["goal"] = [-0.1, 0.7, 0.15]  # another episode, another goal: other actions
    assert not torch.allclose(model(batch), told)
    # a head trained on the goal and a context vector gets both, in the run's order
    wide = Any2Policy(Any2PolicyConfig(observations=("image", "state"), instructions=("text",),
                                       feature_dims={"image": 8, "text": 6}, state_dim=4, action_dim=3, d_model=16,
                                       n_head=2, n_layer=1, tokenlearner_hidden=8, dropout=0.0, goal_dim=6,
                                       goal_token=True)).eval()
    _module().oracle_goal(wide, lambda: env, ("init_positions.goal", "init_positions.object"))
    torch.testing.assert_close(wide.goal(batch)[0], torch.tensor([-0.1, 0.7, 0.15, 0.0, 0.6, 0.02]))
    with pytest.raises(SystemExit, match="goal_token"):
        _module().oracle_goal(tiny(False), lambda: env)
