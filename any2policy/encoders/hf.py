"""The `hf` backend: pretrained `transformers` towers loaded from a LOCAL directory, never downloaded.

- image: CLIP / SigLIP / DINOv2 (incl. with registers) vision towers; the patch grid of the last hidden
  state is average-pooled to 9x9 (DINOv2 at 126 px with patch 14 is exactly 9x9, no pooling).
- text: CLIP / SigLIP / CLAP text towers; the pooled (projected where the model has a projection)
  embedding, L2-normalised, as one token.
- audio: wav2vec2-family (wav2vec2, HuBERT, WavLM: anything taking `input_values`), mean-pooled over
  time; CLAP audio (its own feature extractor, audio resampled 16 -> 48 kHz), projected, L2-normalised.

Every load is `from_pretrained(dir, local_files_only=True)`; a missing directory raises
:class:`MissingCheckpoint` naming the path and the config key.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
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

# Per-family pixel normalisation when the directory has no preprocessor_config.json.
_NORM = {
    "clip": ([0.48145466, 0.4578275, 0.40821073], [0.26862954, 0.26130258, 0.27577711]),
    "siglip": ([0.5, 0.5, 0.5], [0.5, 0.5, 0.5]),
    "dinov2": ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]),
}
_WEIGHT_SUFFIXES = (".safetensors", ".bin", ".json", ".txt", ".model")


def checkpoint_dir(path: str | None, key: str) -> Path:
    """Resolve a config's local checkpoint path or raise a one-line error naming `key`."""
    if not path:
        raise ConfigError(f"{key}: the hf backend needs a local model directory (set {key}: /path/to/model)")
    p = Path(path).expanduser()
    if not (p / "config.json").is_file():
        raise MissingCheckpoint(f"{key}: no model at {p} (expected {p / 'config.json'}); checkpoints are loaded "
                                f"from local directories only, nothing is downloaded")
    return p


def dir_digest(path: Path) -> str:
    """Hash of the checkpoint's weight/config/tokenizer files (names + content)."""
    h = []
    for f in sorted(path.iterdir()):
        if f.is_file() and f.suffix in _WEIGHT_SUFFIXES:
            h.append(f"{f.name}:{file_digest(f)}")
    return hashlib.sha256("|".join(h).encode()).hexdigest()[:16]


def _model_type(path: Path) -> str:
    return json.loads((path / "config.json").read_text()).get("model_type", "")


def _family(model_type: str) -> str:
    for fam in ("dinov2", "siglip", "clip", "clap", "wav2vec2", "hubert", "wavlm"):
        if model_type.startswith(fam):
            return fam
    return model_type


def _load(cls, path: Path):
    """`cls.from_pretrained(path, local_files_only=True)` without the per-key load report on stdout."""
    from transformers.utils import logging as hf_logging

    level = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    try:
        return cls.from_pretrained(path, local_files_only=True)
    finally:
        hf_logging.set_verbosity(level)
        hf_logging.enable_progress_bar()


def _pooled(x) -> torch.Tensor:
    """transformers 5 returns model outputs from get_*_features; older versions a tensor."""
    return x.pooler_output if hasattr(x, "pooler_output") else x


def _frozen(model):
    model.requires_grad_(False)
    return model.eval()


class HFVisionEncoder(ImageEncoder):
    """A ViT tower -> patch tokens `[B, P, D]` -> grid `[B, D, g, g]` -> adaptive avg pool -> `[B, 81, D]`."""

    def __init__(self, path: Path, image_size: int, grid: int = 9):
        super().__init__()
        import transformers as tf

        mt = _model_type(path)
        fam = _family(mt)
        if mt in ("clip", "siglip"):  # a full two-tower checkpoint: keep only its vision transformer
            full = _load(tf.CLIPModel if fam == "clip" else tf.SiglipModel, path)
            self.model, vc = _frozen(full.vision_model), full.config.vision_config
        else:
            cls = {"clip": tf.CLIPVisionModel, "siglip": tf.SiglipVisionModel, "dinov2": (
                tf.Dinov2WithRegistersModel if "registers" in mt else tf.Dinov2Model)}.get(fam)
            if cls is None:
                raise ConfigError(f"encoders.image.path: {path} holds a {mt!r} model; the hf image backend takes "
                                  f"CLIP, SigLIP or DINOv2 vision towers")
            self.model = _frozen(_load(cls, path))
            vc = self.model.config
        self.patch = vc.patch_size
        # CLIP/SigLIP have fixed position embeddings: use their own resolution. DINOv2 interpolates its
        # position embeddings, so it runs at the configured size (126 px -> 9x9 patches).
        self.image_size = image_size if fam == "dinov2" else vc.image_size
        self.image_size -= self.image_size % self.patch
        self.side = self.image_size // self.patch
        mean, std = _NORM.get(fam, _NORM["clip"])
        pp = path / "preprocessor_config.json"
        if pp.is_file():
            cfg = json.loads(pp.read_text())
            mean, std = cfg.get("image_mean", mean), cfg.get("image_std", std)
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32)[None, :, None, None])
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32)[None, :, None, None])
        self.grid, self.dim, self.num_tokens = grid, vc.hidden_size, grid * grid

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        return (resize_images(images, self.image_size) - self.mean) / self.std

    def encode_preprocessed(self, x: torch.Tensor) -> torch.Tensor:
        h = self.model(pixel_values=x).last_hidden_state  # [B, (1 + registers) + P, D]
        p = self.side * self.side
        patches = h[:, -p:]  # the patch tokens are always last (after CLS / register tokens)
        g = patches.transpose(1, 2).reshape(len(x), self.dim, self.side, self.side)
        if self.side != self.grid:
            g = F.adaptive_avg_pool2d(g, self.grid)
        return g.flatten(2).transpose(1, 2).contiguous()  # [B, 81, D]


class HFTextEncoder(TextEncoder):
    """CLIP / SigLIP / CLAP text tower -> pooled (projected) embedding, L2-normalised -> `[B, 1, D]`."""

    def __init__(self, path: Path):
        super().__init__()
        import transformers as tf

        mt = _model_type(path)
        fam = _family(mt)
        self.tokenizer = tf.AutoTokenizer.from_pretrained(path, local_files_only=True)
        full = {"clip": tf.CLIPModel, "siglip": tf.SiglipModel, "clap": tf.ClapModel}.get(mt)
        tower = {"clip_text_model": tf.CLIPTextModel, "siglip_text_model": tf.SiglipTextModel,
                 "clap_text_model": tf.ClapTextModel}.get(mt)
        if full is not None:  # two-tower checkpoint: the projected text embedding (the joint space)
            self.model = _frozen(_load(full, path))
            self._embed = lambda tok: _pooled(self.model.get_text_features(**tok))
            self.dim = self.model.config.projection_dim if hasattr(self.model.config, "projection_dim") else \
                self.model.config.text_config.hidden_size
        elif tower is not None:  # a bare text tower: its pooled output
            self.model = _frozen(_load(tower, path))
            self._embed = lambda tok: self.model(**tok).pooler_output
            self.dim = self.model.config.hidden_size
        else:
            raise ConfigError(f"encoders.text.path: {path} holds a {mt!r} model; the hf text backend takes CLIP, "
                              f"SigLIP or CLAP")
        self.fam = fam
        tc = getattr(self.model.config, "text_config", self.model.config)
        self.max_length = getattr(tc, "max_position_embeddings", 77)

    @torch.inference_mode()
    def forward(self, texts: list[str]) -> torch.Tensor:
        if not texts:
            return torch.zeros(0, 1, self.dim)
        # SigLIP was trained with max-length padding; the others with dynamic padding + attention masks.
        pad = "max_length" if self.fam == "siglip" else True
        tok = self.tokenizer(list(texts), padding=pad, truncation=True, max_length=self.max_length, return_tensors="pt")
        tok = {k: v.to(module_device(self)) for k, v in tok.items()}
        e = self._embed(tok)  # [B, D]
        return F.normalize(e.float(), dim=-1)[:, None].cpu()


class HFAudioEncoder(AudioEncoder):
    """wav2vec2-family (mean over time of the last hidden state) or CLAP audio (projected) -> `[B, 1, D]`."""

    def __init__(self, path: Path, sample_rate: int = 16000):
        super().__init__()
        import transformers as tf

        mt = _model_type(path)
        self.fam, self.sample_rate = _family(mt), sample_rate
        if self.fam == "clap":
            self.model = _frozen(_load(tf.ClapModel if mt == "clap" else tf.ClapAudioModelWithProjection, path))
            fe = path / "preprocessor_config.json"
            self.features = (tf.ClapFeatureExtractor.from_pretrained(path, local_files_only=True) if fe.is_file()
                             else tf.ClapFeatureExtractor())
            self.dim = self.model.config.projection_dim
        elif self.fam in ("wav2vec2", "hubert", "wavlm"):
            self.model = _frozen(_load(tf.AutoModel, path))
            self.features = None
            self.dim = self.model.config.hidden_size
        else:
            raise ConfigError(f"encoders.audio.path: {path} holds a {mt!r} model; the hf audio backend takes "
                              f"wav2vec2 / HuBERT / WavLM or CLAP")

    @torch.inference_mode()
    def forward(self, audio) -> torch.Tensor:
        out = []
        for w in as_float_waves(audio):
            if self.features is not None:  # CLAP: 48 kHz log-mel features from its own extractor
                from scipy.signal import resample_poly

                sr = self.features.sampling_rate
                w48 = resample_poly(w.numpy(), sr, self.sample_rate).astype(np.float32)
                feats = self.features(w48, sampling_rate=sr, return_tensors="pt")["input_features"].to(module_device(self))
                e = self.model.get_audio_features(input_features=feats) if hasattr(self.model, "get_audio_features") \
                    else self.model(input_features=feats).audio_embeds
                e = F.normalize(_pooled(e).float(), dim=-1)
            else:
                x = (w - w.mean()) / (w.std() + 1e-7)  # wav2vec2 feature extractors normalise per clip
                if x.numel() < 400:  # the conv front end needs at least one 25 ms frame
                    x = F.pad(x, (0, 400 - x.numel()))
                e = self.model(input_values=x[None].to(module_device(self))).last_hidden_state.mean(1)  # [1, D]
            out.append(e.float().cpu())
        return torch.stack(out)  # [B, 1, D]


def build_hf(modality: str, cfg) -> tuple[torch.nn.Module, str]:
    """(encoder, weights digest) for one modality of an EncoderConfig with backend `hf`."""
    key = f"encoders.{modality}.path"
    if modality == "image":
        path = checkpoint_dir(cfg.image.path, key)
        return HFVisionEncoder(path, cfg.image.image_size, cfg.image.grid), dir_digest(path)
    if modality == "text":
        path = checkpoint_dir(cfg.text.path, key)
        return HFTextEncoder(path), dir_digest(path)
    if modality == "audio":
        path = checkpoint_dir(cfg.audio.path, key)
        return HFAudioEncoder(path, cfg.audio.sample_rate), dir_digest(path)
    raise ConfigError(f"encoders.{modality}.backend: hf has no {modality} towers (use builtin for point clouds)")
