"""The `builtin` backend: offline, deterministic frozen encoders that need no download.

What these features are: random-but-fixed projections that keep *geometry and appearance* —
where things are in the image (a 9x9 grid of local conv features), the shape and colour of point
groups, the spectral envelope of speech, and wordllama's static word embeddings for text. What they
are not: web-scale semantics. They do not know that a "mug" is a "cup" in pixels, and two paraphrases
are close only as far as their words are (wordllama similarity). A policy learns the mapping from
these features; pretrained towers (`hf`, `imagebind`) are the upgrade when a checkpoint is at hand.

Measured on single-task Meta-World BC (docs/environment.md): a frozen seeded 3-layer conv pooled to
9x9 plus hand state matched an end-to-end CNN (20/20) at 64x64.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from any2policy.common.errors import ConfigError
from any2policy.encoders.base import (
    AudioEncoder,
    ImageEncoder,
    PointCloudEncoder,
    TextEncoder,
    as_float_waves,
    module_device,
    resize_images,
)
from any2policy.encoders.mel import mel_filterbank, normalised_log_mel
from any2policy.encoders.pointcloud_groups import group_points
from any2policy.encoders.seeded import file_digest, seeded_init_, weights_digest


class SeededConvImageEncoder(ImageEncoder):
    """3 conv layers (5x5 then 3x3, ReLU) -> adaptive average pool to a 9x9 grid -> `[B, 81, C_last]`.

    Strides (2, 2, 1) on 96 px give a 24x24 map: each of the 81 cells pools ~3x3 positions whose
    receptive field is ~20 px, so the grid keeps where things are (the spatial detail BC needs).
    """

    def __init__(self, image_size: int = 96, channels=(32, 64, 128), strides=(2, 2, 1), seed: int = 0, grid: int = 9):
        super().__init__()
        if len(channels) != len(strides):
            raise ConfigError(f"encoders.image: channels {channels} and strides {strides} differ in length")
        layers, c_in = [], 3
        for i, (c, s) in enumerate(zip(channels, strides)):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=s, padding=k // 2), nn.ReLU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.image_size, self.grid, self.dim, self.num_tokens = image_size, grid, channels[-1], grid * grid
        seeded_init_(self, seed)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        return resize_images(images, self.image_size).sub_(0.5).mul_(2.0)  # [-1, 1]: zero-mean input for zero-bias convs

    def encode_preprocessed(self, x: torch.Tensor) -> torch.Tensor:
        f = F.adaptive_avg_pool2d(self.net(x), self.grid)  # [B, C, 9, 9]
        return f.flatten(2).transpose(1, 2).contiguous()  # [B, 81, C]


class MiniPointNet(nn.Module):
    """A PointNet per group: shared per-point MLP -> max over the group -> linear. `[B, G, k, C]` -> `[B, G, dim]`.

    Point-BERT's group embedding has a second per-point stage (concat with the pooled feature); frozen
    and random it costs ~6x the time for no measured gain here, so the second stage acts on the pooled
    feature only (8.6k multiply-adds per point instead of 57k).
    """

    def __init__(self, c_in: int, hidden: int, dim: int):
        super().__init__()
        self.point = nn.Sequential(nn.Linear(c_in, hidden), nn.ReLU(), nn.Linear(hidden, 2 * hidden), nn.ReLU())
        self.out = nn.Linear(2 * hidden, dim)

    def forward(self, g: torch.Tensor) -> torch.Tensor:
        return self.out(self.point(g).amax(dim=2))  # [B, G, dim]


class SeededPointGroupEncoder(PointCloudEncoder):
    """FPS centres + kNN groups (:func:`group_points`) -> a seeded mini-PointNet per group + centre embedding.

    Local offsets are multiplied by `local_scale` (20: a ~5 cm group spans ~±1, the range of rgb) so
    shape and colour weigh alike in the zero-bias first layer.
    """

    local_scale = 20.0

    def __init__(self, num_groups: int = 256, group_size: int = 32, hidden: int = 64, dim: int = 128,
                 seed: int = 1, use_rgb: bool = True):
        super().__init__()
        self.num_groups, self.group_size, self.dim, self.num_tokens = num_groups, group_size, dim, num_groups
        self.use_rgb = use_rgb
        self.group_net = MiniPointNet(6 if use_rgb else 3, hidden, dim)
        self.pos_net = nn.Sequential(nn.Linear(3, hidden), nn.ReLU(), nn.Linear(hidden, dim))  # centre -> [dim]
        seeded_init_(self, seed)

    @torch.inference_mode()
    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if points.ndim != 3 or points.shape[-1] not in (3, 6):
            raise ValueError(f"point cloud must be [B, N, 3|6], got {tuple(points.shape)}")
        dev = module_device(self)
        points, mask = points.float().to(dev), mask.to(dev)
        groups, centres, valid = group_points(points[..., :3], mask, self.num_groups, self.group_size)
        local = (points[..., :3].unsqueeze(1).expand(-1, self.num_groups, -1, -1)
                 .gather(2, groups[..., None].expand(-1, -1, -1, 3)) - centres[:, :, None]) * self.local_scale
        feats = [local]
        if self.use_rgb:
            rgb = points[..., 3:6] if points.shape[-1] == 6 else torch.full_like(points[..., :3], 0.5)
            feats.append(rgb.unsqueeze(1).expand(-1, self.num_groups, -1, -1)
                         .gather(2, groups[..., None].expand(-1, -1, -1, 3)) - 0.5)
        tokens = self.group_net(torch.cat(feats, -1)) + self.pos_net(centres)  # [B, G, dim]
        return (tokens * valid[..., None]).cpu(), valid.cpu()


class LogMelConvAudioEncoder(AudioEncoder):
    """16 kHz waveform -> log-mel (n_fft 400, hop 160, 80 bands) -> 3 seeded conv1d -> mean ⊕ max over time.

    The log-mel is normalised per clip (zero mean, unit variance) so loudness and microphone gain do
    not change the token. Output `[B, 1, 2 * channels[-1]]`.
    """

    def __init__(self, sample_rate: int = 16000, n_fft: int = 400, hop: int = 160, n_mels: int = 80,
                 channels=(64, 128, 128), seed: int = 2):
        super().__init__()
        self.sample_rate, self.n_fft, self.hop = sample_rate, n_fft, hop
        self.register_buffer("mel_fb", torch.from_numpy(mel_filterbank(sample_rate, n_fft, n_mels)), persistent=True)
        self.register_buffer("window", torch.from_numpy(np.hanning(n_fft + 1)[:-1].astype(np.float32)))  # periodic Hann
        layers, c_in = [], n_mels
        for c in channels:
            layers += [nn.Conv1d(c_in, c, 5, stride=2, padding=2), nn.ReLU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.dim = 2 * channels[-1]
        seeded_init_(self, seed)

    def log_mel(self, wave: torch.Tensor) -> torch.Tensor:
        """`[S]` float -> `[n_mels, frames]` normalised log-mel."""
        return normalised_log_mel(wave, self.mel_fb, self.window, self.n_fft, self.hop)

    @torch.inference_mode()
    def forward(self, audio) -> torch.Tensor:
        out = []
        for w in as_float_waves(audio):  # clips differ in length: one at a time, no padding artefacts
            f = self.net(self.log_mel(w.to(module_device(self)))[None])  # [1, C, T']
            out.append(torch.cat([f.mean(-1), f.amax(-1)], -1))
        return torch.stack(out).cpu()  # [B, 1, 2C]


class WordLlamaTextEncoder(TextEncoder):
    """wordllama's bundled static embeddings (256-d, average-pooled over tokens, L2-normalised) -> `[B, 1, 256]`."""

    def __init__(self, model: str = "l2_supercat"):
        super().__init__()
        import wordllama
        from wordllama import WordLlama

        pkg = Path(wordllama.__file__).parent
        # Offline quirk (docs/environment.md): the wheel's tokenizer folder name differs from the default
        # lookup, so the package folder itself is the cache and downloads are disabled.
        try:
            self.wl = WordLlama.load(config=model, cache_dir=pkg, disable_download=True)
        except (OSError, ValueError, KeyError) as e:  # wordllama: FileNotFoundError / ValueError variants
            raise ConfigError(f"encoders.text.model: wordllama model {model!r} is not bundled with the wheel ({e})") from None
        self.dim = 256
        weights = sorted((pkg / "weights").glob(f"{model}*256*.safetensors")) or sorted((pkg / "weights").glob(f"{model}*"))
        self.weights_file = weights[0] if weights else None

    def forward(self, texts: list[str]) -> torch.Tensor:
        if not texts:
            return torch.zeros(0, 1, self.dim)
        e = self.wl.embed(list(texts), norm=True)  # [B, 256] float32
        return torch.from_numpy(np.ascontiguousarray(e, np.float32))[:, None]

    def digest(self) -> str:
        return file_digest(self.weights_file) if self.weights_file else f"wordllama-{self.dim}"


def build_builtin(modality: str, cfg) -> tuple[torch.nn.Module, str]:
    """(encoder, weights digest) for one modality of an EncoderConfig."""
    if modality == "image":
        c = cfg.image
        enc = SeededConvImageEncoder(c.image_size, c.channels, c.strides, c.seed, c.grid)
        return enc, weights_digest(enc)
    if modality == "pointcloud":
        c = cfg.pointcloud
        enc = SeededPointGroupEncoder(c.num_groups, c.group_size, c.hidden, c.dim, c.seed, c.use_rgb)
        return enc, weights_digest(enc)
    if modality == "audio":
        c = cfg.audio
        if c.path:  # a speech encoder fitted by `any2policy fit-speech` (any2policy.encoders.speech)
            from any2policy.encoders.speech import WEIGHTS, SpeechTextEncoder

            enc = SpeechTextEncoder.load(c.path)
            return enc, file_digest(Path(c.path) / WEIGHTS)
        enc = LogMelConvAudioEncoder(c.sample_rate, c.n_fft, c.hop, c.n_mels, c.channels, c.seed)
        return enc, weights_digest(enc)
    if modality == "text":
        enc = WordLlamaTextEncoder(cfg.text.model)
        return enc, enc.digest()
    raise ConfigError(f"no builtin encoder for modality {modality!r}")

