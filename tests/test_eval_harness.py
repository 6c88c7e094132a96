"""The harness checked with policies whose score is known, through exactly the code path of a learned one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from any2policy.common.errors import ConfigError
from any2policy.eval.harness import EvalConfig, evaluate
from any2policy.eval.pairings import Pairing
from any2policy.eval.records import read_records

pytestmark = pytest.mark.xdist_group("eval_mujoco")

# Tasks whose scripted expert is reliable within 60 control steps (3 s): a drawer and a button scene.
TASKS = ["drawer-open", "button-press-topdown"]


def test_expert_scores_at_least_90_percent(tmp_path):
    cfg = EvalConfig(policy="expert", out=str(tmp_path), tasks=TASKS, pairings=["text:image", "audio:pointcloud"],
                     episodes=3, max_steps=60, videos_per_pairing=1, seed=100)
    recs = evaluate(cfg)
    assert len(recs) == 2 * 2 * 3
    assert sum(r.success for r in recs) / len(recs) >= 0.9
    assert {r.pairing for r in recs} == {"text:image", "audio:pointcloud"}
    # The held-out paraphrase was used, and one rollout video per pairing was written.
    assert all(r.extra.get("text_value") for r in recs if r.pairing == "text:image")
    videos = sorted(tmp_path.glob("videos/expert/*/*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 1000 for v in videos)


def test_random_policy_near_zero_and_workers_deterministic(tmp_path):
    cfg = EvalConfig(policy="random", out=str(tmp_path / "w2"), tasks=TASKS, pairings=["text:image"], episodes=3,
                     max_steps=40, workers=2, videos_per_pairing=0, seed=200)
    two = evaluate(cfg)
    assert len(two) == 6 and sum(r.success for r in two) <= 1
    # Rerunning the same command resumes: nothing left to run, the log is unchanged.
    again = evaluate(dataclasses.replace(cfg))
    assert len(again) == 6 == len(read_records([tmp_path / "w2" / "episodes.jsonl"]))
    # One worker gives the same episodes as two (seeds are per episode, not per worker).
    one = evaluate(dataclasses.replace(cfg, out=str(tmp_path / "w1"), workers=1))
    key = lambda r: (r.task, r.seed)
    assert [(r.success, r.steps, round(r.ret, 6)) for r in sorted(one, key=key)] == \
           [(r.success, r.steps, round(r.ret, 6)) for r in sorted(two, key=key)]


def test_observation_has_only_the_pairing_modalities():
    from any2policy.envs.suite import SimConfig, make_env
    from any2policy.eval.loading import dataset_recipe
    from any2policy.eval.rollout import ObservationBuilder

    env = make_env("drawer-open", 3, SimConfig(), split="test")
    try:
        env_obs = env.reset()
        build = ObservationBuilder(dataset_recipe(None))
        o = build(env_obs, Pairing.parse("text:pointcloud"))
        assert "image" not in o and o["pointcloud"].shape == (1024, 6) and o["pointcloud_mask"].dtype == bool
        assert o["pointcloud_mask"].sum() > 100 and o["state"].shape == (16,)
        o = build(env_obs, Pairing.parse("text:image"))
        assert "pointcloud" not in o and o["image"].shape == (128, 128, 3) and o["image"].dtype == np.uint8
        assert o["modalities"] == ("image",)
    finally:
        env.close()


class _AlwaysYellow:
    """The scripted reach expert steered to the yellow ball whatever is asked: ignores the instruction."""

    def reset(self, instruction):
        self._env = None

    def privileged(self, env, env_obs):
        self._env, self._obs = env, env_obs

    def act(self, observation):
        fooled = self._obs.privileged.copy()
        fooled[36:39] = self._env.mw.target_positions()[0]  # the goal slot the expert steers to
        return np.asarray(self._env._expert.get_action(fooled), np.float32)


def test_first_target_tells_which_target_an_episode_went_to(tmp_path):
    """Per episode, the target the fingertips reach first: the asked one for the expert, the yellow ball for
    a policy that ignores the instruction (so 'another' when blue is asked), none for a pause; stock: ''.
    The harness logs it and results.md counts it per family and pairing."""
    from any2policy.envs.suite import SimConfig, make_env
    from any2policy.eval.policies import ExpertPolicy
    from any2policy.eval.rollout import ObservationBuilder, run_episode

    class Pause:
        def reset(self, instruction):
            pass

        def act(self, observation):
            return np.zeros(4, np.float32)

    first = {}
    for task, policy in (("reach-blue", _AlwaysYellow()), ("reach-yellow", _AlwaysYellow()),
                         ("reach-blue", ExpertPolicy()), ("reach-blue", Pause()), ("drawer-open", Pause())):
        env = make_env(task, 0, SimConfig(), split="test")
        for seed in range(2):
            out = run_episode(env, policy, {}, Pairing.parse("text:image"), ObservationBuilder(), seed, max_steps=80)
            first.setdefault((task, type(policy).__name__), []).append((out.first_target, out.success))
        env.close()
    assert first[("reach-blue", "_AlwaysYellow")] == [("another", False)] * 2
    assert first[("reach-yellow", "_AlwaysYellow")] == [("named", True)] * 2
    assert first[("reach-blue", "ExpertPolicy")] == [("named", True)] * 2
    assert first[("reach-blue", "Pause")] == [("none", False)] * 2
    assert first[("drawer-open", "Pause")] == [("", False)] * 2

    # (the expert behind --policy expert is the operator asked for: here the smooth push operator)
    # The expert's straight path can cross another target on its way (push-blue at seeds 301 and 311,
    # reach-green at 330): its "another" is then right. Seeds 320-321 leave both paths clear.
    cfg = EvalConfig(policy="expert", out=str(tmp_path), tasks=["reach-green", "drawer-open", "push-blue"],
                     pairings=["text:image"], episodes=2, max_steps=80, videos_per_pairing=0, seed=320, operator="smooth")
    recs = evaluate(cfg)
    assert {r.task: r.extra.get("first_target") for r in recs} == {"reach-green": "named", "drawer-open": None,
                                                                   "push-blue": "named"}
    assert all(r.success for r in recs)
    assert all(r.ret > 0 for r in recs)  # Meta-World's reward is summed (it was always 0)
    from any2policy.eval.report import write_report

    write_report(read_records([tmp_path / "episodes.jsonl"]), tmp_path)
    md = (tmp_path / "results.md").read_text()
    assert "| expert-smooth | text:image | reach-colors | 2/2 | 2/2 | 0 | 2 / 0 / 0 |" in md


def test_first_target_counts_a_success_and_uses_the_family_radius():
    """A success is the named target reached even when the end-of-step position has left the ball again
    (success is tested at every substep); pick-place's ball is Meta-World's 7 cm, not 5."""
    from any2policy.envs.suite import SimConfig, make_env
    from any2policy.eval.rollout import FirstTarget

    class Far:  # the object 20 cm from both targets at the end of the step
        target_radius = 0.05

        def target_distances(self):
            return np.array([0.2, 0.2]), 1

    first = FirstTarget(Far())
    first.update(False)
    assert first.value == "none"
    first.update(True)
    assert first.value == "named"
    cfg = SimConfig(cameras=(), depth_cameras=())
    for task, radius in (("pick-place-blue", 0.07), ("push-blue", 0.05), ("reach-blue", 0.05)):
        env = make_env(task, 0, cfg, render=False)
        env.reset()
        assert FirstTarget(env).radius == env.target_radius == radius
        env.close()


def test_another_operator_is_another_label_and_changed_settings_are_refused(tmp_path):
    """`eval --policy expert --operator smooth` into a folder that has the Meta-World expert's episodes
    logs its own label instead of finding them done; a rerun with another horizon would mix two
    settings under one label: refused, naming the setting."""
    base = dict(policy="expert", out=str(tmp_path), tasks=["reach-green"], pairings=["text:image"], episodes=1,
                max_steps=60, videos_per_pairing=0, seed=300)
    assert {r.policy for r in evaluate(EvalConfig(**base))} == {"expert"}
    assert {r.policy for r in evaluate(EvalConfig(**base, operator="smooth"))} == {"expert-smooth"}
    assert len(read_records([tmp_path / "episodes.jsonl"])) == 2
    with pytest.raises(ConfigError, match=r"eval_config_expert\.json: the episodes logged as 'expert' .*max_steps 60 -> 40"):
        evaluate(EvalConfig(**{**base, "max_steps": 40}))
    evaluate(EvalConfig(**{**base, "episodes": 2}))  # more episodes with the same settings: fine
    assert len(read_records([tmp_path / "episodes.jsonl"])) == 3


def test_pairings_a_policy_was_not_trained_for_are_refused(tmp_path):
    """A text -> image model run with --pairs all used to report cells like audio -> point cloud that were
    'no instruction, image' under another name; LeRobot's policies take the task text and cameras only."""
    import json

    from any2policy.eval.harness import check_pairings

    run = tmp_path / "specific-text__image" / "pretrained_model"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"type": "any2policy", "policy": {
        "instructions": ["text"], "observations": ["image", "state"]}}))
    ok = EvalConfig(policy=str(run.parent), out=str(tmp_path), pairings=["text:image"])
    check_pairings(ok)
    with pytest.raises(ConfigError, match=r"cannot take pairing\(s\) audio:image, text:pointcloud \(trained on "
                                          r"text -> image, state\)"):
        check_pairings(dataclasses.replace(ok, pairings=["text:image", "audio:image", "text:pointcloud"]))
    check_pairings(dataclasses.replace(ok, policy="expert", pairings=["audio:pointcloud"]))  # the expert takes any


def test_a_pairing_group_means_the_pairings_the_policy_takes_and_names_the_rest(tmp_path, caplog):
    """`--pairs all` on a text+audio -> image+video model: the 19 pairings less those needing a goal image, a
    demo video or a point cloud, with a warning naming them; a pairing named outright is still refused."""
    import json

    from any2policy.eval.harness import pairings_for
    from any2policy.eval.pairings import parse_pairings

    run = tmp_path / "run" / "pretrained_model"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"type": "any2policy", "policy": {
        "instructions": ["text", "audio"], "observations": ["image", "video", "state"]}}))
    every = [p.name for p in parse_pairings("all")]
    with caplog.at_level("WARNING"):
        got = pairings_for(str(run.parent), "all")
    want = [n for n in every if not any(m in n for m in ("image_goal", "video_demo", "pointcloud"))]
    assert got == want and {"text:image", "audio:video", "text+audio:image", "text:image+video"} <= set(got)
    skipped = [n for n in every if n not in want]
    assert skipped and all(n in caplog.text for n in skipped) and "trained on audio, text -> image, state, video" in caplog.text
    assert pairings_for(str(run.parent), "text:pointcloud") == ["text:pointcloud"]  # named: check_pairings refuses it
    assert pairings_for("expert", "all") == every  # the expert takes any
    blind = tmp_path / "blind" / "pretrained_model"
    blind.mkdir(parents=True)
    (blind / "config.json").write_text(json.dumps({"type": "any2policy", "policy": {"instructions": [],
                                                                                   "observations": ["pointcloud"]}}))
    with pytest.raises(ConfigError, match="takes none of these pairings"):
        pairings_for(str(blind.parent), "table4")  # every combination of Table 4 needs the image


def test_rollouts_render_at_the_dataset_resolution(tmp_path):
    """A suite recorded with --resolution 224 was evaluated at the default 128 px."""
    import json

    from any2policy.eval.loading import dataset_resolution

    info = tmp_path / "meta" / "info.json"
    info.parent.mkdir(parents=True)
    feats = {"observation.images.scene": {"dtype": "video", "shape": [224, 224, 3]},
             "observation.images.scene_depth": {"dtype": "image", "shape": [224, 224, 1]},
             "observation.state": {"dtype": "float32", "shape": [16]}}
    info.write_text(json.dumps({"features": feats}))
    assert dataset_resolution(tmp_path) == {"height": 224, "width": 224} and dataset_resolution(None) == {}
    feats["observation.images.gripper"] = {"dtype": "video", "shape": [64, 64, 3]}
    info.write_text(json.dumps({"features": feats}))
    with pytest.raises(ConfigError, match="different sizes"):
        dataset_resolution(tmp_path)


def test_a_combination_gets_the_assets_its_modalities_get_alone():
    """Which paraphrase / voice / goal image / demo an episode uses depends on (task, seed) only: with one
    stream drawn along the pairing, text+audio heard another voice than audio alone, so a combination and
    its single pairings were not compared on the same instruction."""
    from any2policy.eval.loading import InstructionProvider
    from any2policy.eval.pairings import Pairing

    pools = {"texts": [f"t{i}" for i in range(5)], "audio": [f"a{i}" for i in range(7)],
             "goal_images": [f"g{i}" for i in range(3)], "demo_videos": [f"d{i}" for i in range(4)]}
    provide = InstructionProvider(None, assets={"drawer-open": pools})
    combos = [Pairing.parse(p) for p in ("text+audio:image", "audio+image_goal:image", "image_goal+video_demo:image",
                                         "video_demo+text+audio:video")]
    drawn = set()
    for seed in range(20):
        alone = {m: provide("drawer-open", Pairing((m,), ("image",)), seed)[1][m]
                 for m in ("text", "audio", "image_goal", "video_demo")}
        for c in combos:
            _, used = provide("drawer-open", c, seed)
            assert {m: used[m] for m in c.instructions} == {m: alone[m] for m in c.instructions}, (seed, c.name)
        drawn.add(alone["audio"])
    assert len(drawn) > 3  # the pools are really drawn from across seeds, not always index 0


def test_the_training_seed_comes_from_the_run_or_the_flag(tmp_path):
    """An Any2Policy run's config.yaml train.seed, a control's seed, else 0; --train-seed overrides it and
    is part of what makes an episode done: another seed of the same label is run, not skipped."""
    import argparse
    import json

    from any2policy.eval.commands import add_arguments
    from any2policy.eval.loading import resolve_tasks, resolve_train_seed

    run = tmp_path / "run"
    (run / "pretrained_model").mkdir(parents=True)
    (run / "config.yaml").write_text("train:\n  seed: 3\n")
    assert resolve_train_seed(str(run)) == resolve_train_seed(str(run / "pretrained_model")) == 3
    ctl = tmp_path / "ctl"
    ctl.mkdir()
    (ctl / "control.json").write_text(json.dumps({"kind": "blind", "config": {"seed": 2}}))
    assert resolve_train_seed(str(ctl)) == 2 and resolve_train_seed("expert") == 0
    (run / "config.yaml").write_text("train:\n  seed: three\n")
    with pytest.raises(ConfigError, match="training seed 'three' is not an integer; give --train-seed"):
        resolve_train_seed(str(run))

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--policy", "expert", "--out", "x", "--swap", "--train-seed", "4"])
    assert args.swap and args.train_seed == 4
    assert resolve_tasks(EvalConfig(policy="expert", out="", tasks=["drawer-open", "push-colors"])) == \
        ["drawer-open", "push-yellow", "push-blue", "push-green"]  # a family name: its goals
    base = dict(policy="expert", out=str(tmp_path / "ev"), tasks=["drawer-open"], episodes=1, max_steps=3,
                videos_per_pairing=0)
    assert [r.train_seed for r in evaluate(EvalConfig(**base, train_seed=5))] == [5]
    assert [r.train_seed for r in evaluate(EvalConfig(**base, train_seed=6))] == [6]
    assert sorted(r.train_seed for r in read_records([tmp_path / "ev" / "episodes.jsonl"])) == [5, 6]
    assert [r.train_seed for r in evaluate(EvalConfig(**base))] == [0]  # the expert's own: 0


def test_the_given_goal_is_where_the_experts_episode_of_the_same_scene_ends_and_grasps(tmp_path):
    """`eval --goal-given` reads the hindsight labels of the scripted expert's own episode on the scene:
    on push, the final hand point lies over the asked pad (not its siblings) and the grasp point over the
    puck; asking for it of a policy with no goal head is refused by name."""
    from any2policy.envs.suite import SimConfig, make_env
    from any2policy.envs.tasks import family_tasks
    from any2policy.eval.harness import check_goal_given
    from any2policy.eval.rollout import expert_hindsight

    xyz = (9, 10, 11)  # the suite state's end-effector position
    for task in family_tasks("push-colors")[:2]:
        env = make_env(task, 20000, SimConfig(cameras=(), depth_cameras=()), split="test", render=False)
        env.reset()
        puck = env.mw._get_pos_objects()[:3].copy()
        goal = expert_hindsight(env, ("hindsight:final", "hindsight:grasp"), xyz + xyz, max_steps=100)
        assert env.succeeded, task  # the expert's episode it read did push the puck home
        final, grasp = goal[:3], goal[3:]
        pads = np.stack([env.goal_point(i) for i in range(3)])
        assert int(np.argmin(np.linalg.norm(pads[:, :2] - final[:2], axis=1))) == env.task.goal_index, task
        assert np.linalg.norm(grasp[:2] - puck[:2]) < 0.03, (task, grasp, puck)
        env.close()
    with pytest.raises(ConfigError, match="not an Any2Policy run"):
        check_goal_given("expert")
    import json

    for sample in ({}, {"goal_key": "init_positions.goal"}):  # no goal head; a goal from a simulator field
        run = tmp_path / f"run{len(sample)}" / "pretrained_model"
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"type": "any2policy", "policy": {"goal_dim": 3 if sample else 0},
                                                     "sample": sample}))
        with pytest.raises(ConfigError, match="no goal head trained on hindsight labels"):
            check_goal_given(str(run.parent))
    with pytest.raises(ConfigError, match="hindsight"):
        expert_hindsight(None, ("init_positions.goal",), xyz, max_steps=10)
