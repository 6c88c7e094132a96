"""The converter hands the episode MCAP what Foxglove needs to place things: the cloud's frame, /tf
(recorded tf_static + recipe extrinsics) and the RGB camera's calibration from its paired depth camera."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _synth_convert import K_TINY, T0_S, S, rig_recipe, scene_depth_mm, scene_rgb, ticks

from any2policy.data.convert import ConvertOptions, convert, pair_camera_info
from any2policy.data.episode import AlignedEpisode
from any2policy.data.messages import CameraInfoMsg
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")

# Camera 1 m above the world origin looking straight down: optical z = world -z, so a pixel at depth d
# lands at world z = 1 - d. Rotation diag(1, -1, -1) = 180 deg about x = quaternion (1, 0, 0, 0).
EXTRINSICS = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]]
OPTICAL = "scene_camera_optical_frame"
BASE_TF = {"parent": "world", "child": "base_link", "translation": [0.1, 0.2, 0.0], "rotation_xyzw": [0, 0, 0, 1]}


def write_tf_rig(path: Path, seconds: float = 0.6, h: int = 24, w: int = 32) -> Path:
    """RGB + depth sharing one CameraInfo (frame OPTICAL), joint states, and one latched /tf_static."""
    from any2policy.data.writers.ros2_mcap import Ros2McapWriter

    with Ros2McapWriter(path) as wr:
        wr.transform("/tf_static", T0_S * S, BASE_TF["parent"], BASE_TF["child"], BASE_TF["translation"],
                     BASE_TF["rotation_xyzw"])
        events = [(t, 0, k) for k, t in enumerate(ticks(30, T0_S, T0_S + seconds))]
        events += [(t, 1, k) for k, t in enumerate(ticks(100, T0_S, T0_S + seconds))]
        for t, kind, k in sorted(events):
            if kind == 0:
                wr.image("/camera/scene/image_raw", t, scene_rgb(k, h, w), frame_id=OPTICAL)
                wr.image("/camera/scene/depth", t, scene_depth_mm(k, h, w), frame_id=OPTICAL)
                wr.camera_info("/camera/scene/camera_info", t, K_TINY, width=w, height=h, frame_id=OPTICAL)
            else:
                wr.joint_state("/joint_states", t, ["j0", "j1"], np.sin(np.arange(2) + t / S))
    return path


@pytest.fixture(scope="module")
def episode_mcap(tmp_path_factory):
    from any2policy.data.writers.mcap_episode import read_episode_mcap

    d = tmp_path_factory.mktemp("tf")
    write_tf_rig(d / "rec.mcap")
    recipe = rig_recipe("tfrig", action={"from": "observation.state", "shift": 1},
                        pointcloud={"from": "observation.images.scene_depth", "rgb_from": "observation.images.scene",
                                    "num_points": 64, "voxel_size": 0.0, "frame": "world",
                                    "extrinsics": EXTRINSICS})
    for topic in ("/cmd", "/instruction", "/instruction_audio"):
        del recipe["streams"][topic]
    out = d / "ds"
    summary = convert(ConvertOptions(inputs=[d / "rec.mcap"], out=out, recipe=Recipe.from_dict(recipe),
                                     write_mcap=True, write_assets=False))
    assert summary.episodes == 1, summary.text()
    return read_episode_mcap(out / "mcap" / "episode_000000.mcap")


def test_world_frame_clouds_are_labelled_world(episode_mcap):
    messages, _ = episode_mcap
    clouds = [m for _, m in messages["/observation/pointcloud"]]
    assert clouds and all(c.frame_id == "world" for c in clouds)
    xyz = np.frombuffer(clouds[0].data, dtype=np.dtype([("xyz", "<f4", 3), ("rgba", "u1", 4)]))["xyz"]
    # depths are 0.8 m (table) and 0.5 m (square): world z = 1 - d, i.e. the cloud really is in the world frame
    np.testing.assert_allclose(np.unique(np.round(xyz[:, 2], 3)), [0.2, 0.5], atol=2e-3)


def test_tf_carries_recorded_static_transforms_and_recipe_extrinsics(episode_mcap):
    messages, _ = episode_mcap
    tfs = {m.child_frame_id: m for _, m in messages["/tf"]}
    assert set(tfs) == {"base_link", OPTICAL}
    base = tfs["base_link"]
    assert base.parent_frame_id == "world"
    assert [base.translation.x, base.translation.y, base.translation.z] == pytest.approx(BASE_TF["translation"])
    cam = tfs[OPTICAL]
    assert cam.parent_frame_id == "world"
    assert [cam.translation.x, cam.translation.y, cam.translation.z] == pytest.approx([0, 0, 1.0])
    q = np.array([cam.rotation.x, cam.rotation.y, cam.rotation.z, cam.rotation.w])
    assert abs(abs(q @ [1, 0, 0, 0]) - 1) < 1e-9  # 180 deg about x (q and -q are the same rotation)


def test_rgb_gets_the_depth_cameras_calibration(episode_mcap):
    messages, _ = episode_mcap
    calib = [m for _, m in messages["/observation/images/scene/calibration"]]
    assert len(calib) == len(messages["/observation/images/scene"])
    assert calib[0].frame_id == OPTICAL and (calib[0].width, calib[0].height) == (32, 24)
    np.testing.assert_allclose(np.reshape(calib[0].K, (3, 3)), K_TINY)
    assert messages["/observation/images/scene"][0][1].frame_id == OPTICAL


def _episode(rgb_shape, depth_shape) -> AlignedEpisode:
    return AlignedEpisode(source=Path("x.mcap"), index_in_source=0, fps=10, t0_ns=0,
                          frames={"observation.images.wrist": np.zeros((2, *rgb_shape, 3), np.uint8),
                                  "observation.images.wrist_depth": np.zeros((2, *depth_shape), np.float32)},
                          camera_info={"observation.images.wrist_depth": CameraInfoMsg(4, 3, K_TINY)})


def test_pairing_by_camera_namespace_needs_the_same_resolution():
    recipe = Recipe.from_dict({"name": "n", "fps": 10, "streams": {
        "/wrist/color/image_raw": {"feature": "observation.images.wrist"},
        "/wrist/color/depth": {"feature": "observation.images.wrist_depth", "camera_info": "/wrist/color/info"}}})
    ep = _episode((3, 4), (3, 4))
    pair_camera_info(ep, recipe)
    assert ep.camera_info["observation.images.wrist"] is ep.camera_info["observation.images.wrist_depth"]
    ep = _episode((6, 8), (3, 4))  # not registered: the depth intrinsics would be wrong for it
    pair_camera_info(ep, recipe)
    assert "observation.images.wrist" not in ep.camera_info


def test_one_camera_info_topic_calibrates_every_feature_that_names_it():
    """The suite's recipe names /camera/scene/camera_info for both the scene RGB and its depth."""
    from _synth_convert import depth, image, merge

    from any2policy.data.sync import align_recording

    info = "/camera/scene/camera_info"
    recipe = Recipe.from_dict({"name": "n", "fps": 10, "time_base": "log", "streams": {
        "/rgb": {"feature": "observation.images.scene", "camera_info": info},
        "/depth": {"feature": "observation.images.scene_depth", "camera_info": info}}})
    times = [T0_S * S + k * S // 10 for k in range(4)]
    msgs = merge([(info, t, CameraInfoMsg(4, 4, K_TINY, frame_id=OPTICAL)) for t in times],
                 [("/rgb", t, image(k)) for k, t in enumerate(times)],
                 [("/depth", t, depth(k)) for k, t in enumerate(times)])
    (ep,) = align_recording(recipe, "mem.mcap", msgs)
    assert set(ep.camera_info) == {"observation.images.scene", "observation.images.scene_depth"}


def test_a_native_cloud_keeps_its_header_frame_in_the_episode_mcap(tmp_path):
    """A PointCloud2's frame_id was dropped: the episode MCAP labelled the lidar's points with the depth
    camera's frame (Foxglove drew them from the camera). A frame that changes mid-episode is reported."""
    from _synth_convert import write_rig_mcap

    from any2policy.data.writers.mcap_episode import read_episode_mcap

    recs = tmp_path / "recs"
    recs.mkdir()
    write_rig_mcap(recs / "r0.mcap", seconds=1.0, points_hz=10, points_frame="rig_lidar")
    recipe = Recipe.from_dict(rig_recipe(pointcloud={"from": "/points", "num_points": 64, "voxel_size": 0.0}))
    s = convert(ConvertOptions(inputs=[recs], out=tmp_path / "ds", recipe=recipe, write_mcap=True, write_assets=False))
    assert s.exit_code == 0 and s.episodes == 1, s.text()
    messages, _ = read_episode_mcap(tmp_path / "ds" / "mcap" / "episode_000000.mcap")
    clouds = [m for _, m in messages["/observation/pointcloud"]]
    assert clouds and {c.frame_id for c in clouds} == {"rig_lidar"}
    assert {m.frame_id for _, m in messages["/observation/images/scene_depth"]} != {"rig_lidar"}  # the depth camera's own

    bad = tmp_path / "bad"
    bad.mkdir()
    write_rig_mcap(bad / "r0.mcap", seconds=1.0, points_hz=10, points_frame="rig_lidar",
                   faults={"points_frame_at": (4, "base_link")})
    s = convert(ConvertOptions(inputs=[bad], out=tmp_path / "ds_bad", recipe=recipe, write_mcap=True,
                               write_assets=False))
    # the points are kept (the frame is only their label); the change is reported once, the first kept
    assert s.exit_code == 0 and s.episodes == 1, s.text()
    assert s.text().count("/points frame_id changed from 'rig_lidar' to 'base_link'") == 1, s.text()
    messages, _ = read_episode_mcap(tmp_path / "ds_bad" / "mcap" / "episode_000000.mcap")
    assert {m.frame_id for _, m in messages["/observation/pointcloud"]} == {"rig_lidar"}
