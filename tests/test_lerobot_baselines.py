"""LeRobot's own policies, trained by `lerobot-train` on a converted sim-suite dataset, evaluated
through our harness (`any2policy eval --policy <lerobot output dir>`): the paper-tables baseline path.

The models are shrunk (2 optimiser steps, tiny widths) so this checks plumbing, not skill: the view
without the features LeRobot cannot take, lerobot's trainer and checkpoint, `LeRobotPolicy` loading it
with its saved processors, the rollout and the report.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from any2policy.cli import main
from any2policy.envs.tasks import SUITE_DIR

pytestmark = pytest.mark.xdist_group("lerobot_baselines")
TINY = {  # lerobot-train flags that make each policy a seconds-sized model
    "act": ["--policy.chunk_size=4", "--policy.n_action_steps=4", "--policy.dim_model=32", "--policy.n_heads=2",
            "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
            "--batch_size=2", "--log_freq=1"],
    # horizon 8 = 2 observed + 4 executed + 3 dropped last frames - 1 (lerobot checks the relation)
    "diffusion": ["--policy.n_obs_steps=2", "--policy.horizon=8", "--policy.n_action_steps=4",
                  "--policy.drop_n_last_frames=3", "--policy.down_dims=[16,32]", "--policy.diffusion_step_embed_dim=16",
                  "--policy.spatial_softmax_num_keypoints=8", "--policy.num_inference_steps=2",
                  "--batch_size=2", "--log_freq=1"],
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rec, ds = tmp_path_factory.mktemp("rec"), tmp_path_factory.mktemp("lb") / "dataset"
    # 4 episodes: 70/10/20 % splits give train episodes to learn from and a test split
    assert main(["record-sim", "--tasks", "reach-green", "--episodes", "4", "--clean", "--out", str(rec), "-q"]) == 0
    assert main(["convert", str(rec), "--recipe", str(SUITE_DIR / "recipe.yaml"), "--out", str(ds), "--no-mcap",
                 "--depth-codec", "image", "-q"]) == 0
    return ds


@pytest.mark.parametrize("policy", sorted(TINY))
def test_lerobot_policy_trains_on_the_view_and_is_evaluated_by_the_harness(pt, dataset, tmp_path, policy):
    view = pt.lerobot_view(dataset)
    info = json.loads((view / "meta" / "info.json").read_text())
    assert not set(pt.NOT_FOR_LEROBOT) & set(info["features"])
    assert {"observation.images.scene", "observation.images.gripper", "observation.state"} <= set(info["features"])

    run = tmp_path / f"lerobot-{policy}"
    pt._lerobot_train(dataset, run, policy, 2, 0, *TINY[policy])
    assert (run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()

    from any2policy.common.errors import ConfigError
    from any2policy.eval.lerobot_policy import LeRobotPolicy

    agent = LeRobotPolicy(run)
    import torch

    agent.seed(7)  # the harness seeds every policy per episode (Diffusion samples noise)
    x = torch.randn(3)
    agent.seed(7)
    assert torch.equal(x, torch.randn(3))
    with pytest.raises(ConfigError, match="text instruction only"):
        agent.reset({"audio": np.zeros(160, np.float32)})

    out = tmp_path / "eval"
    assert main(["eval", "--policy", str(run), "--dataset", str(dataset), "--tasks", "reach-green",
                 "--pairs", "text:image", "--episodes", "1", "--max-steps", "6", "--videos", "0",
                 "--out", str(out), "-q"]) == 0
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["policy"] == f"lerobot-{policy}" and rows[0]["pairing"] == "text:image"
    assert rows[0]["steps"] == 6  # an untrained model does not finish the task in 6 steps
    assert f"lerobot-{policy}" in (out / "results.md").read_text()


def test_a_stopped_lerobot_training_resumes_from_its_last_checkpoint(pt, dataset, tmp_path, capsys):
    """ACT takes hours a seed on CPU: a run stopped part-way goes on from its last checkpoint (lerobot's
    own --resume) instead of starting again; a finished run keeps only its last checkpoint."""
    run = tmp_path / "lerobot-act"
    pt._lerobot_train(dataset, run, "act", 2, 0, *TINY["act"], save_every=2)
    assert pt._lerobot_last_step(run) == 2 and "resuming" not in capsys.readouterr().out
    pt._lerobot_train(dataset, run, "act", 4, 0, *TINY["act"], save_every=2)  # as if it had been stopped at 2 of 4
    assert f"resuming {run} from its step-2 checkpoint" in capsys.readouterr().out
    assert pt._lerobot_last_step(run) == 4
    state = json.loads((run / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert state["step"] == 4 and sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000004", "last"]
