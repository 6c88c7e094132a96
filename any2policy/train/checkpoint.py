"""Checkpoints as ONE safetensors file per step: model(s), optimiser(s), scheduler(s), RNG states, step.

Why safetensors for everything: loading a checkpoint must never unpickle (a `.pt` from the internet can
run code). Tensors go into the file's tensor table; the few non-tensor values (optimiser
hyper-parameters, scheduler counters, the Python RNG state, the step, the config hash) go into its
string metadata as JSON. The file is written atomically, so a kill leaves the previous checkpoint
intact, and only the last `keep_last` are kept.

Tensor keys: `module/<name>/<param>`, `optim/<name>/<param id>/<slot>`, `rng/torch`, `rng/numpy`,
`rng/cuda/<i>`, `extra/<key>`; metadata key `any2policy` holds the JSON.
"""

from __future__ import annotations

import json
import random
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from any2policy.common.errors import ConfigError, MissingCheckpoint
from any2policy.common.io import atomic_path

FORMAT = "any2policy-checkpoint-v1"
_NAME = re.compile(r"^step_(\d{8})\.safetensors$")


@dataclass
class TrainState:
    """Everything the loop restores besides the weights: where it was and what it had counted."""

    step: int = 0  # optimiser steps completed
    nonfinite_steps: int = 0  # steps skipped by the NaN/inf guard so far
    samples_seen: int = 0  # training samples consumed (global, all processes)
    extra: dict[str, Any] = field(default_factory=dict)  # JSON-able state of the data source / objective


def _tensor(x: Any) -> torch.Tensor:
    t = torch.as_tensor(x).detach().cpu()
    return t.contiguous().clone()  # safetensors refuses shared / non-contiguous storage


def capture_rng() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Python, numpy (global) and torch (CPU + CUDA) generator states as tensors + JSON."""
    tensors = {"rng/torch": torch.get_rng_state()}
    np_state = np.random.get_state()
    tensors["rng/numpy"] = torch.from_numpy(np_state[1].astype(np.int64))
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng/cuda/{i}"] = s
    py = random.getstate()
    meta = {"python": [py[0], list(py[1]), py[2]], "numpy": [np_state[0], *map(float, np_state[2:])]}
    return tensors, meta


def restore_rng(tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]) -> None:
    torch.set_rng_state(tensors["rng/torch"])
    name, pos, has_gauss, gauss = meta["numpy"]
    np.random.set_state((name, tensors["rng/numpy"].numpy().astype(np.uint32), int(pos), int(has_gauss), gauss))
    v, state, gauss_next = meta["python"]
    random.setstate((v, tuple(state), gauss_next))
    cuda = sorted(k for k in tensors if k.startswith("rng/cuda/"))
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([tensors[k] for k in cuda])


def _split_state(prefix: str, state: Mapping[str, Any], tensors: dict, meta: dict) -> None:
    """A state dict with tensors / arrays and plain values -> tensor table + JSON."""
    for k, v in state.items():
        if isinstance(v, (torch.Tensor, np.ndarray)):
            tensors[f"{prefix}/{k}"] = _tensor(v)
        else:
            meta[k] = v


def save_checkpoint(path: str | Path, *, config_hash: str, state: TrainState,
                    modules: Mapping[str, nn.Module], optimizers: Mapping[str, torch.optim.Optimizer] = {},
                    schedulers: Mapping[str, Any] = {}, extra_tensors: Mapping[str, Any] = {}) -> Path:
    """Write one checkpoint file atomically. `extra_tensors` (e.g. a replay buffer) are saved as is."""
    tensors: dict[str, torch.Tensor] = {}
    meta: dict[str, Any] = {"format": FORMAT, "config_hash": config_hash, "state": state.__dict__,
                            "optim": {}, "sched": {}, "extra_meta": {}}
    for name, m in modules.items():
        for k, v in m.state_dict().items():
            tensors[f"module/{name}/{k}"] = _tensor(v)
    for name, opt in optimizers.items():
        sd = opt.state_dict()
        slots = {}
        for pid, pstate in sd["state"].items():
            slots[str(pid)] = {}
            _split_state(f"optim/{name}/{pid}", pstate, tensors, slots[str(pid)])
        meta["optim"][name] = {"param_groups": sd["param_groups"], "slots": slots,
                               "tensor_slots": {str(pid): [k for k, v in ps.items() if torch.is_tensor(v)]
                                                for pid, ps in sd["state"].items()}}
    for name, sch in schedulers.items():
        meta["sched"][name] = sch.state_dict()
    _split_state("extra", extra_tensors, tensors, meta["extra_meta"])
    rng_t, rng_meta = capture_rng()
    tensors.update(rng_t)
    meta["rng"] = rng_meta
    path = Path(path)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"any2policy": json.dumps(meta)})
    return path


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(tensors, metadata) of a checkpoint file; a file that is not ours is a ConfigError."""
    path = Path(path)
    if not path.is_file():
        raise MissingCheckpoint(f"{path}: checkpoint not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get("any2policy")
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no __iter__)
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error types for damaged headers
        raise ConfigError(f"{path}: not a readable safetensors checkpoint ({e})") from None
    if raw is None or json.loads(raw).get("format") != FORMAT:
        raise ConfigError(f"{path}: not an any2policy training checkpoint (format {FORMAT!r} expected)")
    return tensors, json.loads(raw)


def load_checkpoint(path: str | Path, *, config_hash: str, modules: Mapping[str, nn.Module],
                    optimizers: Mapping[str, torch.optim.Optimizer] = {}, schedulers: Mapping[str, Any] = {},
                    rng: bool = True) -> tuple[TrainState, dict[str, Any]]:
    """Restore everything in place; returns (train state, extra state). Checks the config hash first."""
    tensors, meta = read_checkpoint(path)
    if meta["config_hash"] != config_hash:
        raise ConfigError(f"{path}: checkpoint was written by a different config (hash {meta['config_hash']} "
                          f"!= {config_hash}); use a new --out, or the run's own config.yaml")
    for name, m in modules.items():
        prefix = f"module/{name}/"
        sd = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        missing, unexpected = m.load_state_dict(sd, strict=False)
        if missing or unexpected:
            raise ConfigError(f"{path}: module {name!r} does not match the checkpoint "
                              f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    for name, opt in optimizers.items():
        om = meta["optim"][name]
        state = {}
        for pid, slots in om["slots"].items():
            s = dict(slots)
            for k in om["tensor_slots"][pid]:
                s[k] = tensors[f"optim/{name}/{pid}/{k}"]
            state[int(pid)] = s
        opt.load_state_dict({"state": state, "param_groups": om["param_groups"]})
    for name, sch in schedulers.items():
        sch.load_state_dict(meta["sched"][name])
    if rng:
        restore_rng(tensors, meta["rng"])
    extra = dict(meta["extra_meta"])
    extra.update({k[len("extra/"):]: v for k, v in tensors.items() if k.startswith("extra/")})
    return TrainState(**meta["state"]), extra


class CheckpointDir:
    """`RUN/checkpoints/step_XXXXXXXX.safetensors`, newest last; keeps the last `keep_last`."""

    def __init__(self, run_dir: str | Path, keep_last: int = 3):
        self.dir = Path(run_dir) / "checkpoints"
        self.keep_last = keep_last

    def path(self, step: int) -> Path:
        return self.dir / f"step_{step:08d}.safetensors"

    def all(self) -> list[Path]:
        if not self.dir.is_dir():
            return []
        return sorted(p for p in self.dir.iterdir() if _NAME.match(p.name))

    def latest(self) -> Path | None:
        found = self.all()
        return found[-1] if found else None

    def prune(self) -> None:
        for p in self.all()[: -self.keep_last]:
            p.unlink(missing_ok=True)
