"""A converted dataset trains with lerobot's own ACT (`lerobot-train`, CPU, 2 steps, offline).

ACT takes every `observation.images.*` feature as an RGB camera, so this recipe has RGB, state,
commands, text and a PointCloud2-derived point cloud + bool mask (no depth camera: a 1-channel depth
video does not fit ACT's ResNet; see docs/convert.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from _synth_convert import rig_recipe, write_rig_mcap

from any2policy.data.convert import ConvertOptions, convert
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")


def test_lerobot_train_act_runs_on_a_converted_dataset(tmp_path):
    recs = tmp_path / "recs"
    recs.mkdir()
    for i in range(2):
        write_rig_mcap(recs / f"r{i}.mcap", seconds=1.0, seed=i, points_hz=10)
    r = rig_recipe(pointcloud={"from": "/points", "num_points": 128, "voxel_size": 0.0})
    del r["streams"]["/camera/scene/depth"]
    out = tmp_path / "ds"
    s = convert(ConvertOptions(inputs=[recs], out=out, recipe=Recipe.from_dict(r), write_mcap=False,
                               write_assets=False))
    assert s.exit_code == 0 and s.episodes == 2, s.text()
    exe = Path(sys.executable).with_name("lerobot-train")
    cmd = [str(exe), "--dataset.repo_id=local/rig", f"--dataset.root={out}", "--policy.type=act",
           "--policy.device=cpu", "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false",
           "--policy.chunk_size=4", "--policy.n_action_steps=4", "--policy.dim_model=32", "--policy.n_heads=2",
           "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
           "--wandb.enable=false", "--steps=2", "--batch_size=2", "--num_workers=0", "--log_freq=1",
           "--save_checkpoint=false", f"--output_dir={tmp_path / 'train'}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, check=False)
    tail = (p.stdout + p.stderr)[-3000:]
    assert p.returncode == 0, tail
    assert "step:2" in tail.replace(" ", "") or "End of training" in tail, tail
