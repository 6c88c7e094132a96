"""The swap control: the same scene and asked goal, the instruction of a sibling goal, in every modality;
the scripted expert follows the instruction it is given, so its swap gap is large; a policy that ignores
the instruction has a gap whose interval contains 0."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest

from any2policy.envs.tasks import FAMILIES, family_tasks
from any2policy.eval.harness import EvalConfig, Job, _run_job, evaluate, plan_jobs, swap_sibling
from any2policy.eval.pairings import Pairing
from any2policy.eval.records import EpisodeRecord, append_record, read_records

pytestmark = pytest.mark.xdist_group("eval_mujoco")

ALL = "text+audio+image_goal+video_demo:image"


def test_the_sibling_is_another_goal_of_the_family_balanced_over_seeds():
    """Per scene (seed) every goal gets another goal's instruction and every instruction is given once;
    over consecutive seeds each goal meets each sibling equally often; a stock task has none."""
    for fam in FAMILIES:
        goals = family_tasks(fam)
        for seed in range(6):
            siblings = [swap_sibling(t, seed) for t in goals]
            assert sorted(siblings) == sorted(goals) and all(s != t for s, t in zip(siblings, goals))
            assert siblings == [swap_sibling(t, seed) for t in goals]  # deterministic
        for t in goals:
            met = [swap_sibling(t, seed) for seed in range(100, 104)]
            assert sorted(met) == sorted([g for g in goals if g != t] * 2)
    assert swap_sibling("drawer-open", 3) is None


class _Recorder:
    """Keeps the instruction and the first frame of each episode; does nothing."""

    name = "recorder"

    def __init__(self, reads_text: bool = False):
        self.reads_text = reads_text
        self.episodes: list[tuple[dict, np.ndarray | None]] = []

    def reset(self, instruction):
        self.episodes.append((dict(instruction), None))

    def act(self, observation):
        if self.episodes[-1][1] is None:
            self.episodes[-1] = (self.episodes[-1][0], observation["image"].copy())
        return np.zeros(4, np.float32)


def _assets(tasks):
    """Pools whose every asset names its task, so a drawn asset says whose it is."""
    sizes = {"texts": 5, "audio": 4, "goal_images": 3, "demo_videos": 2}
    return {t: {k: [f"{t}/{k}{i}" for i in range(n)] for k, n in sizes.items()} for t in tasks}


def test_a_swap_episode_is_the_same_scene_with_the_siblings_assets_in_every_modality(tmp_path):
    """Same task, seed and first frame as the own episode; paraphrase, voice, goal image and demo all the
    sibling's, the very ones the sibling's own episode of that seed gets; logged apart (condition, key)."""
    from any2policy.eval.loading import InstructionProvider, build_context

    tasks = ["reach-blue", "drawer-open"]
    cfg = EvalConfig(policy="expert", out=str(tmp_path), tasks=tasks, pairings=[ALL, "audio:image"], episodes=2,
                     max_steps=2, videos_per_pairing=0, seed=40, swap=True, train_seed=0)
    jobs = plan_jobs(cfg, tasks, "recorder")
    swaps = [j for j in jobs if j.condition == "swap"]
    assert {j.task for j in swaps} == {"reach-blue"} and len(swaps) == 2 * 2  # stock task: no swap episode
    assert {(j.seed, j.instruction_task) for j in swaps} == {(40, swap_sibling("reach-blue", 40)),
                                                            (41, swap_sibling("reach-blue", 41))}
    ctx = build_context(cfg)
    provide = InstructionProvider(None, assets=_assets(family_tasks("reach-colors") + ["drawer-open"]))
    ctx["instructions"] = provide
    recorder = ctx["policy"] = _Recorder()
    for seed in (40, 41):
        sibling = swap_sibling("reach-blue", seed)
        own, swap = _run_job(Job("reach-blue", ALL, seed, ""), ctx), _run_job(Job("reach-blue", ALL, seed, "", sibling), ctx)
        (own_ins, own_frame), (swap_ins, swap_frame) = recorder.episodes[-2:]
        np.testing.assert_array_equal(own_frame, swap_frame)  # the same scene: the same first frame
        assert set(swap_ins) == {"text", "audio", "image_goal", "video_demo"}
        assert all(v.startswith(f"{sibling}/") for v in swap_ins.values())
        assert all(v.startswith("reach-blue/") for v in own_ins.values())
        # drawn exactly as the sibling's own episode of this seed draws them
        assert swap_ins == provide(sibling, Pairing.parse(ALL), seed)[0]
        assert (own.condition, own.instruction_task, swap.condition, swap.instruction_task) == \
            ("own", "reach-blue", "swap", sibling)
        assert swap.extra["text_value"] == swap_ins["text"] and (own.seed, own.task) == (swap.seed, swap.task)
        assert own.key != swap.key
    # a policy that reads the text (the scripted expert) gets the text of the same task and seed in any pairing
    ctx["policy"] = reader = _Recorder(reads_text=True)
    sibling = swap_sibling("reach-blue", 40)
    _run_job(Job("reach-blue", "audio:image", 40, "", sibling), ctx)
    ins = reader.episodes[-1][0]
    assert set(ins) == {"audio", "text"} and ins["text"].startswith(f"{sibling}/texts")
    _run_job(Job("reach-blue", "audio:image", 40, ""), ctx)
    assert reader.episodes[-1][0]["text"].startswith("reach-blue/texts")
    _run_job(Job("reach-blue", "audio:image", 40, ""), dict(ctx, policy=recorder))
    assert set(recorder.episodes[-1][0]) == {"audio"}  # any other policy: the pairing's modalities only


def test_the_expert_steers_to_the_target_its_text_names(monkeypatch):
    """Its own instruction: exactly the suite's expert action; a sibling's: the expert action for that
    target; a text it cannot place: the asked goal, with a warning."""
    from any2policy.envs.suite import SimConfig, make_env
    from any2policy.eval import policies
    from any2policy.eval.policies import ExpertPolicy
    from any2policy.eval.rollout import ObservationBuilder

    warned = []
    monkeypatch.setattr(policies.log, "warning", lambda *a: warned.append(a[1]))
    texts = {"reach-blue": {"own": "go to the blue cube", "sibling": "Touch the  GREEN cylinder with the gripper",
                            "other scene": "shove the puck onto the green diamond", "unknown": "dance"},
             "push-blue": {"own": "push the puck onto the blue square", "sibling": "shove the puck onto the green diamond",
                           "other scene": "touch the green cylinder with the gripper", "unknown": "dance"}}
    expert = ExpertPolicy()
    for task, told in texts.items():
        env = make_env(task, 7, SimConfig(), split="test")
        obs = env.reset()
        np.testing.assert_allclose(env.goal_point(1), obs.privileged[-3:], atol=1e-9)  # the asked goal is the env's
        for what, text in told.items():
            expert.reset({"text": text})
            expert.privileged(env, obs)
            got = expert.act(ObservationBuilder()(obs, Pairing.parse("text:image")))
            np.testing.assert_array_equal(got, env.expert_action(obs, goal_index=2 if what == "sibling" else None))
        np.testing.assert_array_equal(env.expert_action(obs, goal_index=1), env.expert_action(obs))
        if task == "reach-blue":  # (the push expert first goes to the puck, whatever the goal)
            assert not np.allclose(env.expert_action(obs, goal_index=2), env.expert_action(obs))
        else:  # the goal slot of the privileged observation is the named target's
            fooled = obs.privileged.copy()
            fooled[-3:] = env.goal_point(2)
            np.testing.assert_array_equal(env.expert_action(obs, goal_index=2), env._expert.get_action(fooled))
        env.close()
    assert sorted(warned) == sorted(["dance", texts["reach-blue"]["other scene"], texts["push-blue"]["other scene"]])


def test_the_experts_swap_gap_on_reach_and_push(tmp_path):
    """With its own instruction the expert reaches the asked goal; with a sibling's it goes to the sibling's
    target and fails the asked goal: the family layouts leave a clear straight path to every target
    (FamilySpec.clear_path), so its path never crosses the asked one on the way. Three scenes per family,
    every goal asked. A rerun resumes."""
    from any2policy.eval.report import summary_lines, swap_gaps, write_report

    cfg = EvalConfig(policy="expert", out=str(tmp_path), tasks=["reach-colors", "push-colors"], pairings=["text:image"],
                     episodes=3, max_steps=60, videos_per_pairing=0, seed=0, swap=True)
    recs = evaluate(cfg)
    assert len(recs) == 2 * 3 * 3 * 2 and {r.train_seed for r in recs} == {0}
    own = [r for r in recs if r.condition == "own"]
    swap = [r for r in recs if r.condition == "swap"]
    assert all(r.success for r in own)
    assert all(r.instruction_task == swap_sibling(r.task, r.seed) and r.extra["text_value"] for r in swap)
    # every swap episode went to the sibling's target first; only push-green at seed 0 met the asked goal
    # afterwards (the puck, left at the named pad, drifted on to it before the 60 steps ran out)
    assert all(r.extra["first_target"] == "named" for r in swap)
    assert [(r.task, r.seed) for r in swap if r.success] == [("push-green", 0)]
    gaps = swap_gaps(recs)
    for fam in ("reach-colors", "push-colors"):
        g = gaps[("expert", "text:image", f"family:{fam}")]
        assert (g.pairs, g.own_successes, g.swap_successes) == (9, 9, 1 if fam == "push-colors" else 0), fam
    pooled = gaps[("expert", "text:image", "multi-goal")]
    assert pooled.gap.estimate == pytest.approx(17 / 18) and pooled.gap.low > 0.8 and pooled.gap.high == 1.0
    assert any(line.lstrip().startswith("swap gap") for line in summary_lines(recs))
    assert len(evaluate(dataclasses.replace(cfg))) == len(recs)  # resumed: the swap episodes count as done
    paths = write_report(recs, tmp_path)
    assert "### Swap control" in paths["md"].read_text()
    row = next(r for r in csv.DictReader(paths["csv"].read_text().splitlines())
               if (r["policy"], r["scope"]) == ("expert", "family:reach-colors"))
    assert row["swap_pairs"] == "9" and int(row["n"]) == 9  # the cell's own episodes only


def test_a_policy_that_ignores_the_instruction_has_a_gap_interval_containing_zero(tmp_path):
    """Synthetic random-policy logs: own and swap episodes succeed independently of the instruction (10 %),
    so the gap's interval contains 0 in about 95 of 100 logs; the report shows it per family and pooled."""
    from any2policy.eval.report import swap_gaps, write_report

    def log(rng, seeds=20):
        out = []
        for fam in ("reach-colors", "push-colors"):
            for seed in range(seeds):
                for task in family_tasks(fam):
                    for condition in ("own", "swap"):
                        out.append(EpisodeRecord("random", task, fam, "text:image", seed, bool(rng.random() < 0.1), 100,
                                                 0.0, condition=condition,
                                                 instruction_task=task if condition == "own" else swap_sibling(task, seed)))
        return out

    rng = np.random.default_rng(5)
    contains = []
    for _ in range(100):
        g = swap_gaps(log(rng))[("random", "text:image", "multi-goal")].gap
        contains.append(g.low <= 0 <= g.high)
    assert np.mean(contains) >= 0.9
    recs = log(np.random.default_rng(0))
    g = swap_gaps(recs)[("random", "text:image", "multi-goal")]
    assert g.gap.low <= 0 <= g.gap.high and g.pairs == 120 and g.gap.units == 40
    for r in recs:
        append_record(tmp_path / "episodes.jsonl", r)
    md = write_report(read_records([tmp_path / "episodes.jsonl"]), tmp_path)["md"].read_text()
    assert "| random | text:image | reach-colors | 60 |" in md and "| random | text:image | all families | 120 |" in md
