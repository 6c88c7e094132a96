"""benchmarks/paper_tables.py: the stage plan it runs and the claims check it prints, from a synthetic log."""

from __future__ import annotations

from pathlib import Path

import pytest

from any2policy.eval.pairings import parse_pairings
from any2policy.eval.records import EpisodeRecord


def test_every_model_is_trained_on_the_same_steps_and_evaluated(pt, tmp_path):
    size = pt.SIZES["tiny"]
    stages, evals = pt.build_stages(size, tmp_path, workers=2, seed=0)
    names = [s.name for s in stages]
    assert names[:4] == ["record", "convert", "speech", "cache"]
    table1 = [p.name for p in parse_pairings("table1")]
    expected = {"any2policy", "goal-head", "no-alignment", "lerobot-act", "lerobot-diffusion", "blind", "instruction-blind",
                *(f"modality-specific[{p}]" for p in table1)}
    assert expected <= set(evals)
    assert any(label.startswith("alignment-") for label in evals)
    # one training stage per trained model, one evaluation stage per label, each after the data stages
    for label, (runs, _) in evals.items():
        assert [s for s, _ in runs] == [0]  # tiny: one training seed
        assert f"eval-{label}@s0" in names
        if label not in ("blind", "instruction-blind"):
            assert names.index(f"train-{label}@s0") < names.index(f"eval-{label}@s0")
    assert evals["any2policy"][1] == "all" and evals["lerobot-act"][1] == "text:image"
    for p in table1:  # a modality-specific model is evaluated on its own pairing only
        assert evals[f"modality-specific[{p}]"][1] == p


def test_every_model_is_trained_at_every_training_seed(pt, tmp_path, monkeypatch):
    """small/paper train each model at 3 seeds, each into its own folder and log; the controls too."""
    import dataclasses

    size = dataclasses.replace(pt.SIZES["tiny"], train_seeds=3)
    stages, evals = pt.build_stages(size, tmp_path, workers=2, seed=5)
    assert pt.SIZES["small"].train_seeds == pt.SIZES["paper"].train_seeds == 3
    runs = dict(evals["any2policy"][0])
    assert sorted(runs) == [5, 6, 7] and len(set(runs.values())) == 3
    for kind in ("blind", "instruction-blind"):  # every control at every seed, each into its own folder
        assert evals[kind][0] == [(5, tmp_path / "controls" / kind), (6, tmp_path / "controls/seed-6" / kind),
                                  (7, tmp_path / "controls/seed-7" / kind)]
    assert [st.name for st in stages if st.name.startswith("controls")] == ["controls", "controls@s6", "controls@s7"]
    from any2policy.eval import controls

    trained = []
    monkeypatch.setattr(controls, "train_control", lambda ds, folder, cfg, enc: trained.append((folder, cfg.kind, cfg.seed)))
    next(st for st in stages if st.name == "controls@s6").run()
    assert trained == [(tmp_path / "controls/seed-6/blind", "blind", 6),
                       (tmp_path / "controls/seed-6/instruction-blind", "instruction-blind", 6)]
    # every model at the first seed, then our further seeds, LeRobot's (hours a model on CPU) last
    names = [st.name for st in stages if st.name.startswith("train-")]
    n = len(pt.model_labels())
    assert [x[len("train-"):-len("@s5")] for x in names[:n]] == pt.model_labels()
    assert all(x.endswith("@s5") for x in names[:n]) and names[n] == "train-any2policy@s6"
    assert names[-4:] == [f"train-lerobot-{k}@s{s}" for s in (6, 7) for k in ("act", "diffusion")]
    assert names.index("train-goal-head@s7") < names.index("train-lerobot-act@s6")
    by_name = {s.name: s for s in stages}
    calls = []
    monkeypatch.setattr(pt, "_cli", lambda *args, **kw: calls.append(args))
    for s in (5, 7):
        by_name[f"train-any2policy@s{s}"].run()
        by_name[f"eval-any2policy@s{s}"].run()
    (t5, e5, t7, e7) = calls
    assert t5[t5.index("--seed") + 1] == "5" and t7[t7.index("--seed") + 1] == "7"
    assert t5[t5.index("--out") + 1] != t7[t7.index("--out") + 1]
    assert e5[e5.index("--out") + 1] == str(pt.eval_log(tmp_path, 5).parent) != e7[e7.index("--out") + 1]
    assert by_name["eval-any2policy@s7"].outputs == [pt.eval_log(tmp_path, 7)]


def test_seed_table_counts_each_seed_log(pt, tmp_path):
    import dataclasses

    from any2policy.eval.records import append_record

    for s, wins in ((0, 3), (1, 7)):
        stock = [dataclasses.replace(r, family="") for r in _episodes("any2policy", "text:image", 1, task="drawer-open")]
        for r in _episodes("any2policy", "text:image", wins) + stock:
            append_record(pt.eval_log(tmp_path, s), r)
    table = pt.seed_table(tmp_path, [0, 1, 2])
    row = next(line for line in table.splitlines() if line.startswith("| any2policy"))
    assert row == "| any2policy | 4/20 (1/10; 3/10) | 8/20 (1/10; 7/10) | - |"


def test_models_train_from_the_demo_config_and_keep_the_state(pt, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(pt, "_cli", lambda *args, **kw: calls.append(args))
    stages = {s.name: s for s in pt.build_stages(pt.SIZES["tiny"], tmp_path, workers=2, seed=0)[0]}
    for name in ("train-any2policy@s0", "train-modality-specific[audio:pointcloud]@s0", "train-no-alignment@s0",
                 "train-goal-head@s0"):
        stages[name].run()
    full, specific, no_align, goal = calls
    for args in calls:
        assert args[0] == "train" and args[args.index("--steps") + 1] == str(pt.SIZES["tiny"].steps)
        # every model reads the same features: the demo's encoders with the fitted speech encoder
        assert args[args.index("--encoders") + 1] == str(tmp_path / "speech" / "encoders.yaml")
    config = Path(full[full.index("--config") + 1])
    assert config.read_text() == "{}\n"  # the library's default recipe, which the demo trains too
    assert specific[specific.index("--observations") + 1] == "pointcloud,state"
    assert specific[specific.index("--instructions") + 1] == "audio"
    assert no_align[no_align.index("--alignment") + 1] == "none" and "--observations" not in full
    # the goal-head row: the bundled preset, the default recipe with its goal labelled by the simulator's target
    from any2policy.policy import Any2PolicyConfig
    from any2policy.presets import resolve_config
    from any2policy.train.config import AuxConfig, from_dict, load_yaml

    preset = load_yaml(goal[goal.index("--config") + 1])
    assert Path(goal[goal.index("--config") + 1]) == resolve_config("privileged-goal")
    aux = from_dict(AuxConfig, preset["aux"], where="privileged-goal")
    assert (aux.goal_key, aux.goal_context) == ("init_positions.goal", [])
    assert "policy" not in preset and "--goal-key" not in full + goal
    policy = from_dict(Any2PolicyConfig, preset.get("policy", {}), where="goal-head")
    assert policy.goal_token and policy.goal_token_teacher == Any2PolicyConfig().goal_token_teacher



def test_each_model_is_evaluated_right_after_it_trains_and_models_can_be_chosen(pt, tmp_path, monkeypatch):
    """A run stopped half-way has tables for every model it finished; --models narrows the plan."""
    stages, evals = pt.build_stages(pt.SIZES["tiny"], tmp_path, workers=2, seed=0)
    names = [s.name for s in stages]
    assert names[4:7] == ["controls", "eval-blind@s0", "eval-instruction-blind@s0"]
    trained = [n[len("train-"):-len("@s0")] for n in names if n.startswith("train-")]
    assert trained == pt.model_labels() and trained[:2] == ["any2policy", "no-alignment"]
    for label in trained:
        assert names[names.index(f"train-{label}@s0") + 1] == f"eval-{label}@s0"

    chosen = pt.select_models("no-alignment,modality-specific")
    assert chosen[0] == "no-alignment" and len(chosen) == 13 and all(c.startswith("modality-specific[") for c in chosen[1:])
    # the default reading (a) is the any2policy model itself: not trained twice
    assert pt.select_models("alignment") == ["alignment-b", "alignment-c"] and "alignment-a" not in pt.model_labels()
    with pytest.raises(SystemExit, match="unknown model 'act'"):
        pt.select_models("act")
    stages, evals = pt.build_stages(pt.SIZES["tiny"], tmp_path, workers=2, seed=0, models=["any2policy"])
    assert set(evals) == {"any2policy", "blind", "instruction-blind"}

    # training runs data parallel on both cores with one thread each (as the demo does)
    calls = []
    monkeypatch.setattr(pt, "_cli", lambda *args, **kw: calls.append((args, kw)))
    next(s for s in stages if s.name == "train-any2policy@s0").run()
    (args, kw), = calls
    assert kw["procs"] == 2 and args[args.index("--threads") + 1] == "1"


def _episodes(policy: str, pairing: str, wins: int, n: int = 10, task: str = "reach-blue") -> list[EpisodeRecord]:
    return [EpisodeRecord(policy=policy, task=task, family="reach-colors", pairing=pairing, seed=10_000 + i,
                          success=i < wins, steps=10, ret=0.0) for i in range(n)]


def test_claims_are_computed_from_the_log(pt):
    table1 = [p.name for p in parse_pairings("table1")]
    records = []
    for p in table1:
        records += _episodes("any2policy", p, 9)
        records += _episodes("no-alignment", p, 1)  # any2policy clearly higher everywhere
        records += _episodes("modality-specific", p, 9 if p.startswith("text") else 10)  # specific higher on most
    combos = [p.name for p in parse_pairings("table4")]
    for p in combos:
        records += _episodes("any2policy", p, 3)  # every combination below text -> image (9/10)
    text = pt.claims({0: records})
    lines = [line for line in text.splitlines() if line.startswith("- Claim")]
    by_claim = {line.split(" (")[0]: line for line in lines[:3]}  # scope "all" comes first
    assert "12/12 pairings" in by_claim["- Claim 2"] and "agrees" in by_claim["- Claim 2"]
    assert "0/12 pairings" in by_claim["- Claim 1"] and "disagrees" in by_claim["- Claim 1"]
    assert f"0/{len(combos)} combinations" in by_claim["- Claim 3"] and "disagrees" in by_claim["- Claim 3"]
    # 9/10 vs 1/10: Wilson intervals [60-98] and [2-40] do not overlap, on every pairing
    assert "(12 with non-overlapping" in by_claim["- Claim 2"] and "Partial" not in by_claim["- Claim 2"]
    assert "within noise" not in by_claim["- Claim 2"]


def test_equal_rates_give_no_verdict(pt):
    """A smoke run where every model scores 0 % neither agrees nor disagrees with the paper."""
    table1 = [p.name for p in parse_pairings("table1")]
    records = [r for p in table1 for pol in ("any2policy", "no-alignment", "modality-specific")
               for r in _episodes(pol, p, 0)]
    records += [r for p in parse_pairings("table4") for r in _episodes("any2policy", p.name, 0)]
    claim_lines = [line for line in pt.claims({0: records}).splitlines() if line.startswith("- Claim")]
    assert claim_lines and all("no verdict" in line for line in claim_lines)



def test_report_only_writes_the_tables_of_a_run_in_progress(pt, tmp_path, capsys):
    """--report-only runs no stage and writes paper_tables.md from the logs and stage marks so far."""
    from any2policy.common.io import atomic_write_json
    from any2policy.eval.records import append_record

    for r in _episodes("any2policy", "text:image", 4) + _episodes("no-alignment", "text:image", 2):
        append_record(pt.eval_log(tmp_path, 0), r)
    atomic_write_json(tmp_path / "stages" / "train-any2policy@s0.json",
                      {"stage": "train-any2policy@s0", "seconds": 1200.0, "ok": True})
    atomic_write_json(tmp_path / "stages" / "train-no-alignment@s0.partial.json", {"seconds": 700.4})
    assert pt.main(["--size", "tiny", "--out", str(tmp_path), "--report-only"]) == 0
    md = (tmp_path / "paper_tables.md").read_text()
    assert "| train-any2policy@s0 | ok | 1200 |" in md
    assert "| train-no-alignment@s0 | stopped part-way (resumes) | 700 |" in md
    assert "Claim 2 (embodied alignment helps): any2policy is higher on 1/1 pairings" in md
    assert "Partial: 1 of 12 pairings measured so far." in md
    assert not (tmp_path / "recordings").exists()  # nothing was run


def test_a_model_whose_training_failed_is_not_evaluated(pt, tmp_path, capsys):
    """A failed training leaves its last checkpoint's model on disk; evaluating it would log a half-trained
    model under the finished one's name (it did, once). The next model still trains."""
    from any2policy.demo import Stage

    ran = []

    def fail() -> None:
        raise RuntimeError("stage command failed (exit 1)")

    stages = [Stage("train-a@s0", "train a", fail, [tmp_path]),
              Stage("eval-a@s0", "evaluate a", lambda: ran.append("eval-a"), [tmp_path / "log"], needs="train-a@s0"),
              Stage("train-b@s0", "train b", lambda: ran.append("train-b"), [tmp_path]),
              Stage("eval-b@s0", "evaluate b", lambda: ran.append("eval-b"), [tmp_path], needs="train-b@s0")]
    status = pt.run_stages(stages, tmp_path, keep_going=False)
    assert ran == ["train-b", "eval-b"]
    assert not status["eval-a@s0"]["ok"] and "train-a@s0 did not finish" in status["eval-a@s0"]["error"]
    assert "eval-a@s0: skipped" in capsys.readouterr().out
    # the built plan ties each evaluation to its own training stage
    built, _ = pt.build_stages(pt.SIZES["tiny"], tmp_path, workers=2, seed=0)
    for st in built:
        if st.name in ("eval-blind@s0", "eval-instruction-blind@s0"):
            assert st.needs == "controls"  # controls trained again: their old episodes go
        elif st.name.startswith("eval-"):
            assert st.needs == "train-" + st.name[len("eval-"):]


def test_lerobot_models_are_cpu_sized_below_the_paper_size(pt, tmp_path, monkeypatch):
    """At `small` (and `tiny`) LeRobot's models get the CPU-sized flags, at `paper` LeRobot's defaults;
    the flags build valid lerobot configs (ACT checks its chunk against n_action_steps, Diffusion its
    horizon against the U-Net's downsampling)."""
    import yaml
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    calls = {}
    monkeypatch.setattr(pt, "_lerobot_train", lambda ds, out, kind, steps, seed, *flags: calls.update({kind: flags}))
    for size, expect in (("small", pt.CPU_LEROBOT), ("paper", {"act": (), "diffusion": ()})):
        calls.clear()
        stages, _ = pt.build_stages(pt.SIZES[size], tmp_path, workers=2, seed=0, models=["lerobot-act", "lerobot-diffusion"])
        for st in stages:
            if st.name in ("train-lerobot-act@s0", "train-lerobot-diffusion@s0"):
                st.run()
        assert calls == expect, size

    for kind, cls in (("act", ACTConfig), ("diffusion", DiffusionConfig)):
        kw = {}
        for flag in pt.CPU_LEROBOT[kind]:
            key, value = flag.removeprefix("--policy.").split("=", 1)
            kw[key] = yaml.safe_load(value)
        cfg = cls(**kw)  # raises on an invalid combination
        assert all(getattr(cfg, k) == v for k, v in kw.items())


def test_claims_compare_two_models_only_on_the_training_seeds_both_have(pt):
    """Part-way through seed 1 any2policy has two seeds and no-alignment one: pooled, any2policy's second
    seed would decide the claim (15/20 vs 6/10); on the common seed it is lower (5/10 vs 6/10)."""
    table1 = [p.name for p in parse_pairings("table1")]
    by_seed = {0: [r for p in table1 for r in _episodes("any2policy", p, 5) + _episodes("no-alignment", p, 6)],
               1: [r for p in table1 for r in _episodes("any2policy", p, 10)]}
    claim2 = next(line for line in pt.claims(by_seed).splitlines() if line.startswith("- Claim 2"))
    assert "higher on 0/12 pairings" in claim2 and "disagrees" in claim2
    assert "within noise: no pairing separated either way" in claim2  # 5/10 vs 6/10 everywhere
    assert "Partial: training seeds 0 of 0, 1 compared." in claim2
    by_seed[1] += [r for p in table1 for r in _episodes("no-alignment", p, 0)]  # seed 1 finished: 15/20 vs 6/20
    claim2 = next(line for line in pt.claims(by_seed).splitlines() if line.startswith("- Claim 2"))
    assert "higher on 12/12 pairings" in claim2 and "agrees" in claim2 and "Partial" not in claim2


def test_a_model_trained_again_is_evaluated_again(pt, tmp_path, monkeypatch):
    """Retraining a model (its folder deleted after a fix) must drop its earlier episodes, which the
    harness would otherwise keep as done and mix with the new model's; other models' stay."""
    from any2policy.eval.records import append_record, read_records

    log = pt.eval_log(tmp_path, 0)
    for r in _episodes("modality-specific", "text:image", 3) + _episodes("modality-specific", "text:video", 3) \
            + _episodes("any2policy", "text:image", 3):
        append_record(log, r)
    stages, _ = pt.build_stages(pt.SIZES["tiny"], tmp_path, workers=2, seed=0, models=["modality-specific[text:image]"])
    stages = [st for st in stages if st.name.endswith("[text:image]@s0")]
    evals = []
    monkeypatch.setattr(pt, "_cli", lambda *args, **kw: evals.append(args[0]))
    for st in stages:  # both marked done by an earlier run; only the evaluation's outputs exist
        (tmp_path / "stages").mkdir(exist_ok=True)
        (tmp_path / "stages" / f"{st.name}.json").write_text('{"seconds": 1, "ok": true}')
    pt.run_stages(stages, tmp_path, keep_going=False)  # the model folder is gone: trained again
    assert evals == ["train", "eval"]
    left = {(r.policy, r.pairing) for r in read_records([log])}
    assert left == {("modality-specific", "text:video"), ("any2policy", "text:image")}

    evals.clear()
    (tmp_path / "models" / "seed-0" / "specific-text__image").mkdir(parents=True)
    pt.run_stages(stages, tmp_path, keep_going=False)  # nothing to redo now
    assert evals == []


def test_a_stage_resumed_in_a_later_invocation_reports_all_its_time(pt, tmp_path, monkeypatch):
    """The run spans sessions: a stage killed part-way reported only its last invocation's seconds
    (an evaluation resumed for its last episodes showed 3 s). Its seconds so far are saved while it runs."""
    import json
    import time as _time

    from any2policy.demo import Stage

    monkeypatch.setattr(pt, "HEARTBEAT_S", 0.02)

    def killed() -> None:
        _time.sleep(0.3)
        raise RuntimeError("killed")

    pt.run_stages([Stage("train-x@s0", "train x", killed, [tmp_path / "x"])], tmp_path, keep_going=True)
    partial = json.loads((tmp_path / "stages" / "train-x@s0.partial.json").read_text())["seconds"]
    assert partial >= 0.3
    status = pt.run_stages([Stage("train-x@s0", "train x", lambda: _time.sleep(0.1), [tmp_path])], tmp_path,
                           keep_going=True)
    assert status["train-x@s0"]["ok"] and status["train-x@s0"]["seconds"] >= partial + 0.1
    assert json.loads((tmp_path / "stages" / "train-x@s0.json").read_text())["seconds"] == status["train-x@s0"]["seconds"]
    assert not (tmp_path / "stages" / "train-x@s0.partial.json").exists()


def _write_dataset(root: Path, actions: list[list[float]]) -> Path:
    """A converted dataset's data and task table, as far as the fingerprint reads them."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta").mkdir()
    n = len(actions)
    pq.write_table(pa.table({"episode_index": [0] * n, "frame_index": list(range(n)), "action": actions,
                             "observation.state": [[0.5, 0.25]] * n}), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": ["reach the blue marker"]}), root / "meta" / "tasks.parquet")
    return root


def test_a_run_continues_from_its_record_on_a_fresh_machine(pt, tmp_path, monkeypatch):
    """A `small` run outlives a session's machine: its record (markers, episode logs) is all that
    survives. On a fresh folder, the models the record evaluated are neither trained nor evaluated
    again; a model it trained but did not evaluate is trained again (its checkpoint is gone)."""
    import json

    from any2policy.demo import Stage
    from any2policy.eval.records import append_record, read_records

    record, ran = tmp_path / "record", []

    def plan(out: Path) -> list[Stage]:
        log = pt.eval_log(out, 0)

        def train(name: str) -> None:
            ran.append(f"train-{name}")
            (out / "models" / name).mkdir(parents=True)

        def evaluate(name: str) -> None:
            ran.append(f"eval-{name}")
            for r in _episodes(name, "text:image", 3):
                append_record(log, r)

        stages = []
        for name in ("a", "b"):
            stages.append(Stage(f"train-{name}@s0", f"train {name}", lambda n=name: train(n), [out / "models" / name]))
            stages.append(Stage(f"eval-{name}@s0", f"evaluate {name}", lambda n=name: evaluate(n), [log],
                                needs=f"train-{name}@s0"))
        return stages

    first = tmp_path / "machine-1"
    stages = plan(first)
    # machine 1 trains and evaluates a, trains b, and is gone before b's evaluation
    pt.run_stages(stages[:3], first, keep_going=False, after_each=lambda: pt.export_record(first, record))
    assert ran == ["train-a", "eval-a", "train-b"]
    assert sorted(p.name for p in (record / "stages").iterdir()) == ["eval-a@s0.json", "train-a@s0.json",
                                                                       "train-b@s0.json"]
    assert len(read_records([pt.eval_log(record, 0)])) == 10

    (first / "eval" / "seed-0" / "eval_config_a.json").write_text('{"dataset": "/machine-1/dataset"}')
    pt.export_record(first, record)
    assert (record / "eval" / "seed-0" / "eval_config_a.json").is_file()  # for the reader
    second, ran[:] = tmp_path / "machine-2", []
    assert pt.import_record(record, second) == 4  # not the settings file: it names machine 1's paths
    assert not (second / "eval" / "seed-0" / "eval_config_a.json").exists()
    assert json.loads((second / pt.IMPORTED).read_text()) == ["eval-a@s0", "train-a@s0", "train-b@s0"]
    pt.run_stages(plan(second), second, keep_going=False, after_each=lambda: pt.export_record(second, record))
    assert ran == ["train-b", "eval-b"]  # a: evaluated in the record; b: its checkpoint stayed on machine 1
    assert {r.policy for r in read_records([pt.eval_log(record, 0)])} == {"a", "b"}
    assert (record / "eval" / "seed-0" / "eval_config_a.json").is_file()  # machine 2 never had it: kept
    assert pt.import_record(record, second) == 0  # the folder's own files are newer: nothing overwritten
    assert json.loads((second / pt.IMPORTED).read_text()) == ["eval-a@s0", "train-a@s0"]  # b is this machine's

    # the record mirrors the folder: a marker removed there (its model to be trained again) goes, and a
    # stage's partial clock (this machine's) is never kept
    (second / "stages" / "eval-b@s0.json").unlink()
    (second / "stages" / "train-c@s0.partial.json").write_text('{"seconds": 5}')
    pt.export_record(second, record)
    assert not (record / "stages" / "eval-b@s0.json").exists()
    assert not (record / "stages" / "train-c@s0.partial.json").exists()


def test_a_record_and_a_folder_with_other_episodes_are_not_mixed(pt, tmp_path):
    """A folder that ran on its own and a record that went on elsewhere hold two runs' episodes under
    the same model names: merging them would mix models, so the import stops and names both files.
    A log that one of them only continues is taken, the longer one."""
    from any2policy.common.errors import Any2PolicyError
    from any2policy.eval.records import append_record, read_records

    record, out = tmp_path / "record", tmp_path / "out"
    for r in _episodes("a", "text:image", 2, n=4):
        append_record(pt.eval_log(record, 0), r)
    for r in _episodes("a", "text:image", 2, n=2):  # the record's first two episodes: it continued them
        append_record(pt.eval_log(out, 0), r)
    pt.import_record(record, out)
    assert len(read_records([pt.eval_log(out, 0)])) == 4
    pt.import_record(record, out)  # OUT now continues the record: nothing to do
    other = tmp_path / "other"
    for r in _episodes("a", "text:image", 0, n=3):  # the same episodes, another model's outcomes
        append_record(pt.eval_log(other, 0), r)
    with pytest.raises(Any2PolicyError, match="hold different episodes"):
        pt.import_record(record, other)


def test_a_record_refuses_a_different_dataset(pt, tmp_path):
    """The record's episodes are only worth continuing on the dataset they were logged on: the
    fingerprint reads actions and states, so another recorder or converter is caught, by name."""
    from any2policy.common.errors import Any2PolicyError

    out, record = tmp_path / "out", tmp_path / "record"
    ds = _write_dataset(tmp_path / "dataset", [[0.1, 0.2], [0.3, 0.4]])
    fp = pt.check_fingerprint(ds, out, record)
    pt.export_record(out, record)
    assert pt.check_fingerprint(ds, tmp_path / "fresh", record) == fp  # the same data on a fresh machine
    other = _write_dataset(tmp_path / "other", [[0.1, 0.2], [0.3, 0.41]])
    assert pt.dataset_fingerprint(other) != fp
    with pytest.raises(Any2PolicyError, match=r"dataset_fingerprint\.json"):
        pt.check_fingerprint(other, tmp_path / "fresh2", record)
    with pytest.raises(Any2PolicyError, match="no data"):
        pt.dataset_fingerprint(tmp_path / "missing")


def test_report_only_from_a_record_on_a_fresh_machine(pt, tmp_path):
    """`--report-only --record DIR` on a folder that has nothing: the tables come from the record's logs
    and markers, nothing runs, and the record gains the tables and nothing else."""
    from any2policy.common.io import atomic_write_json
    from any2policy.eval.records import append_record

    record, out = tmp_path / "record", tmp_path / "out"
    for r in _episodes("any2policy", "text:image", 4) + _episodes("no-alignment", "text:image", 2):
        append_record(pt.eval_log(record, 0), r)
    atomic_write_json(record / "stages" / "train-any2policy@s0.json",
                      {"stage": "train-any2policy@s0", "seconds": 1200.0, "ok": True})
    before = sorted(p.relative_to(record) for p in record.rglob("*"))
    assert pt.main(["--size", "tiny", "--out", str(out), "--report-only", "--record", str(record)]) == 0
    md = (out / "paper_tables.md").read_text()
    assert "| train-any2policy@s0 | ok | 1200 |" in md
    assert "Claim 2 (embodied alignment helps): any2policy is higher on 1/1 pairings" in md
    assert not (out / "recordings").exists()
    after = sorted(p.relative_to(record) for p in record.rglob("*"))
    assert set(after) - set(before) == {Path("paper_tables.md"), Path("eval/results.md"), Path("eval/results.csv")}
    assert (record / "paper_tables.md").read_text() == md
