"""Offline text-to-speech for spoken instructions: the `espeak-ng` binary, 16 kHz mono int16.

The Any2Policy paper turns each text instruction into speech so a policy can be conditioned on audio.
No neural TTS ships weights offline here (piper downloads its voices), so we call espeak-ng: ~30 ms
per sentence, fully deterministic for the same text, voice and rate, several accents and variants.

espeak-ng writes a 22.05 kHz wav to stdout; we resample to the 16 kHz every speech encoder expects
with a polyphase filter (exact rational ratio 320/441, no drift).
"""

from __future__ import annotations

import functools
import io
import shutil
import subprocess
from math import gcd
from pathlib import Path

import numpy as np

from any2policy.common.errors import ConfigError, DataError
from any2policy.common.io import atomic_path

SAMPLE_RATE = 16000  # what the dataset stores and the audio encoders read

# Voices that exist in Debian's espeak-ng 1.51 and that sound different from each other (the test
# checks every pair differs). "<language>+<variant>" picks a voice variant from espeak-ng-data/voices/!v.
VOICES: tuple[str, ...] = (
    "en-us",           # American English, default male
    "en-gb",           # British English (Received-ish), male
    "en-us+f3",        # American, female variant
    "en-us+m3",        # American, second male variant
    "en-gb+f3",        # British, female variant (see _canonical_voice)
    "en-gb-scotland",  # Scottish English
    "en-gb-x-rp",      # Received Pronunciation
    "en-029",          # Caribbean English
)


def _espeak() -> str:
    exe = shutil.which("espeak-ng")
    if exe is None:
        raise ConfigError("espeak-ng is not installed (needed to synthesise spoken instructions): "
                          "apt-get install -y espeak-ng")
    return exe


@functools.lru_cache(maxsize=1)
def _known_voices() -> tuple[frozenset[str], frozenset[str]]:
    """(language/voice names, variant names) that this espeak-ng install knows."""
    exe = _espeak()

    def table(arg: str) -> list[list[str]]:
        out = subprocess.run([exe, arg], capture_output=True, text=True, check=True).stdout
        return [line.split() for line in out.splitlines()[1:] if line.strip()]

    languages = set()
    for row in table("--voices"):
        # columns: Pty Language Age/Gender VoiceName File [Other languages]; file is e.g. gmw/en-US
        languages.update({row[1], row[3], row[4]})
    variants = {row[4].split("/", 1)[1] for row in table("--voices=variant") if "/" in row[4]}
    return frozenset(languages), frozenset(variants)


def _canonical_voice(voice: str) -> str:
    """Validate `voice` and return the name espeak-ng really honours.

    espeak-ng 1.51 silently ignores a variant on "en-gb" ("en-gb+f3" speaks exactly like "en-gb"),
    while the same file reached as "en" takes it. Both names point at voices/gmw/en, so we rewrite.
    An unknown language is an error from espeak-ng; an unknown variant is silently dropped by it,
    so we check variants ourselves.
    """
    languages, variants = _known_voices()
    language, _, variant = voice.partition("+")
    if language not in languages:
        raise ConfigError(f"unknown espeak-ng voice {voice!r} (language {language!r}); "
                          f"see `espeak-ng --voices`, e.g. {', '.join(VOICES[:4])}")
    if variant and variant not in variants:
        raise ConfigError(f"unknown espeak-ng voice variant {variant!r} in {voice!r}; "
                          "see `espeak-ng --voices=variant` (e.g. f3, m3)")
    if variant and language == "en-gb":
        language = "en"
    return f"{language}+{variant}" if variant else language


def resample(samples: np.ndarray, sr_in: int, sr_out: int) -> np.ndarray:
    """Polyphase resampling of int16 ``[S]`` audio; returns int16 ``[S * sr_out / sr_in]``."""
    if sr_in == sr_out:
        return samples.astype(np.int16, copy=False)
    from scipy.signal import resample_poly

    g = gcd(sr_in, sr_out)
    y = resample_poly(samples.astype(np.float32), sr_out // g, sr_in // g)
    return np.clip(np.round(y), -32768, 32767).astype(np.int16)


def speak(text: str, voice: str = "en-us", rate_wpm: int = 160, sample_rate: int = SAMPLE_RATE) -> np.ndarray:
    """Synthesise `text` with espeak-ng; returns mono PCM int16 ``[S]`` at `sample_rate` Hz.

    Deterministic: the same (text, voice, rate_wpm, sample_rate) always gives the same samples.
    """
    import soundfile as sf

    if not text or not text.strip():
        raise DataError("cannot speak an empty instruction text")
    exe = _espeak()
    name = _canonical_voice(voice)
    # "--" ends options so a text starting with "-" is spoken, not parsed; -z drops the final pause.
    proc = subprocess.run([exe, "-v", name, "-s", str(int(rate_wpm)), "-z", "--stdout", "--", text],
                          capture_output=True, check=False)  # returncode checked below
    if proc.returncode != 0 or len(proc.stdout) <= 44:
        msg = proc.stderr.decode(errors="replace").strip() or f"exit code {proc.returncode}"
        raise DataError(f"espeak-ng failed for voice {voice!r} on {text!r}: {msg}")
    # espeak streams its wav with placeholder sizes in the header; soundfile reads up to the real end.
    pcm, sr = sf.read(io.BytesIO(proc.stdout), dtype="int16")
    if pcm.ndim == 2:
        pcm = pcm[:, 0]
    return resample(pcm, sr, sample_rate)


def write_wav(path: str | Path, samples: np.ndarray, sr: int = SAMPLE_RATE) -> None:
    """Write int16 ``[S]`` (or ``[S, C]``) PCM as a 16-bit wav, atomically."""
    import soundfile as sf

    samples = np.asarray(samples)
    if samples.dtype != np.int16:
        raise DataError(f"{path}: wav samples must be int16, got {samples.dtype}")
    with atomic_path(path) as tmp:
        sf.write(str(tmp), samples, sr, subtype="PCM_16", format="WAV")


def read_wav(path: str | Path) -> tuple[np.ndarray, int]:
    """Read a wav as int16 ``[S]`` (mono) or ``[S, C]`` and its sample rate."""
    import soundfile as sf

    pcm, sr = sf.read(str(path), dtype="int16")
    return pcm, int(sr)
