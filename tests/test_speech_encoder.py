"""The speech encoder fitted into the text space (any2policy.encoders.speech) on real espeak-ng speech."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from any2policy.common.errors import ConfigError
from any2policy.data.tts import _canonical_voice, speak
from any2policy.encoders.builtin import WordLlamaTextEncoder
from any2policy.encoders.factory import create_encoders
from any2policy.encoders.speech import (
    META,
    WEIGHTS,
    SpeechFitConfig,
    SpeechTextEncoder,
    dataset_speech,
    fit_speech_encoder,
    training_voices,
)

TASKS = {"drawer-open": ["open the drawer", "pull the drawer open", "slide the drawer out by its handle"],
         "button": ["press the button from the top", "push the button down", "press down on the red button"],
         "reach-blue": ["reach the blue cube", "move the gripper to the blue cube", "touch the blue cube"]}
HELD_OUT = {"drawer-open": ["open the drawer all the way"], "button": ["press the button"],
            "reach-blue": ["go to the blue cube"]}


@pytest.fixture(scope="module")
def text_encoder():
    return WordLlamaTextEncoder()


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, text_encoder):
    out = tmp_path_factory.mktemp("speech")
    cfg = SpeechFitConfig(utterances=300, steps=200, width=64)
    meta = fit_speech_encoder([t for ts in TASKS.values() for t in ts], ["en-gb+f3"], text_encoder, out, cfg,
                              check=HELD_OUT, prototypes=TASKS, progress=False)
    return out, meta


def test_no_training_voice_shares_a_held_out_voice_or_its_variant():
    voices = training_voices(["en-gb+f3"])
    assert voices and all(not v.endswith("+f3") for v in voices)
    assert "en-us" in voices and "en-gb+f1" in voices
    for v in voices:  # every name is one espeak-ng honours (unknown variants would be dropped silently)
        _canonical_voice(v)


def test_fit_writes_weights_and_metadata_and_the_loss_falls(fitted):
    out, meta = fitted
    assert (out / WEIGHTS).is_file() and json.loads((out / META).read_text()) == json.loads(json.dumps(meta))
    curve = meta["curve"]
    assert curve[-1][1] < 0.6 * curve[0][1]  # loss
    assert curve[-1][2] > 0.8  # cosine to the target text embedding on training clips
    assert meta["held_out_voices"] == ["en-gb+f3"] and all("+f3" not in v for v in meta["voices"])


def test_held_out_texts_in_the_held_out_voice_land_next_to_their_own_task(fitted, text_encoder):
    """An unseen paraphrase, spoken by a voice the fit never heard, is nearest its own task's texts."""
    out, meta = fitted
    enc = SpeechTextEncoder.load(out)
    names = list(TASKS)
    protos = torch.nn.functional.normalize(torch.stack([text_encoder(TASKS[k])[:, 0].mean(0) for k in names]), dim=-1)
    right = 0
    for i, k in enumerate(names):
        e = enc([speak(HELD_OUT[k][0], "en-gb+f3")])  # [1, 1, 256]
        assert e.shape == (1, 1, 256) and abs(float(e.norm()) - 1) < 1e-5
        right += int(torch.argmax(protos @ e[0, 0]) == i)
    assert right == len(names)
    assert meta["check"]["nearest_task_correct"] == meta["check"]["clips"] == 3


def test_builtin_backend_loads_the_fitted_encoder_from_the_config(fitted):
    out, _ = fitted
    plain = create_encoders({"backend": "builtin"}, reuse=False)
    speech = create_encoders({"backend": "builtin", "audio": {"path": str(out)}}, reuse=False)
    assert isinstance(speech.audio, SpeechTextEncoder) and not isinstance(plain.audio, SpeechTextEncoder)
    assert speech.weight_digests["audio"] != plain.weight_digests["audio"] and speech.digest() != plain.digest()
    clip = speak("open the drawer", "en-us")
    tok = speech.encode_audio([clip, clip[: len(clip) // 2]])
    assert tok.shape == (2, 1, speech.audio.dim)
    # one clip alone or in a padded batch gives the same token (padding is masked out of the mean)
    alone = speech.encode_audio([clip[: len(clip) // 2]])
    np.testing.assert_allclose(tok[1].numpy(), alone[0].numpy(), atol=1e-5)


def test_a_folder_without_a_fit_is_refused_with_the_command_to_make_one(tmp_path):
    with pytest.raises(ConfigError, match="fit-speech"):
        create_encoders({"backend": "builtin", "audio": {"path": str(tmp_path)}}, reuse=False)


def test_dataset_speech_reads_training_texts_and_held_out_voices(tmp_path):
    root = tmp_path / "ds"
    inst = root / "meta" / "any2policy"
    (inst / "a").mkdir(parents=True)
    for name in ("0_en-us.wav", "4_en-us.wav", "0_en-gb_f3.wav"):
        (inst / "a" / name).write_bytes(b"")
    (inst / "instructions.json").write_text(json.dumps({"0": {
        "name": "drawer-open", "texts": ["open the drawer", "pull the drawer open", "open it all the way"],
        "text_splits": ["train", "train", "test"],
        "audio": [{"path": "meta/any2policy/a/0_en-us.wav", "voice": "en-us", "split": "train", "text_index": 0},
                  {"path": "meta/any2policy/a/4_en-us.wav", "voice": "en-us", "split": "test", "text_index": 2},
                  {"path": "meta/any2policy/a/0_en-gb_f3.wav", "voice": "en-gb+f3", "split": "test", "text_index": 0}]}}))
    d = dataset_speech(root)
    assert d.sentences == ["open the drawer", "pull the drawer open"]
    assert d.held_out_voices == ["en-gb+f3"]  # en-us speaks a held-out text, but it is a training voice
    assert d.test_by_task == {"drawer-open": ["open it all the way"]}


def test_cli_fits_on_a_dataset_writes_a_usable_config_and_keeps_a_finished_fit(tmp_path, capsys):
    """`any2policy fit-speech DS` -> OUT/encoders.yaml that `cache --encoders` reads; a rerun is a no-op."""
    from _synth_encoders import make_dataset

    from any2policy.cli import main
    from any2policy.encoders.cache import build_cache

    ds = make_dataset(tmp_path / "ds")
    out = tmp_path / "speech"
    args = ["fit-speech", str(ds), "--out", str(out), "--utterances", "40", "--steps", "5"]
    assert main(args) == 0
    yaml_path = capsys.readouterr().out.strip().splitlines()[-1]
    assert yaml_path == str(out / "encoders.yaml")
    stamp = (out / WEIGHTS).stat().st_mtime_ns
    assert main(args) == 0 and (out / WEIGHTS).stat().st_mtime_ns == stamp  # kept, not refitted
    # ... but not once the dataset's sentences changed (re-converted in place): fitted again
    side = ds / "meta" / "any2policy" / "instructions.json"
    tasks = json.loads(side.read_text())
    tasks["0"]["texts"][0] = "open the top drawer"
    side.write_text(json.dumps(tasks))
    assert main(args) == 0 and (out / WEIGHTS).stat().st_mtime_ns != stamp
    cache = build_cache(ds, yaml_path)
    assert cache.dims["audio"] == 256
    plain = build_cache(ds, "builtin")
    assert cache.path != plain.path  # a different audio encoder never reuses the other's features
