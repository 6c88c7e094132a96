"""What a converted dataset needs to be trainable, checked once it is merged (``convert.merge_shards``).

    warnings = check_training_ready(root)   # one line each; meta/stats.json may be rewritten

* **no ``action`` feature**: a state-only dataset (no command stream, no ``action: {from: ...}``)
  trains no policy; said once for the dataset, not only per recording;
* **episodes of <= 1 frame**: nothing to learn a transition from (and lerobot's delta timestamps
  pad every sample of such an episode); each is named with its source recording;
* **zero-spread dimensions** of ``action``, ``observation.state`` and other float vectors: a
  dimension whose values never change (``max - min`` or ``std <= 1e-6 * max(1, |mean|)``: a gripper
  that never moved, a frozen joint) makes mean/std normalisation divide by ~0 -- lerobot adds
  ``eps = 1e-8``, so a deviation of 1 mm at deployment normalises to ~1e5. (The range decides:
  lerobot's float32 std of a constant 0.1 comes out as 7e-5, not 0.) Their ``std`` in ``meta/stats.json`` is
  set to 1 (what ``policy/modeling_any2policy.py`` does with its own statistics): the dimension
  normalises to 0 in training, and to its raw deviation later. The other stats (mean, min, max,
  quantiles) stay as computed. Each such dimension is named in a warning;
* **constant channels** of a per-point feature (the point cloud, whose stats are per channel): colour
  columns that are zero in every point are padding, not data (the converter writes ``[N, 3]`` clouds
  when there is no colour, so this flags datasets made elsewhere or merged from both kinds).

Bool features (the point-cloud mask) have no stats entry on purpose (``writers/lerobot.py:
drop_bool_stats``): lerobot 0.6.1's normaliser casts every statistic of its step to the batch
tensor's dtype, and a bool statistic then fails with ``bool - bool``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from any2policy.common.io import atomic_write_text

ZERO_SPREAD_REL = 1e-6


def zero_spread(stats: dict, features: dict) -> dict[str, list[int]]:
    """Feature -> indices of the dimensions whose std is zero or float noise: the entries of a float vector,
    or the channels of a per-point float feature (shape ``[N, C]``, stats per channel: the point cloud)."""
    out: dict[str, list[int]] = {}
    for key, feat in features.items():
        if feat.get("dtype") not in ("float32", "float64") or len(feat.get("shape", ())) not in (1, 2):
            continue
        st = stats.get(key) or {}
        if "std" not in st or "mean" not in st:
            continue
        std = np.asarray(st["std"], np.float64).ravel()
        mean = np.asarray(st["mean"], np.float64).ravel()
        spread = (np.asarray(st["max"], np.float64).ravel() - np.asarray(st["min"], np.float64).ravel()
                  if "min" in st and "max" in st else std)
        if not std.shape == mean.shape == spread.shape or std.shape[0] != feat["shape"][-1]:
            continue
        tiny = ZERO_SPREAD_REL * np.maximum(1.0, np.abs(mean))
        bad = np.flatnonzero(~np.isfinite(std) | (std <= tiny) | (spread <= tiny))
        if len(bad):
            out[key] = [int(i) for i in bad]
    return out


def check_training_ready(root: Path) -> list[str]:
    """The warnings of the module docstring for the dataset at `root`; floors zero-spread stds in
    ``meta/stats.json`` (rewritten atomically; a hard-linked source shard is not touched)."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    features = info.get("features", {})
    warnings: list[str] = []
    if "action" not in features:
        warnings.append("the dataset has no `action` feature (no command topic in the recipe and no `action: {from: "
                        "observation.state, shift: 1}`): it trains no policy; add the command topic to the recipe")
    episodes_path = root / "meta" / "any2policy" / "episodes.json"
    if episodes_path.is_file():
        rows = json.loads(episodes_path.read_text())
        short = [(int(i), r) for i, r in rows.items() if int(r.get("frames", 0)) <= 1]
        for i, r in sorted(short)[:20]:
            warnings.append(f"episode {i} ({r.get('source')}, episode {r.get('index_in_source')} of it) has "
                            f"{r.get('frames')} frame(s): nothing to learn a transition from")
        if len(short) > 20:
            warnings.append(f"... and {len(short) - 20} more episodes of <= 1 frame")
    stats_path = root / "meta" / "stats.json"
    if stats_path.is_file():
        stats = json.loads(stats_path.read_text())
        flat = zero_spread(stats, features)
        for key, idx in flat.items():
            label = [str(n) for n in _dimension_names(features[key], idx)]
            std = np.asarray(stats[key]["std"], np.float64).ravel()
            what = "channel(s) are constant over every point" if len(features[key]["shape"]) == 2 else \
                "dimension(s) never change"
            warnings.append(f"{key}: {len(idx)} {what} ({', '.join(label[:12])}"
                            + (", ..." if len(label) > 12 else "") + "): their std in meta/stats.json is set to 1 "
                            "so mean/std normalisation cannot blow up")
            shape = np.shape(stats[key]["std"])
            std[idx] = 1.0
            stats[key]["std"] = std.reshape(shape).tolist()
        if flat:
            atomic_write_text(stats_path, json.dumps(stats, indent=4) + "\n")
    return warnings


def _dimension_names(feature: dict, idx: list[int]) -> list[str]:
    """Names of the flagged entries: a vector's `names`, or a per-point feature's channel letters
    (``["points", "xyzrgb"]`` -> x, y, z, r, g, b); the index where a feature has no names."""
    names = feature.get("names") or []
    if isinstance(names, dict):  # lerobot's {"motors": [...]} form
        names = next(iter(names.values()), [])
    if len(feature["shape"]) == 2 and isinstance(names, list) and len(names) == 2 \
            and len(str(names[1])) == feature["shape"][-1]:
        names = list(str(names[1]))
    return [str(names[i]) if isinstance(names, list) and i < len(names) else str(i) for i in idx]
