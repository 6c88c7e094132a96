"""Log-mel features shared by the seeded audio encoder (builtin.py) and the fitted speech encoder (speech.py)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def normalised_log_mel(wave: torch.Tensor, mel_fb: torch.Tensor, window: torch.Tensor, n_fft: int, hop: int) -> torch.Tensor:
    """`[S]` float waveform -> `[n_mels, frames]` log-mel, zero mean and unit variance over the clip."""
    if wave.numel() < n_fft:
        wave = F.pad(wave, (0, n_fft - wave.numel()))
    spec = torch.stft(wave, n_fft, hop, window=window, center=True, return_complex=True)
    lm = torch.log(mel_fb @ spec.abs().pow(2) + 1e-6)  # [n_mels, frames]
    return (lm - lm.mean()) / (lm.std() + 1e-5)


def mel_filterbank(sample_rate: int, n_fft: int, n_mels: int, f_min: float = 0.0, f_max: float | None = None) -> np.ndarray:
    """Triangular HTK-mel filters, `[n_mels, n_fft // 2 + 1]` float32, each normalised to unit area (Slaney)."""
    f_max = f_max or sample_rate / 2
    hz_to_mel = lambda f: 2595.0 * np.log10(1.0 + np.asarray(f) / 700.0)
    mel_to_hz = lambda m: 700.0 * (10.0 ** (np.asarray(m) / 2595.0) - 1.0)
    edges = mel_to_hz(np.linspace(hz_to_mel(f_min), hz_to_mel(f_max), n_mels + 2))  # [n_mels + 2] Hz
    freqs = np.linspace(0, sample_rate / 2, n_fft // 2 + 1)
    lo, mid, hi = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    fb = np.maximum(0.0, np.minimum((freqs - lo) / (mid - lo), (hi - freqs) / (hi - mid)))
    fb *= 2.0 / (hi - lo)  # equal area per band, so wide high bands do not dominate
    return fb.astype(np.float32)
