"""The episodes sidecar the converter writes (a dict keyed by episode index) gives the training split."""

import json

from any2policy.encoders.dataset import episode_splits


def test_converter_layout_keyed_by_episode_index(tmp_path):
    side = tmp_path / "meta" / "any2policy"
    side.mkdir(parents=True)
    (side / "episodes.json").write_text(json.dumps({"0": {"split": "train", "task": "a"},
                                                    "1": {"split": "test", "task": "a"},
                                                    "2": {"task": "b"}}))
    assert episode_splits(tmp_path) == {0: "train", 1: "test", 2: "train"}


def test_row_list_layout_and_missing_sidecar(tmp_path):
    assert episode_splits(tmp_path) == {}
    side = tmp_path / "meta" / "any2policy"
    side.mkdir(parents=True)
    (side / "episodes.json").write_text(json.dumps([{"episode_index": 3, "split": "val"}]))
    assert episode_splits(tmp_path) == {3: "val"}
