"""CSF on a toy linear point mass: a short run identifies the state linearly and explores."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from any2policy.rl.envs import EnvConfig
from any2policy.rl.skills import SkillAgentConfig, SkillsConfig, train_skills


@pytest.mark.xdist_group("csf_toy")
def test_csf_identifies_the_point_mass_state(tmp_path):
    torch.set_num_threads(1)
    cfg = SkillsConfig(env=EnvConfig(name="toy:pointmass", max_episode_steps=50),
                       agent=SkillAgentConfig(method="csf", hidden=128, lr=1e-3), steps=1200, batch_size=128,
                       update_every=4, seed_steps=500, eval_every=500, eval_skills=16, log_every=500, ckpt_every=1200)
    trainer, evaluator = train_skills(cfg, tmp_path / "run")
    rows = [r for r in trainer.logger.rows() if r.get("ident/r2_phi") not in (None, "")]
    untrained, final = rows[0], evaluator.last["metrics"]  # row 0: step 500, the end of the random warm-up
    assert int(untrained["step"]) == 500 and len(rows) == 3
    assert final["r2_phi"] >= 0.9 and final["r2_delta"] >= 0.9, final
    assert final["coverage"] >= 3 * float(untrained["ident/coverage"]), (untrained, final)
    saved = json.loads((tmp_path / "run" / "identifiability.json").read_text())
    assert saved["step"] == 1200 and np.isclose(saved["r2_phi"], final["r2_phi"])
    for name in ("phi_trajectories.png", "identifiability_curves.png", "curves.png", "README.md", "config.yaml"):
        assert (tmp_path / "run" / name).is_file(), name
