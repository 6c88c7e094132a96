"""The Any2Policy model: shapes for every modality pairing, masking invariance, caching, no NaN."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import torch
from _synth_policy import MODALITY_KEYS, synth_batch, tiny_config, without

from any2policy.common.errors import ConfigError, MissingCheckpoint
from any2policy.policy import INSTRUCTIONS, OBSERVATIONS, Any2Policy

ALIGNMENTS = ("a", "b", "c", "none")
torch.set_num_threads(1)  # tiny tensors: threads only add contention on the shared 2-core runner


def randomised(model):
    """Trained-looking weights: the init (zero gates, 0.02 std) makes every effect tiny, hiding leaks."""
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    return model.eval()


@pytest.fixture(scope="module")
def models():
    out = {}
    for a in ALIGNMENTS:
        torch.manual_seed(0)
        out[a] = randomised(Any2Policy(tiny_config(alignment=a)))
    return out


@pytest.fixture(autouse=True)
def _no_grad():
    with torch.no_grad():
        yield


def subsets(names, min_size=0):
    return [c for k in range(min_size, len(names) + 1) for c in itertools.combinations(names, k)]


def test_shapes_for_every_modality_combination(models):
    batch = synth_batch(2)
    obs_sets = [s for s in subsets(OBSERVATIONS, 1) if set(s) - {"state"}]
    combos = list(itertools.product(obs_sets, subsets(INSTRUCTIONS)))
    assert len(combos) == 14 * 16
    for obs, ins in combos:
        keep = set(obs) | set(ins)
        b = without(batch, *[m for m in MODALITY_KEYS if m not in keep])
        for a in (ALIGNMENTS if len(ins) in (0, 4) else ("a",)):
            out = models[a](b)
            assert out.shape == (2, 1, 2), (obs, ins, a)
            assert torch.isfinite(out).all(), (obs, ins, a)


@pytest.mark.parametrize("alignment", ALIGNMENTS)
def test_masking_a_modality_equals_removing_it(models, alignment):
    model, batch = models[alignment], synth_batch(3)
    for m in MODALITY_KEYS:
        masked = dict(batch, **{f"{MODALITY_KEYS[m][0]}_present": torch.zeros(3, dtype=torch.bool)})
        a, b = model(masked), model(without(batch, m))
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5, msg=f"{alignment}: {m}")
        assert not torch.allclose(model(batch), b, atol=1e-4), f"{alignment}: {m} had no effect at all"
    # per sample: masking sample 1 only changes sample 1
    part = dict(batch, **{"obs.image_present": torch.tensor([True, False, True])})
    full, gone = model(batch), model(without(batch, "image"))
    out = model(part)
    torch.testing.assert_close(out[[0, 2]], full[[0, 2]], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[1], gone[1], atol=1e-5, rtol=1e-5)


def test_padded_points_and_frames_do_not_matter(models):
    model, batch = models["a"], synth_batch(2)
    noisy = dict(batch)
    noisy["obs.pointcloud"] = batch["obs.pointcloud"].clone()
    noisy["obs.pointcloud"][:, 200:] = 1e3  # padding content changes, the mask says padding
    noisy["obs.video"] = batch["obs.video"].clone()
    noisy["obs.video"][0, 0] = -1e3  # the masked first frame of sample 0
    torch.testing.assert_close(model(noisy), model(batch), atol=1e-5, rtol=1e-5)


def test_nothing_present_is_finite_not_nan(models):
    batch = synth_batch(2)
    none = dict(batch, **{f"{MODALITY_KEYS[m][0]}_present": torch.zeros(2, dtype=torch.bool) for m in MODALITY_KEYS})
    none["obs.pointcloud_mask"] = torch.zeros(2, 256, dtype=torch.bool)  # an empty cloud too
    for model in models.values():
        assert torch.isfinite(model(none)).all()
        assert torch.isfinite(model({"prev_action": batch["prev_action"]})).all()  # no modality at all


def test_cached_instruction_equals_recomputed(models):
    batch = synth_batch(3)
    for model in models.values():
        cache = model.encode_instruction({k: v[:1] for k, v in batch.items()})  # one episode's instruction
        same = {k: v[:1].expand_as(v) if k.startswith("ins.") else v for k, v in batch.items()}
        torch.testing.assert_close(model(same, instruction=cache), model(same), atol=1e-5, rtol=1e-5)


def test_instruction_and_history_change_the_output(models):
    model, batch = models["a"], synth_batch(2)
    other = dict(batch, **{"ins.text": torch.randn_like(batch["ins.text"])})
    assert not torch.allclose(model(batch), model(other), atol=1e-5)
    valid = dict(batch, prev_action_valid=torch.ones(2, dtype=torch.bool))
    assert not torch.allclose(model(batch)[0], model(valid)[0], atol=1e-6)  # "no previous action" token at t = 0


def test_subset_sampling_trains_every_single_modality_and_pairing():
    """Default `modality_sampling: subset`: k ~ U{1..n} modalities per group, so single modalities (what a
    per-pairing evaluation feeds) are common, never an empty group, and state is always kept."""
    torch.manual_seed(0)
    cfg = tiny_config()
    assert cfg.modality_sampling == "subset"
    model = Any2Policy(cfg).train()
    B = 4000
    batch = synth_batch(B)
    for mod in ("image_mask", "video_mask", "pointcloud_mask", "video_demo_mask"):  # every modality really there
        key = next((k for k in batch if k.endswith(mod)), None)
        if key is not None:
            batch[key] = torch.ones_like(batch[key])
    for group, n in ((cfg.instructions, 4), (("image", "video", "pointcloud", "state"), 3)):
        got = model.presence(batch, group, B, torch.device("cpu"))
        P = torch.stack([got[m] for m in group if m != "state"], 1)
        k = P.sum(1)
        assert (k >= 1).all() and (k <= n).all()
        for size in range(1, n + 1):  # subset size uniform on 1..n
            assert abs((k == size).float().mean().item() - 1 / n) < 0.04
        singles = P[k == 1].float().mean(0)  # which modality a single-modality sample keeps: uniform
        assert torch.allclose(singles, torch.full_like(singles, 1 / n), atol=0.05)
        if "state" in got:
            assert got["state"].all()
    model.eval()
    assert all(v.all() for v in model.presence(batch, cfg.instructions, B, torch.device("cpu")).values())


def test_chunking_predicts_h_actions():
    torch.manual_seed(0)
    model = Any2Policy(tiny_config(chunk_size=5)).eval()
    assert model(synth_batch(2)).shape == (2, 5, 2)


def test_token_budget_matches_the_paper():
    cfg = tiny_config(observations=("image", "video", "pointcloud"), video_tokens_per="clip")
    model = Any2Policy(cfg)
    # 8 + 8 + 16 tokens + one modality token before each of the 3 modalities + the null token
    assert model.fusion_tokens() == 8 + 8 + 16 + 3 + 1
    per_frame = Any2Policy(tiny_config(observations=("image", "video", "pointcloud")))
    assert per_frame.fusion_tokens() == 8 + 2 * 8 + 16 + 3 + 1
    no_tl = Any2Policy(tiny_config(observations=("image", "video", "pointcloud"), use_tokenlearner=False))
    assert no_tl.fusion_tokens() == 81 + 2 * 81 + 256 + 3 + 1


def test_bad_configs_are_clear_errors():
    with pytest.raises(ConfigError, match="policy.alignment"):
        tiny_config(alignment="d")
    with pytest.raises(ConfigError, match="policy.observations"):
        tiny_config(observations=("state",))
    with pytest.raises(ConfigError, match="policy.instructions"):
        tiny_config(instructions=("smell",))
    with pytest.raises(ConfigError, match="divisible"):
        tiny_config(d_model=30, n_head=4)
    with pytest.raises(ConfigError, match="policy.modality_sampling"):
        tiny_config(modality_sampling="dropout")


@pytest.mark.parametrize("kw", [dict(video_tokens_per="clip"), dict(use_tokenlearner=False),
                                dict(history_action=False), dict(alignment="none", chunk_size=3),
                                dict(state_token=False), dict(image_grid_token=3)])
def test_variants_run_and_keep_masking_invariance(kw):
    torch.manual_seed(0)
    cfg = tiny_config(**kw)
    model = randomised(Any2Policy(cfg))
    batch = synth_batch(2, cfg)
    out = model(batch)
    assert out.shape == (2, cfg.chunk_size, 2) and torch.isfinite(out).all()
    masked = dict(batch, **{"obs.video_present": torch.zeros(2, dtype=torch.bool)})
    torch.testing.assert_close(model(masked), model(without(batch, "video")), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("use_tokenlearner", [True, False])
def test_padded_point_cloud_groups_change_nothing(use_tokenlearner):
    """Padding is removed, not attended: without TokenLearner the point-cloud tokens are the groups
    themselves, and the padded ones were attended (the action moved with their values)."""
    torch.manual_seed(0)
    cfg = tiny_config(use_tokenlearner=use_tokenlearner, image_grid_token=0)
    model = randomised(Any2Policy(cfg)).eval()
    batch = synth_batch(2, cfg)
    pad = ~batch["obs.pointcloud_mask"].bool()
    assert pad.any()
    other = dict(batch, **{"obs.pointcloud": torch.where(pad[..., None], torch.randn_like(batch["obs.pointcloud"]) * 5,
                                                         batch["obs.pointcloud"])})
    torch.testing.assert_close(model(other), model(batch), atol=1e-6, rtol=1e-6)


def test_save_and_load_pretrained_round_trip(tmp_path):
    torch.manual_seed(0)
    model = randomised(Any2Policy(tiny_config(alignment="c")))
    model.set_stats(torch.tensor([1.0, -1.0]), torch.tensor([2.0, 0.0]))  # a constant dimension keeps std 1
    assert model.action_std.tolist() == [2.0, 1.0]
    model.save_pretrained(tmp_path / "pm", {"note": "x"})
    loaded, meta = Any2Policy.from_pretrained(tmp_path / "pm")
    batch = synth_batch(2)
    torch.testing.assert_close(loaded.predict_action(batch), model.predict_action(batch))
    assert meta["note"] == "x" and meta["policy"]["alignment"] == "c"
    with pytest.raises(ConfigError, match="no config.json"):
        Any2Policy.from_pretrained(tmp_path / "missing")


def test_the_state_reaches_the_rollout_through_its_own_token(tmp_path):
    torch.manual_seed(0)
    model = randomised(Any2Policy(tiny_config(chunk_size=2)))
    assert model.n_context == 2 and model.rollout_pos.shape[1] == 2 + 2  # [history, state, 2 action queries]
    batch = synth_batch(2)
    moved = dict(batch, **{"obs.state": batch["obs.state"] + 1.0})
    # Cut the fusion path (the alignment sees no observation token): only the rollout token carries the state.
    with torch.no_grad():
        model.alignment.obs_stage.attn.v.weight.zero_()
        model.alignment.obs_stage.attn.v.bias.zero_()
    assert not torch.allclose(model(batch), model(moved), atol=1e-5)
    model.state_in = None  # the same cut model without the rollout token: the state no longer matters
    model.n_context = 1
    model.rollout_pos = torch.nn.Parameter(model.rollout_pos[:, [0, 2, 3]])
    torch.testing.assert_close(model(batch), model(moved))

    # A checkpoint whose weights its config.json does not describe is refused, naming the keys.
    torch.manual_seed(0)
    old = randomised(Any2Policy(tiny_config(state_token=False)))
    old.save_pretrained(tmp_path / "pm")
    cfg_file = tmp_path / "pm" / "config.json"
    meta = json.loads(cfg_file.read_text())
    meta["policy"]["state_token"] = True
    cfg_file.write_text(json.dumps(meta))
    with pytest.raises(MissingCheckpoint, match="does not match its config.json"):
        Any2Policy.from_pretrained(tmp_path / "pm")


def test_temporal_ensemble_averages_every_chunks_prediction_for_the_current_step():
    from any2policy.policy.control import TemporalEnsemble

    # Chunks that agree (chunk t = [a_t, a_t+1, a_t+2]) ensemble to exactly a_t at every step.
    traj = np.arange(20, dtype=np.float64)[:, None] * np.array([[1.0, -2.0]])
    te = TemporalEnsemble(0.3)
    for t in range(10):
        np.testing.assert_allclose(te(traj[t:t + 3]), traj[t])
    # Disagreeing chunks: weights exp(-coeff * i), i = 0 the oldest kept chunk; only the last H are kept.
    te = TemporalEnsemble(0.5)
    c = [np.full((3, 1), v, dtype=np.float64) + np.arange(3)[:, None] * 10 for v in (0.0, 1.0, 2.0, 3.0)]
    assert te(c[0])[0] == 0.0
    w = np.exp(-0.5 * np.arange(2))
    np.testing.assert_allclose(te(c[1])[0], (w[0] * 10.0 + w[1] * 1.0) / w.sum())  # c0[1], c1[0]
    te(c[2])
    w = np.exp(-0.5 * np.arange(3))
    np.testing.assert_allclose(te(c[3])[0], (w[0] * 21.0 + w[1] * 12.0 + w[2] * 3.0) / w.sum())  # c0 dropped
    te.reset()
    assert te(c[2])[0] == 2.0  # a new episode forgets the old chunks
    plain = TemporalEnsemble(0.0)
    plain(c[0])
    np.testing.assert_allclose(plain(c[1])[0], 5.5)  # coeff 0: the plain mean
    with pytest.raises(ConfigError, match="temporal_ensemble_coeff"):
        tiny_config(temporal_ensemble_coeff=-1.0)


def test_feature_statistics_standardise_the_frozen_tokens(tmp_path):
    from safetensors.torch import load_file, save_file

    from any2policy.policy.modeling_any2policy import feature_stats

    cfg = tiny_config()
    batch = synth_batch(64, cfg)
    # A static scene: image tokens = a large per-position constant + a small per-frame change.
    scene = torch.randn(81, 12) * 3.0
    for k in ("obs.image", "ins.image_goal"):
        batch[k] = scene + 0.05 * torch.randn(64, 81, 12)
    batch["obs.video"] = scene + 0.05 * torch.randn(64, cfg.video_frames, 81, 12)
    batch["obs.video"][0, 0] = 1e4  # a padded frame (mask False) must not count
    batch["ins.video_demo"] = scene + 0.05 * torch.randn(64, cfg.demo_frames, 81, 12)
    stats = feature_stats(batch, cfg.observations + cfg.instructions)
    assert set(stats) == {"image", "pointcloud", "text", "audio"}
    mean, std = stats["image"]
    assert mean.shape == std.shape == (81, 12)  # per grid position and channel
    torch.testing.assert_close(mean, scene, atol=0.02, rtol=0)
    assert float(std.max()) < 0.1 and stats["text"][0].shape == (9,)
    pc = batch["obs.pointcloud"][batch["obs.pointcloud_mask"]]  # padded groups (mask False) are left out
    torch.testing.assert_close(stats["pointcloud"][0], pc.mean(0))

    torch.manual_seed(0)
    model = randomised(Any2Policy(cfg))
    base = model(batch)
    model.set_feature_stats(stats)
    assert not torch.allclose(model(batch), base)
    # Standardised, the small per-frame change is what the projection sees: centred, spread ~1 (the stats
    # pool image, video, goal and demo tokens; the std floor shrinks it a little), where the raw tokens'
    # mean was 60x their spread.
    z = (batch["obs.image"] - model.feat_image_mean) / model.feat_image_std
    assert float(z.mean(0).abs().mean()) < 0.3 and 0.7 < float(z.std(0).mean()) < 1.1
    # Saved with the weights; weights without them are refused, naming the statistics they lack.
    model.save_pretrained(tmp_path / "pm")
    loaded, _ = Any2Policy.from_pretrained(tmp_path / "pm")
    torch.testing.assert_close(loaded(batch), model(batch))
    weights = {k: v for k, v in load_file(str(tmp_path / "pm" / "model.safetensors")).items() if not k.startswith("feat_")}
    save_file(weights, str(tmp_path / "pm" / "model.safetensors"))
    with pytest.raises(MissingCheckpoint, match="missing.*feat_"):
        Any2Policy.from_pretrained(tmp_path / "pm")


def test_the_grid_token_reads_where_a_feature_is():
    """image_grid_token: one extra image token, a linear function of the flattened grid, so moving a
    feature from one position to another changes it (TokenLearner alone is a weighted sum over positions)."""
    torch.manual_seed(0)
    cfg = tiny_config(image_grid_token=4)
    model = randomised(Any2Policy(cfg))
    assert model.tokenizers["image"].n_tokens == cfg.image_tokens + 1
    assert model.tokenizers["image_goal"].n_tokens == cfg.image_tokens + 1
    assert model.tokenizers["video"].grid is None and model.tokenizers["pointcloud"].grid is None
    x = torch.zeros(1, 81, 12)
    x[0, 10] = 1.0
    y = torch.zeros(1, 81, 12)
    y[0, 70] = 1.0
    grid = model.tokenizers["image"].grid
    assert grid(x).shape == (1, cfg.d_model) and not torch.allclose(grid(x), grid(y))
    out = model(synth_batch(2, cfg))
    assert out.shape == (2, cfg.chunk_size, 2) and torch.isfinite(out).all()



def test_alignment_c_film_starts_at_zero():
    """Alignment (c)'s FiLM of the values starts at zero (the policy's weight init used to overwrite it)."""
    assert Any2Policy(tiny_config(alignment="c")).alignment.film.weight.abs().max() == 0


def test_feature_moments_gathered_batch_by_batch_equal_one_pass():
    """The LeRobot plugin standardises tokens from moments added batch by batch: they must give the
    statistics of all the samples at once (masked video frames and absent instructions left out)."""
    from any2policy.policy.modeling_any2policy import feature_moments, feature_stats

    g = torch.Generator().manual_seed(0)
    batch = {"obs.image": torch.randn(6, 81, 5, generator=g) * 3 + 1, "ins.text": torch.randn(6, 1, 4, generator=g),
             "ins.text_present": torch.tensor([1, 1, 0, 1, 1, 1]), "obs.video": torch.randn(6, 2, 81, 5, generator=g),
             "obs.video_mask": torch.tensor([[1, 0], [1, 1], [1, 1], [0, 1], [1, 1], [1, 0]])}
    mods = ("image", "video", "text")
    whole = feature_stats(batch, mods)
    parts = [feature_moments({k: v[i:i + 2] for k, v in batch.items()}, mods) for i in (0, 2, 4)]
    added = {enc: sum((p[enc] for p in parts[1:]), parts[0][enc]) for enc in parts[0]}
    assert added["image"].n == 6 + 9 and added["text"].n == 5
    for enc, (mean, std) in whole.items():
        m, s = added[enc].mean_std()
        torch.testing.assert_close(m, mean)
        torch.testing.assert_close(s, std)
    # and they are what they say: per position over images + valid video frames
    x = torch.cat([batch["obs.image"], batch["obs.video"][batch["obs.video_mask"].bool()]])
    torch.testing.assert_close(whole["image"][1], x.std(0))


def test_tokens_that_never_changed_are_centred_not_amplified():
    """A single-task dataset's text token is the same in every sample: its std is 0, and a floor of 1e-7
    multiplied any other instruction at inference by 1e7. Such an encoder is centred with unit scale."""
    from any2policy.policy import Any2Policy, Any2PolicyConfig

    cfg = Any2PolicyConfig(observations=("image",), instructions=("text",), feature_dims={"image": 8, "text": 4},
                           action_dim=2, d_model=16, n_head=2, n_layer=1)
    model = Any2Policy(cfg)
    text = torch.tensor([0.5, -1.0, 2.0, 0.0])
    model.set_feature_stats({"text": (text, torch.zeros(4)), "image": (torch.zeros(81, 8), torch.full((81, 8), 0.5))})
    other = torch.tensor([[[0.6, -1.0, 2.0, 0.1]]])
    torch.testing.assert_close(model.normalize_input("text", other), other - text)
    torch.testing.assert_close(model.feat_image_std, torch.full((81, 8), 0.55))  # the usual rule elsewhere
