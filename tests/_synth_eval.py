"""A tiny multi-task Any2Policy trained in seconds on expert rollouts of one multi-goal scene.

The three reach-colors goals share their layout for a given test-split seed (only the instruction says
which target), so the training frames of the three tasks start identical and only the instruction can
explain the different expert actions. The observation tokens come from the real builtin encoders via
`OnlineEncoder` and the evaluator's `ObservationBuilder` (the path the agent uses at test time); the
instruction assets are made as the dataset makes them: held-out paraphrase, its speech, the episode's
last frame as goal image, its frames as demo video.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

FAMILY = ("reach-yellow", "reach-blue", "reach-green")
TEXTS = {"reach-yellow": "touch the yellow ball", "reach-blue": "touch the blue cube",
         "reach-green": "touch the green cylinder"}
SEED = 11


def expert_rollouts(max_steps: int = 14):
    """{task: (env observations [T], expert actions [T, 4])} for SEED (same layout for every goal)."""
    from any2policy.envs.suite import SimConfig, make_env

    out = {}
    for task in FAMILY:
        env = make_env(task, SEED, SimConfig(), split="test")  # test layouts: shared per seed
        obs, seq, acts = env.reset(), [], []
        for _ in range(max_steps):
            a = env.expert_action(obs)
            seq.append(obs)
            acts.append(a)
            obs, _ok, done = env.step(a)
            if done:
                break
        seq.append(obs)
        env.close()
        out[task] = (seq, np.stack(acts).astype(np.float32))
    return out


def instruction_assets(rollouts) -> dict[str, dict[str, list]]:
    from any2policy.data.tts import speak

    return {t: {"texts": [TEXTS[t]], "audio": [speak(TEXTS[t], "en-us")],
                "goal_images": [seq[-1].images["scene"]],
                "demo_videos": [np.stack([o.images["scene"] for o in seq])]} for t, (seq, _) in rollouts.items()}


def train_tiny_policy(out_dir, steps: int = 300, seed: int = 0):
    """Fit a small Any2Policy (all modalities) to the rollouts; saved like `any2policy train` exports it."""
    from any2policy.encoders import EncoderConfig, OnlineEncoder, SampleConfig, create_encoders
    from any2policy.eval.loading import dataset_recipe
    from any2policy.eval.pairings import Pairing
    from any2policy.eval.rollout import ObservationBuilder
    from any2policy.policy import Any2PolicyConfig
    from any2policy.policy.modeling_any2policy import Any2Policy

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    rollouts = expert_rollouts()
    assets = instruction_assets(rollouts)
    enc_cfg = EncoderConfig()
    enc = create_encoders(enc_cfg)
    sample = SampleConfig(video_frames=2, demo_frames=4)
    online = OnlineEncoder(enc, sample)
    build = ObservationBuilder(dataset_recipe(None))
    pairing = Pairing.parse("text:image+video+pointcloud")
    samples = []
    for task, (seq, acts) in rollouts.items():
        ins = online.encode_instruction({"text": assets[task]["texts"][0], "audio": assets[task]["audio"][0],
                                         "image_goal": assets[task]["goal_images"][0],
                                         "video_demo": assets[task]["demo_videos"][0]})
        online.reset()
        build.start_episode()
        for t, a in enumerate(acts):
            o = online.encode_observation({k: v for k, v in build(seq[t], pairing).items()
                                           if k in ("image", "pointcloud", "pointcloud_mask", "state")})
            prev = acts[t - 1] if t else np.zeros(4, np.float32)
            samples.append({**{k: v[0] for k, v in {**ins, **o}.items()}, "action": torch.from_numpy(a),
                            "prev_action": torch.from_numpy(prev), "prev_action_valid": torch.tensor(t > 0)})
    batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
    cfg = Any2PolicyConfig(observations=("image", "video", "pointcloud", "state"),
                           instructions=("text", "audio", "image_goal", "video_demo"), feature_dims=enc.dims,
                           state_dim=16, action_dim=4, video_frames=2, demo_frames=4, d_model=32, n_head=2,
                           n_layer=1, dropout=0.0, tokenlearner_hidden=8,
                           modality_sampling="none",  # fitted on every modality at once (seconds, not minutes)
                           history_action=True, chunk_size=1, image_grid_token=0)  # the layout it was written for
    model = Any2Policy(cfg)
    acts = batch["action"]
    states = batch["obs.state"]
    model.set_stats(acts.mean(0), acts.std(0) + 1e-3, states.mean(0), states.std(0) + 1e-3)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    model.train()
    for _ in range(steps):
        pred = model(batch)[:, 0]  # [B, A] normalised
        loss = torch.nn.functional.mse_loss(pred, model.normalize_action(acts))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    model.save_pretrained(out_dir, {"encoders": enc_cfg.to_dict(), "encoder_digest": enc.digest(),
                                    "sample": dataclasses.asdict(sample)})
    return out_dir, rollouts, assets, float(loss.detach())
