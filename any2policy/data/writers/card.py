"""The dataset card: ``DIR/README.md`` in the Hugging Face dataset-card format, generated from the data.

Everything on the card is read back from the files a conversion wrote (``meta/info.json``,
``meta/tasks.parquet``, ``meta/episodes/``, ``meta/any2policy/*.json``), never from what the converter
meant to write, so the card cannot drift from the dataset. The template is ``cards/dataset_card.md``
(``string.Template`` placeholders, so the template stays plain Markdown).

    write_dataset_card(root, extra={"license": "mit", "description": "..."})
"""

from __future__ import annotations

import json
import os
import string
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from any2policy.common.errors import DataError
from any2policy.common.io import atomic_write_text, card_template

TEMPLATE = card_template("dataset_card.md")
SIDECAR = Path("meta") / "any2policy"
_BUILTIN = {"timestamp", "frame_index", "episode_index", "index", "task_index"}

FEATURE_NOTES = {
    "observation.pointcloud": "xyz (m) (+ rgb 0..1 when the cloud has colour); rows with mask False are padding",
    "observation.pointcloud_mask": "True = real point",
    "instruction.text": "instruction text per frame",
}


def _read_json(path: Path, default: Any) -> Any:
    return json.loads(path.read_text()) if path.is_file() else default


def _episodes_table(root: Path):
    import pandas as pd

    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        return None
    return pd.concat([pd.read_parquet(f, columns=["episode_index", "tasks", "length"]) for f in files],
                     ignore_index=True)


def _md(text: Any) -> str:
    """A value safe inside a Markdown table cell."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _features_rows(info: dict) -> list[str]:
    rows = []
    for key, f in info.get("features", {}).items():
        if key in _BUILTIN:
            continue
        dtype = f.get("dtype")
        finfo = f.get("info") or {}
        note = FEATURE_NOTES.get(key, "")
        if key == "action" and finfo.get("meaning"):  # what the recipe says the action is (Recipe.action_info)
            note = f"{finfo.get('kind', '')}: {finfo['meaning']}"
        if dtype == "video":
            dtype = "video (depth)" if finfo.get("is_depth_map") else "video"
            note = note or ", ".join(str(x) for x in [finfo.get("video.codec"), finfo.get("video.pix_fmt")] if x)
        names = f.get("names")
        if isinstance(names, dict):
            names = next(iter(names.values()), None)
        # names label the entries of a vector; for images and [N, D] arrays they name axes, not shown
        if isinstance(names, list) and len(f.get("shape", ())) == 1 and dtype not in ("video", "video (depth)", "image"):
            shown = ", ".join(map(str, names[:8])) + (f", ... ({len(names)})" if len(names) > 8 else "")
            note = f"{shown}" + (f"; {note}" if note else "")
        rows.append(f"| `{key}` | {dtype} | {tuple(f.get('shape', ()))} | {_md(note)} |")
    return rows


def _feature_summary(info: dict, codecs: list[str]) -> str:
    feats = info.get("features", {})
    parts = []
    if codecs:
        parts.append(f"Cameras are stored as videos ({', '.join(codecs)})")
    depth = [f for f in feats.values() if (f.get("info") or {}).get("is_depth_map") or f.get("dtype") == "image"
             and len(f.get("shape", [])) == 3 and f["shape"][-1] == 1]
    if any(f.get("dtype") == "video" for f in depth):
        parts.append("depth maps as lerobot's native depth videos (12-bit, log-quantised; lerobot's default range 0.01-10 m, "
                     "read back as float32 mm)")
    if any(f.get("dtype") == "image" for f in depth):
        parts.append("depth maps as lossless 16-bit PNG images (uint16 mm)")
    if "observation.pointcloud" in feats:
        parts.append("the point cloud as a fixed-size float32 array with a validity mask")
    return ("; ".join(parts) + ".") if parts else ""


def _tasks_rows(root: Path, episodes) -> list[str]:
    import pandas as pd

    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        return []
    tasks = pd.read_parquet(path)
    per_task_eps, per_task_frames = Counter(), Counter()
    if episodes is not None:
        for ts, n in zip(episodes["tasks"], episodes["length"]):
            for t in list(ts):
                per_task_eps[t] += 1
                per_task_frames[t] += int(n)
    rows = []
    for text, idx in sorted(zip(tasks.index, tasks["task_index"]), key=lambda x: int(x[1])):
        rows.append(f"| {int(idx)} | {_md(text)} | {per_task_eps[text]} | {per_task_frames[text]} |")
    return rows


def _train_test(items: list[dict] | list[str]) -> str:
    splits = Counter(i["split"] if isinstance(i, dict) else i for i in items)
    return f"{splits.get('train', 0)} / {splits.get('test', 0)}"


def _instructions_rows(index: dict) -> list[str]:
    rows = []
    for k in sorted(index, key=int):
        e = index[k]
        voices = sorted({a["voice"] for a in e.get("audio", [])})
        text_splits = e.get("text_splits", ["train"] * len(e.get("texts", [])))
        rows.append(f"| {k} | {_md(e.get('name') or '—')} | {_train_test(text_splits)} | "
                    f"{_md(', '.join(voices) or '—')} | {_train_test(e.get('audio', []))} | "
                    f"{_train_test(e.get('goal_images', []))} | {_train_test(e.get('demo_videos', []))} |")
    return rows


def _sync_rows(sync: dict) -> tuple[list[str], str]:
    """Aggregate per-episode diagnostics (see any2policy.data.sync) per topic."""
    topics: dict[str, dict] = {}
    frames = grid = dropped = 0
    for diag in sync.values():
        frames += int(diag.get("frames", 0))
        grid += int(diag.get("grid_points", 0))
        dropped += int(diag.get("dropped_frames", 0))
        for topic, d in (diag.get("topics") or {}).items():
            agg = topics.setdefault(topic, {"feature": d.get("feature"), "sync": d.get("sync"), "rates": [],
                                            "p50": [], "p99": [], "max": 0.0, "n": Counter()})
            if d.get("rate_hz"):
                agg["rates"].append(float(d["rate_hz"]))
            dt = d.get("abs_dt_s") or {}
            agg["p50"].append(float(dt.get("p50", 0.0)))
            agg["p99"].append(float(dt.get("p99", 0.0)))
            agg["max"] = max(agg["max"], float(dt.get("max", 0.0)))
            for key in ("exact", "nearest", "interpolated", "held", "dropped", "duplicates", "out_of_order"):
                agg["n"][key] += int(d.get(key, 0) or 0)
    rows = []
    for topic, a in sorted(topics.items()):
        rate = f"{np.mean(a['rates']):.2f}" if a["rates"] else "—"
        dt = f"{1e3 * np.median(a['p50']):.2f} / {1e3 * max(a['p99']):.2f} / {1e3 * a['max']:.2f}"
        n = a["n"]
        repaired = n["duplicates"] + n["out_of_order"]
        rows.append(f"| `{_md(topic)}` | `{a['feature']}` | {a['sync']} | {rate} | {dt} | {n['exact']} | "
                    f"{n['nearest']} | {n['interpolated']} | {n['held']} | {n['dropped']} | {repaired} |")
    summary = (f"{frames} frames kept of {grid} grid points, {dropped} dropped "
               f"({100.0 * dropped / grid:.2f} %)." if grid else "no sync diagnostics were recorded.")
    return rows, summary


def _sources(episodes_meta: dict) -> str:
    if not episodes_meta:
        return "Not recorded (this dataset has no `meta/any2policy/episodes.json`)."
    paths = [Path(str(e.get("source", "?"))) for e in episodes_meta.values()]
    # named relative to the folder they share: robotA/episode_000 and robotB/episode_000 are two recordings
    common = Path(os.path.commonpath([str(p) for p in paths])) if len(set(paths)) > 1 else None
    by_source = Counter(str(p.relative_to(common)) if common is not None and p != common else p.name for p in paths)
    lines = [f"{len(by_source)} recording(s):", ""]
    lines += [f"- `{_md(name)}`: {n} episode(s)" for name, n in sorted(by_source.items())]
    return "\n".join(lines)


def _front_matter(info: dict, extra: dict, n_frames: int) -> str:
    size = ("n<1K" if n_frames < 1_000 else "1K<n<10K" if n_frames < 10_000 else "10K<n<100K"
            if n_frames < 100_000 else "100K<n<1M" if n_frames < 1_000_000 else "n>1M")
    data_glob = info.get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    data_glob = data_glob.replace("{chunk_index:03d}", "*").replace("{file_index:03d}", "*")
    fm = {
        "license": extra.get("license", "other"),
        "task_categories": ["robotics"],
        "tags": sorted(set(["LeRobot", "any2policy"] + list(extra.get("tags", [])))),
        "size_categories": [size],
        "configs": [{"config_name": "default", "data_files": data_glob}],
    }
    if extra.get("pretty_name"):
        fm["pretty_name"] = extra["pretty_name"]
    return yaml.safe_dump(fm, sort_keys=False).rstrip()


def render_dataset_card(root: Path, extra: dict | None = None) -> str:
    """The card text for the dataset at `root` (see :func:`write_dataset_card`)."""
    root = Path(root)
    extra = dict(extra or {})
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DataError("not a LeRobot dataset (meta/info.json missing)", file=str(root))
    info = json.loads(info_path.read_text())
    episodes = _episodes_table(root)
    episodes_meta = _read_json(root / SIDECAR / "episodes.json", {})
    instructions = _read_json(root / SIDECAR / "instructions.json", {})
    sync_rows, sync_summary = _sync_rows(_read_json(root / SIDECAR / "sync.json", {}))
    n_frames = int(info.get("total_frames", 0))
    fps = info.get("fps", 0)

    splits = Counter(str(e.get("split", "train")) for e in episodes_meta.values())
    split_text = ", ".join(f"{k}: {v}" for k, v in sorted(splits.items())) or \
        ", ".join(f"{k}: {v}" for k, v in (info.get("splits") or {}).items()) or "no splits"
    if len(splits) > 1 and set(info.get("splits") or {}) <= {"train"}:
        # lerobot's splits are index ranges; ours interleave per task, so info.json says all-train
        split_text += ("; per episode in `meta/any2policy/episodes.json` - lerobot's `meta/info.json` lists every "
                       "episode as train, so give `lerobot-train --dataset.episodes` the train ones")
    outcomes = [e.get("success") for e in episodes_meta.values() if e.get("success") is not None]
    success = f"{sum(map(bool, outcomes))} / {len(outcomes)} episodes" if outcomes else "not recorded"
    n_sources = len({str(e.get("source")) for e in episodes_meta.values()})
    codecs = sorted({(f.get("info") or {}).get("video.codec", "?") for f in info.get("features", {}).values()
                     if f.get("dtype") == "video"})
    licence = extra.get("license", "other")
    none_row = lambda cols: "| " + " | ".join(["—"] * cols) + " |"
    fields = {
        "front_matter": _front_matter(info, extra, n_frames),
        "name": extra.get("pretty_name") or extra.get("name") or root.name,
        "description": extra.get("description", f"{int(info.get('total_episodes', 0))} episode(s) of "
                                 f"`{info.get('robot_type') or 'a robot'}` over {int(info.get('total_tasks', 0))} task(s)."),
        "codebase_version": info.get("codebase_version", "?"),
        "robot_type": info.get("robot_type") or "unknown",
        "total_episodes": int(info.get("total_episodes", 0)),
        "splits": split_text,
        "total_frames": n_frames,
        "fps": fps,
        "duration": f"{n_frames / fps / 60:.1f} min" if fps else "?",
        "total_tasks": int(info.get("total_tasks", 0)),
        "success": success,
        "license": licence,
        "provenance": (extra.get("provenance") or (f"Converted by any2policy from {n_sources} robot recording(s)"
                                                   if episodes_meta else
                                                   "This card was generated by any2policy from the dataset's metadata"))
                      + (", with multimodal task instructions (text, speech, goal images, demonstration "
                         "videos) per the Any2Policy paper." if instructions else "."),
        "feature_summary": _feature_summary(info, codecs),
        "assets_import": "from any2policy.data.instructions import InstructionAssets\n" if instructions else "",
        "assets_snippet": ('assets = InstructionAssets(root).for_task(int(frame["task_index"]), split="train")\n'
                           'assets["texts"], assets["audio"], assets["goal_images"], assets["demo_videos"]\n')
                          if instructions else "",
        "mcap_note": ("Each episode is also a Foxglove-ready MCAP file in `mcap/episode_XXXXXX.mcap`. "
                      if (root / "mcap").is_dir() else ""),
        "features_table": "\n".join(_features_rows(info)) or none_row(4),
        "tasks_table": "\n".join(_tasks_rows(root, episodes)) or none_row(4),
        "instructions_table": "\n".join(_instructions_rows(instructions)) or none_row(7),
        "sync_episodes": len(_read_json(root / SIDECAR / "sync.json", {})),
        "sync_summary": sync_summary,
        "sync_table": "\n".join(sync_rows) or none_row(11),
        "sources": _sources(episodes_meta),
        "root_hint": extra.get("root_hint", str(root)),
        "repo_id": extra.get("repo_id", f"local/{root.name}"),
        "license_text": extra.get("license_text", f"`{licence}`. Each source recording keeps its own licence."
                                  if licence != "other" else
                                  "Not stated by the converter (`other`); each source recording keeps its own licence."),
    }
    if not TEMPLATE.is_file():
        raise DataError(f"dataset card template missing: {TEMPLATE} (run from an any2policy checkout)")
    return string.Template(TEMPLATE.read_text()).substitute(fields)


def write_dataset_card(root: Path, extra: dict | None = None) -> Path:
    """Write ``root/README.md`` (atomically) from the dataset's own files; returns its path.

    extra: optional ``license`` (SPDX id, default ``other``), ``pretty_name``, ``description``, ``provenance``,
    ``tags``, ``repo_id``, ``license_text``.
    """
    path = Path(root) / "README.md"
    atomic_write_text(path, render_dataset_card(root, extra))
    return path
