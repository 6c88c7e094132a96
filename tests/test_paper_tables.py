"""benchmarks/paper_tables.py: the stage plan it runs and the claims check it prints, from a synthetic log."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from any2policy.eval.pairings import parse_pairings
from any2policy.eval.records import EpisodeRecord

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pt():
    spec = importlib.util.spec_from_file_location("paper_tables", REPO / "benchmarks" / "paper_tables.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["paper_tables"] = mod  # its dataclasses look their module up while being defined
    spec.loader.exec_module(mod)
    yield mod
    del sys.modules["paper_tables"]


def test_every_model_is_trained_on_the_same_steps_and_evaluated(pt, tmp_path):
    size = pt.SIZES["tiny"]
    stages, evals = pt.build_stages(size, tmp_path, workers=2, seed=0)
    names = [s.name for s in stages]
    assert names[:4] == ["record", "convert", "speech", "cache"]
    table1 = [p.name for p in parse_pairings("table1")]
    expected = {"any2policy", "no-alignment", "lerobot-act", "lerobot-diffusion", "blind", "instruction-blind",
                *(f"modality-specific[{p}]" for p in table1)}
    assert expected <= set(evals)
    assert any(label.startswith("alignment-") for label in evals)
    # one training stage per trained model, one evaluation stage per label, each after the data stages
    for label in evals:
        assert f"eval-{label}" in names
        if label not in ("blind", "instruction-blind"):
            assert names.index(f"train-{label}") < names.index(f"eval-{label}")
    assert evals["any2policy"][1] == "all" and evals["lerobot-act"][1] == "text:image"
    for p in table1:  # a modality-specific model is evaluated on its own pairing only
        assert evals[f"modality-specific[{p}]"][1] == p


def test_models_train_from_the_demo_config_and_keep_the_state(pt, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(pt, "_cli", lambda *args, **kw: calls.append(args))
    stages = {s.name: s for s in pt.build_stages(pt.SIZES["tiny"], tmp_path, workers=2, seed=0)[0]}
    for name in ("train-any2policy", "train-modality-specific[audio:pointcloud]", "train-no-alignment"):
        stages[name].run()
    full, specific, no_align = calls
    for args in calls:
        assert args[0] == "train" and args[args.index("--steps") + 1] == str(pt.SIZES["tiny"].steps)
        config = Path(args[args.index("--config") + 1])
        # every model reads the same features: the demo's encoders with the fitted speech encoder
        assert args[args.index("--encoders") + 1] == str(tmp_path / "speech" / "encoders.yaml")
    assert "observations: [image, video, pointcloud, state]" in config.read_text()
    assert specific[specific.index("--observations") + 1] == "pointcloud,state"
    assert specific[specific.index("--instructions") + 1] == "audio"
    assert no_align[no_align.index("--alignment") + 1] == "none" and "--observations" not in full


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
    text = pt.claims(records)
    lines = [line for line in text.splitlines() if line.startswith("- Claim")]
    by_claim = {line.split(" (")[0]: line for line in lines[:3]}  # scope "all" comes first
    assert "12/12 pairings" in by_claim["- Claim 2"] and "agrees" in by_claim["- Claim 2"]
    assert "0/12 pairings" in by_claim["- Claim 1"] and "disagrees" in by_claim["- Claim 1"]
    assert f"0/{len(combos)} combinations" in by_claim["- Claim 3"] and "disagrees" in by_claim["- Claim 3"]
    # 9/10 vs 1/10: Wilson intervals [60-98] and [2-40] do not overlap, on every pairing
    assert "(12 with non-overlapping" in by_claim["- Claim 2"]


def test_equal_rates_give_no_verdict(pt):
    """A smoke run where every model scores 0 % neither agrees nor disagrees with the paper."""
    table1 = [p.name for p in parse_pairings("table1")]
    records = [r for p in table1 for pol in ("any2policy", "no-alignment", "modality-specific")
               for r in _episodes(pol, p, 0)]
    records += [r for p in parse_pairings("table4") for r in _episodes("any2policy", p.name, 0)]
    claim_lines = [line for line in pt.claims(records).splitlines() if line.startswith("- Claim")]
    assert claim_lines and all("no verdict" in line for line in claim_lines)

