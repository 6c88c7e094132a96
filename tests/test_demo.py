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
    assert [s.name for s in stages] == ["record", "convert", "cache", "train", "controls", "eval"]
    assert all(s.outputs for s in stages)
