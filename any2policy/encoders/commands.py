"""`any2policy cache DATASET --encoders <name|config.yaml>`: build (or resume) the feature cache.

`any2policy fit-speech DATASET`: fit the speech encoder on the dataset's training instructions
(any2policy.encoders.speech) and write an encoder config that uses it.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", type=Path, help="LeRobot v3 dataset root (a `convert --out` folder)")
    p.add_argument("--encoders", default="builtin",
                   help="encoder preset name (builtin) or a YAML/JSON EncoderConfig file (default: builtin)")
    p.add_argument("--workers", type=int, default=1, help="encoding processes, one shard at a time each (default 1)")
    p.add_argument("--batch-size", type=int, default=64, help="frames per encoder call (default 64)")
    p.add_argument("--dtype", choices=("float32", "float16"), default="float32",
                   help="token storage type; float16 halves the cache (default float32: tokens equal on-the-fly ones)")


def run(args: argparse.Namespace) -> int:
    from any2policy.common.log import get_logger
    from any2policy.encoders.cache import build_cache

    cache = build_cache(args.dataset, args.encoders, workers=args.workers, batch_size=args.batch_size, dtype=args.dtype)
    m = cache.manifest
    frames = sum(m["episodes"].values())
    get_logger(__name__).info("%s: %d episodes, %d frames, cameras %s, point cloud %s, %.1f MB (%.1f kB/frame)",
                              cache.path, len(m["episodes"]), frames, ", ".join(m["cameras"]) or "none",
                              "yes" if m["pointcloud"] else "no", cache.size_bytes / 1e6,
                              cache.size_bytes / max(frames, 1) / 1e3)
    print(cache.path)
    return 0


def add_fit_speech_arguments(p: argparse.ArgumentParser) -> None:
    from any2policy.encoders.speech import SpeechFitConfig

    d = SpeechFitConfig()
    p.add_argument("dataset", type=Path, help="LeRobot v3 dataset root with instruction assets (a `convert --out` folder)")
    p.add_argument("--out", type=Path, help="speech encoder folder (default: DATASET/encoders/speech)")
    p.add_argument("--encoders", default="builtin",
                   help="encoder config whose text encoder gives the target space; the written "
                        "OUT/encoders.yaml is this config with encoders.audio.path = OUT (default: builtin)")
    p.add_argument("--utterances", type=int, default=d.utterances, help="synthetic clips (default: %(default)s)")
    p.add_argument("--steps", type=int, default=d.steps, help="optimiser steps (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="corpus and weight seed (default: %(default)s)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="fit again even if OUT holds a finished fit")


def run_fit_speech(args: argparse.Namespace) -> int:
    import dataclasses
    import hashlib
    import json

    import torch
    import yaml

    from any2policy.common.errors import ConfigError
    from any2policy.common.io import atomic_write_json, atomic_write_text
    from any2policy.common.log import get_logger
    from any2policy.encoders.config import EncoderConfig
    from any2policy.encoders.factory import create_encoders
    from any2policy.encoders.speech import META, SpeechFitConfig, dataset_speech, fit_speech_encoder

    log = get_logger(__name__)
    if args.utterances < 1 or args.steps < 1:
        raise ConfigError("fit-speech: --utterances and --steps must be >= 1")
    torch.set_num_threads(max(1, args.threads))
    out = (args.out or args.dataset / "encoders" / "speech").resolve()
    cfg = SpeechFitConfig(utterances=args.utterances, steps=args.steps, seed=args.seed)
    base = EncoderConfig.load(args.encoders)
    done = out / META
    data = dataset_speech(args.dataset)
    # what the fit is for, besides its own settings: the text space it fits into and the sentences and
    # voices it is fitted on (another --encoders or a re-converted dataset reused a stale fit)
    inputs = {"text_encoder": base.to_dict().get("text"), "held_out_voices": sorted(data.held_out_voices),
              "sentences_sha1": hashlib.sha1(json.dumps(sorted(map(str, data.sentences))).encode()).hexdigest()}
    inputs_file = out / "fit_inputs.json"
    same = done.is_file() and inputs_file.is_file() and \
        json.loads(done.read_text()).get("config") == json.loads(json.dumps(dataclasses.asdict(cfg))) and \
        json.loads(inputs_file.read_text()) == json.loads(json.dumps(inputs))
    if same and not args.force:
        log.info("%s: fitted earlier with the same settings, text encoder and sentences; kept (--force fits again)", out)
    else:
        log.info("fit-speech: %d training sentences of %d tasks; held-out voices %s are never spoken",
                 len(data.sentences), len(data.train_by_task), ", ".join(data.held_out_voices) or "none")
        text = create_encoders(base).text
        meta = fit_speech_encoder(data.sentences, data.held_out_voices, text, out, cfg, check=data.test_by_task or None,
                                  prototypes=data.train_by_task)
        chk = meta.get("check")
        log.info("fitted in %.0f s (speech %.0f s); final loss %.3f, cosine %.3f%s", meta["fit_seconds"],
                 meta["synth_seconds"], meta["curve"][-1][1], meta["curve"][-1][2],
                 "" if not chk else f"; held-out texts in held-out voices: nearest task right "
                                    f"{chk['nearest_task_correct']}/{chk['clips']}, cosine {chk['mean_cosine_to_own_text']}")
        atomic_write_json(inputs_file, inputs)
    enc = base.to_dict()
    enc["name"] = f"{base.name}+speech"
    enc["audio"]["path"] = str(out)
    atomic_write_text(out / "encoders.yaml", yaml.safe_dump(enc, sort_keys=False))
    print(out / "encoders.yaml")
    return 0


COMMANDS = {"cache": (add_arguments, run), "fit-speech": (add_fit_speech_arguments, run_fit_speech)}
