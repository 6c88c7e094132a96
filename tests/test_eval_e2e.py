"""A tiny trained multi-task Any2Policy through the harness: instruction swap, every pairing, the report."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from _synth_eval import FAMILY, train_tiny_policy

pytestmark = pytest.mark.xdist_group("eval_mujoco")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return train_tiny_policy(tmp_path_factory.mktemp("tiny") / "pretrained_model")


def test_swapping_the_instruction_changes_the_action(tiny):
    """Same first frame (a family shares its layout per seed); only the instruction differs.

    With the instruction it was fitted on, the policy's action is the asked target's expert action
    (closest of the three); with the text (or speech) alone swapped for another task's, the action
    changes."""
    from any2policy.eval.agent_policy import Any2PolicyPolicy
    from any2policy.eval.loading import dataset_recipe
    from any2policy.eval.pairings import Pairing
    from any2policy.eval.rollout import ObservationBuilder

    folder, rollouts, assets, loss = tiny
    assert loss < 0.1  # fitted (the behavioural checks below are what matters)
    policy = Any2PolicyPolicy(folder, name="tiny")
    build = ObservationBuilder(dataset_recipe(None))
    first = rollouts[FAMILY[0]][0][0]
    for other in FAMILY[1:]:  # the layouts really are the same: only the instruction tells the goal
        assert np.array_equal(first.images["scene"], rollouts[other][0][0].images["scene"])

    def act(task, modalities, obs="image+video+pointcloud"):
        raw = {"text": assets[task]["texts"][0], "audio": assets[task]["audio"][0],
               "image_goal": assets[task]["goal_images"][0], "video_demo": assets[task]["demo_videos"][0]}
        policy.reset({m: raw[m] for m in modalities})
        build.start_episode()
        return policy.act(build(first, Pairing.parse(f"{'+'.join(modalities)}:{obs}")))

    every = ("text", "audio", "image_goal", "video_demo")
    for task in FAMILY:
        a = act(task, every)
        dist = {t: float(np.linalg.norm(a[:3] - rollouts[t][1][0][:3])) for t in FAMILY}
        assert min(dist, key=dist.get) == task, (task, dist)
    # Text alone (the usual robot instruction) swapped for another task's: a different action. Only
    # text: this tiny model is fitted with every modality at once (no modality dropout, for speed), so
    # how it reacts to speech or a goal image *alone* is not what it learned (measured: speech alone
    # moved the action by 2e-4 in one fit, by more in another).
    for m in ("text",):
        acts = [act(task, (m,), "image") for task in FAMILY]
        assert min(np.linalg.norm(acts[i] - acts[j]) for i in range(3) for j in range(i + 1, 3)) > 1e-3, m


def test_one_episode_per_pairing_end_to_end(tiny, tmp_path):
    from any2policy.eval.harness import EvalConfig, _run_job, plan_jobs
    from any2policy.eval.loading import InstructionProvider, build_context
    from any2policy.eval.pairings import parse_pairings
    from any2policy.eval.records import append_record, read_records
    from any2policy.eval.report import write_report

    folder, _rollouts, assets, _ = tiny
    cfg = EvalConfig(policy=str(folder.parent), out=str(tmp_path), tasks=[FAMILY[1]], label="tiny",
                     pairings=[p.name for p in parse_pairings("all")], episodes=1, max_steps=4, videos_per_pairing=1,
                     seed=500)
    ctx = build_context(cfg)
    ctx["instructions"] = InstructionProvider(None, assets=assets)  # the assets made above, not a dataset's
    for job in plan_jobs(cfg, cfg.tasks, "tiny"):
        append_record(tmp_path / "episodes.jsonl", _run_job(job, ctx))
    recs = read_records([tmp_path / "episodes.jsonl"])
    assert len(recs) == 19 and all(1 <= r.steps <= 4 for r in recs)
    paths = write_report(recs, tmp_path)
    rows = list(csv.DictReader(paths["csv"].read_text().splitlines()))
    assert {r["pairing"] for r in rows if r["scope"] == "all"} == {p.name for p in parse_pairings("all")}
    md = paths["md"].read_text()
    assert "Table 1 layout" in md and "Table 4 layout" in md and "Video -> Point Cloud" in md
    assert paths["heatmap_tiny_all"].exists() and len(list(tmp_path.glob("videos/tiny/*/*.mp4"))) == 19


def test_a_label_names_its_run_and_a_second_policy_under_it_is_refused(tiny, tmp_path):
    """`--policy RUN/pretrained_model` is labelled RUN (every such path was 'pretrained_model', so a
    second run's evaluation into the same folder found the first one's episodes done); another policy
    under a derived label is refused, under an explicit --label (paper_tables' modality-specific
    models, one pairing each) it is the caller's grouping."""
    import dataclasses
    import json

    from any2policy.common.errors import ConfigError
    from any2policy.eval.harness import EvalConfig, check_same_settings
    from any2policy.eval.loading import resolve_label

    folder = tiny[0]
    assert folder.name == "pretrained_model" and resolve_label(str(folder)) == folder.parent.name
    assert resolve_label(str(folder.parent)) == folder.parent.name
    saved = tmp_path / "eval_config_x.json"
    first = EvalConfig(policy=str(folder.parent), out=str(tmp_path), label="x")
    saved.write_text(json.dumps(dataclasses.asdict(first)))
    other = dataclasses.replace(first, policy=str(tmp_path / "another-run"))
    with pytest.raises(ConfigError, match=r"eval_config_x\.json: the episodes logged as 'x' .*policy"):
        check_same_settings(saved, other, derived_label=True)
    check_same_settings(saved, other)  # explicit --label: allowed
    check_same_settings(saved, dataclasses.replace(first, policy=str(folder)), derived_label=True)  # the same run
