"""`any2policy rl` and `any2policy skills` end to end on the toy point mass (in-process, seconds)."""

from __future__ import annotations

import csv
import json

import torch

from any2policy.cli import main


def test_rl_command_runs_and_resumes_to_a_longer_total(tmp_path, capsys):
    torch.set_num_threads(1)
    out = str(tmp_path / "sac")
    common = ["rl", "--env", "toy:pointmass", "--agent", "sac", "--out", out, "--seed-steps", "40", "--hidden", "16",
              "--batch-size", "8", "--eval-every", "50", "--eval-episodes", "1", "--log-every", "50", "--ckpt-every", "50",
              "-q"]
    assert main(common + ["--steps", "100"]) == 0
    assert main(common + ["--steps", "150", "--resume"]) == 0
    assert main(common + ["--steps", "150", "--resume"]) == 2  # nothing left to do: a one-line error
    assert "already trained to step 150" in capsys.readouterr().err
    with open(tmp_path / "sac" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [50, 100, 150]
    assert all(r["eval/return"] != "" for r in rows) and rows[-1]["loss/critic"] != ""
    assert "SAC on toy:pointmass" in (tmp_path / "sac" / "README.md").read_text()


def test_skills_command_writes_identifiability(tmp_path):
    torch.set_num_threads(1)
    out = tmp_path / "csf"
    assert main(["skills", "--env", "toy:pointmass", "--method", "diayn", "--steps", "200", "--hidden", "16",
                 "--seed-steps", "50", "--update-every", "4", "--eval-every", "100", "--eval-skills", "4",
                 "--episode-steps", "20", "--log-every", "100", "--out", str(out), "-q"]) == 0
    m = json.loads((out / "identifiability.json").read_text())
    assert m["step"] == 200 and {"r2_phi", "r2_delta", "coverage", "oracle_return"} <= set(m)


def test_user_errors_are_one_line(tmp_path, capsys):
    assert main(["rl", "--env", "gym:Ant-v5", "--agent", "drqv2", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pixel observations" in err[0] and "Traceback" not in err[0]
    assert main(["rl", "--env", "dmc:cheetah-fly", "--out", str(tmp_path / "y")]) == 2
    assert "unknown dm_control task" in capsys.readouterr().err
