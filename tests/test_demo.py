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


def test_acceptance_line_gives_the_margin_over_both_controls():
    from any2policy.demo import _image_margin
    from any2policy.eval.records import EpisodeRecord

    def eps(policy, pairing, wins, n):
        return [EpisodeRecord(policy=policy, task="drawer-open", family="", pairing=pairing, seed=i, success=i < wins,
                              steps=5, ret=0.0) for i in range(n)]

    records = (eps("any2policy", "text:image", 5, 10) + eps("any2policy", "audio:image+video", 3, 10)
               + eps("any2policy", "text:pointcloud", 10, 10)  # not an image observation: left out
               + eps("blind", "text:image", 1, 10) + eps("instruction-blind", "text:image", 6, 10))
    assert _image_margin(records) == (
        "image-observation pairings: 40 % of 20 episodes vs blind control 10 % on the scenes of 20 of them -> margin "
        "+30 points; instruction-blind control 60 % on the scenes of 20 of them -> margin -20 points")
    # a control run on other seeds too is compared on the shared ones only: seeds 10-19 all succeed, and
    # pooled they would have lifted the blind rate to 55 % and turned the margin negative
    more = records + [EpisodeRecord("blind", "drawer-open", "", "text:image", 10 + i, True, 5, 0.0) for i in range(10)]
    assert "blind control 10 % on the scenes of 20 of them -> margin +30 points" in _image_margin(more)
    # the policy's episodes without a control scene are left out of the margin, and it says so
    fewer = [r for r in records if not (r.policy == "blind" and r.seed >= 5)]
    assert "blind control 20 % on the scenes of 10 of them (any2policy 80 % on them) -> margin +60 points" in \
        _image_margin(fewer)
    elsewhere = [r for r in records if r.policy == "any2policy"] + eps("blind", "text:image", 1, 30)[20:]
    assert _image_margin(elsewhere).endswith("no control was run on their scenes (task, seed): no margin")
    assert "not measured" in _image_margin(eps("any2policy", "text:image", 5, 10))
