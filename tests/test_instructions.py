"""Instruction assets: tasks.yaml validation, assets built from a real (tiny) LeRobot dataset, the
held-out split, fallback for tasks without an entry, recorded speech, the loader, atomic rebuild."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest
from _synth_modalities import CAMERA, H, W, frame_pixels, identify, make_dataset

from any2policy.common.errors import ConfigError, DataError
from any2policy.data import tts
from any2policy.data.instructions import (
    INDEX_FILE,
    InstructionAssets,
    build_instruction_assets,
    load_tasks_yaml,
    parse_tasks,
    read_mp4,
)

TASKS_YAML = """
voices: [en-us, en-gb+f3]
tasks:
  drawer-open:
    texts: [open the drawer, pull the drawer open, slide the drawer out]
    goal_images: {episodes: [0, 2], frame: last}
    demo_videos: {episodes: [0, 1, 2], camera: observation.images.scene, max_frames: 4}
    held_out: {texts: [2], voices: [en-gb+f3], goal_images: [1], demo_videos: [2]}
  button-press:
    texts: [press the button, push the button down]
    voices: [en-us+f3]
    goal_images: {episodes: [1], frame: first}
  not-recorded:
    texts: [juggle three balls]
"""

EPISODES = [("open the drawer", 6), ("press the button", 5), ("open the drawer", 7),
            ("press the button", 4), ("close the window", 5), ("open the drawer", 9)]
NAMES = ["drawer-open", "button-press", "drawer-open", "button-press", None, "drawer-open"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = make_dataset(tmp_path_factory.mktemp("ds") / "tiny", EPISODES)
    meta = LeRobotDatasetMetadata("local/tiny", root=root)
    task_index = {t: int(i) for t, i in zip(meta.tasks.index, meta.tasks["task_index"])}
    rows = [{"episode_index": e, "task_index": task_index[t], "task": t, "task_name": n,
             "split": "test" if e == 5 else "train"} for e, ((t, _), n) in enumerate(zip(EPISODES, NAMES))]
    spec_path = root.parent / "tasks.yaml"
    spec_path.write_text(TASKS_YAML)
    index = build_instruction_assets(root, load_tasks_yaml(spec_path), rows)
    return root, rows, task_index, index


@pytest.mark.xdist_group("instructions")
def test_index_lists_every_task_with_its_assets(dataset):
    root, _, task_index, index = dataset
    on_disk = json.loads((root / INDEX_FILE).read_text())
    assert on_disk == json.loads(json.dumps(index))
    assert set(index) == {str(i) for i in task_index.values()}
    drawer = index[str(task_index["open the drawer"])]
    assert drawer["name"] == "drawer-open" and drawer["task"] == "open the drawer"
    assert drawer["texts"][1] == "pull the drawer open"
    assert drawer["text_splits"] == ["train", "train", "test"]
    assert len(drawer["audio"]) == 3 * 2  # k texts x voices
    assert len(drawer["goal_images"]) == 2 and len(drawer["demo_videos"]) == 3
    for asset in drawer["audio"] + drawer["goal_images"] + drawer["demo_videos"]:
        assert (root / asset["path"]).is_file()
        assert asset["path"].startswith(f"meta/any2policy/instructions/{task_index['open the drawer']:03d}/")
    assert (root / drawer["text_json"]).is_file()
    assert not list((root / "meta" / "any2policy").glob(".*.tmp"))


@pytest.mark.xdist_group("instructions")
def test_held_out_assets_are_tagged_test(dataset):
    _, _, task_index, index = dataset
    drawer = index[str(task_index["open the drawer"])]
    for a in drawer["audio"]:
        assert a["split"] == ("test" if a["text_index"] == 2 or a["voice"] == "en-gb+f3" else "train"), a
    assert [g["split"] for g in drawer["goal_images"]] == ["train", "test"]
    assert [d["split"] for d in drawer["demo_videos"]] == ["train", "train", "test"]


@pytest.mark.xdist_group("instructions")
def test_goal_images_come_from_the_designated_episode_and_frame(dataset):
    root, _, task_index, _ = dataset
    assets = InstructionAssets(root)
    drawer = assets.for_task(task_index["open the drawer"], split=None)
    # drawer-open episodes in order are 0, 2, 5; goal ordinals [0, 2] -> episodes 0 and 5, last frame
    assert [identify(g) for g in drawer["goal_images"]] == [(0, 5), (5, 8)]
    assert drawer["goal_images"][0].shape == (H, W, 3) and drawer["goal_images"][0].dtype == np.uint8
    e = assets.entry(task_index["open the drawer"])
    assert [(g["episode_index"], g["frame_index"]) for g in e["goal_images"]] == [(0, 5), (5, 8)]
    button = assets.for_task(task_index["press the button"])
    # button-press episodes are 1, 3; ordinal 1 -> episode 3, first frame
    assert [identify(g) for g in button["goal_images"]] == [(3, 0)]
    # close to the recorded frame through AV1 + PNG
    diff = np.abs(button["goal_images"][0].astype(int) - frame_pixels(3, 0)).mean()
    assert diff < 6, diff


@pytest.mark.xdist_group("instructions")
def test_demo_videos_are_evenly_subsampled_clips(dataset):
    root, _, task_index, index = dataset
    demos = InstructionAssets(root).for_task(task_index["open the drawer"], split=None)["demo_videos"]
    entries = index[str(task_index["open the drawer"])]["demo_videos"]
    assert [d["episode_index"] for d in entries] == [0, 2, 5]
    # episode 2 has 7 frames -> 4 frames at indices 0, 2, 4, 6 ; episode 5: 9 frames -> 0, 3, 5, 8
    assert [identify(f) for f in demos[1]] == [(2, 0), (2, 2), (2, 4), (2, 6)]
    assert [identify(f) for f in demos[2]] == [(5, 0), (5, 3), (5, 5), (5, 8)]
    assert demos[0].shape == (4, H, W, 3) and demos[0].dtype == np.uint8
    assert entries[1]["fps"] == pytest.approx(10 * 3 / 6)
    assert read_mp4(root / entries[0]["path"]).shape == (4, H, W, 3)


@pytest.mark.xdist_group("instructions")
def test_audio_is_the_speech_of_each_text_in_each_voice(dataset):
    root, _, task_index, index = dataset
    drawer = index[str(task_index["open the drawer"])]
    a = next(x for x in drawer["audio"] if x["text_index"] == 1 and x["voice"] == "en-us")
    pcm, sr = tts.read_wav(root / a["path"])
    assert sr == 16000 and pcm.ndim == 1 and pcm.dtype == np.int16
    np.testing.assert_array_equal(pcm, tts.speak("pull the drawer open", voice="en-us"))
    train = InstructionAssets(root).for_task(task_index["open the drawer"], split="train")
    assert train["texts"] == ["open the drawer", "pull the drawer open"]
    assert train["voices"] == ["en-us", "en-us"] and len(train["audio"]) == 2
    assert len(train["goal_images"]) == 1 and len(train["demo_videos"]) == 2
    test = InstructionAssets(root).for_task(task_index["open the drawer"], split="test")
    assert test["texts"] == ["slide the drawer out"] and len(test["audio"]) == 4
    button = index[str(task_index["press the button"])]
    assert {x["voice"] for x in button["audio"]} == {"en-us+f3"}  # the task's own voices


@pytest.mark.xdist_group("instructions")
def test_task_without_entry_gets_its_recorded_text_and_speech(dataset):
    root, _, task_index, index = dataset
    window = index[str(task_index["close the window"])]
    assert window["name"] is None and window["texts"] == ["close the window"]
    assert [a["voice"] for a in window["audio"]] == ["en-us", "en-gb+f3"]
    assert window["goal_images"] == [] and window["demo_videos"] == []
    got = InstructionAssets(root).for_task(task_index["close the window"])
    assert got["texts"] == ["close the window"] and len(got["audio"]) == 2


class MemoryFrames:
    """A FrameSource over in-memory frames (what a converter can pass instead of re-reading videos)."""

    def __init__(self, episode: int, n: int, fps: float = 20.0, odd: bool = False):
        self.length, self.fps, self.episode, self.odd = n, fps, episode, odd

    def cameras(self):
        return [CAMERA]

    def frames(self, camera, indices):
        frames = np.stack([frame_pixels(self.episode, int(i) % self.length) for i in indices])
        return frames[:, :-1, :-1] if self.odd else frames  # 31 x 47: not yuv420p-friendly


def test_frames_reader_rows_and_recorded_audio_without_a_lerobot_dataset(tmp_path):
    spec = parse_tasks({"voices": ["en-us"], "tasks": {"reach": {
        "texts": ["reach the goal"], "demo_videos": {"episodes": [0], "max_frames": 64},
        "goal_images": {"episodes": [0], "frame": -2}}}})
    speech = tts.speak("reach the red goal", voice="en-gb")
    stereo_22k = np.repeat(tts.resample(speech, 16000, 22050)[:, None], 2, axis=1)
    rows = [{"episode_index": 0, "task_index": 0, "task": "reach the goal", "task_name": "reach", "split": "test",
             "frames_reader": MemoryFrames(0, 12, odd=True), "audio": {"samples": stereo_22k, "sample_rate": 22050}}]
    index = build_instruction_assets(tmp_path, spec, rows)
    e = index["0"]
    assert e["goal_images"][0]["frame_index"] == 10
    assert e["demo_videos"][0]["num_frames"] == 12 and e["demo_videos"][0]["fps"] == pytest.approx(20.0)
    recorded = [a for a in e["audio"] if a["voice"] == "recorded"]
    assert recorded and recorded[0]["split"] == "test" and recorded[0]["text_index"] == 0
    pcm, sr = tts.read_wav(tmp_path / recorded[0]["path"])
    assert sr == 16000 and pcm.ndim == 1 and abs(len(pcm) - len(speech)) <= 2
    clip = InstructionAssets(tmp_path).for_task(0, split=None)["demo_videos"][0]
    assert clip.shape == (12, H - 1, W - 1, 3)  # the encoder's padding row/column is cropped on read
    assert [identify(f)[1] for f in clip] == list(range(12))

    # a rebuild replaces the whole asset folder: files of a dropped task disappear
    rows2 = [dict(rows[0], task_index=1, audio=None)]
    build_instruction_assets(tmp_path, spec, rows2)
    assert not (tmp_path / "meta/any2policy/instructions/000").exists()
    assert set(json.loads((tmp_path / INDEX_FILE).read_text())) == {"1"}


@pytest.mark.parametrize("text, message", [
    ("tasks: {a: {texts: []}}", "tasks.a.texts: must not be empty"),
    ("tasks: {a: {goal_images: {episodes: [0]}}}", "tasks.a: missing key 'texts'"),
    ("tasks: {a: {texts: [x], colour: red}}", r"tasks.a: unknown key\(s\) \['colour'\]"),
    ("tasks: {a: {texts: [x], goal_images: {episodes: [zero]}}}", "tasks.a.goal_images.episodes: must be a list of integers"),
    ("tasks: {a: {texts: [x], goal_images: {episodes: [0], frame: middle}}}", "tasks.a.goal_images.frame"),
    ("tasks: {a: {texts: [x], demo_videos: {episodes: [0], max_frames: 1}}}", "max_frames: must be an integer >= 2"),
    ("tasks: {a: {texts: [x, y], held_out: {texts: [2]}}}", "tasks.a.held_out.texts: index 2 is out of range"),
    ("tasks: {a: {texts: [x], held_out: {voices: [en-us+f3]}}}", "held_out.voices: 'en-us\\+f3' is not one"),
    ("voices: [klingon]\ntasks: {}", r"voices\[0\]: unknown espeak-ng voice 'klingon'"),
    ("tasks: [a, b]", "tasks: must be a mapping"),
    ("tasks: {a: {texts: [x], goal_images: {episodes: [0, -1]}}}", "goal_images.episodes: must be distinct integers >= 0"),
    ("voices: [en-us, en-us]\ntasks: {}", r"voices: has repeated entries: \['en-us'\]"),
    ("tasks: {a: {texts: [x]}}\n  bad: [indent", "not valid YAML"),
])
def test_bad_tasks_yaml_names_file_and_key(tmp_path, text, message):
    path = tmp_path / "tasks.yaml"
    path.write_text(textwrap.dedent(text))
    with pytest.raises(ConfigError, match=message) as err:
        load_tasks_yaml(path)
    assert str(path) in str(err.value)


def test_missing_files_and_tasks_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="tasks file not found"):
        load_tasks_yaml(tmp_path / "nope.yaml")
    with pytest.raises(DataError, match="no instruction assets"):
        InstructionAssets(tmp_path)
    build_instruction_assets(tmp_path, None, [{"episode_index": 0, "task_index": 0, "task": "wave"}])
    with pytest.raises(DataError, match="task_index 7 has no instruction assets"):
        InstructionAssets(tmp_path).for_task(7)
    with pytest.raises(ConfigError, match="split"):
        InstructionAssets(tmp_path).for_task(0, split="val")


def test_recorded_speech_is_found_through_the_converters_episodes_json(tmp_path):
    import soundfile as sf

    from any2policy.common.io import atomic_write_json

    speech = tts.speak("wave hello", voice="en-us+m3")
    wav = tmp_path / "meta/any2policy/audio/episode_000001.audio.wav"
    wav.parent.mkdir(parents=True)
    sf.write(wav, tts.resample(speech, 16000, 44100), 44100, subtype="PCM_16")
    atomic_write_json(tmp_path / "meta/any2policy/episodes.json",
                      {"1": {"task": "wave hello", "audio": {"instruction.audio": {
                          "file": "meta/any2policy/audio/episode_000001.audio.wav", "sample_rate": 44100}}}})
    rows = [{"episode_index": 0, "task_index": 0, "task": "wave hello"},
            {"episode_index": 1, "task_index": 0, "task": "wave hello", "split": "val"}]
    e = build_instruction_assets(tmp_path, None, rows)["0"]
    recorded = [a for a in e["audio"] if a["voice"] == "recorded"]
    assert [(a["episode_index"], a["text_index"], a["split"]) for a in recorded] == [(1, 0, "train")]
    pcm, sr = tts.read_wav(tmp_path / recorded[0]["path"])
    assert sr == 16000 and abs(len(pcm) - len(speech)) <= 2
    # the round trip 16k -> 44.1k -> 16k keeps the waveform (correlation, not bit-exactness)
    n = min(len(pcm), len(speech))
    assert np.corrcoef(pcm[:n].astype(float), speech[:n].astype(float))[0, 1] > 0.99


def test_goal_images_and_demos_from_png_image_features(tmp_path):
    root = make_dataset(tmp_path / "png", [("stack the blocks", 3), ("stack the blocks", 4)], camera_dtype="image")
    spec = parse_tasks({"voices": ["en-us"], "tasks": {"stack": {
        "texts": ["stack the blocks"], "goal_images": {"episodes": [1]}, "demo_videos": {"episodes": [0]}}}})
    rows = [{"episode_index": e, "task_index": 0, "task": "stack the blocks", "task_name": "stack"} for e in (0, 1)]
    build_instruction_assets(root, spec, rows)
    got = InstructionAssets(root).for_task(0)
    np.testing.assert_array_equal(got["goal_images"][0], frame_pixels(1, 3))  # PNG is lossless
    assert [identify(f) for f in got["demo_videos"][0]] == [(0, 0), (0, 1), (0, 2)]


def test_held_out_goals_and_demos_come_from_test_episodes():
    """tasks.yaml's held-out ordinal 4 is a training episode at `small` (14 train, 2 val, 4 test of 20):
    the 'unseen' goal image was the last frame of an episode the policy imitated. A held-out pick takes
    a test episode instead; training picks stay where the card put them."""
    from any2policy.data.instructions import _held_out_from_test

    rows = [{"episode_index": i, "split": "train" if i < 14 else "val" if i < 16 else "test"} for i in range(20)]
    picks = [(k, rows[o]) for k, o in enumerate([0, 1, 2, 3, 4])]
    out = _held_out_from_test(picks, {4}, rows)
    assert [r["episode_index"] for _, r in out] == [0, 1, 2, 3, 16] and out[4][1]["split"] == "test"
    assert _held_out_from_test(picks, {4}, rows[:14]) == picks  # no test episode: kept as it is


@pytest.mark.xdist_group("instructions")
def test_speech_synthesised_in_parallel_is_each_texts_own_speech(dataset):
    """Every text is spoken up front, a few espeak-ng processes at a time: each wav is what one
    ``tts.speak`` call gives; the caller's torch thread count is left as it was."""
    import torch

    root, _, _, index = dataset
    spec = load_tasks_yaml(root.parent / "tasks.yaml")
    for entry in index.values():
        voices = (spec.tasks[entry["name"]].voices or spec.voices) if entry["name"] in spec.tasks else spec.voices
        spoken = [a for a in entry["audio"] if a["voice"] != "recorded"]
        assert len(spoken) == len(entry["texts"]) * len(voices)
        for a in spoken:
            pcm, _ = tts.read_wav(root / a["path"])
            np.testing.assert_array_equal(pcm, tts.speak(entry["texts"][a["text_index"]], voice=a["voice"]))
    assert torch.get_num_threads() == 1  # conftest's setting, restored after the decoding
