"""Typed training configs, saved as YAML with every run, and the hash that ties a checkpoint to them.

Every run directory holds `config.yaml` (everything needed to re-run it). A checkpoint stores the hash
of the config fields that change the math (:func:`config_hash`); resuming with different ones is a
:class:`~any2policy.common.errors.ConfigError`, never a silent mix of two runs.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from any2policy.common.config import from_dict, load_yaml, save_yaml, to_dict  # noqa: F401 (the trainer's config I/O)
from any2policy.common.dicts import nested_differences
from any2policy.common.errors import ConfigError
from any2policy.objectives.tsar import TSARConfig

# Fields that only change *how often we look*, not what is computed; a resumed run may change them.
# `steps` is here too: `--steps` is the total, and extending a finished run is a normal request.
# The sharpness probe only reads the weights (its RNG draws are forked off, train/sharpness.py).
NON_HASHED_FIELDS = frozenset({"steps", "log_every", "ckpt_every", "keep_last", "num_workers", "threads", "device",
                               "progress", "sharpness_every", "sharpness_iters"})
OPTIMIZERS = ("adamw", "adam", "adgd", "sgd")


@dataclass
class OptimConfig:
    """Optimiser + learning-rate schedule. Defaults: the paper's real-robot recipe (Any2Policy Sec. 4)."""

    name: str = "adamw"  # adamw | adam | adgd (adaptive GD, train/adgd.py) | sgd (plain GD, no momentum)
    lr: float = 3e-5  # peak learning rate, reached at the end of warm-up (adgd: the cap on its adaptive step)
    weight_decay: float = 1e-6  # decoupled (AdamW) or L2 (Adam) decay on >= 2-D weights only
    betas: tuple[float, float] = (0.9, 0.999)  # Adam moment coefficients
    eps: float = 1e-8  # Adam denominator epsilon
    schedule: str = "linear"  # linear | cosine | constant: decay after warm-up, down to lr * final_lr_frac
    warmup_frac: float = 0.02  # fraction of total steps spent ramping linearly from 0 to lr
    final_lr_frac: float = 0.0  # lr at the last step, as a fraction of the peak
    grad_clip: float = 1.0  # max global grad L2 norm per optimiser (0 = off)
    # adgd only (left out of the config hash otherwise, docs/training.md):
    adgd_lr0: float = 1e-4  # its first step, before any curvature estimate (then capped by lr as always)
    adgd_floor: float = 0.0  # its step never falls below adgd_floor * lr (0 = the published rule; minibatch safeguard)
    # Δg from this step's batch at both iterates (one more forward + backward a step): minibatch noise in the
    # published consecutive difference shrinks the step geometrically (train/adgd.py). Off for full batches.
    adgd_same_batch: bool = True

    def __post_init__(self) -> None:
        self.betas = tuple(float(b) for b in self.betas)  # YAML gives a list
        if self.name not in OPTIMIZERS:
            raise ConfigError(f"optim.name: {self.name!r} is not one of {', '.join(OPTIMIZERS)}")
        if not (self.adgd_lr0 > 0 and 0.0 <= self.adgd_floor <= 1.0):
            raise ConfigError(f"optim: adgd_lr0 > 0 and 0 <= adgd_floor <= 1 (got adgd_lr0={self.adgd_lr0}, "
                              f"adgd_floor={self.adgd_floor})")
        if self.schedule not in ("linear", "cosine", "constant"):
            raise ConfigError(f"optim.schedule: {self.schedule!r} is not one of linear, cosine, constant")
        if not (self.lr > 0 and 0 <= self.warmup_frac < 1 and 0 <= self.final_lr_frac <= 1 and self.grad_clip >= 0):
            raise ConfigError(f"optim: lr > 0, 0 <= warmup_frac < 1, 0 <= final_lr_frac <= 1, grad_clip >= 0 "
                              f"(got lr={self.lr}, warmup_frac={self.warmup_frac}, "
                              f"final_lr_frac={self.final_lr_frac}, grad_clip={self.grad_clip})")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> OptimConfig:
        """`paper`: AdamW 3e-5, wd 1e-6, linear decay, 2 % warm-up, clip 1.0 (real robot).
        `sim`: Adam 1e-3, wd 1e-6, cosine, 2 % warm-up, clip 1.0 (the paper's Franka-Kitchen setting;
        it used 3e-4 for ManiSkill-2: pass `lr=3e-4`)."""
        presets = {
            "paper": dict(name="adamw", lr=3e-5, weight_decay=1e-6, schedule="linear"),
            "sim": dict(name="adam", lr=1e-3, weight_decay=1e-6, schedule="cosine"),
        }
        if name not in presets:
            raise ConfigError(f"--preset: {name!r} is not one of {', '.join(presets)}")
        return cls(**{**presets[name], **overrides})


@dataclass
class TrainConfig:
    """The loop itself: how long, how big, how often to log and checkpoint."""

    steps: int = 1500  # total optimiser steps (a resumed run continues up to this)
    batch_size: int = 64  # GLOBAL batch per step, split evenly over data-parallel processes
    seed: int = 0  # seeds python, numpy, torch and the data order
    log_every: int = 10  # steps between CSV/TensorBoard rows
    ckpt_every: int = 500  # steps between checkpoints (and one at the end)
    keep_last: int = 3  # checkpoints kept on disk (older ones are deleted)
    max_nonfinite_steps: int = 20  # a NaN/inf loss or gradient skips the step; this many in total stops the run
    num_workers: int = 0  # DataLoader worker processes (0 = load in the training process)
    threads: int = 0  # torch intra-op threads per process (0 = torch's default; 1 on a busy shared CPU:
    #                   measured 57 ms vs 3.4 s per tiny-model step with 2 threads on an oversubscribed 2-core box)
    device: str = "auto"  # auto (cuda if available) | cpu | cuda | cuda:N
    progress: bool = True  # tqdm bar with loss and samples/s
    # Sharpness probe (train/sharpness.py): every N steps, the top Hessian eigenvalue of the training loss on
    # the fixed step-0 batch, logged as `sharpness`, `step_size` and `lr_x_sharpness`. 0 = off; a multiple
    # of log_every. Costs up to 2 * sharpness_iters Hessian-vector products (~3 backward passes each) per probe.
    sharpness_every: int = 0
    sharpness_iters: int = 20  # power-iteration products per probe (stops earlier at 1e-3 relative change)
    # optimiser + schedule: the `sim` preset (Adam 1e-3, cosine), what every measured model here used
    optim: OptimConfig = field(default_factory=lambda: OptimConfig.preset("sim"))

    def __post_init__(self) -> None:
        if isinstance(self.optim, dict):
            self.optim = from_dict(OptimConfig, self.optim, where="train.optim")
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "keep_last", "sharpness_iters"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"train.{name} must be >= 1 (got {getattr(self, name)})")
        if self.sharpness_every < 0 or (self.sharpness_every and self.sharpness_every % self.log_every):
            # a probe's values ride on the metric row of its step: off a row they would never be logged
            raise ConfigError(f"train.sharpness_every must be 0 (off) or a multiple of train.log_every "
                              f"{self.log_every} (got {self.sharpness_every})")


AUX_OBJECTIVES = ("none", "tsar")


@dataclass
class AuxConfig:
    """An auxiliary representation objective beside behaviour cloning (`any2policy train --aux tsar`).

    One loss, one optimiser: ``L = L_BC + weight · L_aux``. The auxiliary loss shapes parameters the
    BC loss also trains (the policy's observation projections); with a second optimiser they would be
    stepped by two Adam states at two learning rates per step. In one sum, ``weight`` is simply the
    ratio of the two gradients, and one clip and one LR schedule cover both (docs/rl.md).
    """

    name: str = "none"  # none | tsar
    weight: float = 0.1  # λ of the auxiliary loss (ours: BC's normalised MSE stays the larger term)
    batch_size: int = 8  # global sequences of K+1 frames per step, split over processes like train.batch_size
    tsar: TSARConfig = field(default_factory=TSARConfig)  # K (seq_len), masking, EMA τ, heads; its batch_size
    #                                                       and lr are the RL loop's (here: batch_size above, optim)
    # Goal prediction beside either: λ_g of a head that predicts each episode's goal vector (`goal_key`, then
    # `goal_context`) from the observation and the instruction (policy.goal_dim, objectives/bc.py). The
    # labels: `hindsight:final` / `hindsight:grasp` (where the demo's hand ended / where its gripper acted,
    # from the robot's own state) or a dotted path into episodes.json metadata (SampleConfig.goal_key).
    goal_weight: float = 10.0
    goal_key: str = "hindsight:final"
    goal_state: list[str] = field(default_factory=lambda: ["x", "y", "z"])  # state names hindsight labels read
    goal_gripper: str = "gripper"  # action name whose command marks hindsight:grasp
    # Probability that a multi-goal sample is asked for a sibling goal of the same scene: its instruction
    # and goal label swapped, its action left out of BC (SampleConfig.goal_relabel). The goal term can
    # then fall only by reading the instruction: docs/notebook.md, 2026-12-18 (83c7e40).
    goal_relabel: float = 0.5
    # Goal parts appended to the goal label (SampleConfig.goal_context): where the gripper acted (the puck).
    goal_context: list[str] = field(default_factory=lambda: ["hindsight:grasp"])

    def __post_init__(self) -> None:
        if isinstance(self.tsar, dict):
            self.tsar = from_dict(TSARConfig, self.tsar, where="aux.tsar")
        if self.name not in AUX_OBJECTIVES:
            raise ConfigError(f"aux.name: {self.name!r} is not one of {', '.join(AUX_OBJECTIVES)}")
        if not self.goal_weight >= 0:
            raise ConfigError(f"aux.goal_weight must be >= 0 (got {self.goal_weight})")
        if not 0.0 <= self.goal_relabel < 1.0 or (self.goal_relabel and not self.goal_weight):
            raise ConfigError(f"aux.goal_relabel must be in [0, 1) and needs aux.goal_weight > 0 "
                              f"(got {self.goal_relabel}, goal_weight {self.goal_weight})")
        if not (self.weight >= 0 and self.batch_size >= 1 and self.tsar.seq_len >= 1
                and 1 <= self.tsar.reward_steps <= self.tsar.seq_len):
            raise ConfigError(f"aux: weight >= 0, batch_size >= 1, 1 <= tsar.reward_steps <= tsar.seq_len (got "
                              f"weight={self.weight}, batch_size={self.batch_size}, seq_len={self.tsar.seq_len}, "
                              f"reward_steps={self.tsar.reward_steps})")


def config_hash(config: Any) -> str:
    """sha256 (16 hex) of the fields that change the math; see :data:`NON_HASHED_FIELDS` (and the off `aux` parts)."""

    def strip(d: Any) -> Any:
        if isinstance(d, dict):
            return {k: strip(v) for k, v in d.items() if k not in NON_HASHED_FIELDS}
        if isinstance(d, list):
            return [strip(v) for v in d]
        return d

    d = to_dict(config)
    # The adgd fields change nothing for the other optimisers: left out, adam/adamw runs keep the hash
    # they had before adgd existed.
    for holder in (d, d.get("train") if isinstance(d, dict) else None):
        optim = holder.get("optim") if isinstance(holder, dict) else None
        if isinstance(optim, dict) and optim.get("name") != "adgd":
            holder["optim"] = {k: v for k, v in optim.items() if not k.startswith("adgd_")}
    # What is off changes nothing: leaving it out keeps the hash of runs started before the option
    # existed, so their checkpoints still resume. No goal head: no goal fields; `aux` wholly off (none,
    # no goal head): no `aux` at all.
    if isinstance(d, dict) and isinstance(d.get("policy"), dict):
        off = {"goal_dim": lambda v: not v, "goal_token": lambda v: not v,
               "goal_token_teacher": lambda v: not v}  # field -> "is it off?"
        no_goal = not d["policy"].get("goal_dim")  # no head: none of the goal head's fields
        d["policy"] = {k: v for k, v in d["policy"].items()
                       if not ((k in off and off[k](v)) or (no_goal and k in ("goal_readout", "goal_parts",
                                                                               "goal_state_index")))}
    if isinstance(d, dict) and isinstance(d.get("aux"), dict):
        aux = d["aux"]
        optional = ("goal_relabel", "goal_context")  # goal options added after the goal head
        if not aux.get("goal_weight"):
            aux = d["aux"] = {k: v for k, v in aux.items()
                              if k not in ("goal_weight", "goal_key", "goal_state", "goal_gripper", *optional)}
        else:
            aux = d["aux"] = {k: v for k, v in aux.items() if not (k in optional and not v)}
        if aux.get("name") == "none" and "goal_weight" not in aux:
            del d["aux"]
    blob = json.dumps(strip(d), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def config_differences(old: Any, new: Any) -> list[str]:
    """`key: old -> new` for every hashed field that differs (nested keys dotted), for error messages."""
    return [f"{key or 'config'}: {a!r} -> {b!r}"
            for key, a, b in nested_differences(to_dict(old), to_dict(new), skip=NON_HASHED_FIELDS, missing="<unset>")]
