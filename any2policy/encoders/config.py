"""`EncoderConfig`: which frozen encoder each modality uses, as a typed dataclass read from YAML/JSON.

One top-level `backend` applies to every modality unless a modality names its own, so a config can
mix a DINOv2 image tower with the builtin point-cloud grouping and wordllama text:

```yaml
backend: builtin
image: {backend: hf, path: /models/dinov2-small, image_size: 126}
```

The config's :meth:`EncoderConfig.digest` covers every field; the feature cache adds the hash of the
actual weights (see :meth:`any2policy.encoders.base.Encoders.digest`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from any2policy.common.errors import ConfigError

BACKENDS = ("builtin", "hf", "imagebind")


@dataclass
class ImageEncoderConfig:
    backend: str | None = None  # None -> EncoderConfig.backend
    path: str | None = None  # local checkpoint directory (hf / imagebind)
    image_size: int = 96  # frames are resized to image_size x image_size before encoding
    channels: tuple[int, ...] = (32, 64, 128)  # builtin: output channels of the 3 conv layers (last = D_img)
    strides: tuple[int, ...] = (2, 2, 1)  # builtin: 96 -> 48 -> 24 -> 24, then pooled to the 9x9 grid
    seed: int = 0  # builtin: weight seed
    grid: int = 9  # tokens per side: 9x9 = 81 (Any2Policy)


@dataclass
class PointCloudEncoderConfig:
    backend: str | None = None  # None -> EncoderConfig.backend (every backend uses the grouping encoder)
    num_groups: int = 256  # FPS centres = tokens (Any2Policy: 256)
    group_size: int = 32  # k nearest neighbours per centre (Point-BERT)
    hidden: int = 64  # mini-PointNet first layer width
    dim: int = 128  # D_pc
    seed: int = 1  # weight seed
    use_rgb: bool = True  # feed rgb (columns 3:6) to the mini-PointNet when present


@dataclass
class TextEncoderConfig:
    backend: str | None = None  # None -> EncoderConfig.backend
    path: str | None = None  # hf: local CLIP / CLAP / SigLIP directory with tokenizer files
    model: str = "l2_supercat"  # builtin: wordllama model bundled with the wheel (256-d)


@dataclass
class AudioEncoderConfig:
    backend: str | None = None  # None -> EncoderConfig.backend
    # hf: local wav2vec2 / CLAP directory; builtin: a speech encoder folder written by `any2policy fit-speech`
    # (speech mapped into the text encoder's space); None: the seeded log-mel conv
    path: str | None = None
    sample_rate: int = 16000  # expected input rate (Hz)
    n_fft: int = 400  # builtin log-mel: 25 ms window
    hop: int = 160  # builtin log-mel: 10 ms hop
    n_mels: int = 80  # builtin log-mel bands
    channels: tuple[int, ...] = (64, 128, 128)  # builtin conv1d widths (last = D_aud / 2: mean+max pooled)
    seed: int = 2  # builtin weight seed


@dataclass
class EncoderConfig:
    name: str = "builtin"  # label used in logs and the cache folder's manifest
    backend: str = "builtin"  # default backend: builtin | hf | imagebind
    image: ImageEncoderConfig = field(default_factory=ImageEncoderConfig)  # also goal images, video frames
    pointcloud: PointCloudEncoderConfig = field(default_factory=PointCloudEncoderConfig)
    text: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    audio: AudioEncoderConfig = field(default_factory=AudioEncoderConfig)
    device: str = "cpu"  # torch device the encoders run on; tokens always return on the CPU (not in the digest)

    def __post_init__(self) -> None:
        for name in ("image", "pointcloud", "text", "audio"):
            sub = getattr(self, name)
            if isinstance(sub, dict):  # from_dict already converts; this keeps direct construction tolerant
                setattr(self, name, _build(_SUBS[name], sub, f"encoders.{name}"))
        for key, b in [("backend", self.backend)] + [(f"{m}.backend", getattr(self, m).backend)
                                                     for m in ("image", "pointcloud", "text", "audio")]:
            if b is not None and b not in BACKENDS:
                raise ConfigError(f"encoders.{key}: unknown backend {b!r} (choose from {', '.join(BACKENDS)})")

    def backend_of(self, modality: str) -> str:
        return getattr(self, modality).backend or self.backend

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """Hash of every field that changes the tokens (the device does not)."""
        d = self.to_dict()
        d.pop("device")
        d.pop("name")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "encoders") -> EncoderConfig:
        return _build(cls, d, source)

    @classmethod
    def load(cls, spec: str | Path | EncoderConfig | dict | None) -> EncoderConfig:
        """A preset name (`builtin`), a YAML/JSON file path, a dict, or a config (returned as is)."""
        if spec is None:
            return cls()
        if isinstance(spec, EncoderConfig):
            return spec
        if isinstance(spec, dict):
            return cls.from_dict(spec)
        text = str(spec)
        if text in PRESETS:
            return cls.from_dict(PRESETS[text], f"preset {text!r}")
        path = Path(text)
        if not path.is_file():
            raise ConfigError(f"--encoders {text!r}: neither a preset ({', '.join(PRESETS)}) nor an existing "
                              f"YAML/JSON file")
        import yaml

        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML/JSON ({e})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of encoder settings")
        data = data.get("encoders", data)  # accept a full training config with an `encoders:` section
        data.setdefault("name", path.stem)
        return cls.from_dict(data, str(path))


_SUBS = {"image": ImageEncoderConfig, "pointcloud": PointCloudEncoderConfig, "text": TextEncoderConfig,
         "audio": AudioEncoderConfig}

# Presets by name: `--encoders builtin` is the offline default.
PRESETS: dict[str, dict[str, Any]] = {"builtin": {"name": "builtin", "backend": "builtin"}}


def _build(cls, d: dict[str, Any], source: str):
    if not isinstance(d, dict):
        raise ConfigError(f"{source}: expected a mapping, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(unknown)} (known: {', '.join(fields)})")
    kw = {}
    for k, v in d.items():
        if k in _SUBS and cls is EncoderConfig:
            v = _build(_SUBS[k], v or {}, f"{source}.{k}")
        elif isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    try:
        return cls(**kw)
    except TypeError as e:
        raise ConfigError(f"{source}: {e}") from None
