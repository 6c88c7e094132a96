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


def test_the_experts_push_grasp_is_measured_where_its_gripper_closes():
    """`grasp_distances`: the fingertip-puck distance at the step the gripper command first passes
    half-way; the expert closes over the puck, a policy that never closes gives no entry."""
    from any2policy.common.mujoco_setup import setup_mujoco

    setup_mujoco()
    from any2policy.eval.harness import EvalConfig
    from any2policy.eval.loading import build_context

    mod = _module()
    tasks = ["push-blue"]
    ctx = build_context(EvalConfig(policy="expert", out="unused", tasks=tasks, max_steps=60, seed=10000))
    traces = {}
    got = mod.tally(ctx, tasks, "text:image", range(10000, 10002), near=0.08, traces=traces)["push"]
    assert got["success"] == 2, got
    d = mod.grasp_distances(traces["push"])
    assert len(d) == 2 and all(0.0 < x < 0.1 for x in d), d
    assert all(t.grip[0] <= mod.GRIP_HALF for t in traces["push"])  # it starts open
    traces["push"][0].grip = [0.0] * len(traces["push"][0].grip)
    assert len(mod.grasp_distances(traces["push"])) == 1
