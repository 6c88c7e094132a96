"""AdGD (adaptive GD from the local Lipschitz constant, `optim.name: adgd`) and the trainer's sharpness probe.

- the step rule on quadratics whose Lipschitz constant is known: λ_k >= 1/(2L), L_k <= L, convergence,
  and steps past 2/L (the edge of stability) with a non-monotone loss;
- power iteration against the exact top eigenvalue of a small model's Hessian;
- the trainer: resume with AdGD equals an uninterrupted run bit for bit, the probe leaves training unchanged,
  its logged values are the Hessian's, and the config checks.
"""

from __future__ import annotations

import argparse
import copy
import csv
import itertools
import math

import _toy_training as _toy
import pytest
import torch
from _toy_training import mse_update
from torch import nn
from torch.func import functional_call

from any2policy.common.errors import ConfigError
from any2policy.train import OfflineData, OptimConfig, TrainConfig, Trainer, config_hash, to_dict
from any2policy.train.adgd import AdGD
from any2policy.train.optim import build_optimizer
from any2policy.train.sharpness import hvp_fn, sharpness, top_eigenvalue

torch.set_num_threads(1)  # tiny tensors: threads only add contention on the shared 2-core runner


# ---------------------------------------------------------------------------------------------------
# the step rule on quadratics


def run_quadratic(eig: torch.Tensor, steps: int, **kw) -> tuple[torch.Tensor, list[float], list[float], list[float]]:
    """AdGD on f(x) = ½ Σ eig_i x_i² from a fixed x0: (x_final, step sizes, Lipschitz estimates, losses)."""
    x = nn.Parameter(torch.randn(len(eig), dtype=torch.float64, generator=torch.Generator().manual_seed(0)))
    opt = AdGD([x], **kw)
    lams, lips, losses = [], [], []
    for _ in range(steps):
        loss = 0.5 * (eig * x * x).sum()
        losses.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
        lams.append(opt.last_step_size)
        lips.append(opt.last_lipschitz)
    return x.detach(), lams, lips, losses


def test_step_rule_on_a_quadratic_with_known_lipschitz_constant():
    L, mu = 10.0, 0.1
    eig = torch.linspace(mu, L, 20, dtype=torch.float64)
    x, lams, lips, losses = run_quadratic(eig, 400, lr0=1e-6)
    assert lams[0] == 1e-6  # the initial step
    # The estimate ‖AΔx‖/‖Δx‖ never exceeds L, so no step after the first is below 1/(2L) (MM20, Lemma 1).
    assert all(0 < lip <= L * (1 + 1e-12) for lip in lips[1:])
    assert min(lams[1:]) >= 1 / (2 * L) * (1 - 1e-12)
    assert losses[-1] < 1e-9 * losses[0] and float(x.abs().max()) < 1e-4  # the iterate converges
    # ...and it gets there with steps GD could not take for long: λL > 2, the loss rising on the way
    assert max(lam * L for lam in lams) > 2
    assert any(b > a for a, b in itertools.pairwise(losses))


def test_one_dimensional_quadratic_estimates_its_curvature_exactly():
    _, lams, lips, _ = run_quadratic(torch.tensor([4.0], dtype=torch.float64), 5)
    assert lips[1] == pytest.approx(4.0, rel=1e-12)
    assert lams[1] == pytest.approx(1 / 8, rel=1e-12)  # 1 / (2 L): θ_0 = inf leaves only the estimate


def test_cap_floor_and_zero_gradient_safeguards():
    eig = torch.linspace(0.1, 10.0, 8, dtype=torch.float64)
    _, lams, _, _ = run_quadratic(eig, 100, lr=0.05)
    assert max(lams) <= 0.05 and max(lams) == 0.05  # the cap binds
    _, lams, _, _ = run_quadratic(eig, 50, lr=0.05, floor=0.5)
    assert min(lams[1:]) >= 0.025
    # At a stationary point Δg = 0 and then Δx = 0: no curvature information, the step must stay usable.
    x = nn.Parameter(torch.zeros(3, dtype=torch.float64))
    opt = AdGD([x], lr=1.0, lr0=1e-3)
    for k in range(5):
        opt.zero_grad()
        loss = ((x - (1.0 if k >= 3 else 0.0)) ** 2).sum()  # the target moves after three flat steps
        loss.backward()
        opt.step()
        assert 0 < opt.last_step_size <= 1.0 and math.isfinite(opt.last_step_size)
    assert float(x.detach().abs().sum()) > 0  # it moved once there was a gradient


def test_state_dict_round_trip_continues_identically():
    torch.manual_seed(0)
    a = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1))
    b = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1))
    b.load_state_dict(a.state_dict())
    data = torch.randn(32, 3, generator=torch.Generator().manual_seed(1))
    target = data.sum(1, keepdim=True).sin()
    opt_a = build_optimizer(a, OptimConfig(name="adgd", lr=1.0, weight_decay=1e-3))

    def step(model, opt):
        opt.zero_grad()
        (model(data) - target).pow(2).mean().backward()
        opt.step()

    for _ in range(6):
        step(a, opt_a)
    b.load_state_dict(a.state_dict())
    opt_b = build_optimizer(b, OptimConfig(name="adgd", lr=1.0, weight_decay=1e-3))
    # a copy, as a checkpoint file gives: torch's load_state_dict keeps the very tensors it is handed
    opt_b.load_state_dict(copy.deepcopy(opt_a.state_dict()))
    for _ in range(6):
        step(a, opt_a)
        step(b, opt_b)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert opt_a.last_step_size == opt_b.last_step_size > 0


# ---------------------------------------------------------------------------------------------------
# power iteration against the exact Hessian


def exact_hessian(model: nn.Module, loss_of) -> torch.Tensor:
    """[P, P] Hessian of loss_of(model with flat parameters) by torch.autograd.functional.hessian."""
    names = [n for n, _ in model.named_parameters()]
    shapes = [p.shape for _, p in model.named_parameters()]
    flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()])

    def f(v):
        parts, i = {}, 0
        for n, s in zip(names, shapes):
            parts[n] = v[i:i + s.numel()].view(s)
            i += s.numel()
        return loss_of(lambda x: functional_call(model, parts, (x,)))

    return torch.autograd.functional.hessian(f, flat)


def test_power_iteration_matches_the_exact_top_eigenvalue():
    torch.manual_seed(3)
    model = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 1)).double()
    x = torch.randn(24, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    y = torch.randn(24, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    loss_of = lambda net: (net(x) - y).pow(2).mean()
    top = float(torch.linalg.eigvalsh(exact_hessian(model, loss_of)).max())
    est, used = sharpness(lambda: loss_of(model), list(model.parameters()), iters=1000, tol=1e-12)
    assert est == pytest.approx(top, rel=1e-6) and used <= 2000
    # the trainer's budget: a few products give the top eigenvalue to a few per cent
    est20, used20 = sharpness(lambda: loss_of(model), list(model.parameters()), iters=20)
    assert est20 == pytest.approx(top, rel=0.05) and used20 <= 40


def test_a_dominant_negative_eigenvalue_is_not_the_sharpness():
    x = nn.Parameter(torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64))
    d = torch.tensor([-5.0, 1.0, 2.0], dtype=torch.float64)  # |−5| dominates; the top eigenvalue is 2
    hvp = hvp_fn(0.5 * (d * x * x).sum(), [x])
    est, used = top_eigenvalue(hvp, [x], iters=200, tol=1e-12, generator=torch.Generator().manual_seed(0))
    assert est == pytest.approx(2.0, rel=1e-6) and used > 1


# ---------------------------------------------------------------------------------------------------
# the trainer


def Toy():
    return _toy.Toy(squash=True)


def make_model():
    return _toy.make_model(nn.Tanh)


def cfg(**kw):
    base = dict(steps=30, batch_size=8, log_every=1, ckpt_every=5, keep_last=2, progress=False, device="cpu",
                sharpness_every=5, sharpness_iters=8,
                optim=OptimConfig(name="adgd", lr=0.5, schedule="cosine", warmup_frac=0.1, grad_clip=1.0))
    base.update(kw)
    return TrainConfig(**base)


def run(run_dir, c, *, resume=False, callbacks=None):
    model = make_model()
    t = Trainer(run_dir, c, modules={"policy": model}, update=mse_update(model),
                data=OfflineData(Toy(), c.batch_size, seed=c.seed), resume=resume, callbacks=callbacks)
    t.fit()
    return t


def rows(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


class StopAt:
    def __init__(self, step):
        self.step = step

    def after_step(self, trainer, step, metrics):
        if step == self.step:
            raise KeyboardInterrupt


def test_resume_with_adgd_equals_an_uninterrupted_run(tmp_path):
    full = run(tmp_path / "full", cfg())
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "cut", cfg(), callbacks=[StopAt(17)])  # last checkpoint at 15
    resumed = run(tmp_path / "cut", cfg(), resume=True)
    a, b = rows(tmp_path / "full"), rows(tmp_path / "cut")
    assert [r["step"] for r in b] == [str(s) for s in range(1, 31)]
    keys = ("loss", "step_size", "sharpness", "lr_x_sharpness", "grad_norm")
    assert [[r[k] for k in keys] for r in a] == [[r[k] for k in keys] for r in b]
    pa, pb = full.modules["policy"].state_dict(), resumed.modules["policy"].state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)  # bit-identical weights
    assert float(a[-1]["loss"]) < float(a[0]["loss"]) / 2  # and it learned
    steps = [float(r["step_size"]) for r in a]
    assert len(set(steps)) > 5 and all(0 < s <= 0.5 for s in steps)  # adaptive, under the (scheduled) cap
    assert "adgd, step cap 0.5" in (tmp_path / "cut" / "README.md").read_text()


def test_sharpness_probe_changes_nothing_and_is_logged(tmp_path):
    adam = OptimConfig.preset("sim", lr=5e-2)
    off = run(tmp_path / "off", cfg(optim=adam, sharpness_every=0))
    on = run(tmp_path / "on", cfg(optim=adam))
    a, b = rows(tmp_path / "off"), rows(tmp_path / "on")
    assert [r["loss"] for r in a] == [r["loss"] for r in b]  # same dropout draws, same weights
    po, pn = off.modules["policy"].state_dict(), on.modules["policy"].state_dict()
    assert all(torch.equal(po[k], pn[k]) for k in po)
    probed = [r for r in b if r.get("sharpness")]
    assert [int(r["step"]) for r in probed] == [5, 10, 15, 20, 25, 30]
    assert not any(r.get("sharpness") for r in b if int(r["step"]) % 5)
    for r in probed:
        s, eta = float(r["sharpness"]), float(r["step_size"])
        assert s > 0 and eta > 0 and float(r["lr_x_sharpness"]) == pytest.approx(eta * s, rel=1e-12)
        assert 1 <= float(r["sharpness_hvps"]) <= 16
    assert "sharpness" not in a[0]  # off: no columns
    events = b"".join(p.read_bytes() for p in (tmp_path / "on" / "tb").iterdir())
    assert b"lr_x_sharpness" in events and b"sharpness" in events
    assert (tmp_path / "on" / "curves.png").is_file()


def test_trainer_probe_is_the_hessian_of_the_eval_mode_loss_on_the_step0_batch(tmp_path):
    c = cfg(steps=10, sharpness_every=5, sharpness_iters=20, optim=OptimConfig(name="sgd", lr=0.05, schedule="constant",
                                                                                warmup_frac=0.0, grad_clip=0.0))
    t = run(tmp_path / "r", c)
    r = [row for row in rows(tmp_path / "r") if row.get("sharpness")]
    assert [float(row["step_size"]) for row in r] == [0.05, 0.05]  # GD's step is its lr
    model = t.modules["policy"]
    batch = OfflineData(Toy(), 8, seed=0).probe_batch()
    model.eval()  # dropout off: the one function every product of the probe sees
    top = float(torch.linalg.eigvalsh(exact_hessian(
        model, lambda net: (net(batch["x"]).squeeze(-1) - batch["y"]).pow(2).mean())).max())
    model.train()
    name, probed = t.probe_sharpness(10)
    # a Rayleigh quotient: from below, stopped at a 1e-3 relative change within the 20-product budget
    assert name == "main" and probed["sharpness"] == pytest.approx(top, rel=1e-2)
    assert probed["sharpness"] <= top * (1 + 1e-5)
    assert model.training  # the probe put the training mode back


def test_config_checks_and_unchanged_hashes(tmp_path):
    with pytest.raises(ConfigError, match="multiple of train.log_every"):
        TrainConfig(log_every=10, sharpness_every=15)
    with pytest.raises(ConfigError, match="adamw, adam, adgd, sgd"):
        OptimConfig(name="lion")
    with pytest.raises(ConfigError, match="adgd_floor"):
        OptimConfig(name="adgd", adgd_floor=2.0)

    class Online:  # a data source without a fixed probe batch
        def batches(self, start_step):
            while True:
                yield {}

    with pytest.raises(ConfigError, match="probe batch"):
        Trainer(tmp_path / "x", cfg(), modules={"m": nn.Linear(1, 1)}, update=lambda b, c: {}, data=Online())
    # Runs saved before these options existed had none of their keys: their hash must not move.
    for optim in (OptimConfig.preset("sim"), OptimConfig.preset("paper")):
        new = TrainConfig(optim=optim, sharpness_every=10)
        old = to_dict(new)
        for k in ("sharpness_every", "sharpness_iters"):
            del old[k]
        for k in ("adgd_lr0", "adgd_floor", "adgd_same_batch"):
            del old["optim"][k]
        assert config_hash(old) == config_hash(new)
    base = TrainConfig(optim=OptimConfig(name="adgd"))
    assert config_hash(base) != config_hash(TrainConfig(optim=OptimConfig(name="adgd", adgd_floor=0.1)))
    assert config_hash(base) == config_hash(TrainConfig(optim=OptimConfig(name="adgd"), sharpness_every=10))


def test_train_cli_selects_adgd_and_the_probe(tmp_path):
    from any2policy.train.commands import add_arguments, build_config

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--dataset", str(tmp_path), "--out", str(tmp_path / "run"), "--optim", "adgd", "--lr", "0.1",
                         "--log-every", "10", "--sharpness-every", "50"])
    t = build_config(args).train
    assert (t.optim.name, t.optim.lr, t.sharpness_every, t.optim.adgd_same_batch) == ("adgd", 0.1, 50, True)


def test_bc_update_on_the_policy_is_probed_and_stepped(tmp_path):
    """The policy's fused attention has no double backward: the probe must switch to the math kernel."""
    from _synth_policy import synth_batch, tiny_config

    from any2policy.objectives.bc import bc_update
    from any2policy.policy.modeling_any2policy import Any2Policy

    pcfg = tiny_config(dropout=0.1)
    batch = synth_batch(8, pcfg)

    class Samples(torch.utils.data.Dataset):
        def __len__(self):
            return 8

        def __getitem__(self, i):
            return {k: v[i] for k, v in batch.items()}

    torch.manual_seed(0)
    model = Any2Policy(pcfg)
    c = cfg(steps=4, batch_size=4, log_every=2, ckpt_every=4, sharpness_every=2, sharpness_iters=3,
            optim=OptimConfig(name="adgd", lr=0.1, schedule="constant", warmup_frac=0.0, grad_clip=1.0))
    Trainer(tmp_path / "bc", c, modules={"policy": model}, update=bc_update(model), data=OfflineData(Samples(), 4)).fit()
    r = rows(tmp_path / "bc")
    assert [row["step"] for row in r] == ["2", "4"]
    assert all(math.isfinite(float(row["sharpness"])) and float(row["step_size"]) > 0 for row in r)


def test_same_batch_differences_keep_the_minibatch_step_alive(tmp_path):
    """Consecutive minibatch gradients differ by their sampling noise: the published difference then
    collapses the step; the same-batch one (this batch's gradient at the previous iterate) does not."""
    adgd = dict(name="adgd", lr=1.0, schedule="constant", warmup_frac=0.0, grad_clip=0.0)
    c = dict(steps=12, sharpness_every=0)
    run(tmp_path / "published", cfg(optim=OptimConfig(**adgd, adgd_same_batch=False), **c))
    run(tmp_path / "same", cfg(optim=OptimConfig(**adgd), **c))
    published = [float(r["step_size"]) for r in rows(tmp_path / "published")]
    same = [float(r["step_size"]) for r in rows(tmp_path / "same")]
    assert published[-1] < 1e-6  # measured: 1e-4 -> 5e-8 in 12 steps
    assert min(same[1:]) > 1e-2  # measured: >= 0.02


def test_same_batch_reference_equals_the_previous_gradient_on_a_full_batch(tmp_path):
    """One batch, no dropout: ∇f(x_{k-1}) recomputed by the dry run is the previous step's gradient, so both
    rules take the same steps (and the dry run put the weights back where it found them)."""

    def run_full(run_dir, same_batch):
        torch.manual_seed(0)
        model = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 1))
        # adgd_lr0 1e-2: the epoch's shuffle reorders the batch's sum, and the first difference of two
        # gradients λ_0·L apart must stand well above that float32 rounding
        c = cfg(steps=15, batch_size=40, sharpness_every=0, optim=OptimConfig(
            name="adgd", lr=5.0, schedule="constant", warmup_frac=0.0, grad_clip=0.0, adgd_same_batch=same_batch,
            adgd_lr0=1e-2))
        Trainer(run_dir, c, modules={"policy": model}, update=mse_update(model), data=OfflineData(Toy(), 40)).fit()
        return model, [float(r["step_size"]) for r in rows(run_dir)]

    m0, s0 = run_full(tmp_path / "a", False)
    m1, s1 = run_full(tmp_path / "b", True)
    assert s0 == pytest.approx(s1, rel=1e-5) and len(set(s0)) > 3
    assert all(torch.allclose(p, q, rtol=1e-5, atol=1e-7) for p, q in zip(m0.parameters(), m1.parameters()))
