"""The optional `imagebind` backend (the paper's encoders), from a local checkpoint file.

ImageBind (Girdhar et al. 2023; code and weights CC BY-NC-SA 4.0, non-commercial) is not a dependency:
install it yourself (`pip install git+https://github.com/facebookresearch/ImageBind`) and download
`imagebind_huge.pth` by hand, then point `encoders.<modality>.path` at the file.

Token-level outputs: ImageBind's `forward` returns only pooled 1024-d vectors, so images go through the
vision preprocessor and trunk directly; the trunk's 16x16 patch tokens (224 px, patch 14) are pooled
to the 9x9 grid → `[B, 81, 1280]`. Text and audio are one token each in Any2Policy, so they use the
pooled, projected, normalised heads → `[B, 1, 1024]`. ImageBind has no point-cloud modality: the
point-cloud slot always uses the builtin grouping encoder (as Point-Bind does before alignment).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F

from any2policy.common.errors import ConfigError, MissingCheckpoint
from any2policy.encoders.base import (
    AudioEncoder,
    ImageEncoder,
    TextEncoder,
    as_float_waves,
    module_device,
    resize_images,
)
from any2policy.encoders.seeded import file_digest

INSTALL = ("the imagebind backend needs the `imagebind` package, which is not installed: "
           "`pip install git+https://github.com/facebookresearch/ImageBind` (CC BY-NC-SA 4.0, non-commercial), "
           "then set encoders.<modality>.path to a local imagebind_huge.pth")

_MODELS: dict[str, torch.nn.Module] = {}  # one trunk set per checkpoint, shared by the three modalities


def _import():
    try:
        from imagebind.models import imagebind_model
        from imagebind.models.imagebind_model import ModalityType
    except ImportError:
        raise ConfigError(INSTALL) from None
    return imagebind_model, ModalityType


def _load(path: str | None, key: str) -> tuple[torch.nn.Module, object, Path]:
    imagebind_model, ModalityType = _import()
    if not path:
        raise ConfigError(f"{key}: the imagebind backend needs a local checkpoint file (imagebind_huge.pth)")
    p = Path(path).expanduser()
    if not p.is_file():
        raise MissingCheckpoint(f"{key}: no ImageBind checkpoint at {p}; nothing is downloaded")
    if str(p) not in _MODELS:
        model = imagebind_model.imagebind_huge(pretrained=False)
        model.load_state_dict(torch.load(p, map_location="cpu", weights_only=True))
        _MODELS[str(p)] = model.eval().requires_grad_(False)
    return _MODELS[str(p)], ModalityType, p


class ImageBindVisionEncoder(ImageEncoder):
    """Vision trunk patch tokens `[B, 256, 1280]` (16x16) -> adaptive avg pool -> `[B, 81, 1280]`."""

    image_size = 224

    def __init__(self, model, modality_type, grid: int = 9):
        super().__init__()
        self.model, self.mt = model, modality_type
        self.grid, self.num_tokens, self.dim = grid, grid * grid, 1280
        self.register_buffer("mean", torch.tensor([0.48145466, 0.4578275, 0.40821073])[None, :, None, None])
        self.register_buffer("std", torch.tensor([0.26862954, 0.26130258, 0.27577711])[None, :, None, None])

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        return (resize_images(images, self.image_size) - self.mean) / self.std

    def encode_preprocessed(self, x: torch.Tensor) -> torch.Tensor:
        inputs = self.model.modality_preprocessors[self.mt.VISION](**{self.mt.VISION: x})
        h = self.model.modality_trunks[self.mt.VISION](**inputs["trunk"])  # [B, 1 + 256, 1280]
        side = round((h.shape[1] - 1) ** 0.5)
        g = h[:, -side * side:].transpose(1, 2).reshape(len(x), h.shape[-1], side, side)
        return F.adaptive_avg_pool2d(g, self.grid).flatten(2).transpose(1, 2).contiguous()


class ImageBindTextEncoder(TextEncoder):
    """Pooled, projected, normalised text embedding -> `[B, 1, 1024]`."""

    def __init__(self, model, modality_type):
        super().__init__()
        from imagebind import data

        self.model, self.mt, self.data, self.dim = model, modality_type, data, 1024

    @torch.inference_mode()
    def forward(self, texts: list[str]) -> torch.Tensor:
        tokens = self.data.load_and_transform_text(list(texts), module_device(self))
        return self.model({self.mt.TEXT: tokens})[self.mt.TEXT][:, None].float().cpu()


def audio_clip_bounds(n_samples: int, sample_rate: int = 16000, clip_s: float = 2.0,
                      clips: int = 3) -> list[tuple[int, int]]:
    """Sample ranges of ImageBind's audio clips: `clips` windows of `clip_s`, evenly spaced from the start
    to the end of the waveform (all at 0 when it is shorter than one window; the mel step pads them).

    ImageBind embeds each window and averages the embeddings; one 2 s crop dropped the rest of an
    instruction (spoken ones here last 2-4 s)."""
    dur, step = n_samples / sample_rate, max(1, clips - 1)
    starts = [max(dur - clip_s, 0.0) * i / step for i in range(clips)]
    return [(round(t * sample_rate), round((t + clip_s) * sample_rate)) for t in starts]


class ImageBindAudioEncoder(AudioEncoder):
    """16 kHz clips -> ImageBind's 128-bin mel windows (3 x 2 s) -> embedded by its audio head (normalised,
    scaled) and averaged over the windows by its forward -> `[B, 1, 1024]`."""

    clips = 3  # ImageBind's clips_per_video for audio
    clip_s = 2.0  # its clip_duration

    def __init__(self, model, modality_type):
        super().__init__()
        from imagebind import data

        self.model, self.mt, self.data, self.dim = model, modality_type, data, 1024

    @torch.inference_mode()
    def forward(self, audio) -> torch.Tensor:
        out = []
        for w in as_float_waves(audio):
            # ImageBind's own transform: 128 mel bins x 204 frames per 2 s window, its normalisation
            mels = [(self.data.waveform2melspec(w[None, a:b], 16000, 128, 204) - (-4.268)) / 9.138  # [1, 128, 204]
                    for a, b in audio_clip_bounds(len(w), 16000, self.clip_s, self.clips)]
            x = torch.stack(mels)[None].to(module_device(self))  # [B=1, clips, 1, 128, 204]
            out.append(self.model({self.mt.AUDIO: x})[self.mt.AUDIO].float().cpu())  # the model averages clips
        return torch.stack(out)


def build_imagebind(modality: str, cfg) -> tuple[torch.nn.Module, str]:
    key = f"encoders.{modality}.path"
    if modality not in ("image", "text", "audio"):
        raise ConfigError(f"encoders.{modality}.backend: ImageBind has no {modality} trunk (use builtin)")
    model, mt, p = _load(getattr(cfg, modality).path, key)
    enc = {"image": lambda: ImageBindVisionEncoder(model, mt, cfg.image.grid),
           "text": lambda: ImageBindTextEncoder(model, mt),
           "audio": lambda: ImageBindAudioEncoder(model, mt)}[modality]()
    # the audio windowing is part of what the tokens are: a cache or checkpoint of one-crop tokens must
    # not match three-window ones
    tag = f":audio-{ImageBindAudioEncoder.clips}x{ImageBindAudioEncoder.clip_s:g}s" if modality == "audio" else ""
    return enc, file_digest(p) + tag

