"""The shared trainer on a toy regression: resume equals an uninterrupted run, NaN guard, config checks."""

from __future__ import annotations

import csv
import math

import pytest
import torch
from _toy_training import Toy, make_model, mse_update

from any2policy.common.errors import ConfigError
from any2policy.train import OfflineData, OptimConfig, TrainConfig, Trainer, TrainingDiverged
from any2policy.train.checkpoint import read_checkpoint
from any2policy.train.optim import lr_factor

torch.set_num_threads(1)  # tiny tensors: threads only add contention on the shared 2-core runner


def cfg(**kw):
    base = dict(steps=30, batch_size=8, log_every=1, ckpt_every=5, keep_last=2, progress=False, device="cpu",
                optim=OptimConfig.preset("sim", lr=5e-2))
    base.update(kw)
    return TrainConfig(**base)


def run(run_dir, c, *, resume=False, callbacks=None):
    model = make_model()
    t = Trainer(run_dir, c, modules={"policy": model}, update=mse_update(model),
                data=OfflineData(Toy(), c.batch_size, seed=c.seed), resume=resume, callbacks=callbacks)
    t.fit()
    return t


def losses(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


class StopAt:
    def __init__(self, step):
        self.step = step

    def after_step(self, trainer, step, metrics):
        if step == self.step:
            raise KeyboardInterrupt


def test_resume_reproduces_uninterrupted_run(tmp_path):
    full = run(tmp_path / "full", cfg())
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "cut", cfg(), callbacks=[StopAt(17)])  # last checkpoint at 15, rows up to 16 logged
    resumed = run(tmp_path / "cut", cfg(), resume=True)
    a, b = losses(tmp_path / "full"), losses(tmp_path / "cut")
    assert [s for s, _ in b] == list(range(1, 31))  # rows logged after step 15 by the killed run were dropped
    assert a == b  # bit-identical continuation
    assert a[-1][1] < a[0][1] / 2  # and it actually learned
    assert resumed.state.step == full.state.step == 30
    # keep_last=2 and the run dir holds the card, curves and TensorBoard events
    assert [p.name for p in resumed.ckpt.all()] == ["step_00000025.safetensors", "step_00000030.safetensors"]
    for name in ("README.md", "curves.png", "config.yaml"):
        assert (tmp_path / "cut" / name).is_file()
    assert any((tmp_path / "cut" / "tb").iterdir())
    card = (tmp_path / "cut" / "README.md").read_text()
    assert "Steps: 30" in card and "adam, lr 0.05" in card


def test_checkpoint_from_another_config_is_a_clear_error(tmp_path):
    run(tmp_path / "r", cfg(steps=5))
    with pytest.raises(ConfigError, match="different config"):
        run(tmp_path / "r", cfg(steps=10, optim=OptimConfig.preset("sim", lr=5e-3)), resume=True)
    # `steps` is not part of the hash: extending a finished run is allowed
    t = run(tmp_path / "r", cfg(steps=8), resume=True)
    assert t.state.step == 8


def test_checkpoint_is_plain_safetensors_with_everything(tmp_path):
    t = run(tmp_path / "r", cfg(steps=5))
    tensors, meta = read_checkpoint(t.ckpt.latest())
    assert {"rng/torch", "rng/numpy"} <= set(tensors)
    assert any(k.startswith("module/policy/") for k in tensors)
    assert any(k.startswith("optim/main/") for k in tensors)
    assert meta["state"]["step"] == 5 and meta["sched"]["main"]["last_epoch"] == 5
    (tmp_path / "bad.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a readable"):
        read_checkpoint(tmp_path / "bad.safetensors")


def test_nonfinite_guard_skips_counts_and_stops(tmp_path):
    model = make_model()

    def update(batch, ctx):
        loss = (model(batch["x"]).squeeze(-1) - batch["y"]).pow(2).mean()
        if ctx.step in (2, 3):
            loss = loss * float("nan")
        before = [p.detach().clone() for p in model.parameters()]
        applied = ctx.optimize(loss)
        if not applied:  # a skipped step leaves the weights untouched
            assert all(torch.equal(a, p) for a, p in zip(before, model.parameters()))
        return {"loss": loss.detach()}

    c = cfg(steps=6)
    t = Trainer(tmp_path / "r", c, modules={"policy": model}, update=update, data=OfflineData(Toy(), 8))
    st = t.fit()
    assert st.nonfinite_steps == 2 and st.step == 6
    assert all(math.isfinite(p.sum().item()) for p in model.parameters())

    def always_nan(batch, ctx):
        loss = model(batch["x"]).sum() * float("inf")
        ctx.optimize(loss)
        return {"loss": loss.detach()}

    t = Trainer(tmp_path / "r2", cfg(steps=50, max_nonfinite_steps=3), modules={"policy": model},
                update=always_nan, data=OfflineData(Toy(), 8))
    with pytest.raises(TrainingDiverged, match="4 steps had a NaN/inf"):
        t.fit()


def test_schedules_follow_the_paper():
    paper, sim = OptimConfig.preset("paper"), OptimConfig.preset("sim")
    assert (paper.name, paper.lr, paper.weight_decay, paper.schedule, paper.grad_clip) == ("adamw", 3e-5, 1e-6, "linear", 1.0)
    assert (sim.name, sim.lr, sim.schedule) == ("adam", 1e-3, "cosine")
    total = 1000  # warm-up = 20 steps
    assert lr_factor(0, total, paper) == pytest.approx(1 / 20)
    assert lr_factor(19, total, paper) == pytest.approx(1.0)
    assert lr_factor(20 + 490, total, paper) == pytest.approx(0.5)
    assert lr_factor(20 + 490, total, sim) == pytest.approx(0.5)
    assert lr_factor(999, total, sim) == pytest.approx(0.0, abs=1e-4)
    with pytest.raises(ConfigError, match="optim.schedule"):
        OptimConfig(schedule="step")


def test_offline_data_rejects_tiny_dataset():
    with pytest.raises(ConfigError, match="fewer than train.batch_size"):
        OfflineData(Toy(4), 8)


def test_a_batch_larger_than_the_dataset_becomes_the_whole_dataset():
    from any2policy.train.trainer import batch_for

    assert batch_for(100, 64) == 64 and batch_for(5, 64) == 5 and batch_for(5, 64, world=2) == 4
    assert len(list(OfflineData(Toy(5), batch_for(5, 8)).batches(0).__next__()["x"])) == 5
    with pytest.raises(ConfigError, match="1 training samples, fewer than the 2 processes"):
        batch_for(1, 64, world=2)


def test_model_card_skips_metrics_a_step_did_not_log(tmp_path):
    """RL runs log evaluation returns only every few steps: blank CSV cells must not break the card."""
    t = run(tmp_path / "r", cfg(steps=4))
    t.final_metrics = lambda: {"step": "4", "loss": "0.5", "eval_return": ""}
    card = t.write_card().read_text()
    assert "| loss | 0.5 |" in card and "eval_return" not in card
