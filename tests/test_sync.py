"""Alignment unit tests on in-memory message streams (no files): the rules of docs/contracts.md §2."""

from __future__ import annotations

import numpy as np
import pytest
from _synth_convert import S, image, joint, merge, text, vec

from any2policy.common.errors import DataError
from any2policy.data.messages import ImageMsg, VectorMsg
from any2policy.data.recipe import Recipe
from any2policy.data.sync import align_recording, slerp


def recipe(**streams_over) -> Recipe:
    streams = {
        "/state": {"feature": "observation.state", "sync": "interpolate", "tolerance_s": 0.05},
        "/cmd": {"feature": "action", "sync": "hold", "max_age_s": 0.25},
    }
    streams.update(streams_over.pop("streams", {}))
    return Recipe.from_dict({"name": "t", "fps": 10, "time_base": "log", "streams": streams, **streams_over})


def states(rate=100, t0=0.0, t1=1.0, f=lambda t: [t, 2 * t]):
    return [("/state", round((t0 + i / rate) * S), joint(f(t0 + i / rate)))
            for i in range(round((t1 - t0) * rate))]


def test_hold_never_uses_the_future():
    # commands at 0.00, 0.13, 0.26, ... : action at t_k must be the latest command <= t_k
    cmds = [("/cmd", int(k * 0.13 * S), vec([k])) for k in range(8)]
    ep, = align_recording(recipe(), "mem", merge(states(t1=1.0), cmds))
    t = ep.t0_ns / S + np.arange(ep.num_frames) / ep.fps
    expected = np.floor(t / 0.13 + 1e-9)
    assert np.array_equal(ep.frames["action"][:, 0], expected.astype(np.float32))
    assert ep.diagnostics["topics"]["/cmd"]["held"] > 0


def test_hold_max_age_drops_stale_frames():
    cmds = [("/cmd", 0, vec([1.0])), ("/cmd", int(0.9 * S), vec([2.0]))]  # silence 0..0.9 s
    ep, = align_recording(recipe(), "mem", merge(states(t1=1.0), cmds))
    # frames at 0.0, 0.1, 0.2 (age <= 0.25) and 0.9 survive; 0.3..0.8 are dropped and counted
    assert ep.num_frames == 4
    assert ep.diagnostics["topics"]["/cmd"]["dropped"] == 6
    assert ep.diagnostics["dropped_frames"] == 6
    # the gap is named, and the episode's parts are the stretches around it with their own true start
    assert ep.grid_index == [0, 1, 2, 9] and ep.gaps == [
        {"before_frame": 3, "from_s": 0.2, "to_s": 0.9, "missing_frames": 6, "topics": ["/cmd"]}]
    assert ep.parts() == [(0, 3), (3, 4)]
    tail = ep.part(3, 4)
    assert tail.t0_ns == ep.t0_ns + round(0.9 * S) and tail.num_frames == 1 and tail.grid_index == [0]
    assert tail.frames["action"][0, 0] == 2.0 and tail.diagnostics["part"]["frames"] == [3, 4]


def test_interpolation_is_linear_and_never_extrapolates():
    st = [("/state", int(t * S), joint([t * 10])) for t in (0.0, 0.25, 0.5, 0.75)]
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    r = recipe(streams={"/state": {"feature": "observation.state", "sync": "interpolate", "tolerance_s": 0.2}})
    ep, = align_recording(r, "mem", merge(st, cmds))
    # grid 0.0 .. 0.7 (state ends at 0.75: nothing after it is extrapolated)
    assert ep.num_frames == 8
    np.testing.assert_allclose(ep.frames["observation.state"][:, 0], np.arange(8) * 1.0, atol=1e-5)
    d = ep.diagnostics["topics"]["/state"]
    assert (d["exact"], d["interpolated"]) == (2, 6)  # 0.0 and 0.5 hit samples exactly


def test_interpolation_gap_beyond_tolerance_drops():
    st = [("/state", int(t * S), joint([t])) for t in (0.0, 0.1, 0.2, 0.6, 0.7)]
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 0.8, 0.05)]
    r = recipe(streams={"/state": {"feature": "observation.state", "sync": "interpolate", "tolerance_s": 0.15}})
    ep, = align_recording(r, "mem", merge(st, cmds))
    # 0.3 (0.1 from 0.2 but 0.3 from 0.6) and 0.4 and 0.5 have a partner beyond tolerance
    assert ep.num_frames == 5 and ep.diagnostics["topics"]["/state"]["dropped"] == 3


def test_nearest_tolerance_and_jitter():
    rng = np.random.default_rng(0)
    cam = [("/cam", int((k / 30 + rng.uniform(-0.004, 0.004)) * S), image(k)) for k in range(30)]
    del cam[9:12]  # dropped camera frames around 0.3-0.4 s
    r = recipe(streams={"/cam": {"feature": "observation.images.cam", "sync": "nearest", "tolerance_s": 0.02}})
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    ep, = align_recording(r, "mem", merge(states(), cam, cmds))
    d = ep.diagnostics["topics"]["/cam"]
    assert d["dropped"] == 1  # t=0.3 s has no frame within 20 ms (frames 9..11 = 0.30..0.37 s are gone)
    assert d["abs_dt_s"]["max"] <= 0.02
    assert ep.frames["observation.images.cam"].shape[1:] == (4, 4, 3)


def test_span_is_trimmed_to_where_every_stream_has_data():
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0.3, 1.0, 0.05)]
    ep, = align_recording(recipe(), "mem", merge(states(t1=0.8), cmds))
    assert ep.t0_ns == int(0.3 * S)
    assert ep.num_frames == 5  # 0.3 .. 0.7 (state's last sample is at 0.79)


def test_several_topics_concatenate_in_recipe_order():
    r = recipe(streams={"/ee": {"feature": "observation.state", "sync": "interpolate", "tolerance_s": 0.05}})
    ee = [("/ee", int(t * S), VectorMsg(np.array([7.0, 8.0]), names=["x", "y"])) for t in np.arange(0, 1, 0.01)]
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    ep, = align_recording(r, "mem", merge(states(), ee, cmds))
    assert ep.frames["observation.state"].shape[1] == 4
    assert ep.feature_names["observation.state"] == ["j0", "j1", "x", "y"]
    np.testing.assert_allclose(ep.frames["observation.state"][:, 2:], [[7, 8]] * ep.num_frames)


def test_action_from_next_state():
    r = Recipe.from_dict({"name": "t", "fps": 10, "time_base": "log", "action": {"from": "observation.state"},
                          "streams": {"/state": {"feature": "observation.state", "sync": "interpolate"}}})
    ep, = align_recording(r, "mem", states(t1=1.0))
    st, act = ep.frames["observation.state"], ep.frames["action"]
    assert len(st) == len(act) == 9  # grid 0.0..0.9, the last frame has no next state
    np.testing.assert_allclose(act[:-1], st[1:])
    assert ep.feature_names["action"] == ["j0", "j1"]


def _header_stream(stamps_s):
    return [("/state", int((i * 0.01) * S) + 1000, joint([s], stamp=int(s * S))) for i, s in enumerate(stamps_s)]


def test_out_of_order_and_duplicate_stamps_repaired_and_reported():
    stamps = list(np.arange(0, 1.0, 0.01))
    stamps[10], stamps[11] = stamps[11], stamps[10]  # swapped pair
    stamps.insert(20, stamps[20])                     # duplicate
    msgs = _header_stream(stamps)
    r = Recipe.from_dict({"name": "t", "fps": 10, "action": {"from": "observation.state"},
                          "streams": {"/state": {"feature": "observation.state", "sync": "interpolate"}}})
    ep, = align_recording(r, "mem", msgs)
    d = ep.diagnostics["topics"]["/state"]
    assert d["out_of_order"] == 1 and d["duplicates"] == 1
    np.testing.assert_allclose(ep.frames["observation.state"][:, 0], np.arange(ep.num_frames) / 10, atol=1e-5)


def test_out_of_order_rejected_when_recipe_says_so():
    stamps = list(np.arange(0, 1.0, 0.01))
    stamps[10], stamps[11] = stamps[11], stamps[10]
    r = Recipe.from_dict({"name": "t", "fps": 10, "timestamps": "reject", "action": {"from": "observation.state"},
                          "streams": {"/state": {"feature": "observation.state", "sync": "interpolate"}}})
    with pytest.raises(DataError, match=r"mem: /state @ 0\.100000000 s: timestamp out of order"):
        align_recording(r, "mem", _header_stream(stamps))


def test_header_stamp_zero_falls_back_to_log_time_and_skew_is_checked():
    r = Recipe.from_dict({"name": "t", "fps": 10, "action": {"from": "observation.state"},
                          "streams": {"/state": {"feature": "observation.state", "sync": "interpolate"}}})
    msgs = [("/state", int(i * 0.01 * S), joint([i], stamp=0)) for i in range(100)]
    ep, = align_recording(r, "mem", msgs)
    assert ep.diagnostics["topics"]["/state"]["stamp_fallback"] == 100
    msgs[50] = ("/state", msgs[50][1], joint([50], stamp=msgs[50][1] + 2 * S))
    with pytest.raises(DataError, match="header stamp is \\+2.000 s from the log time"):
        align_recording(r, "mem", msgs)


def test_text_hold_and_marker_segmentation():
    r = recipe(streams={"/instruction": {"feature": "instruction.text"}}, episodes={"split": {"marker": "/ep"}})
    marks = [("/ep", 0, text("start")), ("/ep", int(0.5 * S), text("start"))]
    instr = [("/instruction", 0, text("open")), ("/instruction", int(0.5 * S), text("close"))]
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    eps = align_recording(r, "mem", merge(marks, instr, states(), cmds))
    assert [e.index_in_source for e in eps] == [0, 1]
    assert set(eps[0].texts["instruction.text"]) == {"open"}
    assert set(eps[1].texts["instruction.text"]) == {"close"}


def test_gap_segmentation():
    r = recipe(episodes={"split": {"gap_s": 0.5}})
    a = states(t0=0.0, t1=1.0) + states(t0=3.0, t1=4.0)
    cmds = [("/cmd", int(t * S), vec([0])) for t in list(np.arange(0, 1.0, 0.05)) + list(np.arange(3, 4, 0.05))]
    eps = align_recording(r, "mem", merge(a, cmds))
    assert len(eps) == 2 and eps[1].t0_ns == 3 * S


@pytest.mark.parametrize("split", [{"gap_s": 0.5}, {"marker": "/ep"}])
def test_an_instruction_published_once_holds_into_later_episodes(split):
    """A latched instruction sent once at the start: every episode of a gap- or marker-split recording
    has it (the second episode was dropped as empty, complete camera and state data included); in
    marker mode even when it was published before the first start marker."""
    r = recipe(streams={"/instruction": {"feature": "instruction.text"}}, episodes={"split": split})
    instr = [("/instruction", 0, text("open the drawer"))]
    a = states(t0=0.01, t1=1.0) + states(t0=3.0, t1=4.0)
    cmds = [("/cmd", int(t * S), vec([0])) for t in list(np.arange(0.01, 1.0, 0.05)) + list(np.arange(3, 4, 0.05))]
    marks = [("/ep", int(0.005 * S), text("start")), ("/ep", int(2.9 * S), text("start"))] if "marker" in split else []
    eps = align_recording(r, "mem", merge(instr, marks, a, cmds))
    assert len(eps) == 2
    assert all(set(e.texts["instruction.text"]) == {"open the drawer"} for e in eps)


def test_nan_is_a_data_error_naming_topic_and_time():
    st = states()
    st[42] = ("/state", st[42][1], joint([0.0, float("nan")]))
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    with pytest.raises(DataError, match=r"rec.mcap: /state @ 0\.420000000 s: NaN/inf value in observation.state \(j1\)"):
        align_recording(recipe(), "rec.mcap", merge(st, cmds))


def test_image_size_change_mid_stream():
    from any2policy.data.messages import ImageMsg
    cam = [("/cam", int(k / 30 * S), image(k)) for k in range(30)]
    cam[20] = ("/cam", cam[20][1], ImageMsg(np.zeros((8, 8, 3), np.uint8), "rgb8"))
    r = recipe(streams={"/cam": {"feature": "observation.images.cam"}})
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    with pytest.raises(DataError, match="/cam @ 0.666666666 s: 4x4x3 changed to 8x8x3 mid-stream"):
        align_recording(r, "mem", merge(states(), cam, cmds))


def test_bounded_buffers_on_a_long_stream():
    """Buffers hold only the samples around the grid point: the stream never accumulates."""
    from any2policy.data.sync import Aligner

    r = recipe(streams={"/cam": {"feature": "observation.images.cam", "tolerance_s": 0.02}})
    al = Aligner(r, "mem")
    peak = 0

    def gen():
        nonlocal peak
        for k in range(3000):  # 100 s at 30 Hz camera / 100 Hz state
            t = k / 30
            yield "/cam", int(t * S), image(k)
            for j in range(3):
                ts = int((t + j / 100) * S)
                yield "/state", ts, joint([ts / S])
            if k % 2 == 0:
                yield "/cmd", int(t * S) + 1, vec([k])
            eps = getattr(al, "_probe", None)
            if eps is not None:
                peak = max(peak, sum(len(s.samples) for s in eps.streams.values()))

    orig = al._new_episode

    def spy(*a):
        ep = orig(*a)
        al._probe = ep
        return ep
    al._new_episode = spy
    ep, = list(al.episodes(gen()))
    assert ep.num_frames > 990
    assert peak < 20


def test_slerp_midpoint():
    q0 = np.array([0, 0, 0, 1.0])
    q1 = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg about z
    q = slerp(q0, q1, 0.5)
    np.testing.assert_allclose(q, [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)], atol=1e-9)


def test_action_from_state_with_a_dropped_frame_inside_spilled_episode(tmp_path):
    """A hole in the grid: frames whose next grid frame is missing get no action and are removed,
    also from on-disk (spilled) image arrays."""
    from any2policy.data import sync

    r = Recipe.from_dict({"name": "t", "fps": 10, "time_base": "log", "action": {"from": "observation.state"},
                          "streams": {"/state": {"feature": "observation.state", "sync": "interpolate"},
                                      "/cam": {"feature": "observation.images.cam", "tolerance_s": 0.02}}})
    cam = [("/cam", int(k / 30 * S), image(k)) for k in range(30) if not 14 <= k <= 16]  # no frame near 0.5 s
    old = sync.SPILL_MIN_BYTES
    sync.SPILL_MIN_BYTES = 40  # spill the 4x4x3 images (48 B), keep the 2-float state in memory
    try:
        ep, = align_recording(r, "mem", merge(states(), cam), spill_dir=tmp_path)
    finally:
        sync.SPILL_MIN_BYTES = old
    st, act, img = ep.frames["observation.state"], ep.frames["action"], ep.frames["observation.images.cam"]
    # grid 0.0..0.9: 0.5 dropped (no camera frame), 0.4 has no next grid frame, 0.9 is the last
    assert len(st) == len(act) == len(img) == 7
    np.testing.assert_allclose(st[:, 0], [0.0, 0.1, 0.2, 0.3, 0.6, 0.7, 0.8], atol=1e-6)
    np.testing.assert_allclose(act[:, 0], [0.1, 0.2, 0.3, 0.4, 0.7, 0.8, 0.9], atol=1e-6)
    from _synth_convert import scene_rgb
    np.testing.assert_array_equal(img[4], scene_rgb(18, 4, 4))  # the 0.6 s frame


def test_depth_nan_is_no_return_and_inf_is_a_data_error():
    from _synth_convert import depth

    from any2policy.data.messages import CameraInfoMsg, DepthMsg

    def rec(bad: float):
        cam = [("/depth", int(k / 30 * S), DepthMsg(depth(k).depth_m, "32FC1")) for k in range(30)]  # NaN-able
        d = depth(12).depth_m.copy()
        d[1, 2] = bad
        cam[12] = ("/depth", cam[12][1], DepthMsg(d, "32FC1"))
        info = [("/info", int(k / 30 * S), CameraInfoMsg(4, 4, np.eye(3))) for k in range(30)]
        cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
        r = recipe(streams={"/depth": {"feature": "observation.images.cam_depth", "camera_info": "/info",
                                       "tolerance_s": 0.02}})
        return align_recording(r, "rec.mcap", merge(states(), cam, info, cmds))

    (ep,) = rec(float("nan"))
    frames = np.asarray(ep.frames["observation.images.cam_depth"])
    assert np.isfinite(frames).all() and frames[4][1, 2] == 0.0  # frame 4 (0.4 s) is depth message 12
    assert (frames[4] > 0).sum() == 15
    with pytest.raises(DataError, match=r"rec.mcap: /depth @ 0\.400000000 s: depth contains inf values"):
        rec(float("inf"))


def test_two_publishers_on_one_joint_state_topic_are_refused_or_picked_by_joints():
    """Left and right arms alternating on /state: without `joints` the names change mid-stream and the
    recording is refused (the state interleaved both arms under the left's names); with `joints` the
    other publisher's messages are skipped and counted."""
    from any2policy.data.messages import JointStateMsg

    def arm(names, value):
        return JointStateMsg(names, np.full(2, value, float), np.zeros(0), np.zeros(0))

    msgs = [("/state", round(i / 100 * S), arm(["l1", "l2"], 1.0) if i % 2 == 0 else arm(["r1", "r2"], 9.0))
            for i in range(100)]
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    with pytest.raises(DataError, match=r"mem: /state @ 0\.010000000 s: names changed from \['l1', 'l2'\] to "
                                        r"\['r1', 'r2'\] mid-stream"):
        align_recording(recipe(), "mem", merge(msgs, cmds))
    r = recipe(streams={"/state": {"feature": "observation.state", "sync": "interpolate", "tolerance_s": 0.05,
                                   "joints": ["l1", "l2"]}})
    from any2policy.data.sync import Aligner

    aligner = Aligner(r, "mem")
    ep, = aligner.episodes(iter(merge(msgs, cmds)))
    assert np.all(ep.frames["observation.state"] == 1.0) and ep.feature_names["observation.state"] == ["l1", "l2"]
    assert any("/state: 50 JointState message(s) without the recipe's joints ['l1', 'l2'] skipped" in w
               for w in aligner.warnings)


def test_one_image_gives_one_frame_and_frames_are_not_duplicated_past_a_streams_end():
    """A nearest stream's last sample is not repeated into the grid points after it, even within the
    tolerance: one image at 30 fps is one frame, not two of the same picture."""
    cam = [("/cam", int(0.3 * S), image(1))]
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    r = recipe(fps=30, streams={"/cam": {"feature": "observation.images.cam", "sync": "nearest", "tolerance_s": 0.05}})
    ep, = align_recording(r, "mem", merge(states(), cam, cmds))
    assert ep.num_frames == 1 and ep.t0_ns == int(0.3 * S)
    # a camera that stops mid-recording: no frame after its last picture, however long the rest runs
    cam = [("/cam", int(t * S), image(k)) for k, t in enumerate(np.arange(0, 0.5, 1 / 30))]
    ep, = align_recording(r, "mem", merge(states(), cam, cmds))
    last = max(t for _, t, _ in cam)
    assert ep.t0_ns + (ep.grid_index[-1]) * round(S / 30) <= last
    assert ep.num_frames == len(cam)


def flat(v: int) -> ImageMsg:
    return ImageMsg(np.full((4, 4, 3), v, np.uint8), "rgb8")


def test_a_last_sample_just_before_a_grid_point_is_not_lost_to_rounding():
    """Two scans 99 ms apart on a 10 fps grid: the second is the nearest sample of the second grid point
    (1 ms after it), so the episode has two frames, each scan once."""
    cam = [("/cam", int(0.3 * S), flat(1)), ("/cam", int(0.399 * S), flat(2))]
    cmds = [("/cmd", int(t * S), vec([0])) for t in np.arange(0, 1.0, 0.05)]
    r = recipe(streams={"/cam": {"feature": "observation.images.cam", "sync": "nearest", "tolerance_s": 0.05}})
    ep, = align_recording(r, "mem", merge(states(), cam, cmds))
    assert ep.num_frames == 2
    assert ep.frames["observation.images.cam"][:, 0, 0, 0].tolist() == [1, 2]
    # a sample already used by the frame before is not used again for the extra point
    cam = [("/cam", int(0.3 * S), flat(1)), ("/cam", int(0.34 * S), flat(2))]
    ep, = align_recording(r, "mem", merge(states(), cam, cmds))
    assert ep.num_frames == 1
