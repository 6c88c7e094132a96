"""The blind / instruction-blind controls: trained on the train split only, fit it, act through the protocol."""

from __future__ import annotations

import numpy as np
import pytest
from _synth_encoders import ACTION_DIM, EPISODES, STATE_DIM, H, W, make_dataset

from any2policy.eval.controls import ControlConfig, ControlPolicy, train_control

pytestmark = pytest.mark.xdist_group("eval_controls")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ctl") / "ds")


@pytest.mark.parametrize("kind", ["blind", "instruction-blind"])
def test_control_fits_train_split_and_acts(dataset, tmp_path, kind):
    out = train_control(dataset, tmp_path / kind, ControlConfig(kind=kind, steps=300, batch_size=16))
    policy = ControlPolicy(out)
    assert policy.name == kind
    assert policy.meta["frames"] == sum(n for _, n, split in EPISODES if split == "train")  # test episode unused
    assert policy.meta["final_loss"] < 0.3  # normalised MSE: 1.0 is predicting the mean
    policy.reset({"text": "ignored by construction"})
    rng = np.random.default_rng(0)
    obs = {"state": rng.normal(size=STATE_DIM).astype(np.float32),
           "images": {"observation.images.scene": rng.integers(0, 255, (H, W, 3), dtype=np.uint8)}}
    a = policy.act(obs)
    assert a.shape == (ACTION_DIM,) and np.isfinite(a).all()
    if kind == "blind":  # the blind control cannot depend on the image
        obs2 = {**obs, "images": {"observation.images.scene": np.zeros((H, W, 3), np.uint8)}}
        assert np.array_equal(a, policy.act(obs2))


def test_controls_leave_out_failed_demos_like_the_policy(dataset, tmp_path):
    import json
    import shutil

    from any2policy.eval.controls import load_state_actions

    root = tmp_path / "ds"
    shutil.copytree(dataset, root, ignore=shutil.ignore_patterns("cache"))
    eps_file = root / "meta" / "any2policy" / "episodes.json"
    eps = json.loads(eps_file.read_text())
    eps["1"]["success"] = False
    eps_file.write_text(json.dumps(eps))
    state, action = load_state_actions(root)
    assert len(state) == len(action) == EPISODES[0][1]  # train episodes 0 and 1; 1 failed
    assert len(load_state_actions(root, skip_failed=False)[0]) == EPISODES[0][1] + EPISODES[1][1]
