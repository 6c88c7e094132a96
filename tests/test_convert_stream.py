"""The converter streams frames into lerobot while the aligner still runs (a producer thread).

What must hold: the dataset has exactly the aligner's frames (no frame lost or repeated at the
hand-off), a task decided by a recorded instruction that arrives late is every frame's task, derived
actions (`action: {from: observation.state, shift: 1}`) match, and a fault found after frames were
already handed to lerobot is still one line with no thread left behind.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _synth_convert import K_TINY, T0_S, S, rig_recipe, scene_depth_mm, scene_rgb, ticks, write_rig_mcap

from any2policy.data.convert import ConvertOptions, convert, pointcloud_hook
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")

TEXT = "stack the blue block"
RECIPE = rig_recipe(
    name="late", depth_codec="image", action={"from": "observation.state", "shift": 1},
    pointcloud={"from": "observation.images.scene_depth", "rgb_from": "observation.images.scene",
                "num_points": 32, "voxel_size": 0.0, "rate_hz": 5},
)
del RECIPE["streams"]["/cmd"], RECIPE["streams"]["/instruction_audio"]


def write_late_instruction_mcap(path: Path, seconds: float = 1.6, text_at_s: float = 0.9) -> Path:
    """RGB + depth + CameraInfo @ 30 Hz, joints @ 100 Hz (one dropped camera frame in the middle), and
    an empty instruction at the start that becomes the real one `text_at_s` in: the task is known late."""
    from any2policy.data.writers.ros2_mcap import Ros2McapWriter

    events = [(t, 0, k) for k, t in enumerate(ticks(30, T0_S, T0_S + seconds)) if k != 20]
    events += [(t, 1, k) for k, t in enumerate(ticks(100, T0_S, T0_S + seconds))]
    events += [(T0_S * S, 2, 0), (int((T0_S + text_at_s) * S), 2, 1)]
    events.sort()
    with Ros2McapWriter(path) as w:
        for t, kind, k in events:
            if kind == 0:
                w.image("/camera/scene/image_raw", t, scene_rgb(k))
                w.image("/camera/scene/depth", t, scene_depth_mm(k))
                w.camera_info("/camera/scene/camera_info", t, K_TINY, width=32, height=24)
            elif kind == 1:
                w.joint_state("/joint_states", t, ["j0", "j1", "j2"], np.sin(np.arange(3) + t / S))
            else:
                w.string("/instruction", t, TEXT if k else "")
    return path


def aligned(path: Path, recipe: Recipe):
    """The aligner's episode of `path`, computed on its own (frames in memory)."""
    from any2policy.data.readers import open_recording
    from any2policy.data.sync import Aligner

    with open_recording(path) as rec:
        al = Aligner(recipe, path, available_topics={s.name for s in rec.streams()}, hook=pointcloud_hook(recipe))
        (ep,) = list(al.episodes(rec.messages(streams=sorted(al.topics()))))
    return ep


def test_streamed_dataset_has_exactly_the_aligners_frames_and_the_late_task(tmp_path):
    rec = write_late_instruction_mcap(tmp_path / "late.mcap")
    recipe = Recipe.from_dict(RECIPE)
    ep = aligned(rec, recipe)
    assert ep.texts["instruction.text"][0] == "" and ep.texts["instruction.text"][-1] == TEXT
    assert ep.diagnostics["dropped_frames"] >= 1  # the missing camera frame (and the last: no next state)

    s = convert(ConvertOptions(inputs=[rec], out=tmp_path / "out", recipe=recipe, write_mcap=False,
                               write_assets=False))
    assert s.exit_code == 0 and s.frames == ep.num_frames, s.text()
    out = tmp_path / "out"
    data = pa.concat_tables([pq.read_table(p) for p in sorted((out / "data").rglob("*.parquet"))]).to_pydict()
    assert data["frame_index"] == list(range(ep.num_frames))
    for feat in ("observation.state", "action", "observation.pointcloud", "observation.pointcloud_mask"):
        np.testing.assert_array_equal(np.asarray(data[feat]), np.asarray(ep.frames[feat]), err_msg=feat)
    np.testing.assert_array_equal(np.asarray(data["action"])[:-1], np.asarray(ep.frames["observation.state"])[1:])
    assert data["instruction.text"] == ep.texts["instruction.text"]
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pandas()
    assert list(tasks.index) == [TEXT] and set(data["task_index"]) == {0}
    import io

    from PIL import Image  # depth_codec image: uint16 mm, lossless -> compare with the aligner's metres

    depth = [np.asarray(Image.open(io.BytesIO(d["bytes"]))) for d in data["observation.images.scene_depth"]]
    np.testing.assert_array_equal(np.stack(depth), np.rint(np.asarray(ep.frames["observation.images.scene_depth"])
                                                           * 1000).astype(np.uint16))


def test_fault_after_frames_were_streamed_is_one_line_and_leaves_no_thread(tmp_path):
    good = write_rig_mcap(tmp_path / "good.mcap", seconds=0.5)
    bad = write_rig_mcap(tmp_path / "bad.mcap", seconds=1.0, faults={"nan_joint_at": 80})
    s = convert(ConvertOptions(inputs=[good, bad], out=tmp_path / "out", recipe=Recipe.from_dict(rig_recipe()),
                               write_mcap=False, write_assets=False))
    assert s.exit_code == 0 and s.episodes == 1
    (skipped,) = s.skipped
    assert "bad.mcap: /joint_states @ 1.800000000 s: NaN/inf value in observation.state (j1)" in skipped.error
    assert not [t.name for t in threading.enumerate() if t.name.startswith("any2policy-")]  # reader, aligner


def test_a_stale_command_mid_episode_splits_it_and_keeps_time_true(tmp_path):
    """Commands silent 0.8-1.4 s into a 2 s recording (hold max_age 0.2 s): the frames without a command
    are dropped as before, but the episode is now written as two, each on its own true start time, with a
    warning naming the topic and the span, where it used to be one episode with 0.4 s hidden in it."""
    import json

    from _synth_convert import rig_recipe, write_rig_mcap

    from any2policy.data.convert import ConvertOptions, convert
    from any2policy.data.recipe import Recipe

    rec = write_rig_mcap(tmp_path / "gap.mcap", seconds=2.0, faults={"cmd_silence_s": (0.8, 1.4)})
    s = convert(ConvertOptions(inputs=[rec], out=tmp_path / "ds", recipe=Recipe.from_dict(rig_recipe()),
                               write_mcap=True, write_assets=False))
    assert s.exit_code == 0 and s.episodes == 2, s.text()
    # the last command before the silence (0.767 s) holds the grid point at 0.9 s (max_age 0.2 s); the next
    # (1.4 s) starts the second part: grid points 1.0-1.3 s have no command
    warning = next(w for r in s.results for w in r.warnings if "split into two episodes" in w)
    assert "gap.mcap: episode 0: no frame from 0.900 s to 1.400 s" in warning and "4 grid frame(s)" in warning
    assert "stale hold on /cmd" in warning
    meta = json.loads((tmp_path / "ds/meta/any2policy/episodes.json").read_text())
    first, second = meta["0"], meta["1"]
    assert first["frames"] == 10 and second["frames"] == 6  # 0.0-0.9 s and 1.4-1.9 s at 10 fps
    assert second["t0_ns"] - first["t0_ns"] == 1_400_000_000  # the second starts at its own time
    assert second["part"]["frames"] == [10, 16] and second["part"]["gaps"][0]["topics"] == ["/cmd"]
    import pandas as pd

    df = pd.concat(pd.read_parquet(p) for p in sorted((tmp_path / "ds/data").rglob("*.parquet")))
    for i, ep in df.groupby("episode_index"):
        np.testing.assert_allclose(ep["timestamp"].to_numpy(), np.arange(len(ep)) / 10, atol=1e-6)
        # each frame's state is the joints' at that frame's true time (header time base: t0_ns is absolute)
        t = meta[str(i)]["t0_ns"] / 1e9 + np.arange(len(ep)) / 10
        want = np.sin(np.arange(3)[None] + t[:, None])
        np.testing.assert_allclose(np.stack(ep["observation.state"].to_numpy()), want, atol=2e-3)
    assert len(list((tmp_path / "ds").rglob("*.mcap"))) == 2  # one episode MCAP per part
