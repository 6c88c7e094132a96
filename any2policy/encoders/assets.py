"""Instruction assets per task, read from `meta/any2policy/instructions.json` (docs/contracts.md §3).

This is the one place the cache reads the sidecar; it follows the contract directly so that it does
not wait on `any2policy.data.instructions`. Every asset keeps its `split` tag (`train` / `test`).
Datasets without the sidecar (plain LeRobot datasets) get one text per task: lerobot's task string.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from any2policy.common.errors import ConfigError, DataError

MODALITIES = ("text", "audio", "image_goal", "video_demo")


@dataclass
class Asset:
    split: str  # train | val | test
    text: str | None = None  # text paraphrase
    path: Path | None = None  # wav / png / mp4 (absolute)
    info: dict = field(default_factory=dict)  # the sidecar entry (voice, episode_index, fps, ...)


@dataclass
class TaskAssets:
    task_index: int  # lerobot task_index
    name: str  # task name
    items: dict[str, list[Asset]]  # modality -> assets, in sidecar order


def _text_splits(entry: dict, n: int) -> list[str]:
    """Split of each paraphrase: `texts` entries may be dicts with a split, or a `text_splits` list, or
    `held_out.texts` indices; otherwise every paraphrase is a training one."""
    if "text_splits" in entry:
        return [str(s) for s in entry["text_splits"]]
    held = set((entry.get("held_out") or {}).get("texts", []))
    return ["test" if i in held else "train" for i in range(n)]


def dataset_tasks(root: Path) -> dict[str, int]:
    """Task name -> task_index from the dataset's `meta/any2policy/instructions.json`."""
    path = root / "meta" / "any2policy" / "instructions.json"
    if not path.exists():
        raise ConfigError(f"{root}: no meta/any2policy/instructions.json (convert with instruction assets)")
    data = json.loads(path.read_text())
    items = data.items() if isinstance(data, dict) else enumerate(data)
    return {entry["name"]: int(idx) for idx, entry in items}


def load_task_assets(root: Path, tasks: dict[int, str]) -> dict[int, TaskAssets]:
    """task_index -> its assets. `tasks` (lerobot task_index -> text) fills in tasks the sidecar lacks."""
    path = root / "meta" / "any2policy" / "instructions.json"
    out: dict[int, TaskAssets] = {}
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"not valid JSON ({e})", file=str(path)) from None
        for key, entry in data.items():
            ti = int(key)
            texts = entry.get("texts") or [entry.get("task") or tasks.get(ti, "")]
            items: dict[str, list[Asset]] = {m: [] for m in MODALITIES}
            splits = _text_splits(entry, len(texts))
            for i, t in enumerate(texts):
                if isinstance(t, dict):
                    items["text"].append(Asset(str(t.get("split", "train")), text=str(t["text"]), info=t))
                else:
                    items["text"].append(Asset(splits[i] if i < len(splits) else "train", text=str(t)))
            for modality, field_name in (("audio", "audio"), ("image_goal", "goal_images"), ("video_demo", "demo_videos")):
                for a in entry.get(field_name) or []:
                    p = root / a["path"]
                    if not p.is_file():
                        raise DataError(f"task {ti}: {field_name} asset missing", file=str(p))
                    items[modality].append(Asset(str(a.get("split", "train")), path=p, info=a))
            out[ti] = TaskAssets(ti, str(entry.get("name", entry.get("task", ti))), items)
    for ti, text in tasks.items():  # tasks without a sidecar entry: their recorded text only
        if ti not in out:
            out[ti] = TaskAssets(ti, text, {"text": [Asset("train", text=text)], "audio": [], "image_goal": [],
                                            "video_demo": []})
    return out


def read_audio(path: Path, sample_rate: int = 16000) -> np.ndarray:
    """A wav as mono int16 `[S]` at `sample_rate` (resampled when the file differs)."""
    import soundfile as sf

    try:
        data, sr = sf.read(path, dtype="int16", always_2d=True)
    except (RuntimeError, OSError) as e:  # soundfile's LibsndfileError is a RuntimeError
        raise DataError(f"cannot read audio ({e})", file=str(path)) from None
    data = data.mean(1).astype(np.int16) if data.shape[1] > 1 else data[:, 0]
    if sr != sample_rate:
        from scipy.signal import resample_poly

        data = np.clip(resample_poly(data.astype(np.float32), sample_rate, sr), -32768, 32767).astype(np.int16)
    return data


def read_image(path: Path) -> np.ndarray:
    """A PNG/JPEG as uint8 `[H, W, 3]`."""
    from PIL import Image

    try:
        return np.asarray(Image.open(path).convert("RGB"))
    except OSError as e:  # PIL's UnidentifiedImageError is an OSError
        raise DataError(f"cannot read image ({e})", file=str(path)) from None
