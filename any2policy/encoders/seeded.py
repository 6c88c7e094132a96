"""Frozen random weights that are the same on every machine and every torch version.

torch's own initialisers draw from torch's generator, whose stream is not promised to stay fixed
across versions or devices. Here every parameter is drawn from numpy's `default_rng([seed, i])`
(PCG64, a documented, stable stream) in float64 and rounded to float32, so a seed names one set of
weights forever; :func:`weights_digest` hashes them for the feature-cache key.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import torch
from torch import nn


def seeded_init_(module: nn.Module, seed: int) -> nn.Module:
    """He-normal weights (fan-in from the shape), zero biases, drawn per parameter from numpy; frozen.

    He scaling keeps activations at unit scale through ReLU layers, so a random net neither
    explodes nor collapses its features to zero.
    """
    for i, (name, p) in enumerate(module.named_parameters()):
        rng = np.random.default_rng([seed, i])
        if p.ndim == 1:
            value = np.zeros(p.shape)
        else:
            fan_in = int(np.prod(p.shape[1:]))
            value = rng.standard_normal(tuple(p.shape)) * math.sqrt(2.0 / fan_in)
        with torch.no_grad():
            p.copy_(torch.from_numpy(value.astype(np.float32)))
        p.requires_grad_(False)
    return module.eval()


def weights_digest(module: nn.Module) -> str:
    """sha256 over the float32 bytes of every parameter and buffer, in name order (16 hex chars)."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def file_digest(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]
