"""Bad input: one clear line naming file, topic and time; --on-error skip keeps going, fail stops."""

from __future__ import annotations

from pathlib import Path

import pytest
from _synth_convert import rig_recipe, write_rig_mcap

from any2policy.cli import main
from any2policy.data.convert import ConvertOptions, convert
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")

FAST = {"write_mcap": False, "write_assets": False}


def _convert(paths, out, recipe=None, **kw):
    r = Recipe.from_dict(recipe or rig_recipe())
    return convert(ConvertOptions(inputs=list(paths), out=out, recipe=r, **FAST, **kw))


def _one_error(summary) -> str:
    assert len(summary.skipped) == 1, summary.text()
    return summary.skipped[0].error


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return write_rig_mcap(tmp_path_factory.mktemp("good") / "good.mcap", seconds=0.6)


@pytest.mark.parametrize("fault, pattern", [
    ({"nan_joint_at": 30}, r"bad\.mcap: /joint_states @ 1\.300000000 s: NaN/inf value in observation.state \(j1\)"),
    ({"resize_at": 9}, r"bad\.mcap: /camera/scene/image_raw @ 1\.300000000 s: 32x24x3 changed to 16x12x3 mid-stream"),
    ({"reencode_at": 9}, r"bad\.mcap: /camera/scene/image_raw @ 1\.300000000 s: encoding changed from rgb8 to bgr8"),
])
def test_content_faults_skip_the_recording_and_keep_going(tmp_path, good, fault, pattern):
    bad = write_rig_mcap(tmp_path / "bad.mcap", seconds=0.6, faults=fault)
    s = _convert([good, bad], tmp_path / "out")
    assert s.episodes == 1 and s.exit_code == 0
    import re
    assert re.search(pattern, _one_error(s)), _one_error(s)


def test_required_topic_missing(tmp_path):
    rec = write_rig_mcap(tmp_path / "nodepth.mcap", seconds=0.5, depth=False)
    s = _convert([rec], tmp_path / "out")
    assert s.exit_code == 1 and s.episodes == 0
    assert "nodepth.mcap: /camera/scene/depth: required topic missing" in _one_error(s)


def test_depth_without_camera_info(tmp_path):
    rec = write_rig_mcap(tmp_path / "noinfo.mcap", seconds=0.5, camera_info=False)
    s = _convert([rec], tmp_path / "out")
    assert "noinfo.mcap: /camera/scene/depth: depth without CameraInfo: the recipe names " \
           "/camera/scene/camera_info, which the recording lacks" in _one_error(s)
    recipe = rig_recipe()
    del recipe["streams"]["/camera/scene/depth"]["camera_info"]
    s = _convert([rec], tmp_path / "out2", recipe=recipe)
    assert "noinfo.mcap: /camera/scene/depth: depth without CameraInfo" in _one_error(s)


def test_point_clouds_refuse_the_intrinsics_of_another_resolution(tmp_path):
    """CameraInfo for 64x48 with a 32x24 depth image (another camera's, or the colour stream's at another
    resolution) would misplace every point: an error naming the depth feature, the CameraInfo topic, time."""
    rec = write_rig_mcap(tmp_path / "info.mcap", seconds=0.5, faults={"info_of_another_size": True})
    recipe = rig_recipe(pointcloud={"from": "observation.images.scene_depth", "num_points": 64})
    s = _convert([rec], tmp_path / "out", recipe=recipe)
    assert "info.mcap: @ 1.001000000 s: observation.images.scene_depth is 32x24 but its CameraInfo " \
           "(/camera/scene/camera_info) is for 64x48" in _one_error(s)


def test_empty_episode(tmp_path):
    # commands start after the camera and joint states stopped: no span where every stream has data
    rec = write_rig_mcap(tmp_path / "empty.mcap", seconds=0.5, cmd_window_s=(0.6, 1.0))
    s = _convert([rec], tmp_path / "out")
    assert "empty.mcap: empty episode" in _one_error(s)
    # ... naming the stream that starts late and the ones that end before it
    assert "/cmd starts at 0.601 s, after /camera/scene/image_raw (observation.images.scene): data 0.000-0.467 s" \
        in _one_error(s)


def test_duplicate_timestamps_repaired_and_reported(tmp_path):
    import json

    rec = write_rig_mcap(tmp_path / "dup.mcap", seconds=0.6, faults={"dup_joint_at": 20})
    s = _convert([rec], tmp_path / "out")
    assert s.episodes == 1
    sync = json.loads((tmp_path / "out/meta/any2policy/sync.json").read_text())
    assert sync["0"]["topics"]["/joint_states"]["duplicates"] == 1
    s = _convert([rec], tmp_path / "out2", recipe=rig_recipe(timestamps="reject"))
    assert "dup.mcap: /joint_states @ 1.200000000 s: timestamp duplicated" in _one_error(s)


def _truncate(src: Path, dst: Path, frac: float = 0.6) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * frac)])
    return dst


def test_truncated_recording_salvaged_by_default_and_fails_with_on_error_fail(tmp_path):
    full = write_rig_mcap(tmp_path / "full.mcap", seconds=1.5, chunk_size=4096)
    cut = _truncate(full, tmp_path / "cut.mcap")
    s = _convert([cut], tmp_path / "out")
    assert s.episodes == 1 and s.exit_code == 0
    assert 0 < s.frames < 15
    assert any("salvaged the readable prefix" in w for r in s.results for w in r.warnings), s.text()
    s = _convert([cut], tmp_path / "out2", on_error="fail")
    assert s.exit_code != 0 and "cut.mcap" in s.skipped[0].error


def test_on_error_fail_stops_and_keeps_earlier_output_untouched(tmp_path, good):
    bad = write_rig_mcap(tmp_path / "bad.mcap", seconds=0.5, faults={"nan_joint_at": 3})
    s = _convert([bad, good], tmp_path / "out", on_error="fail")
    assert s.exit_code == 2 and s.episodes == 0
    assert not (tmp_path / "out" / "meta").exists()


def test_cli_prints_one_line_no_traceback(tmp_path, good, capsys):
    recipe = tmp_path / "recipe.yaml"
    import yaml
    r = rig_recipe()
    r["streams"]["/cmd"]["sync"] = "closest"
    recipe.write_text(yaml.safe_dump(r))
    rc = main(["convert", str(good), "--out", str(tmp_path / "o"), "--recipe", str(recipe)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert f"{recipe}: streams./cmd.sync: 'closest' is not one of nearest, interpolate, hold" in err

    bad = write_rig_mcap(tmp_path / "bad.mcap", seconds=0.5, faults={"nan_joint_at": 3})
    r["streams"]["/cmd"]["sync"] = "hold"
    recipe.write_text(yaml.safe_dump(r))
    rc = main(["convert", str(bad), "--out", str(tmp_path / "o2"), "--recipe", str(recipe), "--no-mcap",
               "--on-error", "fail"])
    cap = capsys.readouterr()
    assert rc == 2 and "Traceback" not in cap.err + cap.out
    # the run stopped at it: "failed", never "skipped"
    assert "failed (--on-error fail): " in cap.out and "bad.mcap: /joint_states @" in cap.out
    assert "skipped" not in cap.out + cap.err


def test_not_a_recording(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    from any2policy.common.errors import DataError
    with pytest.raises(DataError, match="notes.txt"):
        _convert([tmp_path / "notes.txt"], tmp_path / "out")


def test_a_dead_video_encoder_fails_the_recording_instead_of_hanging(tmp_path):
    """The converter waits while a camera's encoder queue is full; a dead encoder thread (disk full, an
    encoding error) never empties it: a DataError naming the camera, not an endless wait."""
    import queue
    import threading

    from any2policy.common.errors import DataError
    from any2policy.data.writers.lerobot import LeRobotWriter

    full = queue.Queue(maxsize=1)
    full.put(object())
    results = queue.Queue()
    results.put(("error", "No space left on device"))
    dead = threading.Thread(target=lambda: None)
    dead.start()
    dead.join()

    import types

    key = "observation.images.scene"
    encoder = types.SimpleNamespace(_frame_queues={key: full}, _threads={key: dead}, _result_queues={key: results})
    writer = LeRobotWriter.__new__(LeRobotWriter)  # only the encoder wait is exercised
    writer._encoder, writer._episode_frames = encoder, 12
    with pytest.raises(DataError, match=r"observation.images.scene: lerobot's video encoder stopped "
                                        r"\(error: No space left on device\) after 12 frames"):
        writer._wait_for_encoder_room()
    encoder._threads = {key: threading.current_thread()}  # alive, but stuck
    with pytest.raises(DataError, match="made no progress for 0 s"):
        writer._wait_for_encoder_room(timeout_s=0.01)


@pytest.mark.parametrize("fail_at", [2, 9])  # while moving the old entries aside / the new ones in
def test_a_kill_while_publishing_keeps_the_previous_dataset(tmp_path, good, monkeypatch, fail_at):
    """Publishing deleted the previous dataset and then moved the new one in: a kill in between left
    neither. The previous entries now go aside first, and the next conversion puts them back."""
    import json
    import os

    import any2policy.data.convert as conv

    def published(out):  # what a reader finds in OUT (info.json and the episode files it names)
        info = json.loads((out / "meta" / "info.json").read_text())
        return info["total_episodes"], sorted(p.relative_to(out).as_posix() for p in (out / "data").rglob("*.parquet"))

    out = tmp_path / "out"
    assert _convert([good], out).episodes == 1
    before = published(out)
    other = write_rig_mcap(tmp_path / "other.mcap", seconds=0.6, seed=3)
    calls, real = [], os.replace

    def dies(src, dst):  # the publish's renames: old entries aside, then new ones in
        if "previous" in str(dst) or "merged" in str(src):
            calls.append(dst)
            if len(calls) == fail_at:
                raise KeyboardInterrupt("killed")
        return real(src, dst)

    monkeypatch.setattr(conv.os, "replace", dies)
    with pytest.raises(KeyboardInterrupt):
        _convert([good, other], out, resume=True)
    monkeypatch.setattr(conv.os, "replace", real)
    conv._recover_publish(out)
    assert published(out) == before and before[0] == 1
    assert _convert([good, other], out, resume=True).episodes == 2  # the new one publishes on resume
    assert published(out)[0] == 2 and not (out / ".staging" / "previous").exists()


def test_a_frame_of_another_shape_is_a_data_error_naming_the_feature():
    """A later episode with another state width reached lerobot's frame check as a bare ValueError,
    reported as an internal error: now a DataError naming the feature, the shapes and the frame."""
    import types

    import numpy as np
    from lerobot.datasets.feature_utils import validate_frame

    from any2policy.common.errors import DataError
    from any2policy.data.writers.lerobot import LeRobotWriter

    features = {"observation.state": {"dtype": "float32", "shape": (3,), "names": None}}
    writer = LeRobotWriter.__new__(LeRobotWriter)
    writer.features, writer._encoder, writer._episode_frames = features, None, 4
    writer.ds = types.SimpleNamespace(add_frame=lambda frame: validate_frame(frame, features))
    with pytest.raises(DataError, match=r"frame 4 of the episode does not fit the dataset's features: "
                                        r"observation.state has shape \(4,\), the dataset \(3,\)"):
        writer.add_frame({"observation.state": np.zeros(4, np.float32)}, "open the drawer")
    with pytest.raises(DataError, match=r"does not fit the dataset's features: The feature 'observation.state' "
                                        r"of dtype 'float64' is not of the expected dtype 'float32'"):
        writer.ds = types.SimpleNamespace(add_frame=lambda frame: validate_frame(
            {**frame, "observation.state": frame["observation.state"].astype(np.float64)}, features))
        writer.add_frame({"observation.state": np.zeros(3, np.float32)}, "open the drawer")
