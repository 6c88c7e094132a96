"""AlignedEpisode -> LeRobot v3.0 dataset, through lerobot's own API (create / add_frame / save_episode / finalize).

Feature mapping (`docs/contracts.md` §3):

| AlignedEpisode                              | lerobot feature                                              |
|---------------------------------------------|--------------------------------------------------------------|
| ``observation.images.<cam>`` [T,H,W,3] u8   | ``video`` (H, W, 3), names height/width/channels              |
| ``observation.images.<cam>_depth`` [T,H,W] m| depth: ``video`` (H, W, 1) + ``info.is_depth_map`` (lossless  |
|                                             | 12-bit log HEVC, float32 metres in) or, ``depth_codec: image``,|
|                                             | an ``image`` (uint16 mm, raw TIFF embedded in parquet)        |
| ``observation.pointcloud`` [T,N,6] f32      | ``float32`` (N, 6), names points/xyzrgb                       |
| ``observation.pointcloud_mask`` [T,N] bool  | ``bool`` (N,)                                                 |
| ``observation.state`` / ``action`` [T,D]    | ``float32`` (D,), names = joint / pose labels                |
| ``texts["instruction.text"]``               | ``string`` (1,)                                               |
| ``task``                                    | lerobot's per-frame task (-> task_index)                       |

Measured with lerobot 0.6.1: its stats accept the bool mask (mean = fraction of real points) and
ACT trains on such datasets (only `observation.state` and image features are policy inputs; the
point-cloud arrays are carried but unused by ACT).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Self

import numpy as np

from any2policy.common.errors import DataError
from any2policy.common.log import hf_progress_bars_off
from any2policy.data.episode import AlignedEpisode
from any2policy.data.recipe import TEXT_FEATURES

IMAGE_NAMES = ["height", "width", "channels"]


@dataclass
class LeRobotWriterConfig:
    """How features are stored; the same for every shard of a dataset (so shards merge)."""

    repo_id: str                        # local/<name>
    fps: float                          # the aligner's grid rate (lerobot stores int fps)
    robot_type: str | None = None       # lerobot robot_type
    depth_codec: str = "hevc"           # hevc (depth video) | image (uint16 mm depth images)
    video_codec: str = "libsvtav1"      # RGB video codec (lerobot default: SVT-AV1 crf 30 g 2)
    video_causal: bool = True           # no decoded frame may depend on a later one (rgb_encoder_config)
    # x265 preset of the lossless depth video. lerobot leaves it to x265 ("medium", ~190 ms per 640x480
    # frame here); lossless output decodes to the same values with any preset, "ultrafast" is 2-4x
    # faster for ~10 % larger files (docs/convert.md).
    depth_preset: str | None = "ultrafast"
    image_writer_threads: int = 2       # threads writing per-frame image files (image features, non-streaming video)
    parallel_encoding: bool = True      # non-streaming: encode the cameras of an episode in parallel processes
    streaming_encoding: bool = True     # feed video frames straight to encoder threads (no PNG round trip)
    encoder_queue: int = 8              # frames buffered per camera before add_frame waits (backpressure)


def lerobot_features(episode: AlignedEpisode, cfg: LeRobotWriterConfig) -> dict:
    """The lerobot feature spec for episodes shaped like `episode`."""
    first = {key: arr[0] for key, arr in episode.frames.items()}
    first.update({key: texts[0] for key, texts in episode.texts.items()})
    return frame_features(first, episode.feature_names, cfg)


def frame_features(frame: dict, feature_names: dict[str, list[str]], cfg: LeRobotWriterConfig) -> dict:
    """The lerobot feature spec for frames like `frame` (feature -> one frame's array, or str for text),
    known from an episode's first frame: the converter creates the dataset before the episode ends."""
    feats: dict[str, dict] = {}
    for key, value in frame.items():
        if isinstance(value, str):
            continue
        shape = tuple(np.shape(value))
        if key.startswith("observation.images.") and key.endswith("_depth"):
            info = {"is_depth_map": True}
            feats[key] = {"dtype": "video" if cfg.depth_codec == "hevc" else "image",
                          "shape": (*shape[:2], 1), "names": IMAGE_NAMES, "info": info}
        elif key.startswith("observation.images."):
            feats[key] = {"dtype": "video", "shape": shape, "names": IMAGE_NAMES}
        elif key == "observation.pointcloud":
            feats[key] = {"dtype": "float32", "shape": shape, "names": ["points", "xyzrgb" if shape[-1] == 6 else "xyz"]}
        elif key == "observation.pointcloud_mask":
            feats[key] = {"dtype": "bool", "shape": shape, "names": None}
        else:
            names = feature_names.get(key) or [f"{key.split('.')[-1]}_{i}" for i in range(shape[0])]
            if len(names) != shape[0]:
                names = [f"{key.split('.')[-1]}_{i}" for i in range(shape[0])]
            feats[key] = {"dtype": "float32", "shape": shape, "names": list(names)}
    for key, value in frame.items():
        if isinstance(value, str) and key in TEXT_FEATURES:
            feats[key] = {"dtype": "string", "shape": (1,), "names": None}
    return feats


def _frame_value(key: str, value: np.ndarray, feature: dict) -> np.ndarray:
    """Cast one frame to exactly what lerobot's validate_frame expects (dtype and shape)."""
    if feature["dtype"] in ("video", "image") and feature.get("info", {}).get("is_depth_map"):
        d = np.asarray(value, np.float32).reshape(feature["shape"])
        if feature["dtype"] == "image":  # lossless at 1 mm, the resolution of 16UC1 sensors
            return np.clip(np.rint(d * 1000.0), 0, 65535).astype(np.uint16)
        return d
    if feature["dtype"] in ("video", "image"):
        return np.asarray(value, np.uint8)
    return np.asarray(value, dtype=np.dtype(feature["dtype"])).reshape(feature["shape"])


# What makes each codec causal: low-delay prediction (no frame references a later one) and no temporal
# filtering of key frames with their successors (SVT-AV1); no B-frames, look-ahead or macroblock tree
# (x264 / x265 `zerolatency`).
CAUSAL_OPTIONS = {"libsvtav1": {"svtav1-params": "fast-decode=0:pred-struct=1:enable-tf=0"},
                  "h264": {"tune": "zerolatency"}, "hevc": {"tune": "zerolatency"}}


def rgb_encoder_config(cfg: LeRobotWriterConfig):
    """lerobot's RGBEncoderConfig for `cfg` (None: lerobot's default encoder).

    Causal by default. lerobot's default SVT-AV1 settings (random-access prediction, key frames
    temporally filtered with the frames after them) and x264's defaults (B-frames, mbtree look-ahead)
    let a frame's decoded pixels depend on *later* frames: measured on the simulated suite, two
    episodes with pixel-identical first frames decoded up to 25 (AV1) / 69 (x264) grey levels apart,
    depending on where the arm went next. A policy can read the demonstrated future from such frames,
    which no live camera gives it (docs/convert.md, "Causal video").
    """
    from lerobot.configs.video import RGBEncoderConfig

    if not cfg.video_causal:
        return RGBEncoderConfig(vcodec=cfg.video_codec) if cfg.video_codec != "libsvtav1" else None
    # lerobot writes its own `svtav1-params` (fast-decode) whenever fast_decode is set and then drops an
    # `extra_options` one: with fast_decode None ours is the only one (and keeps fast-decode=0).
    extra = {"fast_decode": None} if cfg.video_codec == "libsvtav1" else {}
    return RGBEncoderConfig(vcodec=cfg.video_codec, extra_options=dict(CAUSAL_OPTIONS[cfg.video_codec]), **extra)


def video_leak(feature: dict) -> str | None:
    """Why a dataset video feature's decoded frames may depend on *later* frames, or None if they cannot.

    `feature` is a `meta/info.json` feature entry. Lossless depth video decodes exactly; an RGB video is
    causal when it carries `rgb_encoder_config`'s options (stored by lerobot in `info.video.extra_options`).
    Datasets converted before those options existed, or by other tools with codec defaults, have none.
    LeRobot v2.0 kept these keys in `video_info`; both layouts are read.
    """
    info = {**(feature.get("video_info") or {}), **(feature.get("info") or {})}
    if feature.get("dtype") != "video" or info.get("is_depth_map"):
        return None
    codec, extra = info.get("video.codec"), info.get("video.extra_options") or {}
    if codec in ("av1", "libsvtav1"):
        params = dict(kv.split("=", 1) for kv in str(extra.get("svtav1-params", "")).split(":") if "=" in kv)
        if params.get("pred-struct") == "1" and params.get("enable-tf") == "0":
            return None
        return ("AV1 without low-delay prediction and with temporal filtering (SVT-AV1 defaults: "
                "svtav1-params pred-struct=1:enable-tf=0 missing)")
    if codec in ("h264", "hevc", "libx264", "libx265"):
        if "zerolatency" in str(extra.get("tune", "")):
            return None
        return f"{codec} without tune=zerolatency (B-frames and look-ahead)"
    return f"codec {codec!r}: not known to be causal"


class LeRobotWriter:
    """Write episodes into a new LeRobot dataset at `root` (which must not exist yet).

    ``with LeRobotWriter(root, cfg, features) as w: w.write(ep)`` — `finalize` runs on exit.
    """

    def __init__(self, root: Path, cfg: LeRobotWriterConfig, features: dict):
        from lerobot.configs.video import DepthEncoderConfig
        from lerobot.datasets import LeRobotDataset

        self.root, self.cfg, self.features = Path(root), cfg, features
        # SVT-AV1 writes ~20 info lines per encoded video straight to stderr; errors only (a user's own
        # SVT_LOG wins)
        os.environ.setdefault("SVT_LOG", "1")
        fps = round(cfg.fps)
        if abs(fps - cfg.fps) > 1e-9:
            raise DataError(f"lerobot stores an integer fps; the recipe asks for {cfg.fps}")
        self.ds = LeRobotDataset.create(
            cfg.repo_id, fps, features, root=self.root, robot_type=cfg.robot_type, use_videos=True,
            image_writer_threads=cfg.image_writer_threads,
            rgb_encoder=rgb_encoder_config(cfg),
            depth_encoder=DepthEncoderConfig(preset=cfg.depth_preset) if cfg.depth_preset else None,
            streaming_encoding=cfg.streaming_encoding, encoder_queue_maxsize=cfg.encoder_queue,
        )
        # lerobot's streaming encoder drops a frame when its queue stays full for 0.1 s (upstream
        # #4462: fine for live capture, silent data loss for a converter that reads faster than real
        # time). We apply backpressure instead: wait for room before every add_frame.
        self._encoder = getattr(self.ds.writer, "_streaming_encoder", None)
        self.episodes_written = 0
        self.frames_written = 0
        self._episode_frames = 0  # frames added to the episode lerobot is buffering

    def check_features(self, keys, source) -> None:
        """An episode with feature (and text) `keys` fits this dataset, else one DataError line."""
        keys = set(keys)
        missing = [k for k in self.features if k not in keys]
        extra = sorted(k for k in keys if k not in self.features and k not in TEXT_FEATURES)
        if missing or extra:
            raise DataError(f"episode features differ from the dataset's (missing {missing}, extra {extra})",
                            file=str(source))

    def add_frame(self, frame: dict, task: str) -> None:
        """One frame (feature -> array, or str for text features) through lerobot's ``add_frame``."""
        values = {}
        for key, value in frame.items():
            feature = self.features.get(key)
            if isinstance(value, str):
                if feature is not None:  # a text feature the dataset does not declare is not stored
                    values[key] = value
            else:
                try:
                    values[key] = _frame_value(key, value, feature)
                except ValueError:
                    raise DataError(f"frame {self._episode_frames} of the episode does not fit the dataset's features: "
                                    f"{key} has shape {tuple(np.shape(value))}, the dataset {tuple(feature['shape'])}") from None
        values["task"] = task
        self._wait_for_encoder_room()
        try:
            self.ds.add_frame(values)
        except ValueError as e:  # lerobot's validate_frame: a shape or dtype the dataset does not declare
            raise DataError(f"frame {self._episode_frames} of the episode does not fit the dataset's features: "
                            + " ".join(line.strip() for line in str(e).splitlines() if line.strip())) from None
        self._episode_frames += 1

    def save_episode(self, source) -> int:
        """lerobot's ``save_episode`` for the frames added since the last one. Returns their count."""
        dropped = dict(getattr(self._encoder, "_dropped_frames", {}) or {})
        with hf_progress_bars_off(), distinct_column_stats(), batched_image_embedding():
            self.ds.save_episode(parallel_encoding=self.cfg.parallel_encoding)
        if any(dropped.values()):
            raise DataError(f"lerobot's streaming encoder dropped frames {dropped}; rerun with a larger "
                            "encoder queue or without streaming encoding", file=str(source))
        n, self._episode_frames = self._episode_frames, 0
        self.episodes_written += 1
        self.frames_written += n
        return n

    def write(self, episode: AlignedEpisode, task: str) -> int:
        """add_frame every frame of `episode` with lerobot `task`, then save_episode. Returns the frame count."""
        self.check_features([*episode.frames, *episode.texts], episode.source)
        for k in range(episode.num_frames):
            frame = {key: arr[k] for key, arr in episode.frames.items()}
            frame.update({key: texts[k] for key, texts in episode.texts.items()})
            self.add_frame(frame, task)
        return self.save_episode(episode.source)

    def abort(self) -> None:
        """Stop lerobot's encoder threads of an unfinished episode (the shard folder is thrown away)."""
        if self._episode_frames:
            self.ds.clear_episode_buffer()
            self._episode_frames = 0

    def _wait_for_encoder_room(self, timeout_s: float = 600.0) -> None:
        """Block while a camera's encoder queue is full (lerobot would drop the frame), failing when its
        encoder thread has died (disk full, an encoding error: its queue would never empty again) or
        has made no room for `timeout_s`."""
        queues = getattr(self._encoder, "_frame_queues", None)
        if not queues:
            return
        threads = getattr(self._encoder, "_threads", {})
        deadline = time.monotonic() + timeout_s
        while full := [k for k, q in queues.items() if q.maxsize and q.qsize() >= q.maxsize]:
            for key in full:
                thread = threads.get(key)
                if thread is not None and not thread.is_alive():
                    why = "it exited"
                    with contextlib.suppress(Exception):
                        status, msg = self._encoder._result_queues[key].get_nowait()
                        why = f"{status}: {msg}"
                    raise DataError(f"{key}: lerobot's video encoder stopped ({why}) after "
                                    f"{self._episode_frames} frames of this episode")
            if time.monotonic() > deadline:
                raise DataError(f"{', '.join(full)}: lerobot's video encoder made no progress for {timeout_s:.0f} s "
                                f"(frame {self._episode_frames} of this episode)")
            time.sleep(0.002)

    def finalize(self) -> None:
        self.ds.finalize()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finalize()


@contextlib.contextmanager
def distinct_column_stats():
    """Inside the block, lerobot's episode statistics of a bool ``[T, N]`` feature (the point-cloud
    mask) are computed once per *distinct* column and copied to the columns equal to it.

    lerobot computes min/max/mean/std and five histogram quantiles (5000 bins) for each of the N = 1024
    columns in Python: ~0.25 s per episode on 2 cores, most of ``save_episode``'s own CPU. A mask has
    few distinct columns (all True while >= N points survive; a True prefix of per-frame length
    otherwise). Every statistic of a column depends on that column's values only, and bool sums are
    exact in float32, so the result is identical, value for value and dtype for dtype
    (``tests/test_convert_fastpaths.py::test_distinct_column_stats_are_lerobots``).
    """
    from lerobot.datasets import compute_stats

    original = getattr(compute_stats, "get_feature_stats", None)
    if original is None:  # another lerobot: its own code, unchanged
        yield
        return

    def get_feature_stats(array, axis, keepdims, quantile_list=None):
        if (isinstance(array, np.ndarray) and array.dtype == np.bool_ and array.ndim == 2
                and axis in (0, (0,)) and array.shape[0] >= 2):
            distinct, inverse = np.unique(array, axis=1, return_inverse=True)
            if distinct.shape[1] < array.shape[1]:
                stats = original(np.ascontiguousarray(distinct), axis, keepdims, quantile_list)
                inverse = inverse.reshape(-1)
                return {k: v if k == "count" else v[..., inverse] for k, v in stats.items()}
        return original(array, axis, keepdims, quantile_list)

    compute_stats.get_feature_stats = get_feature_stats
    try:
        yield
    finally:
        compute_stats.get_feature_stats = original


@contextlib.contextmanager
def batched_image_embedding():
    """Inside the block, lerobot's ``save_episode`` embeds the episode's image files (depth stored as
    images) into its Arrow table with one ``embed_table_storage`` call per batch of rows instead of one
    per row: ``embed_table_storage`` re-derives the HF features of the whole schema on every call, the
    larger part of ``embed_images``' cost (~3x faster). The same table -- columns, values, schema
    metadata (with the random HF fingerprint that ``map`` writes in both cases)
    (``tests/test_convert_fastpaths.py::test_batched_image_embedding_is_lerobots``)."""
    from datasets.table import embed_table_storage
    from lerobot.datasets import dataset_writer

    original = getattr(dataset_writer, "embed_images", None)
    if original is None:  # another lerobot: its own code, unchanged
        yield
        return

    def embed_images(dataset):
        fmt = dataset.format
        dataset = dataset.with_format("arrow").map(embed_table_storage, batched=True)
        return dataset.with_format(**fmt)

    dataset_writer.embed_images = embed_images
    try:
        yield
    finally:
        dataset_writer.embed_images = original


def merge_group_size(n: int) -> int:
    """Shards per first-level group when merging `n` shards (0 = one flat ``aggregate_datasets`` call).

    lerobot appends each shard's video to the growing destination mp4 by rewriting it
    (``concatenate_video_files([dst, src], dst)``), so a flat merge of n one-episode shards copies
    O(n^2) video bytes. Merging groups of ~sqrt(n) first and then the groups copies O(n^1.5), and the
    groups can be merged in parallel. Below 16 shards the second level costs more than it saves.
    (The larger, linear cost is lerobot loading each shard's metadata through an HF datasets cache
    build, ~0.5 s per shard: `benchmarks/merge.py` measures both.)
    """
    return 0 if n < 16 else math.isqrt(n - 1) + 1


def merge_datasets(roots: list[Path], repo_id: str, out_root: Path, group: int | None = None,
                   workers: int = 1) -> None:
    """Concatenate finished datasets (in order) into `out_root` with lerobot's ``aggregate_datasets``.

    `group`: shards per first-level merge (None = :func:`merge_group_size`, 0 = flat); the groups go
    into a scratch folder next to `out_root`, `workers` of them at a time (forked processes), and are
    then merged in order, so episode order, indices, videos and stats are those of a flat merge.

    Videos are stream-copied, parquet files concatenated, stats merged. One dataset is hard-linked
    instead (files are never modified in place afterwards: stats.json is replaced atomically). lerobot 0.6.1 writes the merged
    data parquet through ``pa.Table.from_pandas``, which cannot infer the type of a column whose cells
    are 2-D arrays (our ``observation.pointcloud`` [N, 6]) and raises ``ArrowTypeError``. During the
    merge we therefore route that one writer through the dataset's own HF feature schema, exactly as
    lerobot's recorder writes the same column in the first place.
    """
    import shutil

    if len(roots) == 1:  # nothing to concatenate: hard-link the finished dataset (instant, source intact)
        shutil.copytree(roots[0], out_root, copy_function=os.link)
        drop_bool_stats(out_root)
        return
    group = merge_group_size(len(roots)) if group is None else group
    if 1 < group < len(roots):
        scratch = out_root.parent / f".{out_root.name}.groups"
        shutil.rmtree(scratch, ignore_errors=True)
        try:
            jobs = [(roots[k:k + group], repo_id, scratch / f"{k // group:05d}") for k in range(0, len(roots), group)]
            if workers > 1:
                import multiprocessing as mp
                from concurrent.futures import ProcessPoolExecutor

                from lerobot.datasets import aggregate  # noqa: F401 - imported once, inherited by the forks

                with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork")) as pool:
                    list(pool.map(_aggregate, *zip(*jobs)))  # re-raises a group's error here
            else:
                for job in jobs:
                    _aggregate(*job)
            _aggregate([part for _, _, part in jobs], repo_id, out_root)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
    else:
        _aggregate(list(roots), repo_id, out_root)
    drop_bool_stats(out_root)


def _aggregate(roots: list[Path], repo_id: str, out_root: Path) -> None:
    """One ``aggregate_datasets`` call, with the point-cloud column written through its HF schema."""
    from lerobot.datasets import aggregate
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import write_table_one_row_group_per_episode

    import datasets as hf_datasets

    with episode_index_loader():
        features = LeRobotDatasetMetadata(repo_id, root=roots[0]).features
    # pandas cannot concatenate the HF Array2D extension column either: keep one data file per shard
    concatenate_data = not any(len(f["shape"]) > 1 for f in features.values() if f["dtype"] not in ("video", "image"))
    hf_features = get_hf_features_from_features(features)
    original = aggregate.to_parquet_one_row_group_per_episode
    original_images = getattr(aggregate, "to_parquet_with_hf_images", None)

    def typed_writer(df, path):
        if not set(hf_features).issubset(df.columns):
            return original(df, path)
        table = hf_table(df, hf_features)
        if table is None:  # a column our builder does not know: HF's own (slow) encoding
            table = hf_datasets.Dataset.from_dict(df.to_dict(orient="list"), features=hf_features) \
                .with_format("arrow")[:]
        write_table_one_row_group_per_episode(table, path)

    def images_writer(df, path, features=None):
        table = hf_table(df, features, fingerprint=True) if features is not None else None
        if table is None or "episode_index" not in table.column_names:
            return original_images(df, path, features=features)
        write_table_one_row_group_per_episode(table, path)

    aggregate.to_parquet_one_row_group_per_episode = typed_writer
    if original_images is not None:
        aggregate.to_parquet_with_hf_images = images_writer
    # The stream copies remux with movflags=faststart, and FFmpeg's mp4 muxer announces every
    # "second pass" at info level: 180 lines on the terminal for the demo's merge.
    from any2policy.common.log import quiet_libav

    quiet_libav()
    try:
        with (hf_progress_bars_off(), episode_index_loader(),
              hf_cache_in(out_root.parent / f".{out_root.name}.hf-cache")):
            aggregate.aggregate_datasets([repo_id] * len(roots), repo_id, roots=list(roots), aggr_root=out_root,
                                         concatenate_data=concatenate_data)
    finally:
        aggregate.to_parquet_one_row_group_per_episode = original
        if original_images is not None:
            aggregate.to_parquet_with_hf_images = original_images


def hf_table(df, features, fingerprint: bool = False):
    """The Arrow table that lerobot's merge writes for a data frame `df` of frames (the HF ``Features``
    `features` of the dataset), built column by column from numpy, or None when a column is of a kind
    this does not handle (the caller then uses lerobot's own path).

    lerobot builds it with ``datasets.Dataset.from_dict(df.to_dict(orient="list"), features)`` (plus
    ``embed_images`` for image features): every point of every cloud becomes a Python float first,
    ~0.12 s per one-episode shard, twice per shard in a grouped merge. Here: the same column order,
    types, values and schema metadata (``huggingface`` features; with `fingerprint`, the random
    fingerprint that HF's ``map`` in ``embed_images`` adds), ~0.02 s. Image cells must already carry
    their bytes (a finished dataset's do); their path becomes its base name, as ``embed_images`` does.
    ``tests/test_convert_fastpaths.py::test_hf_table_is_lerobots_for_every_column_kind`` compares both builds.
    """
    import pyarrow as pa
    from datasets.arrow_dataset import update_metadata_with_features
    from datasets.features.features import Image, _ArrayXDExtensionType, numpy_to_pyarrow_listarray

    names = list(df.columns)
    if set(names) != set(features):
        return None
    schema = features.arrow_schema
    arrays = []
    try:
        for name in names:
            feature, ftype, values = features[name], schema.field(name).type, df[name].to_numpy()
            if isinstance(feature, Image):
                cells = []
                for c in values:
                    if not isinstance(c, dict) or c.get("bytes") is None:
                        return None
                    path = c.get("path")
                    cells.append({"bytes": c["bytes"], "path": None if path is None else os.path.basename(path)})
                arrays.append(pa.array(cells, type=ftype))
            elif isinstance(ftype, _ArrayXDExtensionType):
                storage = numpy_to_pyarrow_listarray(np.stack(values)).cast(ftype.storage_type)
                arrays.append(pa.ExtensionArray.from_storage(ftype, storage))
            elif pa.types.is_list(ftype) or pa.types.is_fixed_size_list(ftype):
                if not pa.types.is_primitive(ftype.value_type):
                    return None
                stacked = np.stack(values) if values.dtype == object else values
                if stacked.ndim != 2:
                    return None
                arrays.append(numpy_to_pyarrow_listarray(stacked).cast(ftype))
            elif pa.types.is_primitive(ftype) or pa.types.is_string(ftype):
                if values.dtype == object and not pa.types.is_string(ftype):
                    return None
                arrays.append(pa.array(values, type=ftype))
            else:
                return None
    except (ValueError, TypeError, pa.ArrowException):
        return None
    table = update_metadata_with_features(pa.Table.from_arrays(arrays, names=names), features)
    if fingerprint:
        import json

        from datasets.fingerprint import generate_random_fingerprint

        meta = json.loads(table.schema.metadata[b"huggingface"])
        meta["fingerprint"] = generate_random_fingerprint()
        table = table.replace_schema_metadata({"huggingface": json.dumps(meta)})
    return table


def load_episode_index(local_dir: Path):
    """What lerobot's ``io_utils.load_episodes`` returns -- the ``meta/episodes`` rows without their
    ``stats/*`` columns, as an HF dataset with the same features and values -- read with pyarrow.

    lerobot reads every column through ``datasets.Dataset.from_parquet`` (an Arrow cache build under
    ``~/.cache/huggingface``) and then drops the stats: with a point-cloud mask those are ~120 nested
    columns, and HF's feature handling of them costs ~0.25 s per one-episode shard on 2 cores, the
    larger part of the merge's per-shard cost. Reading only the columns kept takes ~25 ms.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    import datasets as hf_datasets

    paths = sorted((Path(local_dir) / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise FileNotFoundError(f"Provided directory does not contain any parquet file: {local_dir}")
    keep = [n for n in pq.read_schema(paths[0]).names if not n.startswith("stats/")]
    return hf_datasets.Dataset(pa.concat_tables([pq.read_table(p, columns=keep) for p in paths]))


@contextlib.contextmanager
def episode_index_loader():
    """Inside the block, lerobot's metadata loads ``meta/episodes`` through :func:`load_episode_index`
    (same rows, features and values; lerobot's own loader if ours fails on a layout it does not know).
    Used around the merge and the instruction assets, in one thread at a time."""
    from lerobot.datasets import dataset_metadata

    original = getattr(dataset_metadata, "load_episodes", None)
    if original is None:  # another lerobot: its own code, unchanged
        yield
        return

    def load(local_dir):
        try:
            return load_episode_index(local_dir)
        except Exception:  # noqa: BLE001 - lerobot's reader decides (and reports) what is wrong
            return original(local_dir)

    dataset_metadata.load_episodes = load
    try:
        yield
    finally:
        dataset_metadata.load_episodes = original


@contextlib.contextmanager
def hf_cache_in(folder: Path):
    """HF ``datasets``' Arrow cache (lerobot's merge reads each shard's data parquet through
    ``Dataset.from_parquet``, which caches a copy) in `folder`, deleted on exit: not under
    ``~/.cache/huggingface``, where every conversion used to leave one cache folder per shard."""
    import shutil

    from datasets import config as hf_config

    original = hf_config.HF_DATASETS_CACHE
    hf_config.HF_DATASETS_CACHE = Path(folder)
    try:
        yield
    finally:
        hf_config.HF_DATASETS_CACHE = original
        shutil.rmtree(folder, ignore_errors=True)


def drop_bool_stats(root: Path) -> list[str]:
    """Remove bool features (the point-cloud mask) from ``meta/stats.json``; returns their names.

    lerobot computes a mean/std for a bool feature, and its normaliser then computes
    ``(mask - mean) / std`` on a bool tensor, which torch refuses ("Subtraction ... with two bool
    tensors"): `lerobot-train --policy.type=act` crashes on the first batch. A mask has no meaningful
    normalisation; without a stats entry lerobot passes the feature through unchanged (IDENTITY).
    The per-episode stats in ``meta/episodes`` keep the mask's counts.
    """
    import json

    from any2policy.common.io import atomic_write_text

    info = json.loads((root / "meta" / "info.json").read_text())
    bools = [k for k, f in info["features"].items() if f["dtype"] == "bool"]
    path = root / "meta" / "stats.json"
    if bools and path.is_file():
        stats = json.loads(path.read_text())
        for k in bools:
            stats.pop(k, None)
        atomic_write_text(path, json.dumps(stats, indent=4) + "\n")
    return bools
