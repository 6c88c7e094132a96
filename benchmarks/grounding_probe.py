"""Can the frozen tokens ground the instruction at all? (printed figures, not a test)

    .venv/bin/python benchmarks/grounding_probe.py --dataset runs/demo/dataset --encoders runs/demo/speech/encoders.yaml

A ceiling for the multi-goal families, independent of the policy. For each family (reach-blue /
-green / -yellow ...) a small readout is trained on the opening frames of the training episodes
(`--opening`, where only the instruction can tell the goal) to predict the asked target's xyz from the
frozen image tokens and the frozen text token:

    q = MLP(text)                        [B, d]    what was asked
    a = softmax_n(k_n . q / sqrt(d))     [B, 81]   where on the 9x9 grid it is (k_n = W_k x_n + p_n)
    xyz = MLP(sum_n a_n (W_v x_n + p_n)) [B, 3]

With `--policy RUN` the readout reads the trained policy's own projected tokens instead (the image
tokens after its learnt projection and grid position, before the TokenLearner; the text token after
its projection): if the frozen tokens ground the goal and these do not, the policy's projection has
thrown away what the instruction names; if these ground it too, the loss is further along its path.

    .venv/bin/python benchmarks/grounding_probe.py --dataset runs/demo/dataset --policy runs/demo/run

With `--fit policy` the readout is the policy's own path instead, trained from scratch on the goal loss
alone (the same frames, labels and steps): a fresh Any2Policy (the demo's width and depth, image + text,
a goal head; `--set policy.FIELD=VALUE` changes one field, e.g. `use_tokenlearner=false`,
`alignment=none`) whose frozen tokens go through its projections, TokenLearner, fusion block and
alignment into the goal head. Where the readout grounds the goal and this path does not, the
architecture blocks it, whatever behaviour cloning does; each `--set` then names a suspect.

    .venv/bin/python benchmarks/grounding_probe.py --dataset runs/demo/dataset --fit policy --set use_tokenlearner=false

It prints how often the predicted point is nearer the asked target than the family's other targets,
on the training frames and on the held-out test episodes (chance: 1 in the number of goals). A readout
that grounds the test scenes well above chance shows the tokens carry what the policy needs; a
policy that stays at chance there fails in its own architecture or training, not in its encoders.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
import yaml
from instruction_use import family_targets
from torch import nn

from any2policy.encoders import CachedBCDataset, EncoderConfig, SampleConfig, ensure_cache
from any2policy.eval.loading import dataset_tasks


class GroundingReadout(nn.Module):
    """`(image [B, N, D], text [B, T]) -> xyz [B, 3]` (normalised units), one attention over the N image
    tokens (the 81 grid cells, or a policy's TokenLearner outputs)."""

    def __init__(self, d_image: int, d_text: int, d: int = 64, n_tokens: int = 81):
        super().__init__()
        self.key, self.value = nn.Linear(d_image, d), nn.Linear(d_image, d)
        self.pos = nn.Parameter(torch.randn(n_tokens, d) * 0.1)  # which token (grid cell) it is
        self.query = nn.Sequential(nn.Linear(d_text, d), nn.GELU(), nn.Linear(d, d))
        self.out = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 3))
        self.scale = d ** -0.5

    def forward(self, image: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        q = self.query(text)  # [B, d]
        att = ((self.key(image) + self.pos) @ q[:, :, None]).squeeze(-1).mul(self.scale).softmax(-1)  # [B, 81]
        return self.out((att[:, :, None] * (self.value(image) + self.pos)).sum(1))


def nearest_rate(pred: torch.Tensor, where: torch.Tensor, asked: torch.Tensor) -> tuple[float, float]:
    """(fraction of predictions `[B, 3]` nearest the asked target among `where [B, G, 3]`, mean error in m)."""
    dist = (where - pred[:, None]).norm(dim=-1)  # [B, G]
    return float((dist.argmin(1) == asked).float().mean()), float(dist[torch.arange(len(asked)), asked].mean())


def fit_readout(train: dict, steps: int = 3000, seed: int = 0,
                policy: dict | None = None) -> tuple[nn.Module, dict]:
    """Train on `train` (`image [N, 81, D]`, `text [N, T]`, `goal [N, 3]`); returns the model and the
    normalisation it applies (training statistics, so the test frames are scaled the same way).
    `policy`: fit a fresh policy's own goal path (`PolicyPath`, these config overrides) instead."""
    torch.manual_seed(seed)
    norm = {"image": (train["image"].mean(0), train["image"].std(0) + 1e-3),
            "text": (train["text"].mean(0), train["text"].std(0) + 1e-3),
            "goal": (train["goal"].mean(0), train["goal"].std(0).clamp_min(1e-3))}  # air targets: z is constant
    model = GroundingReadout(train["image"].shape[-1], train["text"].shape[-1], n_tokens=train["image"].shape[1]) \
        if policy is None else PolicyPath(policy, train, norm).train()
    opt = torch.optim.Adam(model.parameters(), 1e-3, weight_decay=1e-4)
    x, t = ((train[k] - norm[k][0]) / norm[k][1] for k in ("image", "text"))
    y = (train["goal"] - norm["goal"][0]) / norm["goal"][1]
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(0, len(y), (64,), generator=gen)
        loss = (model(x[i], t[i]) - y[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval(), norm


def predict(model: GroundingReadout, norm: dict, part: dict) -> torch.Tensor:
    """xyz in metres `[N, 3]`."""
    with torch.no_grad():
        x, t = ((part[k] - norm[k][0]) / norm[k][1] for k in ("image", "text"))
        return model(x, t) * norm["goal"][1] + norm["goal"][0]


DEMO_POLICY = dict(observations=("image",), instructions=("text",), d_model=128, n_layer=2, n_head=4,
                   chunk_size=8, image_grid_token=16, history_action=False, goal_dim=3)  # demo.py's policy, image + text


class PolicyPath(nn.Module):
    """`(image, text) -> xyz` through a fresh `Any2Policy`'s own modules (fits like `GroundingReadout`).

    The policy normalises its frozen tokens with its own statistics (set from the training frames), so
    `fit_readout`'s standardisation is undone first: the policy sees what training would give it."""

    def __init__(self, overrides: dict, train: dict, norm: dict):
        super().__init__()
        from any2policy.common.config import from_dict
        from any2policy.policy.configuration_any2policy import Any2PolicyConfig
        from any2policy.policy.modeling_any2policy import Any2Policy, feature_stats

        fields = {**DEMO_POLICY, "feature_dims": {"image": int(train["image"].shape[-1]),
                                                  "text": int(train["text"].shape[-1])}, **overrides}
        self.model = Any2Policy(from_dict(Any2PolicyConfig, fields, where="--set"))
        self.model.set_feature_stats(feature_stats({"obs.image": train["image"], "ins.text": train["text"][:, None]},
                                                   ("image", "text")))
        self.norm = norm

    def forward(self, image: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        (mi, si), (mt, st) = self.norm["image"], self.norm["text"]
        return self.model.goal({"obs.image": image * si + mi, "ins.text": (text * st + mt)[:, None]})


def swapped_rate(model: nn.Module, norm: dict, part: dict) -> float:
    """Each frame asked for every goal in turn (one text token per goal, from that goal's own frames of
    the split): how often the predicted point is nearest the goal asked. Unlike the own-instruction
    rate, a readout that follows the arm's heading instead of the text scores chance here."""
    hits = []
    for g in range(part["where"].shape[1]):
        text = part["text"][part["asked"] == g][:1].expand_as(part["text"])
        pred = predict(model, norm, {**part, "text": text})
        hits.append(nearest_rate(pred, part["where"], torch.full_like(part["asked"], g))[0])
    return sum(hits) / len(hits)


def relabel(part: dict, seed: int = 0) -> dict:
    """Every frame once per goal of its family: the frame with goal h's instruction (a text token of
    one of h's own frames, drawn at random: its paraphrases) and h's target as the label. The scene
    then cannot tell the goal: only the text can."""
    gen = torch.Generator().manual_seed(seed)
    n, G = part["where"].shape[:2]
    rows = {k: [] for k in ("image", "text", "goal", "where", "asked")}
    for g in range(G):
        pool = part["text"][part["asked"] == g]
        rows["text"].append(pool[torch.randint(0, len(pool), (n,), generator=gen)])
        rows["goal"].append(part["where"][:, g])
        rows["asked"].append(torch.full((n,), g))
        rows["image"].append(part["image"])
        rows["where"].append(part["where"])
    return {k: torch.cat(v) for k, v in rows.items()}


def family_frames(ds: CachedBCDataset, names: dict[int, str], goals: list[str], targets, opening: int) -> dict:
    """The goals' opening frames of `ds`: image tokens, text token, asked xyz, every goal's xyz, asked index."""
    rows = [ds[i] for i in range(len(ds)) if names[ds.task_of[int(ds.frames[i][0])]] in goals
            and int(ds.frames[i][1]) < opening and int(ds.frames[i][0]) in targets]
    b = torch.utils.data.default_collate(rows)
    eps = [int(e) for e in b["episode_index"]]
    return {"image": b["obs.image"], "text": b["ins.text"][:, 0], "goal": b["goal"],
            "where": torch.stack([torch.stack([targets[e][g] for g in goals]) for e in eps]),
            "asked": torch.tensor([goals.index(names[int(t)]) for t in b["task_index"]])}


STAGES = ("projected", "tokenlearner", "fused", "memory")  # along the policy's path, in order


def policy_tokens(policy, part: dict, stage: str = "projected") -> dict:
    """`part` with its frozen tokens replaced by `policy`'s: the text token projected `[N, d]`; the image
    tokens at `stage`: ``projected`` `[N, 81, d]` (normalised as the policy does, projected, + grid
    position), ``tokenlearner`` `[N, S (+1 grid token), d]` (the image tokenizer's output), ``fused``
    `[N, No, d]` (after the observation fusion block, the image as the only observation) or ``memory``
    `[N, M, d]` (the embodied alignment's output for that observation and the text instruction)."""
    from any2policy.policy.configuration_any2policy import ENCODER_OF

    def project(m: str, x: torch.Tensor) -> torch.Tensor:
        if policy.cfg.normalize_features:
            enc = ENCODER_OF[m]
            x = (x - getattr(policy, f"feat_{enc}_mean")) / getattr(policy, f"feat_{enc}_std")
        tok = policy.tokenizers[m]
        if m == "image" and stage == "tokenlearner":
            return tok(x, None)[0]
        t = tok.proj(x)
        return t + tok.space_emb if tok.space_emb is not None else t

    if stage not in STAGES:
        raise ValueError(f"stage {stage!r}: expected one of {', '.join(STAGES)}")
    with torch.no_grad():
        text = project("text", part["text"][:, None])[:, 0]
        if stage in ("projected", "tokenlearner"):
            return {**part, "image": project("image", part["image"]), "text": text}
        obs, mask = policy.encode_observation({"obs.image": part["image"]})
        if stage == "memory":
            cache = policy.encode_instruction({"ins.text": part["text"][:, None]}).expand(len(obs))
            obs, mask = policy.alignment(obs, mask, cache)
        return {**part, "image": obs * mask[..., None], "text": text}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True, help="a converted dataset with multi-goal families")
    ap.add_argument("--encoders", default="builtin", help="encoder preset or YAML (as for `any2policy cache`)")
    ap.add_argument("--opening", type=int, default=5, help="first N frames of each episode (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=3000, help="readout training steps (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", type=Path, default=None,
                    help="a training run: read its tokens (and its encoders) instead of the frozen ones")
    ap.add_argument("--blank-text", action="store_true",
                    help="zero the readout's text input: can the tokens alone tell the asked target? (at "
                         "--stage memory the policy has read the instruction already)")
    ap.add_argument("--fit", choices=("readout", "policy"), default="readout",
                    help="readout: one text-conditioned attention (default) | policy: a fresh policy's own path")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="with --fit policy: a policy config field (YAML value), e.g. use_tokenlearner=false")
    ap.add_argument("--relabel", action="store_true",
                    help="train on every frame once per goal of its family, with that goal's text and target")
    ap.add_argument("--stage", choices=STAGES, default="projected",
                    help="with --policy: the policy's image tokens after its projection, its TokenLearner, "
                         "its fusion block, or its alignment (default: %(default)s)")
    args = ap.parse_args()
    if args.fit == "policy" and args.policy is not None:
        ap.error("--fit policy trains a fresh policy; --policy reads a trained one's tokens")
    overrides = {k.removeprefix("policy."): yaml.safe_load(v) for k, v in (a.split("=", 1) for a in args.set)}
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // 2))
    policy = None
    encoders = EncoderConfig.load(args.encoders).to_dict()
    if args.policy is not None:
        from any2policy.policy.modeling_any2policy import Any2Policy

        path = args.policy / "pretrained_model" if (args.policy / "pretrained_model").is_dir() else args.policy
        policy, meta = Any2Policy.from_pretrained(path)
        policy.eval()
        encoders = meta.get("encoders", encoders)
    cache = ensure_cache(args.dataset, encoders)
    names = {i: n for n, i in dataset_tasks(args.dataset).items()}
    families = collections.defaultdict(list)
    for task in sorted(names.values()):
        if "-" in task and task.rsplit("-", 1)[0] in ("reach", "push", "pick-place"):
            families[task.rsplit("-", 1)[0]].append(task)
    splits = {s: CachedBCDataset(args.dataset, cache, SampleConfig(
        observations=("image",), instructions=("text",), split=s, instruction_split=s,
        goal_key="init_positions.goal")) for s in ("train", "test")}
    for fam, goals in families.items():
        targets = family_targets(args.dataset, goals)
        parts = {s: family_frames(ds, names, goals, targets, args.opening) for s, ds in splits.items()}
        if policy is not None:
            parts = {s: policy_tokens(policy, part, args.stage) for s, part in parts.items()}
        if args.blank_text:
            parts = {s: {**part, "text": torch.zeros_like(part["text"])} for s, part in parts.items()}
        if args.relabel:
            parts["train-relabelled"] = relabel(parts["train"], args.seed)
        model, norm = fit_readout(parts["train-relabelled" if args.relabel else "train"], args.steps, args.seed,
                                  overrides if args.fit == "policy" else None)
        for s, part in parts.items():
            rate, err = nearest_rate(predict(model, norm, part), part["where"], part["asked"])
            print(f"{fam:10s} {s:5s} ({len(part['asked'])} opening frames): predicted point nearest the asked "
                  f"target {rate:.0%} (chance {1 / len(goals):.0%}), error {100 * err:.1f} cm; every goal asked "
                  f"in turn {swapped_rate(model, norm, part):.0%}")


if __name__ == "__main__":
    main()
