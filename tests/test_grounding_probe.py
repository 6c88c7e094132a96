"""benchmarks/grounding_probe.py: its readout grounds a named target on synthetic tokens it never saw."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from _bench import load_benchmark

REPO = Path(__file__).resolve().parents[1]


def _module():
    return load_benchmark("grounding_probe")


def scenes(n: int, seed: int) -> dict[str, torch.Tensor]:
    """n scenes of a 9x9 token grid holding three coloured targets at random cells, each shown three
    times, once per target named by the text (the suite's shared scenes): only the text tells them
    apart. The asked xyz is that target's cell (x, y) and a fixed height, as for the air targets."""
    g = torch.Generator().manual_seed(seed)
    colours = torch.randn(3, 16, generator=g) * 3.0  # what each target looks like in token space
    image = torch.randn(n, 81, 16, generator=g) * 0.3
    cells = torch.stack([torch.randperm(81, generator=g)[:3] for _ in range(n)])  # [n, 3]
    for c in range(3):
        image[torch.arange(n), cells[:, c]] += colours[c]
    xy = torch.stack([cells % 9, cells // 9], -1).float() / 8.0  # [n, 3, 2]
    where = torch.cat([xy, torch.full((n, 3, 1), 0.15)], -1)  # [n, 3, 3]
    image, where = image.repeat_interleave(3, 0), where.repeat_interleave(3, 0)  # each scene once per target
    asked = torch.arange(3 * n) % 3
    text = torch.eye(3)[asked] + 0.05 * torch.randn(3 * n, 3, generator=g)
    return {"image": image, "text": text, "goal": where[torch.arange(3 * n), asked], "where": where, "asked": asked}


def test_readout_reads_the_text_to_tell_shared_scenes_apart():
    """On scenes shown once per named target, the readout fits which one was named only through the text:
    with it the training frames are grounded, with the text blanked out it stays near 1 in 3."""
    torch.set_num_threads(1)
    mod = _module()
    train = scenes(100, 0)
    fitted = {}
    for label, text in (("text", train["text"]), ("blind", torch.zeros_like(train["text"]))):
        part = dict(train, text=text)
        model, norm = mod.fit_readout({k: part[k] for k in ("image", "text", "goal")}, steps=1000)
        fitted[label] = mod.nearest_rate(mod.predict(model, norm, part), part["where"], part["asked"])
    assert fitted["text"][0] > 0.85 and fitted["text"][1] < 0.1, fitted  # grid cells are 0.125 apart
    assert fitted["blind"][0] < 0.5, fitted


def test_policy_tokens_are_the_policys_own_tokens_before_the_tokenlearner():
    """`--policy` reads what the policy computes from the same features: its normalisation, projection and
    grid position (checked against its own tokenizer with the TokenLearner and grid token off)."""
    sys.path.insert(0, str(REPO / "tests"))
    from _synth_policy import synth_batch, tiny_config

    from any2policy.policy.modeling_any2policy import Any2Policy, feature_stats

    torch.manual_seed(0)
    cfg = tiny_config(use_tokenlearner=False, image_grid_token=0)
    policy = Any2Policy(cfg).eval()
    batch = synth_batch(B=4, cfg=cfg)
    policy.set_feature_stats(feature_stats({k: v * 3 + 1 for k, v in batch.items()}, ("image", "text")))
    part = {"image": batch["obs.image"], "text": batch["ins.text"][:, 0], "goal": torch.zeros(4, 3)}
    got = _module().policy_tokens(policy, part)
    with torch.no_grad():
        for m, x, n in (("image", part["image"], 81), ("text", part["text"][:, None], 1)):
            enc = "image" if m == "image" else "text"
            norm = (x - getattr(policy, f"feat_{enc}_mean")) / getattr(policy, f"feat_{enc}_std")
            want, _ = policy.tokenizers[m](norm, None)
            assert want.shape == (4, n, cfg.d_model)
            torch.testing.assert_close(got[m] if m == "image" else got[m][:, None], want)
    assert got["goal"] is part["goal"]


def test_policy_tokens_after_the_tokenlearner_are_the_image_tokenizers_output():
    sys.path.insert(0, str(REPO / "tests"))
    from _synth_policy import synth_batch, tiny_config

    from any2policy.policy.modeling_any2policy import Any2Policy

    torch.manual_seed(0)
    cfg = tiny_config(image_grid_token=4)
    policy = Any2Policy(cfg).eval()
    batch = synth_batch(B=4, cfg=cfg)
    part = {"image": batch["obs.image"], "text": batch["ins.text"][:, 0]}
    got = _module().policy_tokens(policy, part, stage="tokenlearner")
    with torch.no_grad():
        norm = (part["image"] - policy.feat_image_mean) / policy.feat_image_std
        want, _ = policy.tokenizers["image"](norm, None)
    assert want.shape == (4, cfg.image_tokens + 1, cfg.d_model)  # the TokenLearner's tokens + the grid token
    torch.testing.assert_close(got["image"], want)


def test_policy_tokens_after_fusion_and_alignment_are_the_policys_own():
    sys.path.insert(0, str(REPO / "tests"))
    from _synth_policy import synth_batch, tiny_config

    from any2policy.policy.modeling_any2policy import Any2Policy

    torch.manual_seed(0)
    cfg = tiny_config()
    policy = Any2Policy(cfg).eval()
    batch = synth_batch(B=4, cfg=cfg)
    part = {"image": batch["obs.image"], "text": batch["ins.text"][:, 0]}
    mod = _module()
    with torch.no_grad():
        obs, mask = policy.encode_observation({"obs.image": part["image"]})
        cache = policy.encode_instruction({"ins.text": part["text"][:, None]}).expand(4)
        memory, _ = policy.alignment(obs, mask, cache)
    torch.testing.assert_close(mod.policy_tokens(policy, part, stage="fused")["image"], obs * mask[..., None])
    got = mod.policy_tokens(policy, part, stage="memory")["image"]
    assert got.shape == (4, cfg.n_queries, cfg.d_model)
    torch.testing.assert_close(got, memory)
    other = mod.policy_tokens(policy, {**part, "text": part["text"].flip(0)}, stage="memory")["image"]
    assert not torch.allclose(other, got)  # the memory depends on the instruction


class _Lookup(torch.nn.Module):
    """`image [B, 4, 3]`: tokens 0-2 hold the three targets' xyz, token 3 a one-hot of the frame's own goal
    (a scene that gives its goal away). `follow_text`: answer the target the one-hot text names;
    else the target the scene names, whatever was asked."""

    def __init__(self, follow_text: bool):
        super().__init__()
        self.follow_text = follow_text

    def forward(self, image: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        pick = text if self.follow_text else image[:, 3]
        return (pick[:, :, None] * image[:, :3]).sum(1)


def lookup_part(n: int = 30) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    where = torch.rand(n, 3, 3, generator=g)
    asked = torch.arange(n) % 3
    image = torch.cat([where, torch.eye(3)[asked][:, None]], 1)  # [n, 4, 3]
    return {"image": image, "text": torch.eye(3)[asked], "goal": where[torch.arange(n), asked], "where": where,
            "asked": asked}


def test_every_goal_asked_tells_a_text_reader_from_a_scene_reader():
    """Both readers answer every frame's own instruction; only the text reader follows a swapped one."""
    mod = _module()
    part = lookup_part()
    norm = {k: (torch.zeros(1), torch.ones(1)) for k in ("image", "text", "goal")}
    for follow, swapped in ((True, 1.0), (False, 1 / 3)):
        model = _Lookup(follow)
        assert mod.nearest_rate(mod.predict(model, norm, part), part["where"], part["asked"])[0] == 1.0
        assert abs(mod.swapped_rate(model, norm, part) - swapped) < 1e-6, follow


def test_relabel_asks_every_frame_for_every_goal_with_that_goals_text():
    mod = _module()
    part = lookup_part()
    out = mod.relabel(part)
    n = len(part["asked"])
    assert len(out["asked"]) == 3 * n
    for g in range(3):
        rows = out["asked"] == g
        assert int(rows.sum()) == n  # every frame once per goal
        torch.testing.assert_close(out["image"][rows], part["image"])  # the same scenes
        torch.testing.assert_close(out["goal"][rows], part["where"][:, g])  # labelled with goal g's target
        assert (out["text"][rows] == torch.eye(3)[g]).all()  # goal g's own text (its paraphrases)


def test_policy_path_is_the_policys_own_goal_head_on_unstandardised_tokens():
    """`--fit policy` trains exactly what training would: the fresh policy's `forward_with_goal` goal on
    the frozen tokens as the dataset gives them (the readout's standardisation undone first)."""
    mod = _module()
    g = torch.Generator().manual_seed(0)
    train = {"image": torch.randn(12, 81, 8, generator=g) * 2 + 1, "text": torch.randn(12, 6, generator=g),
             "goal": torch.randn(12, 3, generator=g)}
    norm = {k: (train[k].mean(0), train[k].std(0) + 1e-3) for k in ("image", "text")}
    torch.manual_seed(0)
    path = mod.PolicyPath({"d_model": 16, "n_head": 2, "tokenlearner_hidden": 8, "image_grid_token": 2}, train,
                          norm).eval()
    x, t = ((train[k] - norm[k][0]) / norm[k][1] for k in ("image", "text"))
    with torch.no_grad():
        got = path(x, t)
        _, want = path.model.forward_with_goal({"obs.image": train["image"], "ins.text": train["text"][:, None]})
    assert got.shape == (12, 3)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    assert path.model.cfg.observations == ("image",) and path.model.cfg.instructions == ("text",)
