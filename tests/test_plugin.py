"""The LeRobot plugin: `lerobot-train --policy.type=any2policy` trains on a tiny LeRobot v3 dataset, and the
saved checkpoint loads with `from_pretrained` and acts."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
LEROBOT_TRAIN = Path(sys.executable).with_name("lerobot-train")
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    sys.path.insert(0, str(ROOT / "tests"))
    from _synth_encoders import make_dataset

    tmp = tmp_path_factory.mktemp("plugin")
    root = make_dataset(tmp / "tiny")
    out = tmp / "run"
    cmd = [str(LEROBOT_TRAIN), "--policy.type=any2policy", "--dataset.repo_id=local/tiny", f"--dataset.root={root}",
           "--steps=3", "--batch_size=2", "--policy.device=cpu", "--wandb.enable=false", f"--output_dir={out}",
           "--policy.push_to_hub=false", "--policy.d_model=32", "--policy.n_head=2", "--policy.n_layer=1",
           "--save_freq=3", "--log_freq=1", "--num_workers=0"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=500)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    return root, out, r.stdout + r.stderr


def test_lerobot_train_runs_the_plugin(trained):
    _, out, log = trained
    assert "step:3" in log and "loss:" in log  # three optimiser steps were logged by lerobot
    ckpt = out / "checkpoints" / "000003" / "pretrained_model"
    for name in ("config.json", "model.safetensors"):
        assert (ckpt / name).is_file()
    assert '"type": "any2policy"' in (ckpt / "config.json").read_text()


def test_checkpoint_loads_and_selects_actions(trained):
    from lerobot_policy_any2policy.modeling_any2policy import Any2PolicyPolicy

    _, out, _ = trained
    policy = Any2PolicyPolicy.from_pretrained(out / "checkpoints" / "000003" / "pretrained_model").eval()
    assert policy.image_key == "observation.images.scene"
    assert set(policy.config.input_features) == {"observation.images.scene", "observation.state"}
    batch = {"observation.images.scene": torch.rand(1, 3, 32, 32), "observation.state": torch.zeros(1, 4),
             "task": ["open the drawer"]}
    policy.reset()
    a1 = policy.select_action(batch)
    a2 = policy.select_action(batch)
    assert a1.shape == (1, 3) and torch.isfinite(a1).all()
    assert not torch.allclose(a1, a2)  # the second step sees the previous action (history token)
    # the frozen tokens' statistics came from the 3 x 2 training samples and were saved with the weights
    assert int(policy.feature_stats_seen) == 6
    for enc in ("image", "text"):
        assert not torch.equal(getattr(policy.model, f"feat_{enc}_mean"), torch.zeros_like(getattr(policy.model, f"feat_{enc}_mean")))
        assert not torch.equal(getattr(policy.model, f"feat_{enc}_std"), torch.ones_like(getattr(policy.model, f"feat_{enc}_std")))
    # weights round-trip: the loaded policy predicts what a fresh forward of the same weights predicts
    policy.reset()
    torch.testing.assert_close(policy.select_action(batch), a1)


def test_token_statistics_on_resume_and_from_older_checkpoints(trained):
    """A checkpoint saved before the plugin gathered statistics was trained on raw tokens: it loads with
    nothing to gather (inputs must not switch mid-training). A resume cut short of stats_samples gathers
    again from its first batch (the sums were not saved)."""
    from lerobot_policy_any2policy.modeling_any2policy import Any2PolicyPolicy

    _, out, _ = trained
    ckpt = out / "checkpoints" / "000003" / "pretrained_model"
    policy = Any2PolicyPolicy.from_pretrained(ckpt)
    old = {k: v for k, v in policy.state_dict().items() if k != "feature_stats_seen"}
    fresh = Any2PolicyPolicy.from_pretrained(ckpt)
    fresh.feature_stats_seen.zero_()
    fresh.load_state_dict(old, strict=False)
    assert int(fresh.feature_stats_seen) == fresh.config.stats_samples

    resumed = Any2PolicyPolicy.from_pretrained(ckpt).train()  # seen = 6 of 512, no sums in memory
    dims = resumed.model.cfg.feature_dims
    tokens = {"obs.image": torch.randn(4, 81, dims["image"]), "ins.text": torch.randn(4, 1, dims["text"])}
    resumed._gather_feature_stats(tokens)
    assert int(resumed.feature_stats_seen) == 4  # started over: these 4 samples alone
    torch.testing.assert_close(resumed.model.feat_image_mean, tokens["obs.image"].mean(0))


def test_modality_sampling_reaches_the_core_config(trained):
    """`--policy.modality_sampling` is passed to the core config (saved with the checkpoint), which validates it."""
    import copy

    from lerobot_policy_any2policy.modeling_any2policy import Any2PolicyPolicy

    from any2policy.common.errors import ConfigError

    _, out, _ = trained
    ckpt = out / "checkpoints" / "000003" / "pretrained_model"
    assert '"modality_sampling": "subset"' in (ckpt / "config.json").read_text()
    policy = Any2PolicyPolicy.from_pretrained(ckpt)
    assert policy.model.cfg.modality_sampling == "subset"
    config = copy.deepcopy(policy.config)
    config.modality_sampling = "none"
    assert Any2PolicyPolicy(config).model.cfg.modality_sampling == "none"
    config.modality_sampling = "dropout"
    with pytest.raises(ConfigError, match="policy.modality_sampling"):
        Any2PolicyPolicy(config)
