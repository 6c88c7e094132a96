"""Dataset card: HF front matter, tables read back from a real (tiny) LeRobot dataset and its
any2policy sidecars, a 'how to load' snippet that runs, and the real SO-101 dataset's metadata."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from _synth_modalities import make_dataset

from any2policy.common.errors import DataError
from any2policy.common.io import atomic_write_json
from any2policy.data.instructions import build_instruction_assets, parse_tasks
from any2policy.data.writers.card import render_dataset_card, write_dataset_card

EPISODES = [("open the drawer", 4), ("press the button", 3), ("open the drawer", 5)]


def diag(frames: int, dropped: int, p99: float, held: int) -> dict:
    """Per-episode diagnostics in the aligner's format (any2policy.data.sync)."""
    return {"fps": 10, "grid_points": frames + dropped, "frames": frames, "dropped_frames": dropped, "t0_ns": 0,
            "topics": {
                "/camera/image": {"feature": "observation.images.scene", "sync": "nearest", "count": frames,
                                  "rate_hz": 30.0, "abs_dt_s": {"p50": 0.004, "p90": 0.01, "p99": p99, "max": p99},
                                  "exact": 0, "nearest": frames, "interpolated": 0, "held": 0, "dropped": dropped,
                                  "duplicates": 1, "out_of_order": 0, "stamp_fallback": 0},
                "/cmd": {"feature": "action", "sync": "hold", "count": 3 * frames, "rate_hz": 29.0,
                         "abs_dt_s": {"p50": 0.01, "p90": 0.02, "p99": 0.03, "max": 0.03},
                         "exact": 0, "nearest": 0, "interpolated": 0, "held": held, "dropped": 0,
                         "duplicates": 0, "out_of_order": 2, "stamp_fallback": 0}}}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("card") / "drawer-demo", EPISODES)
    side = root / "meta" / "any2policy"
    atomic_write_json(side / "episodes.json", {
        str(i): {"source": f"/data/rec_{i // 2}.mcap", "task": t, "task_name": None, "split": s, "success": ok}
        for i, ((t, _), s, ok) in enumerate(zip(EPISODES, ["train", "train", "test"], [True, False, True]))})
    atomic_write_json(side / "sync.json", {"0": diag(4, 1, 0.02, 4), "1": diag(3, 0, 0.05, 3), "2": diag(5, 0, 0.01, 5)})
    spec = parse_tasks({"voices": ["en-us", "en-us+f3"], "tasks": {"drawer-open": {
        "texts": ["open the drawer", "pull the drawer open"], "held_out": {"texts": [1]}}}})
    build_instruction_assets(root, spec, [
        {"episode_index": 0, "task_index": 0, "task": "open the drawer", "task_name": "drawer-open"},
        {"episode_index": 1, "task_index": 1, "task": "press the button", "task_name": None},
        {"episode_index": 2, "task_index": 0, "task": "open the drawer", "task_name": "drawer-open"}])
    path = write_dataset_card(root, {"license": "apache-2.0", "pretty_name": "Drawer demo", "tags": ["sawyer"]})
    return root, path.read_text()


def front_matter(card: str) -> dict:
    m = re.match(r"^---\n(.*?)\n---\n", card, re.DOTALL)
    assert m, "no YAML front matter"
    return yaml.safe_load(m.group(1))


def table(card: str, heading: str) -> list[list[str]]:
    """Cells of the first Markdown table in section `## heading` (header and rule skipped)."""
    section = card.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("|")][2:]
    return [[c.strip() for c in re.split(r"(?<!\\)\|", ln)[1:-1]] for ln in lines]


@pytest.mark.xdist_group("card")
def test_front_matter_is_a_valid_hugging_face_dataset_card(dataset):
    from huggingface_hub import DatasetCard

    root, card = dataset
    fm = front_matter(card)
    assert fm["license"] == "apache-2.0" and fm["task_categories"] == ["robotics"]
    assert {"LeRobot", "any2policy", "sawyer"} <= set(fm["tags"])
    assert fm["configs"] == [{"config_name": "default", "data_files": "data/chunk-*/file-*.parquet"}]
    assert fm["size_categories"] == ["n<1K"] and fm["pretty_name"] == "Drawer demo"
    parsed = DatasetCard(card)
    assert parsed.data.license == "apache-2.0" and "robotics" in parsed.data.task_categories
    assert list(root.glob("data/chunk-*/file-*.parquet"))  # the data_files glob matches the files
    assert "$" not in card.replace("${", "")  # every placeholder was filled


@pytest.mark.xdist_group("card")
def test_summary_features_and_tasks_tables(dataset):
    _, card = dataset
    # lerobot's info.json says all-train (its splits are index ranges): the card says where the split is
    assert "| episodes | 3 (test: 1, train: 2; per episode in `meta/any2policy/episodes.json` - lerobot's " \
           "`meta/info.json` lists every episode as train, so give `lerobot-train --dataset.episodes` the train ones) |" in card
    assert "| frames | 12 at 10 fps (0.0 min) |" in card
    assert "| success | 2 / 3 episodes |" in card
    feats = {r[0]: r for r in table(card, "Features")}
    assert set(feats) == {"`observation.images.scene`", "`observation.state`", "`action`", "`instruction.text`"}
    assert feats["`observation.images.scene`"][1:3] == ["video", "(32, 48, 3)"]
    assert feats["`observation.state`"][3] == "j1, j2"
    tasks = table(card, "Tasks")
    assert tasks == [["0", "open the drawer", "2", "9"], ["1", "press the button", "1", "3"]]


@pytest.mark.xdist_group("card")
def test_instruction_modalities_counts(dataset):
    _, card = dataset
    rows = {r[0]: r for r in table(card, "Instruction modalities")}
    assert rows["0"] == ["0", "drawer-open", "1 / 1", "en-us, en-us+f3", "2 / 2", "0 / 0", "0 / 0"]
    assert rows["1"] == ["1", "—", "1 / 0", "en-us, en-us+f3", "2 / 0", "0 / 0", "0 / 0"]


@pytest.mark.xdist_group("card")
def test_sync_summary_aggregates_every_episode(dataset):
    _, card = dataset
    assert "Summary over 3 episode(s): 12 frames kept of 13 grid points, 1 dropped (7.69 %)." in card
    rows = {r[0]: r for r in table(card, "Synchronisation")}
    cam = rows["`/camera/image`"]
    assert cam[1:4] == ["`observation.images.scene`", "nearest", "30.00"]
    assert cam[4] == "4.00 / 50.00 / 50.00"  # median p50, worst p99, worst max, in ms
    assert cam[6] == "12" and cam[9] == "1" and cam[10] == "3"  # nearest, dropped, repaired
    assert rows["`/cmd`"][8] == "12" and rows["`/cmd`"][10] == "6"  # held, out-of-order repaired


@pytest.mark.xdist_group("card")
def test_sources_and_the_how_to_load_snippet_runs(dataset):
    root, card = dataset
    assert "2 recording(s):" in card and "- `rec_0.mcap`: 2 episode(s)" in card
    code = card.split("```python\n", 1)[1].split("```", 1)[0]
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - our own generated snippet
    assert scope["frame"]["observation.state"].shape == (2,)
    assert scope["assets"]["texts"] == ["open the drawer"] and len(scope["assets"]["audio"]) == 2
    assert [p.name for p in root.glob(".README.md*")] == []


def test_real_so101_dataset_card_from_its_metadata(real_data):
    card = render_dataset_card(real_data / "so101_lerobot_v30", {"license": "mit"})
    fm = front_matter(card)
    assert fm["license"] == "mit" and fm["size_categories"] == ["1K<n<10K"]
    assert table(card, "Tasks") == [["0", "pick and place", "6", "1782"]]
    assert "| frames | 1782 at 30 fps (1.0 min) |" in card and "`so101_follower`" in card
    feats = {r[0]: r for r in table(card, "Features")}
    assert feats["`observation.images.wrist`"][1:4] == ["video", "(360, 640, 3)", "av1, yuv420p"]
    assert "InstructionAssets" not in card  # no any2policy assets in that dataset: no snippet for them


def test_not_a_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(DataError, match="meta/info.json missing"):
        write_dataset_card(tmp_path)
    assert not (tmp_path / "README.md").exists()


def test_card_templates_ship_inside_the_wheel():
    """The templates live in cards/; a non-editable install has no cards/ folder, so the wheel carries
    them as any2policy/cards/ (convert and train failed after their work with 'template missing')."""
    import tomllib

    from any2policy.common.io import card_template

    root = Path(__file__).resolve().parents[1]
    included = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["hatch"]["build"]["targets"]["wheel"]["force-include"]
    for name in ("dataset_card.md", "model_card.md"):
        assert card_template(name).is_file()
        assert included[f"cards/{name}"] == f"any2policy/cards/{name}" and (root / "cards" / name).is_file()


def test_the_card_says_how_depth_is_stored():
    """PNG depth (depth_codec: image) is lossless uint16 mm; lerobot's depth videos are 12-bit log codes
    (the card called every depth 'native depth videos')."""
    from any2policy.data.writers.card import _feature_summary

    png = {"features": {"observation.images.scene_depth": {"dtype": "image", "shape": [128, 128, 1]}}}
    video = {"features": {"observation.images.scene_depth": {"dtype": "video", "shape": [128, 128, 1],
                                                             "info": {"is_depth_map": True}}}}
    assert "lossless 16-bit PNG" in _feature_summary(png, []) and "video" not in _feature_summary(png, [])
    assert "12-bit, log-quantised" in _feature_summary(video, ["av1"]) and "PNG" not in _feature_summary(video, ["av1"])


def test_recordings_sharing_a_file_name_are_two_sources():
    """robotA/episode_000 and robotB/episode_000: the card counted one recording with two episodes."""
    from any2policy.data.writers.card import _sources

    text = _sources({"0": {"source": "/logs/robotA/episode_000"}, "1": {"source": "/logs/robotB/episode_000"},
                     "2": {"source": "/logs/robotB/episode_000"}})
    assert text.startswith("2 recording(s):")
    assert "`robotA/episode_000`: 1 episode(s)" in text and "`robotB/episode_000`: 2 episode(s)" in text
