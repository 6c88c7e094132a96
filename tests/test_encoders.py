"""Frozen encoders: token shapes per modality, fixed seeded weights, padding-aware point grouping,
tiny HF models through the real `hf` loading path, and clear errors for missing checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from any2policy.common.errors import ConfigError, MissingCheckpoint
from any2policy.encoders import EncoderConfig, create_encoders
from any2policy.encoders.mel import mel_filterbank
from any2policy.encoders.pointcloud_groups import farthest_point_sample, group_points

pytestmark = pytest.mark.xdist_group("encoders")

# Digests of the builtin weights. They come from numpy's PCG64 stream, so they must never change
# across machines or torch versions; a change here invalidates every user's feature cache.
BUILTIN_DIGESTS = {"image": "builtin:3db393c29f8aee26", "pointcloud": "builtin:0b85f9323e5f9e82",
                   "audio": "builtin:0b78a44af0970dee"}


@pytest.fixture(scope="module")
def enc():
    return create_encoders("builtin")


def test_builtin_token_shapes(enc):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    assert enc.encode_image(img).shape == (3, 81, enc.dims["image"])
    assert enc.encode_video(rng.integers(0, 256, (2, 4, 40, 40, 3), dtype=np.uint8)).shape == (2, 4, 81, enc.dims["image"])
    tok, mask = enc.encode_pointcloud(rng.normal(size=(2, 500, 6)).astype(np.float32))
    assert tok.shape == (2, 256, enc.dims["pointcloud"]) and mask.shape == (2, 256) and mask.all()
    assert enc.encode_pointcloud(rng.normal(size=(1, 300, 3)).astype(np.float32))[0].shape == (1, 256, 128)
    assert enc.encode_text(["open the drawer", "press the button"]).shape == (2, 1, 256)
    assert enc.encode_audio(rng.normal(size=(2, 8000)).astype(np.float32) * 0.1).shape == (2, 1, enc.dims["audio"])
    for t in (enc.encode_image(img), tok, enc.encode_text("x")):
        assert t.dtype == torch.float32 and torch.isfinite(t).all()


def test_builtin_weights_are_fixed_and_independent_of_torch_rng(enc):
    assert {k: enc.weight_digests[k] for k in BUILTIN_DIGESTS} == BUILTIN_DIGESTS
    torch.manual_seed(1234)  # torch's generator must play no part
    again = create_encoders("builtin", reuse=False)
    assert again.digest() == enc.digest()
    img = np.random.default_rng(1).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    assert torch.equal(again.encode_image(img), enc.encode_image(img))
    other = create_encoders({"image": {"seed": 7}}, reuse=False)
    assert other.weight_digests["image"] != enc.weight_digests["image"] and other.digest() != enc.digest()


def test_image_tokens_follow_image_content_spatially(enc):
    img = np.zeros((2, 96, 96, 3), np.uint8)
    img[0, :20, :20] = 255  # a bright square top-left ...
    img[1, -20:, -20:] = 255  # ... or bottom-right
    base = enc.encode_image(np.zeros((1, 96, 96, 3), np.uint8))[0]
    change = (enc.encode_image(img) - base).norm(dim=-1).reshape(2, 9, 9)
    assert change[0, :2, :2].mean() > 5 * change[0, -2:, -2:].mean()  # the grid keeps where things are
    assert change[1, -2:, -2:].mean() > 5 * change[1, :2, :2].mean()
    # batch composition does not change a frame's tokens
    assert torch.allclose(enc.encode_image(img[:1]), enc.encode_image(img)[:1], atol=1e-5)


def test_fps_never_picks_padding_and_spreads_centres():
    g = torch.Generator().manual_seed(0)
    xyz = torch.cat([torch.rand(1, 50, 3, generator=g), torch.rand(1, 50, 3, generator=g) + 10.0], 1)
    mask = torch.ones(1, 100, dtype=torch.bool)
    mask[0, 90:] = False
    xyz[0, 90:] = 1000.0  # padding far away: a padding-unaware FPS would pick it second
    idx, valid = farthest_point_sample(xyz, mask, 16)
    assert (idx < 90).all() and valid.all()
    assert (xyz[0, idx[0, :2], 0] > 5).tolist() in ([False, True], [True, False])  # first two centres: both clusters
    nbr, _, valid = group_points(xyz, mask, 120, 8)  # more groups than real points
    assert valid.sum() == 90 and (nbr < 90).all()
    assert len(set(idx[0].tolist())) == 16


def test_pointcloud_padding_does_not_change_tokens(enc):
    rng = np.random.default_rng(3)
    real = rng.uniform(-0.3, 0.3, (1, 200, 6)).astype(np.float32)
    padded = np.concatenate([real, rng.uniform(5, 9, (1, 56, 6)).astype(np.float32)], 1)
    mask = np.r_[np.ones(200, bool), np.zeros(56, bool)][None]
    t_real, m_real = enc.encode_pointcloud(real)
    t_pad, m_pad = enc.encode_pointcloud(padded, mask)
    assert m_pad.sum() == 200 and torch.equal(m_pad, m_real)
    assert torch.allclose(t_pad, t_real, atol=1e-5)
    assert (t_pad[0, 200:] == 0).all()  # invalid slots are zero and masked


def test_text_paraphrases_are_closer_than_other_tasks(enc):
    t = enc.encode_text(["pick up the red cube", "grasp the red block", "open the microwave"])[:, 0]
    assert torch.allclose(t.norm(dim=-1), torch.ones(3), atol=1e-4)
    assert (t[0] @ t[1]) > (t[0] @ t[2]) + 0.1


def test_audio_int16_float_and_loudness(enc):
    tt = np.arange(12000) / 16000
    wave = (0.2 * np.sin(2 * np.pi * 440 * tt)).astype(np.float32)
    as_int = (wave * 32768).astype(np.int16)
    a, b, loud = enc.encode_audio([wave, as_int, wave * 3])
    assert torch.allclose(a, b, atol=1e-3)
    # per-clip log-mel normalisation: gain-invariant up to the log floor on near-silent bins
    assert (a - loud).norm() < 0.05 * a.norm()
    other = enc.encode_audio([(0.2 * np.sin(2 * np.pi * 2000 * tt)).astype(np.float32)])[0]
    assert (a - other).norm() > 10 * (a - loud).norm()


def test_mel_filterbank():
    fb = mel_filterbank(16000, 400, 80)
    assert fb.shape == (80, 201) and (fb >= 0).all()
    peaks = fb.argmax(1)
    assert (np.diff(peaks) >= 0).all() and peaks[-1] > 150  # ascending bands up to Nyquist


def test_config_yaml_and_errors(tmp_path):
    p = tmp_path / "enc.yaml"
    p.write_text("backend: builtin\nimage: {image_size: 64, seed: 3}\n")
    cfg = EncoderConfig.load(str(p))
    assert cfg.image.image_size == 64 and cfg.name == "enc" and cfg.digest() != EncoderConfig().digest()
    assert EncoderConfig.load("builtin").digest() == EncoderConfig().digest()
    with pytest.raises(ConfigError, match="unknown key"):
        EncoderConfig.from_dict({"image": {"sise": 3}})
    with pytest.raises(ConfigError, match="unknown backend"):
        EncoderConfig.from_dict({"backend": "clip"})
    with pytest.raises(ConfigError, match="neither a preset"):
        EncoderConfig.load("no_such_encoders")


def test_missing_checkpoint_names_path_and_key(tmp_path):
    missing = tmp_path / "dinov2-small"
    with pytest.raises(MissingCheckpoint) as e:
        create_encoders({"image": {"backend": "hf", "path": str(missing)}})
    assert str(missing) in str(e.value) and "encoders.image.path" in str(e.value)
    with pytest.raises(ConfigError, match="encoders.audio.path"):
        create_encoders({"audio": {"backend": "hf"}})
    with pytest.raises(ConfigError, match="pip install"):
        create_encoders({"text": {"backend": "imagebind", "path": str(tmp_path / "imagebind_huge.pth")}})


def test_cli_missing_checkpoint_is_one_line(tmp_path, capsys):
    from any2policy.cli import main

    cfg = tmp_path / "enc.yaml"
    cfg.write_text(f"image: {{backend: hf, path: {tmp_path / 'nope'}}}\n")
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text('{"codebase_version": "v3.0", "fps": 10, "features": {}}')
    (tmp_path / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"episode_index": [0], "length": [1]}), tmp_path / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0]}), tmp_path / "meta" / "tasks.parquet")
    assert main(["cache", str(tmp_path), "--encoders", str(cfg)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "encoders.image.path" in err[0] and str(tmp_path / "nope") in err[0]
    assert main(["cache", str(tmp_path / "missing")]) == 2  # not a dataset: one line naming it
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "meta/info.json" in err[0] and str(tmp_path / "missing") in err[0]


# -- the hf backend on tiny randomly initialised models saved locally -------------------------------------
@pytest.fixture(scope="module")
def hf_models(tmp_path_factory):
    import transformers as tf

    d = tmp_path_factory.mktemp("hf")
    small = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2}
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for suffix in ("", "</w>"):
        for c in "abcdefghijklmnopqrstuvwxyz":
            vocab[c + suffix] = len(vocab)
    torch.manual_seed(0)
    clip = tf.CLIPModel(tf.CLIPConfig(
        text_config=dict(vocab_size=len(vocab), max_position_embeddings=32, eos_token_id=1, bos_token_id=0,
                         pad_token_id=1, **small),
        vision_config=dict(image_size=32, patch_size=8, **small), projection_dim=16))
    clip.save_pretrained(d / "clip")
    tf.CLIPTokenizer(vocab=vocab, merges=[]).save_pretrained(d / "clip")
    tf.Dinov2Model(tf.Dinov2Config(image_size=126, patch_size=14, **small)).save_pretrained(d / "dinov2")
    tf.SiglipVisionModel(tf.SiglipVisionConfig(image_size=32, patch_size=8, **small)).save_pretrained(d / "siglip")
    tf.Wav2Vec2Model(tf.Wav2Vec2Config(conv_dim=(16, 16), conv_stride=(5, 4), conv_kernel=(10, 8),
                                       num_feat_extract_layers=2, num_conv_pos_embeddings=16,
                                       num_conv_pos_embedding_groups=2, **small)).save_pretrained(d / "wav2vec2")
    return d


def test_hf_clip_vision_and_text(hf_models):
    import transformers as tf

    enc = create_encoders({"backend": "hf", "image": {"path": str(hf_models / "clip")},
                           "text": {"path": str(hf_models / "clip")}, "audio": {"backend": "builtin"}})
    img = np.random.default_rng(0).integers(0, 256, (2, 40, 50, 3), dtype=np.uint8)
    tok = enc.encode_image(img)
    assert tok.shape == (2, 81, 32) and enc.dims["text"] == 16
    t = enc.encode_text(["open the drawer", "press the button"])
    assert t.shape == (2, 1, 16) and torch.allclose(t.norm(dim=-1), torch.ones(2, 1), atol=1e-5)
    # the same projected embedding transformers computes itself
    ref = tf.CLIPModel.from_pretrained(hf_models / "clip", local_files_only=True).eval()
    tk = tf.AutoTokenizer.from_pretrained(hf_models / "clip", local_files_only=True)(["open the drawer"], return_tensors="pt")
    with torch.no_grad():
        e = ref.get_text_features(**tk)
    e = e.pooler_output if hasattr(e, "pooler_output") else e
    assert torch.allclose(t[0, 0], torch.nn.functional.normalize(e, dim=-1)[0], atol=1e-5)
    assert enc.weight_digests["image"].startswith("hf:")


def test_hf_dinov2_is_exactly_9x9_at_126px(hf_models):
    import transformers as tf

    enc = create_encoders({"image": {"backend": "hf", "path": str(hf_models / "dinov2"), "image_size": 126}})
    img = np.random.default_rng(1).integers(0, 256, (1, 126, 126, 3), dtype=np.uint8)
    tok = enc.encode_image(img)
    ref = tf.Dinov2Model.from_pretrained(hf_models / "dinov2", local_files_only=True).eval()
    with torch.no_grad():
        h = ref(pixel_values=enc.image.preprocess(torch.from_numpy(img))).last_hidden_state
    assert h.shape[1] == 1 + 81 and torch.allclose(tok, h[:, 1:], atol=1e-5)  # patch tokens, no pooling


def test_hf_siglip_and_wav2vec2(hf_models):
    enc = create_encoders({"image": {"backend": "hf", "path": str(hf_models / "siglip")},
                           "audio": {"backend": "hf", "path": str(hf_models / "wav2vec2")}})
    assert enc.encode_image(np.zeros((2, 20, 20, 3), np.uint8)).shape == (2, 81, 32)
    a = enc.encode_audio([np.random.default_rng(0).normal(size=16000).astype(np.float32), np.zeros(200, np.int16)])
    assert a.shape == (2, 1, 32) and torch.isfinite(a).all()


def test_hf_digest_follows_the_checkpoint(hf_models, tmp_path):
    import shutil

    import transformers as tf

    shutil.copytree(hf_models / "siglip", tmp_path / "siglip")
    a = create_encoders({"image": {"backend": "hf", "path": str(tmp_path / "siglip")}}, reuse=False)
    m = tf.SiglipVisionModel.from_pretrained(tmp_path / "siglip", local_files_only=True)
    with torch.no_grad():
        next(m.parameters()).add_(1.0)
    m.save_pretrained(tmp_path / "siglip")
    b = create_encoders({"image": {"backend": "hf", "path": str(tmp_path / "siglip")}}, reuse=False)
    assert a.digest() != b.digest()  # same config, new weights -> a new cache key


def test_hf_backend_never_downloads(monkeypatch):
    """A hub id instead of a directory is refused before transformers could fetch anything."""
    import socket

    def no_network(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    with pytest.raises(MissingCheckpoint, match="facebook/dinov2-small"):
        create_encoders({"image": {"backend": "hf", "path": "facebook/dinov2-small"}}, reuse=False)


def test_imagebind_audio_embeds_three_windows_over_the_whole_clip(monkeypatch):
    """ImageBind's audio transform takes 3 windows of 2 s spread over the clip and the model averages
    them; one 2 s crop dropped the end of a spoken instruction. Checked with a stand-in `imagebind.data`
    (the package is not installed here) that records the windows it is given."""
    import sys
    import types

    from any2policy.encoders.imagebind import ImageBindAudioEncoder, audio_clip_bounds

    assert audio_clip_bounds(16000 * 5) == [(0, 32000), (24000, 56000), (48000, 80000)]  # 0, 1.5, 3 s
    assert audio_clip_bounds(8000) == [(0, 32000)] * 3  # shorter than a window: all at the start

    seen = []
    data = types.SimpleNamespace(waveform2melspec=lambda w, sr, bins, frames: (
        seen.append((w.shape, float(w[0, 0]))), torch.full((1, bins, frames), float(w[0, 0])))[1])
    monkeypatch.setitem(sys.modules, "imagebind", types.SimpleNamespace(data=data))

    class Model(torch.nn.Module):  # ImageBind's forward: [B, S, 1, 128, 204] -> mean over the S clips
        def forward(self, inputs):
            x = inputs["audio"]
            return {"audio": x.flatten(2).mean(-1).mean(1, keepdim=True).expand(-1, 1024)}

    enc = ImageBindAudioEncoder(Model(), types.SimpleNamespace(AUDIO="audio"))
    wave = np.arange(16000 * 5, dtype=np.float32) / (16000 * 5)  # a ramp: each window starts at its own value
    out = enc(wave[None])
    assert out.shape == (1, 1, 1024)
    assert [s for s, _ in seen] == [torch.Size([1, 32000])] * 3
    np.testing.assert_allclose([v for _, v in seen], [0.0, 0.3, 0.6], atol=1e-6)
    np.testing.assert_allclose(float(out[0, 0, 0]), (np.mean([0.0, 0.3, 0.6]) + 4.268) / 9.138, rtol=1e-5)
