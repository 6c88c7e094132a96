"""The feature cache: every frame and every instruction asset encoded once, stored as memory-mapped `.npy`.

Layout, at `DATASET/cache/<fingerprint>-<key>/` (key = hash of the encoders' digest + storage dtype):

```
manifest.json                          what this cache is: dataset fingerprint, encoder config + digests,
                                       token widths, episodes -> lengths, tasks; written first
obs/<feature>/episode_000007.npy       [T, 81, D_img] per camera; point clouds [T, 256, D_pc]
obs/<feature>/episode_000007.mask.npy  [T, 256] bool (point clouds only)
ins/task_003/<modality>.npy            text [K, 1, D_txt], audio [K, 1, D_aud], image_goal [K, 81, D_img],
                                       video_demo [sum of frames, 81, D_img] (demos back to back)
ins/task_003/items.json                per asset: split, offset, length (+ sidecar info); done marker
index.json                             written last: complete flag, shard sizes, total bytes
```

Every shard is written to a temporary sibling and renamed (`any2policy.common.io.atomic_path`), so a
killed build leaves only whole shards; a rerun skips them (resume). A folder whose manifest does not
match the dataset + encoders it is opened for is refused with a one-line error, never used.
Video observation windows are not stored: they are built at load time from the per-frame image tokens.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from any2policy.common.errors import ConfigError
from any2policy.common.io import atomic_path, atomic_write_json, clean_stale_tmp
from any2policy.common.log import get_logger, progress
from any2policy.encoders.assets import MODALITIES, load_task_assets, read_audio, read_image
from any2policy.encoders.config import EncoderConfig
from any2policy.encoders.dataset_io import (
    DatasetMeta,
    fingerprint,
    iter_camera_frames,
    load_meta,
    read_columns,
    read_video_file,
)

log = get_logger(__name__)

CACHE_VERSION = 1  # bump when the layout changes: old caches then get a new key and are rebuilt
POINTCLOUD, POINTCLOUD_MASK = "observation.pointcloud", "observation.pointcloud_mask"
DTYPES = ("float32", "float16")
DEMO_MAX_FRAMES = 256  # guard against a runaway demo mp4 (the converter writes <= 64 frames)


class StaleCache(ConfigError):
    """A cache folder that belongs to another dataset version or another encoder configuration."""


@dataclass(frozen=True)
class Job:
    kind: str  # "camera" | "pointcloud" | "instructions"
    key: str  # feature name, or "task_003"
    index: int  # episode_index or task_index
    frames: int  # work units for the progress bar


def cache_key(encoder_digest: str, dtype: str) -> str:
    return hashlib.sha256(f"{encoder_digest}|{dtype}|v{CACHE_VERSION}".encode()).hexdigest()[:16]


def shard_path(cache: Path, feature: str, ep: int, mask: bool = False) -> Path:
    return cache / "obs" / feature / f"episode_{ep:06d}{'.mask' if mask else ''}.npy"


def _npy_shape(path: Path) -> tuple[tuple[int, ...], np.dtype] | None:
    """Shape and dtype from a .npy header without reading the data (None if absent/damaged)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            shape, _, dtype = np.lib.format._read_array_header(f, version)
        return tuple(shape), np.dtype(dtype)
    except (OSError, ValueError):
        return None


class CacheIndex:
    """A complete cache folder, opened read-only. Arrays come back as copy-on-write memory maps.

    `obs(feature, ep)` -> `[T, 81|256, D]`, `obs_mask(ep)` -> `[T, 256]`, `ins(task, modality)` ->
    the task's stacked tokens, `items(task, modality)` -> per-asset dicts (split, offset, length).
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        index_file = self.path / "index.json"
        if not index_file.is_file():
            raise StaleCache(f"{self.path}: cache is incomplete (no index.json); run `any2policy cache` again to resume")
        self.index = json.loads(index_file.read_text())
        self.manifest = json.loads((self.path / "manifest.json").read_text())
        if self.manifest.get("version") != CACHE_VERSION:
            raise StaleCache(f"{self.path}: cache layout v{self.manifest.get('version')}, this code reads "
                             f"v{CACHE_VERSION}; rebuild it")
        self._maps: dict[Path, np.ndarray] = {}  # opened shards
        self._items: dict[int, dict] = {}  # task -> items.json

    # -- what this cache is ------------------------------------------------------------------------------
    @property
    def fingerprint(self) -> str:
        return self.manifest["fingerprint"]

    @property
    def encoder_digest(self) -> str:
        return self.manifest["encoder_digest"]

    @property
    def encoder_config(self) -> EncoderConfig:
        """The config the tokens were made with: build the evaluator's encoders from this."""
        return EncoderConfig.from_dict(self.manifest["encoder_config"], f"{self.path}/manifest.json")

    @property
    def dims(self) -> dict[str, int]:
        return dict(self.manifest["dims"])

    @property
    def cameras(self) -> list[str]:
        return list(self.manifest["cameras"])

    @property
    def has_pointcloud(self) -> bool:
        return bool(self.manifest["pointcloud"])

    @property
    def size_bytes(self) -> int:
        return int(self.index["total_bytes"])

    def check(self, root: str | Path | None = None, encoders_digest: str | None = None) -> CacheIndex:
        """Refuse (StaleCache) if the dataset changed since the build or other encoders are meant."""
        if root is not None and (fp := fingerprint(root)) != self.fingerprint:
            raise StaleCache(f"{self.path}: built for dataset fingerprint {self.fingerprint}, but {root} is now {fp} "
                             f"(the dataset changed); run `any2policy cache {root}` to rebuild")
        if encoders_digest is not None and encoders_digest != self.encoder_digest:
            raise StaleCache(f"{self.path}: built with encoders {self.encoder_digest} "
                             f"({self.manifest['encoder_config']['name']}), not the requested {encoders_digest}; "
                             f"build a cache for these encoders with `any2policy cache --encoders ...`")
        return self

    # -- arrays ------------------------------------------------------------------------------------------
    def _map(self, path: Path, shape: tuple | None = None) -> np.ndarray:
        arr = self._maps.get(path)
        if arr is None:
            if not path.is_file():
                raise StaleCache(f"{path}: shard missing from a cache marked complete; delete {self.path} and rebuild")
            arr = np.load(path, mmap_mode="c")  # copy-on-write: torch.from_numpy needs a writable view, no copy
            if shape is not None and tuple(arr.shape) != tuple(shape):
                raise StaleCache(f"{path}: shard has shape {arr.shape}, the manifest expects {tuple(shape)}; "
                                 f"this shard belongs to another build — delete {self.path} and rebuild")
            self._maps[path] = arr
        return arr

    def obs(self, feature: str, ep: int) -> np.ndarray:
        t = self.manifest["episodes"][str(ep)]
        d = self.dims["pointcloud" if feature == POINTCLOUD else "image"]
        return self._map(shard_path(self.path, feature, ep), (t, self.manifest["tokens"][feature], d))

    def obs_mask(self, ep: int) -> np.ndarray:
        t = self.manifest["episodes"][str(ep)]
        return self._map(shard_path(self.path, POINTCLOUD, ep, mask=True), (t, self.manifest["tokens"][POINTCLOUD]))

    def items(self, task: int, modality: str) -> list[dict]:
        if task not in self._items:
            self._items[task] = json.loads((self.path / "ins" / f"task_{task:03d}" / "items.json").read_text())
        return self._items[task][modality]

    def ins(self, task: int, modality: str) -> np.ndarray | None:
        """Stacked tokens of one task's assets of one modality; None if the task has none."""
        items = self.items(task, modality)
        if not items:
            return None
        return self._map(self.path / "ins" / f"task_{task:03d}" / f"{modality}.npy")

    def __getstate__(self):  # DataLoader workers re-open their own memory maps
        return {"path": self.path, "index": self.index, "manifest": self.manifest}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._maps, self._items = {}, {}

    def __repr__(self) -> str:
        return f"CacheIndex({self.path}, {self.size_bytes / 1e6:.1f} MB)"


# -- building ----------------------------------------------------------------------------------------------
def cache_dir(root: str | Path, encoders, dtype: str = "float32") -> Path:
    return Path(root) / "cache" / f"{fingerprint(root)}-{cache_key(encoders.digest(), dtype)}"


def _plan(meta: DatasetMeta, cameras: list[str], pointcloud: bool, tasks: dict) -> list[Job]:
    jobs = []
    for r in meta.episodes:
        ep, n = int(r["episode_index"]), int(r["length"])
        jobs += [Job("camera", cam, ep, n) for cam in cameras]
        if pointcloud:
            jobs.append(Job("pointcloud", POINTCLOUD, ep, n))
    for ti, ta in sorted(tasks.items()):
        jobs.append(Job("instructions", f"task_{ti:03d}", ti, sum(len(v) for v in ta.items.values())))
    return jobs


def _job_done(cache: Path, job: Job, manifest: dict) -> bool:
    """A shard counts as done when it exists with the planned shape; a wrong shape is refused."""
    if job.kind == "instructions":
        return (cache / "ins" / job.key / "items.json").is_file()
    t = manifest["episodes"][str(job.index)]
    mod = "pointcloud" if job.kind == "pointcloud" else "image"
    want = [(shard_path(cache, job.key, job.index), (t, manifest["tokens"][job.key], manifest["dims"][mod]))]
    if job.kind == "pointcloud":
        want.append((shard_path(cache, job.key, job.index, mask=True), (t, manifest["tokens"][job.key])))
    present = [(p, s, _npy_shape(p)) for p, s in want]
    if all(h is None for _, _, h in present):
        return False
    for p, s, h in present:
        if h is not None and h[0] != s:
            raise StaleCache(f"{p}: existing shard has shape {h[0]}, this build expects {s}; the folder mixes "
                             f"builds — delete {cache} and rebuild")
    return all(h is not None for _, _, h in present)


class _Writer:
    """Encodes one job into its shard(s). One instance per process (holds the encoders)."""

    def __init__(self, root: str, cfg_dict: dict, dtype: str, batch_size: int, threads: int | None):
        import torch

        from any2policy.encoders.factory import create_encoders

        if threads:
            torch.set_num_threads(threads)
        self.meta = load_meta(root)
        self.enc = create_encoders(EncoderConfig.from_dict(cfg_dict))
        self.dtype, self.batch_size = np.dtype(dtype), batch_size
        self.tasks = load_task_assets(self.meta.root, self.meta.tasks)

    def run(self, cache: Path, job: Job, manifest: dict) -> int:
        if job.kind == "camera":
            self._camera(cache, job, manifest)
        elif job.kind == "pointcloud":
            self._pointcloud(cache, job, manifest)
        else:
            self._instructions(cache, job)
        return job.frames

    def _camera(self, cache: Path, job: Job, manifest: dict) -> None:
        t = manifest["episodes"][str(job.index)]
        out = shard_path(cache, job.key, job.index)
        with atomic_path(out) as tmp:
            arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=self.dtype, shape=(t, 81, self.enc.image.dim))
            buf, row = [], 0
            for frame in iter_camera_frames(self.meta, job.key, job.index):
                buf.append(frame)
                if len(buf) == self.batch_size:
                    row = self._flush(arr, row, buf)
            row = self._flush(arr, row, buf)
            arr.flush()
            del arr

    def _flush(self, arr: np.ndarray, row: int, buf: list) -> int:
        if buf:
            tok = self.enc.encode_image(np.stack(buf), self.batch_size).numpy()
            arr[row:row + len(buf)] = tok
            row += len(buf)
            buf.clear()
        return row

    def _pointcloud(self, cache: Path, job: Job, manifest: dict) -> None:
        cols = [POINTCLOUD] + ([POINTCLOUD_MASK] if POINTCLOUD_MASK in self.meta.features else [])
        data = read_columns(self.meta, job.index, cols)
        pts = data[POINTCLOUD]
        m = data.get(POINTCLOUD_MASK, np.ones(pts.shape[:2], bool))
        toks, masks = [], []
        for i in range(0, len(pts), self.batch_size):
            tk, mk = self.enc.encode_pointcloud(pts[i:i + self.batch_size], m[i:i + self.batch_size])
            toks.append(tk.numpy())
            masks.append(mk.numpy())
        _save(shard_path(cache, job.key, job.index, mask=True), np.concatenate(masks))
        _save(shard_path(cache, job.key, job.index), np.concatenate(toks).astype(self.dtype))  # last: marks it done

    def _instructions(self, cache: Path, job: Job) -> None:
        ta = self.tasks[job.index]
        folder = cache / "ins" / job.key
        items_out = {}
        for modality in MODALITIES:
            assets = ta.items[modality]
            items_out[modality] = []
            if not assets:
                continue
            if modality == "text":
                tok = self.enc.encode_text([a.text for a in assets]).numpy()
                lens = [1] * len(assets)
            elif modality == "audio":
                tok = self.enc.encode_audio([read_audio(a.path, self.enc.audio.sample_rate) for a in assets]).numpy()
                lens = [1] * len(assets)
            elif modality == "image_goal":
                tok = self.enc.encode_image(np.stack([read_image(a.path) for a in assets])).numpy()
                lens = [1] * len(assets)
            else:
                parts = [self.enc.encode_image(read_video_file(a.path, DEMO_MAX_FRAMES), self.batch_size).numpy()
                         for a in assets]
                lens = [len(p) for p in parts]
                tok = np.concatenate(parts)
            offsets = np.concatenate([[0], np.cumsum(lens)[:-1]]).tolist()
            for a, off, n in zip(assets, offsets, lens):
                entry = {"split": a.split, "offset": int(off), "length": int(n)}
                entry.update({k: v for k, v in a.info.items() if k not in entry and isinstance(v, (str, int, float, bool))})
                if a.text is not None:
                    entry["text"] = a.text
                items_out[modality].append(entry)
            _save(folder / f"{modality}.npy", tok.astype(self.dtype))
        atomic_write_json(folder / "items.json", items_out)  # last: marks the task done


def _save(path: Path, arr: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:  # np.save(path) would append ".npy" to the tmp name
        np.save(f, arr)


_WORKER: _Writer | None = None


def _init_worker(root, cfg_dict, dtype, batch_size, threads):
    global _WORKER
    os.environ.setdefault("ANY2POLICY_NO_PROGRESS", "1")
    _WORKER = _Writer(root, cfg_dict, dtype, batch_size, threads)


def _run_job(cache, job, manifest):
    return _WORKER.run(cache, job, manifest)


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def build_cache(root: str | Path, encoders: EncoderConfig | str | dict | None = None, *, workers: int = 1,
                batch_size: int = 64, dtype: str = "float32") -> CacheIndex:
    """Encode the dataset at `root` (resuming a partial build) and return the complete cache."""
    from any2policy.encoders.factory import create_encoders

    root = Path(root)
    if dtype not in DTYPES:
        raise ConfigError(f"--dtype {dtype!r}: choose from {', '.join(DTYPES)}")
    if batch_size < 1 or workers < 1:
        raise ConfigError("--batch-size and --workers must be >= 1")
    meta = load_meta(root)  # first: a wrong path fails before any encoder is loaded
    cfg = EncoderConfig.load(encoders)
    enc = create_encoders(cfg)
    fp = fingerprint(root)
    path = root / "cache" / f"{fp}-{cache_key(enc.digest(), dtype)}"
    if (path / "index.json").is_file():
        return CacheIndex(path).check(root, enc.digest())

    cameras = meta.camera_keys
    pointcloud = POINTCLOUD in meta.features
    tasks = load_task_assets(root, meta.tasks)
    manifest = {
        "version": CACHE_VERSION, "fingerprint": fp, "encoder_digest": enc.digest(), "encoder_config": cfg.to_dict(),
        "weight_digests": enc.weight_digests, "dtype": dtype, "dims": enc.dims, "cameras": cameras,
        "pointcloud": pointcloud, "tokens": {**{c: enc.image.num_tokens for c in cameras}, POINTCLOUD: enc.pointcloud.num_tokens},
        "episodes": {str(r["episode_index"]): int(r["length"]) for r in meta.episodes}, "fps": meta.fps,
        "tasks": {str(t): ta.name for t, ta in tasks.items()},
    }
    manifest_file = path / "manifest.json"
    if manifest_file.is_file():
        old = json.loads(manifest_file.read_text())
        keys = ("version", "fingerprint", "encoder_digest", "dtype", "dims", "episodes")
        if any(old.get(k) != manifest[k] for k in keys):
            raise StaleCache(f"{path}: its manifest is for another dataset or encoder build; delete the folder and rebuild")
        log.info("resuming the cache build in %s", path)
    else:
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_json(manifest_file, manifest)
    for d in [path, *[p for p in path.rglob("*") if p.is_dir()]]:
        clean_stale_tmp(d)  # half-written shards of a killed build

    jobs = [j for j in _plan(meta, cameras, pointcloud, tasks) if not _job_done(path, j, manifest)]
    total = sum(j.frames for j in jobs)
    log.info("caching %s: %d shards left (%d frames/assets), %s encoders, %d worker(s)", root, len(jobs), total,
             cfg.name, workers)
    args = (str(root), cfg.to_dict(), dtype, batch_size)
    bar = progress(total=total, desc="cache", unit="frame")
    try:
        if workers == 1 or len(jobs) <= 1:
            writer = _Writer(*args, threads=None)
            for j in jobs:
                bar.update(writer.run(path, j, manifest))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            threads = max(1, (os.cpu_count() or 1) // workers)
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                     initargs=(*args, threads)) as pool:
                futures = [pool.submit(_run_job, path, j, manifest) for j in jobs]
                for f in as_completed(futures):
                    bar.update(f.result())
    finally:
        bar.close()

    shards = sorted(str(p.relative_to(path)) for p in path.rglob("*.npy"))
    total_bytes = _dir_bytes(path)
    frames = sum(manifest["episodes"].values())
    atomic_write_json(path / "index.json", {"complete": True, "shards": len(shards), "total_bytes": total_bytes,
                                            "bytes_per_frame": total_bytes / max(frames, 1)})
    log.info("cache ready: %s (%.1f MB, %.1f kB per frame)", path, total_bytes / 1e6, total_bytes / max(frames, 1) / 1e3)
    _report_old_caches(root, path)
    return CacheIndex(path)


def _report_old_caches(root: Path, current: Path) -> None:
    others = [p for p in (root / "cache").iterdir() if p.is_dir() and p != current and not p.name.startswith(".")]
    if others:
        mb = sum(_dir_bytes(p) for p in others) / 1e6
        log.info("%d other cache folder(s) in %s (%.1f MB; other encoders or an older dataset version) — "
                 "delete them with `rm -r` if no longer needed", len(others), root / "cache", mb)


def ensure_cache(dataset_root: str | Path, encoder_cfg: EncoderConfig | str | dict | None = None, **kw) -> CacheIndex:
    """The trainer's entry point: the complete, current cache for (dataset, encoders); built when missing
    or stale (a changed dataset has a new fingerprint, so it gets a new folder)."""
    return build_cache(dataset_root, encoder_cfg, **kw)

