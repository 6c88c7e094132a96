"""The token contract of every frozen encoder (docs/contracts.md §5) and the bundle the rest of the code uses.

Each modality has one small interface; backends (builtin / hf / imagebind) subclass them. Every encoder
is frozen, runs under `torch.inference_mode`, and returns float32 tokens on the CPU:

| modality    | input                                   | output                         |
|-------------|-----------------------------------------|--------------------------------|
| image       | `[B, H, W, 3]` uint8                    | `[B, 81, D_img]` (9x9 grid)    |
| video       | `[B, t, H, W, 3]` uint8                 | `[B, t, 81, D_img]` per frame  |
| point cloud | `[B, N, 3|6]` float32 + mask `[B, N]`   | `[B, 256, D_pc]` + `[B, 256]`  |
| text        | `list[str]` (B)                         | `[B, 1, D_txt]`                |
| audio       | `[B, S]` (or B clips) at 16 kHz         | `[B, 1, D_aud]`                |

Goal images and demo videos go through the image encoder (the paper shares encoders between
instruction and observation when the modality is the same).
"""

from __future__ import annotations

import abc
import hashlib
import itertools
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def as_uint8_images(images) -> torch.Tensor:
    """`[B, H, W, 3]` uint8 (numpy or torch) -> a uint8 tensor; a single `[H, W, 3]` image gets B = 1."""
    if not isinstance(images, torch.Tensor):
        a = np.asarray(images)
        images = a if a.flags.writeable else a.copy()  # PIL / memmap arrays are read-only; torch must not alias them
    t = torch.as_tensor(images)
    if t.ndim == 3:
        t = t[None]
    if t.ndim != 4 or t.shape[-1] != 3 or t.dtype != torch.uint8:
        raise ValueError(f"images must be uint8 [B, H, W, 3], got {tuple(t.shape)} {t.dtype}")
    return t


def resize_images(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 `[B, H, W, 3]` -> float32 `[B, 3, size, size]` in [0, 1].

    One function for cache, training and evaluation, so the three see identical pixels. Antialiased
    bilinear resizing (not nearest) so a 640x360 frame keeps its content at 96x96.
    """
    x = images.permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x


def module_device(m: nn.Module) -> torch.device:
    """Where a module's weights live (inputs are moved there; tokens always come back on the CPU)."""
    for t in itertools.chain(m.parameters(), m.buffers()):
        return t.device
    return torch.device("cpu")


class ImageEncoder(nn.Module, abc.ABC):
    """uint8 `[B, H, W, 3]` -> `[B, grid*grid, dim]` tokens (row-major over the grid, top-left first)."""

    dim: int
    num_tokens: int = 81

    @abc.abstractmethod
    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 `[B, H, W, 3]` -> the float tensor :meth:`encode_preprocessed` takes (resized, normalised)."""

    @abc.abstractmethod
    def encode_preprocessed(self, x: torch.Tensor) -> torch.Tensor:
        """The preprocessed batch -> `[B, 81, dim]`."""

    @torch.inference_mode()
    def forward(self, images) -> torch.Tensor:
        x = self.preprocess(as_uint8_images(images).to(module_device(self)))
        return self.encode_preprocessed(x).float().cpu()


class PointCloudEncoder(nn.Module):
    """float32 `[B, N, 3|6]` (xyz metres + rgb 0..1) + bool mask `[B, N]` -> (`[B, 256, dim]`, `[B, 256]` bool)."""

    dim: int
    num_tokens: int = 256


class TextEncoder(nn.Module):
    """`list[str]` of length B -> `[B, 1, dim]`."""

    dim: int


class AudioEncoder(nn.Module):
    """`[B, S]` waveforms at `sample_rate` (int16 or float in [-1, 1]), or a list of 1-D clips -> `[B, 1, dim]`."""

    dim: int
    sample_rate: int = 16000


def as_float_waves(audio) -> list[torch.Tensor]:
    """int16 / float clips -> a list of float32 1-D tensors in [-1, 1] (clips may differ in length)."""
    if isinstance(audio, (list, tuple)):
        clips = list(audio)
    else:
        a = np.asarray(audio)
        clips = list(a.reshape(-1, a.shape[-1]))  # [B, S] (or one [S] clip)
    out = []
    for c in clips:
        a = np.asarray(c)
        if a.ndim != 1 or a.size == 0:
            raise ValueError(f"audio clips must be non-empty 1-D arrays, got shape {a.shape}")
        out.append(torch.from_numpy(a.astype(np.float32) / 32768.0 if a.dtype == np.int16 else a.astype(np.float32)))
    return out


class Encoders:
    """The four frozen encoders of one :class:`EncoderConfig`, plus video (per-frame image tokens).

    Built by :func:`any2policy.encoders.create_encoders`. `digest()` hashes the config and the weights:
    it is the encoder half of the feature-cache key.
    """

    def __init__(self, config, image: ImageEncoder, pointcloud: PointCloudEncoder, text: TextEncoder,
                 audio: AudioEncoder, weight_digests: dict[str, str]):
        self.config = config
        self.image, self.pointcloud, self.text, self.audio = image, pointcloud, text, audio
        self.weight_digests = dict(weight_digests)

    @property
    def dims(self) -> dict[str, int]:
        """Token widths: {'image', 'pointcloud', 'text', 'audio'} -> D."""
        return {"image": self.image.dim, "pointcloud": self.pointcloud.dim, "text": self.text.dim,
                "audio": self.audio.dim}

    def digest(self) -> str:
        h = hashlib.sha256(self.config.digest().encode())
        for k in sorted(self.weight_digests):
            h.update(f"{k}={self.weight_digests[k]}".encode())
        return h.hexdigest()[:16]

    # -- one call per modality -------------------------------------------------------------------------
    def encode_image(self, images, batch_size: int = 64) -> torch.Tensor:
        """uint8 `[B, H, W, 3]` -> `[B, 81, D_img]`, in chunks of `batch_size` to bound memory."""
        images = as_uint8_images(images)
        return torch.cat([self.image(images[i:i + batch_size]) for i in range(0, len(images), batch_size)])

    def encode_video(self, videos, batch_size: int = 64) -> torch.Tensor:
        """uint8 `[B, t, H, W, 3]` -> `[B, t, 81, D_img]`: each frame through the image encoder."""
        v = torch.as_tensor(np.asarray(videos) if not isinstance(videos, torch.Tensor) else videos)
        if v.ndim != 5:
            raise ValueError(f"videos must be uint8 [B, t, H, W, 3], got {tuple(v.shape)}")
        b, t = v.shape[:2]
        return self.encode_image(v.reshape(b * t, *v.shape[2:]), batch_size).reshape(b, t, self.image.num_tokens, self.image.dim)

    def encode_pointcloud(self, points, mask=None) -> tuple[torch.Tensor, torch.Tensor]:
        """float32 `[B, N, 3|6]` (+ bool `[B, N]`, default all real) -> (`[B, 256, D_pc]`, `[B, 256]`)."""
        # np.array copies: arrow/memmap buffers are read-only and torch must not alias them.
        p = points if isinstance(points, torch.Tensor) else torch.from_numpy(np.array(points, np.float32))
        if p.ndim == 2:
            p = p[None]
            mask = None if mask is None else np.asarray(mask)[None]
        m = torch.ones(p.shape[:2], dtype=torch.bool) if mask is None else torch.as_tensor(np.asarray(mask), dtype=torch.bool)
        return self.pointcloud(p, m)

    def encode_text(self, texts: Sequence[str] | str) -> torch.Tensor:
        """`list[str]` -> `[B, 1, D_txt]`."""
        return self.text([texts] if isinstance(texts, str) else list(texts))

    def encode_audio(self, audio) -> torch.Tensor:
        """`[B, S]` or a list of 1-D clips at 16 kHz -> `[B, 1, D_aud]`."""
        return self.audio(audio)
