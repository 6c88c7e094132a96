"""Frozen multimodal encoders (image, video, point cloud, text, audio) and the feature cache.

Public API (docs/encoders.md, token shapes in docs/contracts.md §5):

- :class:`EncoderConfig`, :func:`create_encoders` -> :class:`Encoders` (builtin / hf / imagebind backends)
- :func:`ensure_cache` -> :class:`CacheIndex` (`any2policy cache DATASET --encoders ...`)
- :class:`CachedBCDataset`, :class:`SampleConfig`: §5 training samples from the cache
- :class:`OnlineEncoder`: the same tokens for raw observations / instructions at evaluation time
"""

from any2policy.encoders.base import Encoders
from any2policy.encoders.config import EncoderConfig
from any2policy.encoders.factory import create_encoders, register_backend

__all__ = [
    "CacheIndex",
    "CachedBCDataset",
    "EncoderConfig",
    "Encoders",
    "OnlineEncoder",
    "SampleConfig",
    "create_encoders",
    "ensure_cache",
    "register_backend",
]


def __getattr__(name):  # cache/dataset modules import pyarrow and av: load them only when used
    if name in ("ensure_cache", "CacheIndex", "build_cache", "StaleCache"):
        from any2policy.encoders import cache
        return getattr(cache, name)
    if name in ("CachedBCDataset", "SampleConfig"):
        from any2policy.encoders import dataset
        return getattr(dataset, name)
    if name == "OnlineEncoder":
        from any2policy.encoders.online import OnlineEncoder
        return OnlineEncoder
    raise AttributeError(name)
