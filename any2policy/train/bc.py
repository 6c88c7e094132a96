"""Behaviour cloning of the Any2Policy policy on a converted dataset's feature cache.

`train_bc(cfg, run_dir)`: feature cache (built when missing or stale) -> `CachedBCDataset` -> policy
with the dataset's action / state statistics -> the shared :class:`~any2policy.train.Trainer` ->
`RUN/pretrained_model/{config.json, model.safetensors}` (exported at every checkpoint and at the end).
With `aux.name: tsar` each step also trains TSAR on K+1-frame cache windows (`train/sequences.py`,
`train/auxiliary.py`): one loss `L_BC + λ·L_TSAR`, one optimiser, the TSAR state checkpointed with the policy.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from any2policy.common.errors import ConfigError
from any2policy.common.log import get_logger
from any2policy.objectives.bc import bc_update
from any2policy.policy.configuration_any2policy import Any2PolicyConfig
from any2policy.policy.modeling_any2policy import Any2Policy
from any2policy.train.auxiliary import build_tsar, unique_parameters
from any2policy.train.config import AuxConfig, TrainConfig, from_dict
from any2policy.train.optim import build_optimizer
from any2policy.train.sequences import SequenceSampler, WithSequences
from any2policy.train.trainer import (
    Dist,
    OfflineData,
    Trainer,
    TrainState,
    batch_for,
    init_distributed,
    seed_everything,
)

log = get_logger(__name__)


@dataclass
class DataConfig:
    """Which samples the cache dataset yields (the modalities come from the policy config)."""

    camera: str | None = None  # image feature for obs.image / obs.video (None: ...images.scene, else the first)
    video_stride: int = 1  # dataset frames between consecutive video-window frames
    split: str = "train"  # episodes of this split (meta/any2policy/episodes.json)
    instruction_split: str = "train"  # instruction assets drawn: train (seen) | test (held out)
    # Failed demos (episodes.json `success: false`, e.g. the operator knocked the puck away) teach the
    # wrong motion; they are left out, as robomimic's filter keys do. Episodes without the flag are kept.
    skip_failed: bool = True


@dataclass
class BCRunConfig:
    """Everything one `any2policy train` run needs; saved as RUN/config.yaml."""

    dataset: str = ""  # LeRobot v3 dataset root (a converted dataset)
    encoders: dict[str, Any] = field(default_factory=lambda: {"name": "builtin", "backend": "builtin"})  # EncoderConfig
    data: DataConfig = field(default_factory=DataConfig)  # sample selection
    policy: Any2PolicyConfig = field(default_factory=Any2PolicyConfig)  # architecture (dims filled from the data)
    train: TrainConfig = field(default_factory=TrainConfig)  # loop, optimiser, schedule
    aux: AuxConfig = field(default_factory=AuxConfig)  # auxiliary objective beside BC (none | tsar)

    def __post_init__(self) -> None:
        for name, cls in (("data", DataConfig), ("policy", Any2PolicyConfig), ("train", TrainConfig),
                          ("aux", AuxConfig)):
            if isinstance(getattr(self, name), dict):
                setattr(self, name, from_dict(cls, getattr(self, name), where=name))


def load_stats(root: Path, dataset) -> dict[str, np.ndarray]:
    """Action / state mean and std from meta/stats.json (recomputed from the training frames if absent),
    and the goal labels' over the training episodes when the dataset yields them."""
    stats_file = root / "meta" / "stats.json"
    stats = json.loads(stats_file.read_text()) if stats_file.is_file() else {}
    out = {}
    for feature, name, arrays in (("action", "action", dataset.actions),
                                  ("observation.state", "state", getattr(dataset, "states", {}))):
        if feature in stats and "mean" in stats[feature] and "std" in stats[feature]:
            out[f"{name}_mean"] = np.asarray(stats[feature]["mean"], np.float32).ravel()
            out[f"{name}_std"] = np.asarray(stats[feature]["std"], np.float32).ravel()
        elif arrays:
            x = np.concatenate(list(arrays.values()))
            out[f"{name}_mean"], out[f"{name}_std"] = x.mean(0), x.std(0)
    goals = getattr(dataset, "goals", {})
    if goals:  # the goal head's label statistics, over the training episodes (not in stats.json)
        g = np.stack([goals[e] for e in sorted(goals)])
        out["goal_mean"], out["goal_std"] = g.mean(0), g.std(0)
    return out


def hindsight_available(root: Path, aux: AuxConfig) -> bool:
    """Whether the dataset can give `aux`'s hindsight goal labels: its observation.state names every
    `aux.goal_state` (metadata goal keys are checked per episode when the dataset is built)."""
    if not any(k.startswith("hindsight:") for k in (aux.goal_key, *aux.goal_context)):
        return True
    feat = json.loads((root / "meta" / "info.json").read_text()).get("features", {}).get("observation.state") or {}
    names = feat.get("names") or []
    names = names.get("motors", []) if isinstance(names, dict) else names
    return all(n in names for n in aux.goal_state)


def sample_feature_stats(dataset, policy_cfg: Any2PolicyConfig, n: int = 512, seed: int = 0):
    """Frozen-token statistics (`feature_stats`) over n training samples drawn with a fixed seed, so
    every torchrun process computes the same ones."""
    from any2policy.policy.modeling_any2policy import feature_stats

    idx = np.random.default_rng(seed).choice(len(dataset), min(n, len(dataset)), replace=False)
    batch = torch.utils.data.default_collate([dataset[int(i)] for i in sorted(idx)])
    return feature_stats(batch, policy_cfg.observations + policy_cfg.instructions)


class ExportPretrained:
    """Writes RUN/pretrained_model at every checkpoint, so the newest exported weights always exist."""

    def __init__(self, model: Any2Policy, extra: dict[str, Any]):
        self.model, self.extra = model, extra

    def on_checkpoint(self, trainer: Trainer, step: int) -> None:
        self.model.save_pretrained(trainer.run_dir / "pretrained_model", {**self.extra, "step": step})


def _aux_line(aux: AuxConfig) -> str:
    goal = (f"; goal head: + {aux.goal_weight:g} · MSE of the episode's `{aux.goal_key}`{''.join(f" + `{k}`" for k in aux.goal_context)} (normalised) predicted from "
            "the pooled aligned memory (training only; `goal_mse` in metrics.csv)" if aux.goal_weight > 0 else "")
    if aux.name == "none":
        return "- Auxiliary objective: none (behaviour cloning only)" + goal
    t = aux.tsar
    return (f"- Auxiliary objective: TSAR (masked state-action-reward prediction), loss = L_BC + {aux.weight:g} · L_TSAR "
            f"on {aux.batch_size} windows of K = {t.seq_len} steps per batch; f_s = the policy's observation "
            f"projections, pooled per frame; {t.mask_ratio:.0%} of state tokens masked, {t.n_layers}-layer "
            f"transformer, InfoNCE to an EMA target (τ = {t.ema_decay:g}), inverse-dynamics and {t.reward_steps}-step "
            f"reward heads (reward 1 on a successful episode's last frame); `tsar/*` in metrics.csv" + goal)


def _card(cfg: BCRunConfig, model: Any2Policy, cache, n_samples: int) -> dict[str, Any]:
    p = cfg.policy
    align = {"a": "(a) queries attend to the instruction, then to the observation",
             "b": "(b) one cross-attention over [instruction; observation] with type embeddings",
             "c": "(c) keys = observation, values FiLM-modulated by the pooled instruction",
             "none": "none (Table 2 ablation: concatenation + MLP alignment)"}[p.alignment]
    enc = cache.encoder_config
    return {
        "title": f"Any2Policy — {Path(cfg.dataset).name}",
        "summary": "A multimodal behaviour-cloning policy (Any2Policy, Sec. 3) trained with `any2policy train`: "
                   "any subset of the instruction and observation modalities below in, continuous actions out.",
        "architecture": "\n".join([
            (f"- {model.num_params():,} trainable parameters; d_model {p.d_model}, {p.n_head} heads, "
             f"L = {p.n_layer} policy blocks, dropout {p.dropout}"),
            (f"- TokenLearner v1.1: image -> {p.image_tokens}, video -> {p.video_tokens} per "
             f"{p.video_tokens_per}, point cloud -> {p.pointcloud_tokens}; fused observation sequence of "
             f"{model.fusion_tokens()} slots, one transformer block"
             + (f"; + 1 grid token per image ({p.image_grid_token} channels per position)" if p.image_grid_token else "")),
            f"- Embodied alignment: {p.n_queries} learnable queries, reading {align}",
            (f"- History-action token: {'on' if p.history_action else 'off'}; action chunk H = {p.chunk_size}; "
             f"BC MSE on per-dimension normalised actions (stats from meta/stats.json, stored with the weights)"),
            _aux_line(cfg.aux)]),
        "encoders": f"`{enc.name}` (backend `{enc.backend}`), token widths {cache.dims}, digest `{cache.encoder_digest}`",
        "dataset": cfg.dataset, "num_samples": n_samples,
        "instructions": ", ".join(p.instructions) or "none",
        "observations": ", ".join(p.observations),
        "usage": "```python\nfrom any2policy.policy.control import load_agent\nagent = load_agent('RUN/pretrained_model')\n"
                 "agent.reset({'text': 'open the drawer'})\naction = agent.act({'image': rgb, 'state': q})\n```",
        "limitations": "Frozen encoders: the policy only knows what their tokens expose (the builtin backend keeps "
                       "geometry and appearance, not web-scale semantics). Trained on one dataset; evaluate per "
                       "modality pairing (`any2policy eval`) before trusting it on a robot.",
    }


def train_bc(cfg: BCRunConfig, run_dir: str | Path, *, resume: bool = False, dist_: Dist | None = None) -> TrainState:
    """Build the cache if needed, fill the data-derived config fields, train, export. Returns the final state."""
    from any2policy.encoders import CachedBCDataset, SampleConfig, ensure_cache

    root = Path(cfg.dataset)
    if not (root / "meta" / "info.json").is_file():
        raise ConfigError(f"--dataset {root}: not a LeRobot v3 dataset (no meta/info.json)")
    if cfg.train.threads > 0:  # before the cache build: its encoders run torch too
        torch.set_num_threads(cfg.train.threads)
    d = dist_ or init_distributed(cfg.train.device)
    if d.main:
        cache = ensure_cache(root, cfg.encoders)
    if d.world > 1:  # the other processes wait for rank 0's cache, then open it
        torch.distributed.barrier()
    if not d.main:
        cache = ensure_cache(root, cfg.encoders)

    p = cfg.policy
    if cfg.aux.goal_weight > 0 and not hindsight_available(root, cfg.aux):
        # The default recipe's goal labels are read from the end effector's position in the robot state: a
        # dataset without it trains without them (without the goal head if its main label is one).
        parts = [k for k in cfg.aux.goal_context if not k.startswith("hindsight:")]
        head = not cfg.aux.goal_key.startswith("hindsight:")
        log.warning("%s: observation.state has no %s (the end effector's position hindsight goal labels read; set "
                    "aux.goal_state to its names): training %s", root, ", ".join(cfg.aux.goal_state),
                    "without the hindsight goal parts" if head else "without the goal head")
        cfg.aux = dataclasses.replace(cfg.aux, goal_context=parts) if head else \
            dataclasses.replace(cfg.aux, goal_weight=0.0, goal_relabel=0.0, goal_context=parts)
    sample = SampleConfig(camera=cfg.data.camera, observations=p.observations, instructions=p.instructions,
                          video_frames=p.video_frames, video_stride=cfg.data.video_stride, demo_frames=p.demo_frames,
                          chunk_size=p.chunk_size, split=cfg.data.split, instruction_split=cfg.data.instruction_split,
                          skip_failed=cfg.data.skip_failed, seed=cfg.train.seed,
                          goal_key=cfg.aux.goal_key if cfg.aux.goal_weight > 0 else None,
                          goal_relabel=cfg.aux.goal_relabel,
                          goal_context=tuple(cfg.aux.goal_context) if cfg.aux.goal_weight > 0 else (),
                          goal_state=tuple(cfg.aux.goal_state), goal_gripper=cfg.aux.goal_gripper)
    dataset = CachedBCDataset(root, cache, sample)
    # Modality-specific training (Table 1) and datasets lacking a modality: train on what is there.
    observations = tuple(m for m in p.observations if m in dataset.observations)
    instructions = tuple(m for m in p.instructions if m in dataset.instructions)
    if not any(m != "state" for m in observations):
        raise ConfigError(f"{root}: none of the observation modalities {list(p.observations)} is in the dataset/cache "
                          f"(it has {list(dataset.observations)})")
    if d.main and dataset.camera and any(m in observations for m in ("image", "video")):
        from any2policy.data.writers.lerobot import video_leak

        feature = json.loads((root / "meta" / "info.json").read_text())["features"].get(dataset.camera, {})
        if why := video_leak(feature):
            log.warning("%s: %s: %s, so its decoded frames depend on later ones and the policy can learn the "
                        "demonstrated future from them (evaluation frames have no such cue); re-convert with "
                        "`video_causal: true` (docs/convert.md, \"Causal video\")", root, dataset.camera, why)
    first = dataset[0]
    cfg.policy = p = dataclasses.replace(
        p, observations=observations, instructions=instructions, feature_dims=dict(cache.dims),
        action_dim=int(first["action"].shape[-1]),
        state_dim=int(first["obs.state"].shape[-1]) if "obs.state" in first else p.state_dim,
        goal_dim=int(first["goal"].shape[-1]) if "goal" in first else 0,
        goal_parts=max(1, dataset.goal_parts),
        # a goal made only of hindsight points is measured in the state's own coordinates: the goal token
        # can then read goal - hand
        goal_state_index=(dataset.goal_state_index * len(dataset.goal_keys)
                          if dataset.goal_keys and "obs.state" in first
                          and all(k.startswith("hindsight:") for k in dataset.goal_keys) else ()))

    seed_everything(cfg.train.seed)
    model = Any2Policy(p)
    model.set_stats(**{k: torch.from_numpy(v) for k, v in load_stats(root, dataset).items()})
    if p.normalize_features:
        model.set_feature_stats(sample_feature_stats(dataset, p, seed=cfg.train.seed))
    batch = batch_for(len(dataset), cfg.train.batch_size, d.world, where=str(root))
    if batch != cfg.train.batch_size:  # the run's config.yaml records the batch it trained with
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=batch))
    data = OfflineData(dataset, cfg.train.batch_size, seed=cfg.train.seed, dist_=d, num_workers=cfg.train.num_workers)
    modules, optimizers, tsar = {"policy": model}, None, None
    if cfg.aux.name == "tsar":
        tsar = build_tsar(cfg.aux, model)
        data = WithSequences(data, SequenceSampler(dataset, cfg.aux.tsar.seq_len, cfg.aux.batch_size,
                                                   seed=cfg.train.seed, dist_=d))
        # The TSAR module holds the target encoder and mask token (checkpointed with it) and *shares* the
        # policy's projections: one optimiser over the union, each parameter once.
        modules["tsar"] = tsar
        optimizers = {"main": build_optimizer(unique_parameters(model, tsar), cfg.train.optim)}
    extra = {"encoders": cache.encoder_config.to_dict(), "encoder_digest": cache.encoder_digest,
             "sample": dataclasses.asdict(sample), "dataset": str(root)}
    log.info("training on %d samples (%s -> %s), %d parameters", len(dataset), ",".join(instructions) or "-",
             ",".join(observations), model.num_params())
    update = bc_update(model, tsar, cfg.aux.weight, goal_weight=cfg.aux.goal_weight)
    trainer = Trainer(run_dir, cfg.train, modules=modules, update=update, data=data,
                      optimizers=optimizers,
                      run_config=cfg, card=_card(cfg, model, cache, len(dataset)),
                      callbacks=[ExportPretrained(model, extra)], resume=resume, dist_=d)
    return trainer.fit()
