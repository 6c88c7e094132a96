"""`any2policy demo`: the stage runner skips finished stages and reruns unfinished ones."""

from __future__ import annotations

import pytest

from any2policy.common.errors import Any2PolicyError
from any2policy.demo import DemoConfig, Stage, build_stages, run_stages


def test_stages_resume(tmp_path):
    calls = []

    def make(name, fail=False):
        def run():
            calls.append(name)
            if fail:
                raise RuntimeError("boom")
            (tmp_path / name).write_text("x")
        return Stage(name, f"stage {name}", run, [tmp_path / name])

    run_stages([make("a"), make("b")], tmp_path / "stages")
    assert calls == ["a", "b"]
    run_stages([make("a"), make("b")], tmp_path / "stages")  # everything finished: nothing reruns
    assert calls == ["a", "b"]
    (tmp_path / "b").unlink()  # an output vanished: that stage reruns, the other is kept
    run_stages([make("a"), make("b")], tmp_path / "stages")
    assert calls == ["a", "b", "b"]
    with pytest.raises(RuntimeError):  # a failing stage leaves no marker: the next run retries it
        run_stages([make("a"), make("c", fail=True)], tmp_path / "stages")
    assert not (tmp_path / "stages" / "c.json").exists()
    with pytest.raises(Any2PolicyError, match="without writing"):
        run_stages([Stage("d", "no output", lambda: None, [tmp_path / "d"])], tmp_path / "stages")


def test_demo_pipeline_is_the_public_commands(tmp_path):
    stages = build_stages(DemoConfig(out=str(tmp_path)))
    assert [s.name for s in stages] == ["record", "convert", "speech", "cache", "train", "controls", "eval"]
    assert all(s.outputs for s in stages)
    plain = build_stages(DemoConfig(out=str(tmp_path), speech_encoder=False))
    assert [s.name for s in plain] == ["record", "convert", "cache", "train", "controls", "eval"]


def test_demo_stages_pass_the_layouts_and_the_fitted_speech_encoder(tmp_path, monkeypatch):
    from any2policy import demo

    calls = []
    monkeypatch.setattr(demo, "_cli", lambda *args, **kw: calls.append(args))
    stages = {s.name: s for s in build_stages(DemoConfig(out=str(tmp_path), train_layouts="family"))}
    for name in ("record", "speech", "cache", "train"):
        stages[name].run()
    record, speech, cache, train = calls
    assert record[record.index("--train-layouts") + 1] == "family"
    assert speech[:2] == ("fit-speech", str(tmp_path / "dataset"))
    yaml_path = str(tmp_path / "speech" / "encoders.yaml")
    assert cache[cache.index("--encoders") + 1] == yaml_path and train[train.index("--encoders") + 1] == yaml_path


def test_demo_trains_the_library_default_and_evaluates_scenes_with_the_swap_control(tmp_path, monkeypatch):
    """The demo's model is a plain `any2policy train` (no config: the library's recipe); its evaluation runs
    `--scenes` test scenes per task, the swap control on the families, and the blind control."""
    from any2policy import demo

    calls = []
    monkeypatch.setattr(demo, "_cli", lambda *args, **kw: calls.append(args))
    monkeypatch.setattr(demo, "_families", lambda ds: {"reach-colors", "push-colors"})
    stages = {s.name: s for s in build_stages(DemoConfig(out=str(tmp_path), scenes=7))}
    stages["train"].run()
    stages["eval"].run()
    train, *evals = calls
    assert train[0] == "train" and "--config" not in train and "--steps" not in train
    assert all(e[e.index("--episodes") + 1] == "7" for e in evals)
    by_label = {(e[e.index("--label") + 1], e[e.index("--pairs") + 1]): e for e in evals}
    assert "--swap" in by_label[("any2policy", "text:image")] and "--tasks" not in by_label[("any2policy", "text:image")]
    audio = by_label[("any2policy", "audio:image")]
    assert "--swap" in audio and audio[audio.index("--tasks") + 1] == "reach-colors,push-colors"
    assert "--swap" not in by_label[("any2policy", "image_goal:image,video_demo:image")]
    assert ("blind", "text:image") in by_label


def test_instruction_lines_give_success_first_target_and_swap_gap_per_family():
    from any2policy.demo import instruction_lines
    from any2policy.eval.records import EpisodeRecord

    def ep(policy, task, seed, ok, first, condition="own", family="reach-colors"):
        return EpisodeRecord(policy=policy, task=task, family=family, pairing="text:image", seed=seed, success=ok,
                             steps=5, ret=0.0, condition=condition, extra={"first_target": first} if family else {})

    recs = []
    for seed in range(10):
        for goal in ("reach-yellow", "reach-blue"):
            recs.append(ep("any2policy", goal, seed, seed < 8, "named" if seed < 8 else "another"))
            recs.append(ep("any2policy", goal, seed, False, "named", condition="swap"))
        recs.append(ep("any2policy", "drawer-open", seed, seed < 9, "", family=""))
        recs.append(ep("blind", "reach-blue", seed, seed < 3, "none"))
    lines = instruction_lines(recs)
    fam = next(line for line in lines if "any2policy" in line and "reach-colors" in line)
    assert "success 80 % [" in fam and "of 20" in fam and "first target named 16/20" in fam
    assert "swap gap +80 [" in fam and "points on 20" in fam
    assert any("stock tasks" in line and "success 90 %" in line for line in lines)
    assert any(line.strip().startswith("blind") and "success 30 %" in line and "swap" not in line for line in lines)


def test_demo_trains_every_model_at_each_training_seed_and_evaluates_later_seeds_on_the_headline(tmp_path, monkeypatch):
    """`--train-seeds 2`: the model, the blind MLP and the instruction-blind Any2Policy at seeds 0 and 1, the
    second seed's in seeds/1/, evaluated on text -> image with the swap control only; one log for all."""
    from any2policy import demo
    from any2policy.eval import controls

    calls, control_seeds = [], []
    monkeypatch.setattr(demo, "_cli", lambda *args, **kw: calls.append(args))
    monkeypatch.setattr(demo, "_families", lambda ds: {"reach-colors"})
    monkeypatch.setattr(controls, "train_control", lambda ds, out, cfg, enc: control_seeds.append((out, cfg.seed)))
    cfg = DemoConfig(out=str(tmp_path), train_seeds=2, instruction_blind=True)
    stages = {s.name: s for s in build_stages(cfg)}
    assert [n for n in stages if n.startswith(("train", "controls", "eval"))] == \
        ["train", "controls", "eval", "train@1", "controls@1", "eval@1"]
    for name in ("train@1", "controls@1", "eval@1"):
        stages[name].run()
    train, iblind, *evals = calls
    assert train[train.index("--seed") + 1] == "1" and train[train.index("--out") + 1] == str(tmp_path / "seeds/1/run")
    assert iblind[iblind.index("--seed") + 1] == "1" and iblind[iblind.index("--instructions") + 1] == ""
    assert control_seeds == [(tmp_path / "seeds/1/controls/blind", 1)]
    assert {e[e.index("--out") + 1] for e in evals} == {str(tmp_path / "eval")}
    mine = [e for e in evals if e[e.index("--label") + 1] == "any2policy"]
    assert [e[e.index("--pairs") + 1] for e in mine] == ["text:image"] and "--swap" in mine[0]
    assert {e[e.index("--label") + 1] for e in evals} == {"any2policy", "blind", "instruction-blind-any2policy"}


def test_paired_lines_subtract_the_control_on_the_same_seed_and_scene():
    from any2policy.demo import paired_lines
    from any2policy.eval.records import EpisodeRecord

    def ep(policy, seed, ok, train_seed):
        return EpisodeRecord(policy=policy, task="reach-blue", family="reach-colors", pairing="text:image", seed=seed,
                             success=ok, steps=5, ret=0.0, train_seed=train_seed)

    recs = [ep("any2policy", s, s < 6, t) for t in (0, 1) for s in range(10)]
    recs += [ep("instruction-blind-any2policy", s, s < 2, t) for t in (0, 1) for s in range(10)]
    recs += [ep("instruction-blind-any2policy", 99, True, 0)]  # a scene the policy was not run on: left out
    (line,) = paired_lines(recs)
    assert "minus instruction-blind-any2policy" in line and "+40 [" in line and "on 20 paired episodes" in line
