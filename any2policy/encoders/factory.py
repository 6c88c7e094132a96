"""`create_encoders(cfg)`: a timm-style factory over a registry of backends keyed by name."""

from __future__ import annotations

from collections.abc import Callable

from any2policy.common.log import get_logger
from any2policy.encoders.base import Encoders
from any2policy.encoders.config import EncoderConfig

log = get_logger(__name__)

# backend name -> build(modality, cfg) -> (encoder module, weights digest). Imports stay lazy so
# `builtin` never imports transformers and a missing imagebind package only matters when asked for.
BackendBuilder = Callable[[str, EncoderConfig], tuple]
_REGISTRY: dict[str, Callable[[], BackendBuilder]] = {}


def register_backend(name: str, loader: Callable[[], BackendBuilder]) -> None:
    """Register `loader() -> build` under `name` (a plugin can add its own backend)."""
    _REGISTRY[name] = loader


def _builtin():
    from any2policy.encoders.builtin import build_builtin
    return build_builtin


def _hf():
    from any2policy.encoders.hf import build_hf
    return build_hf


def _imagebind():
    from any2policy.encoders.imagebind import build_imagebind
    return build_imagebind


register_backend("builtin", _builtin)
register_backend("hf", _hf)
register_backend("imagebind", _imagebind)

_BUILT: dict[tuple[str, str], Encoders] = {}


def create_encoders(cfg: EncoderConfig | str | dict | None = None, *, reuse: bool = True) -> Encoders:
    """Build the frozen encoders of `cfg` (a config, preset name, YAML/JSON path or dict).

    Point clouds always use the builtin grouping encoder: no pretrained backend here has a point-cloud
    tower (ImageBind has none; Point-Bind aligns exactly such a grouping encoder to it). With `reuse`,
    a second call with the same config in one process returns the same (frozen, read-only) encoders.
    """
    import torch

    cfg = EncoderConfig.load(cfg)
    key = (cfg.digest(), cfg.device)
    if reuse and key in _BUILT:
        return _BUILT[key]
    mods, digests = {}, {}
    for modality in ("image", "pointcloud", "text", "audio"):
        backend = "builtin" if modality == "pointcloud" else cfg.backend_of(modality)
        build = _REGISTRY[backend]()
        enc, digest = build(modality, cfg)
        if isinstance(enc, torch.nn.Module):
            enc = enc.to(cfg.device)
        mods[modality], digests[modality] = enc, f"{backend}:{digest}"
    enc = Encoders(cfg, mods["image"], mods["pointcloud"], mods["text"], mods["audio"], digests)
    log.debug("encoders %s: %s (digest %s)", cfg.name, digests, enc.digest())
    if reuse:
        _BUILT[key] = enc
    return enc
