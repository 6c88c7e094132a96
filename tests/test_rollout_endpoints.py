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
        got = mod.tally(ctx, tasks, "text:image", range(10000, 10002), near=0.08)["reach"]
        for env in ctx.get("envs", {}).values():
            env.close()
        if policy == "expert":
            assert got["success"] == 4, got
        else:
            assert got["success"] == 0 and sum(got.values()) == 4, got
    # the expert's last step: the hand at the named target, away from the others
    ctx = build_context(EvalConfig(policy="expert", out="unused", tasks=["reach-green"], max_steps=80, seed=10000))
    mod.tally(ctx, ["reach-green"], "text:image", range(10000, 10001), near=0.08)
    dist, named = mod.endpoint(ctx["envs"]["reach-green"], "reach-green")
    assert dist[named] < 0.05 and dist.argmin() == named
