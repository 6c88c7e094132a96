"""The one training loop, shared by behaviour cloning and online RL.

    trainer = Trainer(run_dir, train_cfg, modules={"policy": model}, update=bc_update, data=OfflineData(ds, ...),
                      run_config=full_config, card=card_fields)
    trainer.fit()

The caller supplies *what* to optimise — an update function ``update(batch, ctx) -> metrics`` that
computes its loss(es) and calls ``ctx.optimize(loss, "name")`` once per optimiser, in its own order
(BC: one call; SAC: critic -> actor -> alpha) — and *where the data comes from* — a
:class:`DataSource` whose ``batches(start_step)`` yields one batch per step (an offline DataLoader, or
an online collector that steps environments). The trainer owns everything else: devices and
data-parallel processes, the NaN/inf guard, gradient clipping, the LR schedule, checkpoint/resume,
logging and the model card.

Data parallel: launched by ``torchrun --nproc_per_node N`` the trainer joins the process group
(gloo on CPU, nccl on GPU) and ``ctx.optimize`` averages gradients over processes before clipping, so
every objective is data-parallel without wrapping models in DDP; each process reads its slice of the
global batch. Only rank 0 writes files.
"""

from __future__ import annotations

import math
import os
import random
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from any2policy.common.errors import Any2PolicyError, ConfigError
from any2policy.common.io import card_template
from any2policy.common.log import get_logger
from any2policy.train.adgd import AdGD
from any2policy.train.checkpoint import CheckpointDir, TrainState, load_checkpoint, save_checkpoint
from any2policy.train.config import TrainConfig, config_differences, config_hash, load_yaml, save_yaml
from any2policy.train.logger import RunLogger, render_card
from any2policy.train.optim import build_optimizer, build_scheduler
from any2policy.train.sharpness import hvp_fn, probe_mode, step_size, top_eigenvalue

log = get_logger(__name__)

CARD_TEMPLATE = card_template("model_card.md")


class TrainingDiverged(Any2PolicyError):
    """Too many steps had a NaN/inf loss or gradient; the last good checkpoint is kept."""


# ---------------------------------------------------------------------------------------------------
# processes and devices


@dataclass(frozen=True)
class Dist:
    """Where this process sits in a data-parallel job (world 1 when not launched by torchrun)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = "auto") -> Dist:
    """Join the torchrun process group if WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        use_cuda = device != "cpu" and torch.cuda.is_available()
        if use_cuda:
            torch.cuda.set_device(local)
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return Dist(rank, world, local)


def resolve_device(name: str, d: Dist) -> torch.device:
    if name == "auto":
        return torch.device(f"cuda:{d.local_rank}" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor of a (nested) batch; non-tensors pass through."""
    if torch.is_tensor(batch):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# ---------------------------------------------------------------------------------------------------
# data sources


@runtime_checkable
class DataSource(Protocol):
    """One batch per step. `batches(start_step)` must yield the same batches from `start_step` on as an
    uninterrupted run did (resume). Optional `state_dict() / load_state_dict(d)` are checkpointed
    (tensors/arrays and JSON values), e.g. a replay buffer and its environment state."""

    def batches(self, start_step: int) -> Iterator[Any]: ...


def batch_for(n_samples: int, batch_size: int, world: int = 1, *, where: str = "the dataset") -> int:
    """The global batch to train with: `batch_size`, or, for a dataset smaller than that, the whole dataset
    as one batch (rounded down to a multiple of the `world` processes), with a warning naming both.

    LeRobot trains such a dataset on a smaller batch (its loader's last partial batch); refusing made a
    one-episode conversion untrainable without a rerun."""
    if n_samples >= batch_size:
        return batch_size
    whole = n_samples - n_samples % world
    if whole < 1:
        raise ConfigError(f"{where} has {n_samples} training samples, fewer than the {world} processes")
    log.warning("%s has %d training samples, fewer than train.batch_size %d: training on all of them as one "
                "batch of %d", where, n_samples, batch_size, whole)
    return whole


class OfflineData:
    """A map-style dataset read in seeded epochs: epoch e is the permutation of torch.Generator(seed + e).

    The global batch of step k is a fixed slice of that permutation, and process r of W takes the r-th
    of W equal parts, so (a) resuming at step k re-creates the exact batches, and (b) W processes see
    exactly the samples one process would see with the same global batch.
    """

    def __init__(self, dataset: torch.utils.data.Dataset, batch_size: int, *, seed: int = 0, dist_: Dist = Dist(),
                 num_workers: int = 0, collate_fn: Callable | None = None):
        if batch_size % dist_.world:
            raise ConfigError(f"train.batch_size {batch_size} is not divisible by the {dist_.world} processes")
        self.dataset, self.batch_size, self.seed, self.dist = dataset, batch_size, seed, dist_
        self.num_workers, self.collate_fn = num_workers, collate_fn
        self.steps_per_epoch = len(dataset) // batch_size
        if self.steps_per_epoch == 0:
            raise ConfigError(f"the dataset has {len(dataset)} training samples, fewer than train.batch_size "
                              f"{batch_size}: lower --batch-size")

    def _epoch_batches(self, epoch: int, first: int) -> list[list[int]]:
        """This process's index lists for steps `first..` of `epoch`."""
        local = self.batch_size // self.dist.world
        perm = torch.randperm(len(self.dataset), generator=torch.Generator().manual_seed(self.seed + epoch))
        out = []
        for k in range(first, self.steps_per_epoch):
            glob = perm[k * self.batch_size:(k + 1) * self.batch_size]
            out.append(glob[self.dist.rank * local:(self.dist.rank + 1) * local].tolist())
        return out

    def probe_batch(self) -> Any:
        """This process's part of step 0's global batch: the fixed batch the sharpness probe reads
        (the same in a resumed run; built without touching the epoch iterator or any global RNG)."""
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(0)
        items = [self.dataset[i] for i in self._epoch_batches(0, 0)[0]]
        return (self.collate_fn or torch.utils.data.default_collate)(items)

    def batches(self, start_step: int) -> Iterator[Any]:
        epoch, first = divmod(start_step, self.steps_per_epoch)
        while True:
            if hasattr(self.dataset, "set_epoch"):  # e.g. a fresh instruction paraphrase draw per epoch
                self.dataset.set_epoch(epoch)
            # A new loader per epoch so worker processes see the epoch, and an own generator: a DataLoader
            # otherwise draws its worker seed from the *global* torch RNG when its iterator is created,
            # which would make a resumed run diverge from an uninterrupted one.
            loader = torch.utils.data.DataLoader(
                self.dataset, batch_sampler=self._epoch_batches(epoch, first), num_workers=self.num_workers,
                collate_fn=self.collate_fn, generator=torch.Generator().manual_seed(self.seed + epoch))
            yield from loader
            epoch, first = epoch + 1, 0


# ---------------------------------------------------------------------------------------------------
# one step


class StepContext:
    """What an update function sees: the step index and `optimize(loss, name)`."""

    def __init__(self, trainer: Trainer, step: int):
        self.trainer, self.step = trainer, step
        self.nonfinite = False  # set when any loss/gradient of this step was NaN/inf (the update was skipped)
        self.grad_norms: dict[str, float] = {}
        self.measure_step = False  # sharpness-probe steps: record each optimiser's scalar step (step_size)
        self.step_sizes: dict[str, float] = {}

    @property
    def device(self) -> torch.device:
        return self.trainer.device

    def optimize(self, loss: torch.Tensor, name: str = "main", *, retain_graph: bool = False) -> bool:
        """backward -> average grads over processes -> NaN/inf check -> clip -> optimiser step.

        Returns False (and leaves the parameters untouched) when the loss or a gradient is not finite.
        """
        t = self.trainer
        opt = t.optimizers[name]
        opt.zero_grad(set_to_none=False)
        bad = not bool(torch.isfinite(loss.detach()).all())
        if not bad:
            loss.backward(retain_graph=retain_graph)
        params = [p for g in opt.param_groups for p in g["params"] if p.requires_grad]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        if t.dist.world > 1:  # one coalesced all-reduce; the bad flag rides along so all ranks agree
            flat = torch.cat([p.grad.reshape(-1) for p in params] + [torch.tensor([float(bad)], device=t.device)])
            dist.all_reduce(flat)
            bad = bool(flat[-1] > 0)
            flat = flat[:-1] / t.dist.world
            offset = 0
            for p in params:
                n = p.numel()
                p.grad.copy_(flat[offset:offset + n].view_as(p))
                offset += n
        clip = t.grad_clip.get(name, t.cfg.optim.grad_clip)
        # without clipping only the norm is needed (clip_grad_norm_ would still multiply every gradient by 1)
        norm = torch.nn.utils.clip_grad_norm_(params, clip) if clip > 0 else \
            torch.nn.utils.get_total_norm([p.grad for p in params])
        bad = bad or not bool(torch.isfinite(norm))
        self.grad_norms[name] = float(norm)
        if bad:
            opt.zero_grad(set_to_none=False)
            self.nonfinite = True
            return False
        before = [p.detach().clone() for p in params] if self.measure_step else None
        opt.step()
        if before is not None:
            self.step_sizes[name] = step_size(opt, before, [p.detach() for p in params], [p.grad for p in params])
        return True


class ProbeContext(StepContext):
    """The context of the sharpness probe's dry run of the update: ``optimize`` records the first loss
    (and its optimiser's name) and returns False, as for a skipped step, so an update that gates its side
    effects on that return value (EMA targets after a step, as ``bc_update`` does) changes nothing."""

    def __init__(self, trainer: Trainer, step: int):
        super().__init__(trainer, step)
        self.loss: torch.Tensor | None = None
        self.name: str | None = None

    def optimize(self, loss: torch.Tensor, name: str = "main", *, retain_graph: bool = False) -> bool:
        if self.loss is None:
            self.loss, self.name = loss, name
        return False


UpdateFn = Callable[[Any, StepContext], Mapping[str, Any]]


class Callback(Protocol):
    """Optional hooks; implement any subset. `after_step` may return extra metrics to log."""

    def after_step(self, trainer: Trainer, step: int, metrics: dict) -> Mapping[str, float] | None: ...
    def on_checkpoint(self, trainer: Trainer, step: int) -> None: ...
    def on_end(self, trainer: Trainer) -> None: ...


# ---------------------------------------------------------------------------------------------------
# the loop


class Trainer:
    """Owns stepping, the NaN guard, clipping, schedules, checkpoints, logs and the card of one run.

    Args:
      run_dir: the run folder (config.yaml, metrics.csv, tb/, curves.png, checkpoints/, README.md).
      cfg: the loop's :class:`TrainConfig`.
      modules: every module whose weights are trained or tracked (targets, EMA copies, normalisers).
      update: ``update(batch, ctx) -> {metric: value}``; call ``ctx.optimize(loss, name)`` per optimiser.
      data: a :class:`DataSource`.
      optimizers: name -> optimiser; default one ``"main"`` over all ``modules`` built from ``cfg.optim``.
      schedulers: name -> LR scheduler; default one per optimiser from ``cfg.optim`` over ``cfg.steps``.
      grad_clip: per-optimiser clip overriding ``cfg.optim.grad_clip``.
      run_config: the whole run's config (dataclass or dict), saved as config.yaml and hashed into
        checkpoints; defaults to ``cfg``.
      card: fields for the model card template (architecture, encoders, dataset, modalities, ...).
      callbacks: objects with optional ``after_step`` / ``on_checkpoint`` / ``on_end``.
      resume: continue from the newest checkpoint in ``run_dir`` (none found = fresh start).
    """

    def __init__(self, run_dir: str | Path, cfg: TrainConfig, *, modules: Mapping[str, nn.Module], update: UpdateFn,
                 data: DataSource, optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
                 schedulers: Mapping[str, Any] | None = None, grad_clip: Mapping[str, float] | None = None,
                 run_config: Any = None, card: Mapping[str, Any] | None = None,
                 callbacks: list[Any] | None = None, resume: bool = False, dist_: Dist | None = None):
        self.run_dir, self.cfg = Path(run_dir), cfg
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.dist = dist_ or init_distributed(cfg.device)
        self.device = resolve_device(cfg.device, self.dist)
        self.modules = {k: m.to(self.device) for k, m in modules.items()}
        self.update, self.data = update, data
        self.optimizers = dict(optimizers) if optimizers is not None else {
            "main": build_optimizer([p for m in self.modules.values() for p in m.parameters()], cfg.optim)}
        self.schedulers = dict(schedulers) if schedulers is not None else {
            k: build_scheduler(o, cfg.optim, cfg.steps) for k, o in self.optimizers.items()}
        self.grad_clip = dict(grad_clip or {})
        self.run_config = run_config if run_config is not None else cfg
        self.config_hash = config_hash(self.run_config)
        self.card = dict(card or {})
        self.callbacks = list(callbacks or [])
        if cfg.sharpness_every and not hasattr(data, "probe_batch"):
            raise ConfigError(f"train.sharpness_every needs a data source with a fixed probe batch (`probe_batch()`, "
                              f"as OfflineData has); {type(data).__name__} has none: set it to 0")
        self._probe_batch: Any = None
        self._same_batch = any(isinstance(o, AdGD) and o.same_batch for o in self.optimizers.values())
        self.ckpt = CheckpointDir(self.run_dir, cfg.keep_last)
        self.state = TrainState()
        if resume and (latest := self.ckpt.latest()) is not None:
            self._restore(latest)
        elif resume:
            log.info("no checkpoint in %s: starting from step 0", self.ckpt.dir)
        if self.dist.main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            save_yaml(self.run_dir / "config.yaml", self.run_config)
        self.logger = RunLogger(self.run_dir, total_steps=cfg.steps, start_step=self.state.step,
                                enabled=self.dist.main, show_progress=cfg.progress)

    # -- checkpoints --------------------------------------------------------------------------------
    def _restore(self, path: Path) -> None:
        try:
            self.state, extra = load_checkpoint(path, config_hash=self.config_hash, modules=self.modules,
                                                optimizers=self.optimizers, schedulers=self.schedulers)
        except ConfigError as e:
            saved = self.run_dir / "config.yaml"  # the run's config as it was saved: say what changed
            if not saved.is_file() or not (diff := config_differences(load_yaml(saved), self.run_config)):
                raise
            raise ConfigError(f"{e}; differs from {saved}: {'; '.join(diff[:8])}") from None
        if hasattr(self.data, "load_state_dict"):
            self.data.load_state_dict({k[5:]: v for k, v in extra.items() if k.startswith("data.")})
        log.info("resumed %s at step %d", path, self.state.step)

    def save(self) -> Path | None:
        extra = {}
        if hasattr(self.data, "state_dict"):
            extra = {f"data.{k}": v for k, v in self.data.state_dict().items()}
        if not self.dist.main:
            return None
        path = save_checkpoint(self.ckpt.path(self.state.step), config_hash=self.config_hash, state=self.state,
                               modules=self.modules, optimizers=self.optimizers, schedulers=self.schedulers,
                               extra_tensors=extra)
        self.ckpt.prune()
        for cb in self.callbacks:
            if hasattr(cb, "on_checkpoint"):
                cb.on_checkpoint(self, self.state.step)
        return path

    # -- the loop -----------------------------------------------------------------------------------
    def _mean_over_processes(self, metrics: dict[str, float]) -> dict[str, float]:
        if self.dist.world == 1 or not metrics:
            return metrics
        keys = sorted(metrics)
        t = torch.tensor([metrics[k] for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return {k: float(v) / self.dist.world for k, v in zip(keys, t.tolist())}

    def _reference_gradients(self, batch: Any, step: int) -> None:
        """Same-batch gradient differences for AdGD (`optim.adgd_same_batch`, train/adgd.py): the gradient of
        this step's loss at the previous iterate x_{k−1}, with the RNG draws the step itself is about to make
        (same dropout masks), averaged over processes and clipped like the step's, left in the optimiser's
        state as `ref_grad`. A dry run of the update (:class:`ProbeContext`): one more forward + backward."""
        opts = {k: o for k, o in self.optimizers.items() if isinstance(o, AdGD) and o.same_batch}
        ps = {k: [p for g in o.param_groups for p in g["params"] if p.requires_grad and "prev_param" in o.state[p]]
              for k, o in opts.items()}
        if not any(ps.values()):
            return
        now = {k: [p.detach().clone() for p in v] for k, v in ps.items()}
        py, np_state = random.getstate(), np.random.get_state()
        try:
            with torch.random.fork_rng(devices=[self.device.index or 0] if self.device.type == "cuda" else []):
                with torch.no_grad():
                    for k, v in ps.items():
                        for p in v:
                            p.copy_(opts[k].state[p]["prev_param"])
                ctx = ProbeContext(self, step)
                self.update(batch, ctx)
                if ctx.loss is None or ctx.name not in ps or not ps[ctx.name] or not torch.isfinite(ctx.loss):
                    return
                params = ps[ctx.name]
                grads = torch.autograd.grad(ctx.loss, params, allow_unused=True)
                grads = [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]
                if self.dist.world > 1:
                    flat = torch.cat([g.reshape(-1) for g in grads])
                    dist.all_reduce(flat)
                    grads = [c.view_as(p) for c, p in zip(torch.split(flat / self.dist.world,
                                                                      [p.numel() for p in params]), params)]
                clip = self.grad_clip.get(ctx.name, self.cfg.optim.grad_clip)
                if clip > 0:  # the step's gradient is clipped: difference the same map
                    scale = min(1.0, clip / (float(torch.linalg.vector_norm(torch.stack(
                        [torch.linalg.vector_norm(g) for g in grads]))) + 1e-6))
                    grads = [g * scale for g in grads]
                for p, g in zip(params, grads):
                    opts[ctx.name].state[p]["ref_grad"] = g.detach()
        finally:
            with torch.no_grad():
                for k, v in ps.items():
                    for p, x in zip(v, now[k]):
                        p.copy_(x)
            random.setstate(py)
            np.random.set_state(np_state)

    def _fetch_probe_batch(self) -> Any:
        """The data source's fixed probe batch, on the device, read with every global RNG put back after."""
        py, np_state = random.getstate(), np.random.get_state()
        with torch.random.fork_rng(devices=[self.device.index or 0] if self.device.type == "cuda" else []):
            batch = to_device(self.data.probe_batch(), self.device)
        random.setstate(py)
        np.random.set_state(np_state)
        return batch

    def probe_sharpness(self, step: int) -> tuple[str | None, dict[str, float]]:
        """S(θ) at the current weights: the top Hessian eigenvalue of the loss the update passes to its first
        ``ctx.optimize`` (a dry run on the fixed probe batch, :class:`ProbeContext`), w.r.t. that optimiser's
        parameters. Returns (optimiser name, {sharpness, sharpness_hvps}); (None, {}) if nothing was optimised."""
        if self._probe_batch is None:
            self._probe_batch = self._fetch_probe_batch()

        def mean_over_processes(v: list[torch.Tensor]) -> list[torch.Tensor]:
            flat = torch.cat([x.reshape(-1) for x in v])
            dist.all_reduce(flat)
            parts = torch.split(flat / self.dist.world, [x.numel() for x in v])
            return [c.view_as(x) for c, x in zip(parts, v)]

        with probe_mode(list(self.modules.values())), torch.enable_grad():
            ctx = ProbeContext(self, step)
            self.update(self._probe_batch, ctx)
            if ctx.loss is None:
                return None, {}
            params = [p for g in self.optimizers[ctx.name].param_groups for p in g["params"] if p.requires_grad]
            hvp = hvp_fn(ctx.loss, params, mean_over_processes if self.dist.world > 1 else None)
            value, used = top_eigenvalue(hvp, params, self.cfg.sharpness_iters,
                                         generator=torch.Generator().manual_seed(self.cfg.seed + step))
        return ctx.name, {"sharpness": value, "sharpness_hvps": float(used)}

    def fit(self) -> TrainState:
        """Run from the current step up to `cfg.steps`; returns the final state."""
        cfg, st = self.cfg, self.state
        if cfg.sharpness_every and self._probe_batch is None:
            # before the epoch iterator starts: reading it may set the dataset's epoch (OfflineData.probe_batch)
            self._probe_batch = self._fetch_probe_batch()
        batches = self.data.batches(st.step)
        try:
            while st.step < cfg.steps:
                for m in self.modules.values():
                    m.train()
                batch = to_device(next(batches), self.device)
                ctx = StepContext(self, st.step)
                probe, probed = None, {}
                if cfg.sharpness_every and (st.step + 1) % cfg.sharpness_every == 0:  # S at the weights this step starts from
                    probe, probed = self.probe_sharpness(st.step)
                    ctx.measure_step = probe is not None
                if self._same_batch:
                    self._reference_gradients(batch, st.step)
                metrics = {k: float(v) for k, v in self.update(batch, ctx).items()}
                if probe is not None:
                    eta = ctx.step_sizes.get(probe, math.nan)  # nan: the step was skipped (non-finite)
                    metrics.update(probed, step_size=eta, lr_x_sharpness=eta * probed["sharpness"])
                for k, o in self.optimizers.items():  # AdGD's adaptive step on every row (`lr` is only its cap)
                    if isinstance(o, AdGD):
                        metrics.setdefault("step_size" if len(self.optimizers) == 1 else f"step_size/{k}",
                                           o.last_step_size)
                metrics.update({f"grad_norm/{k}" if len(ctx.grad_norms) > 1 else "grad_norm": v
                                for k, v in ctx.grad_norms.items()})
                if ctx.nonfinite:
                    st.nonfinite_steps += 1
                    log.warning("step %d: non-finite loss or gradient, update skipped (%d so far)",
                                st.step, st.nonfinite_steps)
                with warnings.catch_warnings():  # a skipped first step makes torch warn about the order
                    warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step")
                    for s in self.schedulers.values():
                        s.step()
                st.step += 1
                st.samples_seen += cfg.batch_size
                for cb in self.callbacks:
                    if hasattr(cb, "after_step"):
                        metrics.update(cb.after_step(self, st.step, metrics) or {})
                if st.step % cfg.log_every == 0 or st.step == cfg.steps:
                    metrics["nonfinite_steps"] = st.nonfinite_steps
                    metrics = self._mean_over_processes(metrics)
                    lr = next(iter(self.optimizers.values())).param_groups[0]["lr"]
                    self.logger.log(st.step, metrics, samples_seen=st.samples_seen, lr=lr)
                self.logger.advance()
                if st.nonfinite_steps > cfg.max_nonfinite_steps:
                    raise TrainingDiverged(
                        f"{st.nonfinite_steps} steps had a NaN/inf loss or gradient (limit train.max_nonfinite_steps "
                        f"= {cfg.max_nonfinite_steps}); last good checkpoint: {self.ckpt.latest()}")
                if st.step % cfg.ckpt_every == 0 or st.step == cfg.steps:
                    self.save()
            for cb in self.callbacks:
                if hasattr(cb, "on_end"):
                    cb.on_end(self)
            if self.dist.main:
                self.logger.plot()
                self.write_card()
        finally:
            self.logger.close()
        return st

    # -- the model card -----------------------------------------------------------------------------
    def final_metrics(self) -> dict[str, float]:
        rows = self.logger.rows()
        return {k: v for k, v in rows[-1].items() if k not in ("wall_s",)} if rows else {}

    def write_card(self, template: str | Path = CARD_TEMPLATE) -> Path:
        last = self.final_metrics()
        # CSV cells of metrics a step did not log are blank: leave them out of the card.
        metrics = "\n".join(f"| {k} | {float(v):.6g} |" for k, v in last.items()
                            if k != "step" and v not in (None, "")) or "| n/a | |"
        fields = {"steps": self.state.step, "batch_size": self.cfg.batch_size, "processes": self.dist.world,
                  "optimizer": f"{self.cfg.optim.name}, {'step cap' if self.cfg.optim.name == 'adgd' else 'lr'} "
                               f"{self.cfg.optim.lr:g}, wd {self.cfg.optim.weight_decay:g}, "
                               f"{self.cfg.optim.schedule} decay, {self.cfg.optim.warmup_frac:.0%} warm-up, "
                               f"grad clip {self.cfg.optim.grad_clip:g}",
                  "nonfinite_steps": self.state.nonfinite_steps, "config_hash": self.config_hash,
                  "metrics_table": metrics, **self.card}
        return render_card(template, fields, self.run_dir / "README.md")
