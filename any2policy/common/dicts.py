"""Nested-dict comparisons shared by the resume checks (recordings, training configs)."""

from __future__ import annotations

from collections.abc import Collection
from typing import Any


def nested_differences(a: Any, b: Any, skip: Collection[str] = (), missing: Any = None,
                       prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted key, value in a, value in b) wherever two nested dicts differ, keys sorted; keys in `skip`
    are ignored at every depth, a key one side lacks reads as `missing`."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for key in sorted(set(a) | set(b), key=str) if key not in skip
                for d in nested_differences(a.get(key, missing), b.get(key, missing), skip, missing, f"{prefix}{key}.")]
    return [] if a == b else [(prefix.rstrip("."), a, b)]


def with_defaults(d: Any, defaults: Any) -> Any:
    """`d` with every key it lacks (nested) taken from `defaults`."""
    if not (isinstance(d, dict) and isinstance(defaults, dict)):
        return d
    return {**defaults, **{k: with_defaults(v, defaults.get(k)) for k, v in d.items()}}
