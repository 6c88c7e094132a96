"""The converter's fast paths around lerobot's writer and merge give exactly what lerobot's own code gives.

`writers/lerobot.py` replaces three slow lerobot/HF steps while lerobot writes and merges the dataset:
the point-cloud mask's per-episode stats (once per distinct column), the merge's reading of
``meta/episodes`` (pyarrow, without the stats columns) and its rebuilding of each data file's Arrow
table (from numpy, not Python lists). Each is checked against lerobot's own path on the same input.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _synth_convert import rig_recipe, write_rig_mcap

from any2policy.data.convert import convert_recording
from any2policy.data.recipe import Recipe
from any2policy.data.writers import lerobot as writer

pytestmark = pytest.mark.xdist_group("convert")

RECIPE = rig_recipe(pointcloud={"from": "observation.images.scene_depth", "rgb_from": "observation.images.scene",
                                "num_points": 64, "voxel_size": 0.0})


def _make_shards(d: Path, depth_codec: str) -> list[Path]:
    """Three one-recording shards, as `convert` makes them."""
    write_rig_mcap(d / "a.mcap", seconds=1.0, seed=0, metadata={"task": "pick"})
    write_rig_mcap(d / "b.mcap", seconds=1.2, seed=1, text="put it in the box")
    write_rig_mcap(d / "c.mcap", seconds=0.8, seed=2)
    recipe = Recipe.from_dict(RECIPE)
    recipe.depth_codec = depth_codec
    staging = d / "staging"
    staging.mkdir()
    out = []
    for name in ("a", "b", "c"):
        res = convert_recording(str(d / f"{name}.mcap"), recipe, str(staging), write_mcap=False)
        assert res.error is None, res.error
        out.append(staging / res.shard / "ds")
    return out


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> list[Path]:
    """Depth as images: the merge's HF image path (``to_parquet_with_hf_images``)."""
    return _make_shards(tmp_path_factory.mktemp("fast"), "image")


@pytest.fixture(scope="module")
def video_shards(tmp_path_factory) -> list[Path]:
    """Depth as video: the merge's pandas path, with the point cloud written through its HF schema."""
    return _make_shards(tmp_path_factory.mktemp("fastv"), "hevc")


def _strip_fingerprint(table):
    """HF stores a random fingerprint in the schema metadata of what ``embed_images`` wrote: it differs
    between any two runs of lerobot's own merge."""
    md = dict(table.schema.metadata or {})
    if b"huggingface" in md:
        hf = json.loads(md[b"huggingface"])
        has = hf.pop("fingerprint", None) is not None
        md[b"huggingface"] = json.dumps(hf).encode()
        return table.replace_schema_metadata(md), has
    return table, False


def _assert_same_files(a: Path, b: Path) -> None:
    import pyarrow.parquet as pq

    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        if rel.suffix == ".parquet":
            (ta, fa), (tb, fb) = (_strip_fingerprint(pq.read_table(root / rel)) for root in (a, b))
            assert ta.equals(tb, check_metadata=True), rel
            assert fa == fb, rel
            assert pq.ParquetFile(a / rel).metadata.num_row_groups == pq.ParquetFile(b / rel).metadata.num_row_groups
        elif rel.suffix == ".json":
            assert json.loads((a / rel).read_text()) == json.loads((b / rel).read_text()), rel
        else:
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


@pytest.mark.parametrize(("depth", "group"), [("image", 0), ("image", 2), ("video", 0)])
def test_merge_fast_paths_equal_lerobots_own(request, tmp_path, monkeypatch, depth, group):
    shards = request.getfixturevalue("shards" if depth == "image" else "video_shards")
    fast = tmp_path / "fast"
    writer.merge_datasets(shards, "local/rig", fast, group=group)

    def lerobots_loader(local_dir):
        raise RuntimeError("use lerobot's own")

    monkeypatch.setattr(writer, "hf_table", lambda *a, **k: None)
    monkeypatch.setattr(writer, "load_episode_index", lerobots_loader)
    slow = tmp_path / "slow"
    writer.merge_datasets(shards, "local/rig", slow, group=group)
    _assert_same_files(slow, fast)


def test_load_episode_index_is_lerobots(shards, tmp_path):
    from lerobot.datasets.io_utils import load_episodes

    merged = tmp_path / "merged"
    writer.merge_datasets(shards, "local/rig", merged, group=0)
    for root in (shards[0], merged):
        ours, theirs = writer.load_episode_index(root), load_episodes(root)
        assert ours.features == theirs.features and ours.column_names == theirs.column_names
        assert ours.to_pandas().equals(theirs.to_pandas())
        assert ours[len(ours) - 1] == theirs[len(theirs) - 1]


def test_hf_table_is_lerobots_for_every_column_kind(shards):
    """The data file of a shard (an image column, fixed-length lists, a 2-D array, a string, scalars),
    rebuilt by lerobot's writer and by ours."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import embed_images

    import datasets as hf_datasets

    root = shards[1]
    features = get_hf_features_from_features(LeRobotDatasetMetadata("local/rig", root=root).features)
    kinds = {type(f).__name__ for f in features.values()}
    assert {"Image", "List", "Array2D", "Value"} <= kinds
    df = hf_datasets.Dataset.from_parquet(str(next((root / "data").rglob("*.parquet")))).to_pandas()
    df["episode_index"] += 7
    df["index"] += 100
    theirs = embed_images(hf_datasets.Dataset.from_dict(df.to_dict(orient="list"), features=features))
    theirs = theirs.with_format("arrow")[:]
    ours = writer.hf_table(df, features, fingerprint=True)
    (t, tf), (o, of) = _strip_fingerprint(theirs), _strip_fingerprint(ours)
    assert o.equals(t, check_metadata=True) and tf and of
    plain = hf_datasets.Dataset.from_dict(df.to_dict(orient="list"), features=features).with_format("arrow")[:]
    assert writer.hf_table(df, features).equals(plain, check_metadata=True)  # the non-image writer's table
    cells = df["observation.images.scene_depth"].tolist()
    cells[0] = {"bytes": None, "path": "frame_000000.tiff"}
    df["observation.images.scene_depth"] = cells
    assert writer.hf_table(df, features) is None  # not embedded yet: lerobot's path embeds it


@pytest.mark.parametrize("kind", ["all_true", "prefix", "random", "all_false", "two_frames"])
def test_distinct_column_stats_are_lerobots(kind):
    from lerobot.datasets import compute_stats

    rng = np.random.default_rng(3)
    t = 2 if kind == "two_frames" else 27
    mask = {"all_true": np.ones((t, 1024), bool), "all_false": np.zeros((t, 1024), bool),
            "random": rng.random((t, 1024)) > 0.5, "two_frames": rng.random((t, 1024)) > 0.9,
            "prefix": np.arange(1024)[None] < rng.integers(0, 1025, t)[:, None]}[kind]
    lerobots = compute_stats.get_feature_stats
    theirs = lerobots(mask, axis=0, keepdims=False)
    with writer.distinct_column_stats():
        ours = compute_stats.get_feature_stats(mask, axis=0, keepdims=False)
        other = compute_stats.get_feature_stats(rng.random((t, 5)).astype(np.float32), axis=0, keepdims=False)
    assert compute_stats.get_feature_stats is lerobots and other["mean"].shape == (5,)
    assert theirs.keys() == ours.keys()
    for k in theirs:
        assert theirs[k].dtype == ours[k].dtype and theirs[k].shape == ours[k].shape, k
        np.testing.assert_array_equal(theirs[k], ours[k], err_msg=k)


@pytest.mark.parametrize("depth_codec", ["image", "hevc"])
def test_a_shard_written_with_the_fast_paths_is_lerobots(request, tmp_path, monkeypatch, depth_codec):
    """A whole shard written again without :func:`distinct_column_stats` and
    :func:`batched_image_embedding`: the same data, episode stats, stats, info and videos."""
    import contextlib

    shards = request.getfixturevalue("shards" if depth_codec == "image" else "video_shards")
    recipe = Recipe.from_dict(RECIPE)
    recipe.depth_codec = depth_codec
    src = Path(json.loads((shards[1].parent / "shard.json").read_text())["source"])
    monkeypatch.setattr(writer, "distinct_column_stats", contextlib.nullcontext)
    monkeypatch.setattr(writer, "batched_image_embedding", contextlib.nullcontext)
    res = convert_recording(str(src), recipe, str(tmp_path), write_mcap=False)
    assert res.error is None
    _assert_same_files(tmp_path / res.shard / "ds", shards[1])


def test_batched_image_embedding_is_lerobots(tmp_path):
    from lerobot.datasets import dataset_writer
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from PIL import Image

    import datasets as hf_datasets

    features = get_hf_features_from_features({
        "depth": {"dtype": "image", "shape": (8, 8, 1), "names": ["height", "width", "channels"]},
        "cloud": {"dtype": "float32", "shape": (16, 6), "names": None},
        "text": {"dtype": "string", "shape": (1,), "names": None}})
    rng = np.random.default_rng(0)
    paths = []
    for i in range(30):
        paths.append(str(tmp_path / f"frame-{i:06d}.tiff"))
        Image.fromarray(rng.integers(0, 5000, (8, 8), dtype=np.uint16)).save(paths[-1])
    data = {"depth": paths, "cloud": rng.random((30, 16, 6), dtype=np.float32), "text": ["pick"] * 30}

    def embedded(fn):
        ds = fn(hf_datasets.Dataset.from_dict(data, features=features, split="train"))
        return _strip_fingerprint(ds.with_format("arrow")[:])

    theirs = embedded(dataset_writer.embed_images)
    with writer.batched_image_embedding():
        ours = embedded(dataset_writer.embed_images)
    assert theirs[1] and ours[1]  # both carry HF's fingerprint
    assert ours[0].equals(theirs[0], check_metadata=True)
    assert ours[0].column("depth")[3].as_py()["bytes"] == Path(paths[3]).read_bytes()


def test_merge_leaves_no_hf_datasets_cache(shards, tmp_path, monkeypatch):
    """lerobot's merge reads each shard's data through ``Dataset.from_parquet``, which caches an Arrow
    copy: it goes to a scratch folder of the merge, not to the user's HF cache."""
    from datasets import config as hf_config

    cache = tmp_path / "hf-cache"
    cache.mkdir()
    monkeypatch.setattr(hf_config, "HF_DATASETS_CACHE", cache)
    out = tmp_path / "merged"
    writer.merge_datasets(shards, "local/rig", out, group=0)
    assert list(cache.iterdir()) == []
    assert hf_config.HF_DATASETS_CACHE == cache
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hf-cache", "merged"]
