"""FFmpeg's terminal log stays quiet in our encoders and after opening a recording (libx264 statistics
used to fill stderr during `any2policy convert`)."""

from __future__ import annotations

import av
import av.logging
import numpy as np
import pytest
from _synth_recordings import JOINTS, T0

from any2policy.data.instructions import write_mp4
from any2policy.data.readers import open_recording
from any2policy.data.writers.mcap_episode import McapEpisodeConfig, _H264Stream
from any2policy.data.writers.ros2_mcap import Ros2McapWriter

FRAMES = np.random.default_rng(0).integers(0, 256, (6, 16, 16, 3), dtype=np.uint8)


@pytest.fixture
def loud_ffmpeg():
    """FFmpeg's printing callback at INFO: the state lerobot's video writer leaves behind."""
    av.logging.restore_default_callback()
    av.logging.set_libav_level(av.logging.INFO)
    yield
    av.logging.set_libav_level(av.logging.ERROR)
    av.logging.set_level(None)  # PyAV's default: FFmpeg logs dropped


def _plain_libx264(path):
    """Encode the way lerobot does: no x264 options of ours, so only libav's level can quiet it."""
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=10)
        s.width, s.height, s.pix_fmt = 16, 16, "yuv420p"
        for img in FRAMES:
            c.mux(s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        c.mux(s.encode())


def test_loud_state_is_loud(tmp_path, loud_ffmpeg, capfd):
    """The check below can fail: in this state a plain libx264 encoder prints its statistics."""
    _plain_libx264(tmp_path / "a.mp4")
    assert "libx264" in capfd.readouterr().err


def test_our_encoders_are_quiet(tmp_path, loud_ffmpeg, capfd):
    write_mp4(tmp_path / "b.mp4", FRAMES, fps=10)
    enc = _H264Stream(16, 16, 10, McapEpisodeConfig(image_format="h264"))
    assert all(len(enc.encode(img)) > 0 for img in FRAMES)
    del enc
    err = capfd.readouterr().err
    assert "libx264" not in err and "frame I:" not in err, err


def test_opening_a_recording_quiets_later_encoders(tmp_path, loud_ffmpeg, capfd):
    """Conversion opens the recording, then lerobot encodes: that encoder must not print either."""
    p = tmp_path / "r.mcap"
    with Ros2McapWriter(p) as w:
        w.joint_state("/joint_states", T0, JOINTS, [0, 0, 0])
    open_recording(p).streams()
    _plain_libx264(tmp_path / "c.mp4")
    err = capfd.readouterr().err
    assert "libx264" not in err, err
