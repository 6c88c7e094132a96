"""A speech encoder that lands in the text encoder's space, fitted offline on synthetic speech.

Why: the paper's audio tower (ImageBind) is aligned to its text tower, so a spoken instruction and its
transcript give nearby tokens and a policy trained on either can read both. The seeded log-mel conv of
the builtin backend keeps the *sound* of a clip but not its words: with 4 training clips per task and
a held-out voice at test, speech scored half of what text did (docs/notebook.md, 2026-12-17, 7e3428d to
bf9213e), and no offline recogniser worked on this audio (pocketsphinx: nonsense). No audio-text
checkpoint can be downloaded here, so we make the alignment ourselves, the way ImageBind does, on data we
can generate:

    texts of the dataset's *training* instructions (whole sentences, spans and word shuffles)
      --espeak-ng, many voices and speeds-->  16 kHz speech  --log-mel-->  [80, T]
      --4 conv1d (2 strided, 2 dilated residual), GELU-->  per-frame [256]  --masked mean-->  L2 norm
    target: the builtin text encoder's embedding of the same text (wordllama, mean of word vectors, 256-d)
    loss: 1 - cosine to the target + `nce_weight` x InfoNCE against every text of the corpus

A mean of per-frame vectors can express "a bag of the words heard", which is what a mean of word
embeddings is. What is held out stays held out: the held-out paraphrases are never spoken, and no
training voice shares its name or its variant with a held-out voice (a voice only test clips use).
Measured on the demo dataset (docs/encoders.md): each task's held-out paraphrase in the held-out voice
is nearest its own task's texts for 9/9 tasks, cosine 0.84 to its own text embedding.

`fit_speech_encoder(...)` writes `OUT/model.safetensors` + `OUT/speech_encoder.json`; the builtin backend
loads the folder when `encoders.audio.path` names it (`SpeechTextEncoder.load`).
"""

from __future__ import annotations

import dataclasses
import json
import random
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from any2policy.common.errors import ConfigError
from any2policy.common.io import atomic_path, atomic_write_json
from any2policy.encoders.base import AudioEncoder, as_float_waves, module_device
from any2policy.encoders.mel import mel_filterbank, normalised_log_mel

WEIGHTS, META = "model.safetensors", "speech_encoder.json"

# espeak-ng voices to speak the corpus with: accents x variants (tts.py checks each name). Held-out
# voices of the dataset, and every voice sharing their variant, are removed from this set.
LANGUAGES = ("en-us", "en-gb", "en-gb-scotland", "en-gb-x-rp", "en-029", "en-us-nyc", "en-gb-x-gbclan",
             "en-gb-x-gbcwmd")
VARIANTS = ("", "m1", "m2", "m3", "m4", "m5", "m6", "m7", "f1", "f2", "f3", "f4", "f5")


@dataclass
class SpeechFitConfig:
    """How the speech encoder is fitted (defaults: ~2 minutes on one core)."""

    utterances: int = 1500  # synthetic clips in the corpus (~20 ms of espeak-ng each)
    steps: int = 600  # optimiser steps
    batch_size: int = 64
    lr: float = 2e-3  # AdamW peak (one-cycle schedule)
    width: int = 128  # conv channels
    temperature: float = 0.05  # InfoNCE temperature
    nce_weight: float = 0.1  # weight of the InfoNCE term next to the cosine term
    rate_wpm: tuple[int, int] = (130, 200)  # espeak-ng speaking rate range
    p_sentence: float = 0.4  # share of whole training sentences in the corpus ...
    p_span: float = 0.3  # ... of contiguous spans of one; the rest are random word sequences of its vocabulary
    max_words: int = 7  # longest random word sequence
    seed: int = 0


def training_voices(held_out: Sequence[str]) -> list[str]:
    """Every corpus voice that shares neither its name nor its variant with a held-out voice."""
    held_variants = {v.partition("+")[2] for v in held_out if "+" in v}
    held_names = set(held_out)
    voices = [f"{lang}+{var}" if var else lang for lang in LANGUAGES for var in VARIANTS
              if var not in held_variants]
    return [v for v in voices if v not in held_names]


class LogMel(nn.Module):
    """16 kHz float waveform `[S]` -> per-clip normalised log-mel `[n_mels, frames]` (the builtin front end)."""

    def __init__(self, sample_rate: int = 16000, n_fft: int = 400, hop: int = 160, n_mels: int = 80):
        super().__init__()
        self.n_fft, self.hop, self.n_mels = n_fft, hop, n_mels
        self.register_buffer("mel_fb", torch.from_numpy(mel_filterbank(sample_rate, n_fft, n_mels)), persistent=False)
        self.register_buffer("window", torch.from_numpy(np.hanning(n_fft + 1)[:-1].astype(np.float32)), persistent=False)

    def forward(self, wave: torch.Tensor) -> torch.Tensor:
        return normalised_log_mel(wave, self.mel_fb, self.window, self.n_fft, self.hop)


class SpeechNet(nn.Module):
    """`[B, n_mels, T]` (+ real frame counts `[B]`) -> `[B, dim]` unit vectors.

    Receptive field ~0.6 s (a word or two): two stride-2 convs, then two dilated residual convs.
    """

    def __init__(self, n_mels: int = 80, width: int = 128, dim: int = 256):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv1d(n_mels, width, 5, 2, 2), nn.Conv1d(width, width, 5, 2, 2),
                                    nn.Conv1d(width, width, 3, 1, 2, dilation=2),
                                    nn.Conv1d(width, width, 3, 1, 4, dilation=4)])
        self.head = nn.Conv1d(width, dim, 1)

    def forward(self, x: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        n = frames.to(x.device)
        for i, conv in enumerate(self.convs):
            y = F.gelu(conv(x))
            x = y if i < 2 else x + y  # [B, width, T/4]
            if i < 2:
                n = (n + 1) // 2  # a stride-2 conv (k 5, pad 2) keeps ceil(n / 2) frames
            # Zero what lies past each clip's end, so a clip gives the same vector alone or padded in a batch.
            keep = (torch.arange(x.shape[-1], device=x.device)[None] < n[:, None]).to(x.dtype)  # [B, T']
            x = x * keep[:, None]
        h = self.head(x)  # [B, dim, T/4]
        pooled = (h * keep[:, None]).sum(-1) / keep.sum(-1, keepdim=True).clamp_min(1.0)
        return F.normalize(pooled, dim=-1)


def pad_batch(mels: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """[n_mels, T_i] clips -> zero-padded `[B, n_mels, T_max]` and frame counts `[B]`."""
    T = max(m.shape[1] for m in mels)
    return (torch.stack([F.pad(m.float(), (0, T - m.shape[1])) for m in mels]),
            torch.tensor([m.shape[1] for m in mels]))


class SpeechTextEncoder(AudioEncoder):
    """The fitted speech encoder as a frozen builtin audio encoder: clips -> `[B, 1, 256]` in text space."""

    def __init__(self, net: SpeechNet, front: LogMel, meta: dict):
        super().__init__()
        self.net, self.front, self.meta = net.eval(), front, meta
        self.dim = int(meta["dim"])
        self.sample_rate = int(meta["sample_rate"])
        for p in self.parameters():
            p.requires_grad_(False)

    @classmethod
    def load(cls, folder: str | Path) -> SpeechTextEncoder:
        from safetensors.torch import load_file

        folder = Path(folder)
        if not (folder / WEIGHTS).is_file() or not (folder / META).is_file():
            raise ConfigError(f"encoders.audio.path {folder}: not a speech encoder folder (needs {WEIGHTS} and "
                              f"{META}; make one with `any2policy fit-speech DATASET --out {folder}`)")
        meta = json.loads((folder / META).read_text())
        net = SpeechNet(meta["n_mels"], meta["width"], meta["dim"])
        net.load_state_dict(load_file(str(folder / WEIGHTS)))
        return cls(net, LogMel(meta["sample_rate"], meta["n_fft"], meta["hop"], meta["n_mels"]), meta)

    @torch.inference_mode()
    def forward(self, audio) -> torch.Tensor:
        dev = module_device(self)
        mels = [self.front(w.to(dev)) for w in as_float_waves(audio)]
        if not mels:
            return torch.zeros(0, 1, self.dim)
        return self.net(*pad_batch(mels)).cpu()[:, None]  # [B, 1, dim]


class Corpus:
    """Texts to speak, drawn from the training instructions: sentences, spans, random word sequences."""

    def __init__(self, sentences: Sequence[str], cfg: SpeechFitConfig):
        self.sentences = sorted({s.strip() for s in sentences if s.strip()})
        if not self.sentences:
            raise ConfigError("fit-speech: the dataset has no training instruction text to speak")
        self.vocab = sorted({w for s in self.sentences for w in re.findall(r"[a-z']+", s.lower())})
        self.cfg = cfg

    def draw(self, rng: random.Random) -> str:
        r, c = rng.random(), self.cfg
        if r < c.p_sentence:
            return rng.choice(self.sentences)
        if r < c.p_sentence + c.p_span:
            words = rng.choice(self.sentences).split()
            i = rng.randrange(len(words))
            return " ".join(words[i:rng.randrange(i + 1, len(words) + 1)])
        return " ".join(rng.choice(self.vocab) for _ in range(rng.randint(1, c.max_words)))


def fit_speech_encoder(sentences: Sequence[str], held_out_voices: Sequence[str], text_encoder: Callable,
                       out: str | Path, cfg: SpeechFitConfig | None = None,
                       check: dict[str, Sequence[str]] | None = None,
                       prototypes: dict[str, Sequence[str]] | None = None, progress: bool = True) -> dict:
    """Fit the speech encoder on spoken `sentences` and write it to `out`; returns its metadata.

    `text_encoder(list[str]) -> [B, 1, D]` gives the targets. `check` ({task: held-out texts}) is spoken
    in the held-out voices after training and compared with each task's mean text embedding of
    `prototypes` ({task: training texts}; default the checked texts themselves), see `held_out_check`.
    """
    from safetensors.torch import save_file

    from any2policy.common.log import progress as progress_bar
    from any2policy.data.tts import speak

    cfg = cfg or SpeechFitConfig()
    rng, gen = random.Random(cfg.seed), torch.Generator().manual_seed(cfg.seed)
    corpus, voices, front = Corpus(sentences, cfg), training_voices(held_out_voices), LogMel()
    quiet = {} if progress else {"disable": True}  # else the shared default (off without a terminal / in CI)
    t0 = time.perf_counter()
    texts, mels = [], []
    for _ in progress_bar(range(cfg.utterances), desc="speak corpus", leave=False, **quiet):
        text = corpus.draw(rng)
        wave = speak(text, rng.choice(voices), rate_wpm=rng.randint(*cfg.rate_wpm))
        mels.append(front(torch.from_numpy(wave.astype(np.float32) / 32768.0)).half())
        texts.append(text)
    targets = text_encoder(texts)[:, 0].float()  # [N, D]
    synth_s = time.perf_counter() - t0

    torch.manual_seed(cfg.seed)
    net = SpeechNet(front.n_mels, cfg.width, targets.shape[1])
    opt = torch.optim.AdamW(net.parameters(), cfg.lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    curve, t1 = [], time.perf_counter()
    bar = progress_bar(range(cfg.steps), desc="fit speech encoder", leave=False, **quiet)
    for step in bar:
        idx = torch.randint(0, len(mels), (cfg.batch_size,), generator=gen)
        emb = net(*pad_batch([mels[i] for i in idx]))  # [B, D]
        cos = (emb * targets[idx]).sum(-1)
        nce = F.cross_entropy(emb @ targets.T / cfg.temperature, idx)  # against every corpus text
        loss = (1 - cos).mean() + cfg.nce_weight * nce
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 50 == 0 or step == cfg.steps - 1:
            curve.append([step, round(loss.item(), 4), round(cos.mean().item(), 4)])
            bar.set_postfix(loss=f"{loss.item():.3f}")
    meta = {"kind": "speech-to-text-space", "dim": int(targets.shape[1]), "width": cfg.width, "n_mels": front.n_mels,
            "n_fft": front.n_fft, "hop": front.hop, "sample_rate": 16000, "config": dataclasses.asdict(cfg),
            "sentences": len(corpus.sentences), "vocabulary": len(corpus.vocab), "voices": voices,
            "held_out_voices": list(held_out_voices), "synth_seconds": round(synth_s, 1),
            "fit_seconds": round(time.perf_counter() - t1, 1), "curve": curve}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / WEIGHTS) as tmp:
        save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(tmp))
    if check:
        meta["check"] = held_out_check(SpeechTextEncoder(net, front, meta), text_encoder, sentences_by_task=check,
                                       voices=list(held_out_voices) or ["en-us"], prototypes=prototypes)
    atomic_write_json(out / META, meta)  # written last: its presence marks a finished fit
    return meta


def held_out_check(encoder: SpeechTextEncoder, text_encoder: Callable, sentences_by_task: dict[str, Sequence[str]],
                   voices: Sequence[str], prototypes: dict[str, Sequence[str]] | None = None) -> dict:
    """Speak each task's texts in each voice: how often is the nearest task prototype the right one?

    Prototypes are each task's mean text embedding (of `prototypes[task]`, default the texts themselves).
    """
    from any2policy.data.tts import speak

    names = list(sentences_by_task)
    ref = prototypes or sentences_by_task
    protos = F.normalize(torch.stack([text_encoder(list(ref[k]))[:, 0].float().mean(0) for k in names]), dim=-1)  # [T, D]
    right = total = 0
    cosines = []
    for ti, task in enumerate(names):
        for text in sentences_by_task[task]:
            for voice in voices:
                e = encoder([speak(text, voice)])[0, 0]
                right += int(torch.argmax(protos @ e) == ti)
                total += 1
                cosines.append(float(e @ text_encoder([text])[0, 0].float()))
    return {"nearest_task_correct": right, "clips": total, "tasks": len(names),
            "mean_cosine_to_own_text": round(float(np.mean(cosines)), 4) if cosines else None, "voices": list(voices)}


@dataclass
class DatasetSpeech:
    """What a dataset gives the fit: training sentences, held-out voices and the held-out texts per task."""

    sentences: list[str]
    held_out_voices: list[str]
    train_by_task: dict[str, list[str]] = field(default_factory=dict)
    test_by_task: dict[str, list[str]] = field(default_factory=dict)


def dataset_speech(root: str | Path) -> DatasetSpeech:
    """Read a converted dataset's instruction assets (meta/any2policy/instructions.json)."""
    from any2policy.encoders.assets import load_task_assets

    assets = load_task_assets(Path(root), {})
    train, test, voices = {}, {}, {"train": set(), "test": set()}
    for ta in assets.values():
        train[ta.name] = [a.text for a in ta.items["text"] if a.split == "train"]
        test[ta.name] = [a.text for a in ta.items["text"] if a.split != "train"]
        for a in ta.items["audio"]:
            if a.info.get("voice") not in (None, "recorded"):
                voices["train" if a.split == "train" else "test"].add(str(a.info["voice"]))
    # A held-out voice is one no training clip uses (a training voice also speaks the held-out texts).
    held_voices = voices["test"] - voices["train"]
    sentences = [t for ts in train.values() for t in ts]
    if not sentences:
        raise ConfigError(f"{root}: no training instruction texts in meta/any2policy/instructions.json "
                          f"(convert the dataset with a tasks file first)")
    return DatasetSpeech(sentences, sorted(held_voices), train, {k: v for k, v in test.items() if v})
