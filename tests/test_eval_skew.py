"""No train/test skew: an evaluation's first observation equals the recorded episode's first frame.

Several MuJoCo environments live in one process here (the evaluator keeps one per task and re-seeds
it), which renders through the wrong OSMesa context unless each makes its own current: the test
interleaves two environments and a re-seeded one before comparing.
"""

from __future__ import annotations

import numpy as np
import pytest

from any2policy.eval.pairings import Pairing

pytestmark = pytest.mark.xdist_group("eval_mujoco")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from any2policy.envs.record import RecordConfig, plan, record_suite

    out = tmp_path_factory.mktemp("rec")
    record_suite(out, ["drawer-open"], 2, RecordConfig(audio=False), seed=0)
    job = next(j for j in plan(["drawer-open"], 2, 0) if j.split == "test")
    return out / job.file, job


def _first(path, topic):
    from any2policy.data.readers import open_recording

    with open_recording(path) as rec:
        for _stream, _t, msg in rec.messages([topic]):
            return msg
    raise AssertionError(f"{topic} not in {path}")


def test_first_frame_equals_recording(recording):
    from any2policy.data.convert import pointcloud_hook
    from any2policy.envs.suite import SimConfig, make_env
    from any2policy.eval.harness import _env_for
    from any2policy.eval.loading import dataset_recipe
    from any2policy.eval.policies import RandomPolicy
    from any2policy.eval.rollout import ObservationBuilder, run_episode

    path, job = recording
    sim = SimConfig()
    ctx = {"make_env": lambda task, seed: make_env(task, seed, sim, split=job.split)}
    recipe = dataset_recipe(None)  # the suite's recipe: world-frame crop + extrinsics, 1024 points
    build = ObservationBuilder(recipe)
    pairing = Pairing.parse("text:image+pointcloud")
    # Another scene made after... and used between the evaluator's renders (the GL-context trap).
    other = make_env("reach-blue", 5, sim, split="test")
    other.reset()
    env = _env_for(ctx, job.task, job.seed + 7)  # first made for another seed, then re-seeded
    run_episode(env, RandomPolicy(), {}, pairing, build, seed=0, max_steps=3)
    other.step(np.zeros(4, np.float32))
    env = _env_for(ctx, job.task, job.seed)
    out = run_episode(env, RandomPolicy(), {}, pairing, build, seed=0, max_steps=1, keep_first=True)
    first = out.first_observation
    other.close()
    env.close()

    rec_rgb = _first(path, "/camera/scene/image_raw").pixels
    assert rec_rgb.shape == first["image"].shape
    assert np.array_equal(rec_rgb, first["image"]), "evaluation frame differs from the recorded frame"
    # The cloud the converter makes from the recorded depth + CameraInfo (its own frame hook) is the
    # cloud the evaluator hands the policy.
    rec_depth = _first(path, "/camera/scene/depth")
    info = _first(path, "/camera/scene/camera_info")
    hook = pointcloud_hook(recipe)
    conv = hook({"observation.images.scene_depth": rec_depth.depth_m, "observation.images.scene": rec_rgb}, 0,
                {"observation.images.scene_depth": info})
    assert np.array_equal(conv["observation.pointcloud_mask"], first["pointcloud_mask"])
    np.testing.assert_allclose(conv["observation.pointcloud"], first["pointcloud"], atol=1e-6)
    # World frame (recipe extrinsics): the table top is at z ~ 0 and nothing is below the crop.
    pts = first["pointcloud"][first["pointcloud_mask"]]
    assert first["pointcloud_mask"].sum() > 500 and pts[:, 2].min() > -0.011


def test_eval_mesh_faces_matches_a_full_mesh_recording(tmp_path):
    """A recording made with full meshes (`record-sim --mesh-faces 0`, as every recording before the
    simplified meshes) is matched by `eval --mesh-faces 0`, not by the default's simplified arm."""
    from any2policy.cli import build_command_parser
    from any2policy.envs.commands import config_from_args
    from any2policy.envs.record import plan, record_suite
    from any2policy.eval.harness import EvalConfig
    from any2policy.eval.loading import build_context

    args = build_command_parser("record-sim")[0].parse_args(["--out", str(tmp_path / "rec"), "--mesh-faces", "0", "--no-audio"])
    rec_cfg = config_from_args(args)
    assert rec_cfg.sim.mesh_faces == 0
    record_suite(tmp_path / "rec", ["drawer-open"], 2, rec_cfg, seed=0)
    job = next(j for j in plan(["drawer-open"], 2, 0) if j.split == "test")
    recorded = _first(tmp_path / "rec" / job.file, "/camera/scene/image_raw").pixels
    firsts = {}
    for faces in (0, 800):
        eval_args = build_command_parser("eval")[0].parse_args(["--policy", "random", "--out", str(tmp_path / "ev"),
                                                                "--mesh-faces", str(faces)])
        ctx = build_context(EvalConfig(policy="random", out=str(tmp_path / "ev"), mesh_faces=eval_args.mesh_faces))
        env = ctx["make_env"](job.task, job.seed)
        firsts[faces] = env.reset().images["scene"]
        env.close()
    assert np.array_equal(firsts[0], recorded)
    assert not np.array_equal(firsts[800], recorded)
