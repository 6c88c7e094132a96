"""espeak-ng speech: deterministic 16 kHz mono int16, distinct voices, clear errors, atomic wav."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from any2policy.common.errors import ConfigError, DataError
from any2policy.data import tts


def test_speak_is_16k_mono_int16_of_plausible_length():
    pcm = tts.speak("open the drawer")
    assert pcm.dtype == np.int16 and pcm.ndim == 1
    seconds = len(pcm) / tts.SAMPLE_RATE
    assert 0.5 < seconds < 3.0, seconds  # three words at 160 wpm
    assert np.abs(pcm).max() > 1000  # not silence


def test_speak_is_deterministic_and_depends_on_text():
    a = tts.speak("pull the drawer open", voice="en-us+f3")
    b = tts.speak("pull the drawer open", voice="en-us+f3")
    c = tts.speak("press the button", voice="en-us+f3")
    np.testing.assert_array_equal(a, b)
    assert len(a) != len(c) or not np.array_equal(a, c)


def test_every_listed_voice_sounds_different():
    clips = {v: tts.speak("close the window", voice=v) for v in tts.VOICES}
    for v, w in itertools.combinations(tts.VOICES, 2):
        x, y = clips[v], clips[w]
        assert len(x) != len(y) or not np.array_equal(x, y), f"{v} and {w} give identical audio"


def test_rate_changes_duration():
    slow = tts.speak("open the drawer and then close it", rate_wpm=100)
    fast = tts.speak("open the drawer and then close it", rate_wpm=250)
    assert len(slow) > 1.5 * len(fast)


def test_resample_keeps_a_tone_at_its_frequency():
    sr_in, f = 22050, 440.0
    t = np.arange(sr_in) / sr_in
    tone = (10000 * np.sin(2 * np.pi * f * t)).astype(np.int16)
    out = tts.resample(tone, sr_in, 16000)
    assert len(out) == 16000
    spectrum = np.abs(np.fft.rfft(out.astype(np.float64)))
    assert abs(np.argmax(spectrum) - f) <= 1  # 1 s of signal -> 1 Hz bins


def test_unknown_voice_and_variant_and_empty_text_are_clear_errors():
    with pytest.raises(ConfigError, match="unknown espeak-ng voice 'xx-nowhere'"):
        tts.speak("hello", voice="xx-nowhere")
    with pytest.raises(ConfigError, match="variant 'zz9'"):
        tts.speak("hello", voice="en-us+zz9")
    with pytest.raises(DataError, match="empty"):
        tts.speak("   ")


def test_missing_binary_is_a_config_error(monkeypatch):
    monkeypatch.setattr(tts.shutil, "which", lambda name: None)
    with pytest.raises(ConfigError, match="espeak-ng is not installed"):
        tts.speak("hello")


def test_write_wav_round_trips_and_leaves_no_temp_file(tmp_path):
    pcm = tts.speak("hello robot")
    path = tmp_path / "a" / "hello.wav"
    tts.write_wav(path, pcm)
    back, sr = tts.read_wav(path)
    assert sr == 16000
    np.testing.assert_array_equal(back, pcm)
    assert [p.name for p in path.parent.iterdir()] == ["hello.wav"]
    with pytest.raises(DataError, match="int16"):
        tts.write_wav(tmp_path / "f.wav", pcm.astype(np.float32))
