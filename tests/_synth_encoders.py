"""Tiny multimodal LeRobot v3 datasets for the encoder / cache tests, written with the real lerobot API.

Layout follows docs/contracts.md §3: a scene video, a point cloud [N, 6] + mask, state, action, and the
`meta/any2policy/{instructions.json, episodes.json}` sidecars with texts, speech wavs, goal PNGs and demo
mp4s, each tagged with a split.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

H = W = 32  # frame size: small enough that video encoding takes milliseconds
N_POINTS = 64  # points per cloud (the encoder still returns 256 group tokens, most masked)
STATE_DIM, ACTION_DIM = 4, 3
FPS = 10
# (task, episode length, split) per episode; two tasks so instruction lookup by task_index is exercised.
EPISODES = [("open the drawer", 7, "train"), ("press the button", 6, "train"), ("open the drawer", 5, "test")]
TEXTS = {0: ["open the drawer", "pull the drawer open", "slide the drawer out"],
         1: ["press the button", "push the button down"]}


def _frame(rng: np.random.Generator, ep: int, t: int) -> dict:
    # A moving bright square: frames differ in a spatially meaningful way, as in a real scene.
    img = np.full((H, W, 3), 40 * ep, np.uint8)
    x = (3 * t + 5 * ep) % (W - 8)
    img[8:16, x:x + 8] = (255, 200 - 20 * t % 200, 30)
    n_real = N_POINTS - 8 * ep  # episodes differ in how many points are padding
    pc = np.zeros((N_POINTS, 6), np.float32)
    pc[:n_real, :3] = rng.uniform(-0.5, 0.5, (n_real, 3))
    pc[:n_real, 3:] = rng.uniform(0, 1, (n_real, 3))
    mask = np.zeros(N_POINTS, bool)
    mask[:n_real] = True
    return {
        "observation.images.scene": img,
        "observation.pointcloud": pc,
        "observation.pointcloud_mask": mask,
        "observation.state": rng.normal(size=STATE_DIM).astype(np.float32),
        "action": np.array([ep, t, ep * 10 + t], np.float32),
    }


def _write_wav(path: Path, seconds: float, freq: float) -> None:
    import soundfile as sf

    t = np.arange(int(16000 * seconds)) / 16000
    sf.write(path, (0.3 * np.sin(2 * np.pi * freq * t) * 32767).astype(np.int16), 16000, subtype="PCM_16")


def _write_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        s.options = {"crf": "18"}
        for f in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def make_dataset(root: Path, *, with_pointcloud: bool = True, with_sidecar: bool = True) -> Path:
    """Write the tiny dataset at `root` (must not exist) and return it."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from PIL import Image

    features = {
        "observation.images.scene": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": [f"s{i}" for i in range(STATE_DIM)]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": [f"a{i}" for i in range(ACTION_DIM)]},
    }
    if with_pointcloud:
        features["observation.pointcloud"] = {"dtype": "float32", "shape": (N_POINTS, 6), "names": None}
        features["observation.pointcloud_mask"] = {"dtype": "bool", "shape": (N_POINTS,), "names": None}
    ds = LeRobotDataset.create("local/synth", FPS, features, root=root, robot_type="synth", use_videos=True,
                               rgb_encoder=RGBEncoderConfig(vcodec="h264"))
    rng = np.random.default_rng(0)
    clips: dict[int, np.ndarray] = {}
    for ep, (task, length, _) in enumerate(EPISODES):
        frames = [_frame(rng, ep, t) for t in range(length)]
        if not with_pointcloud:
            for f in frames:
                del f["observation.pointcloud"], f["observation.pointcloud_mask"]
        for f in frames:
            ds.add_frame({**f, "task": task})
        ds.save_episode()
        clips[ep] = np.stack([f["observation.images.scene"] for f in frames])
    ds.finalize()
    if not with_sidecar:
        return root

    side = root / "meta" / "any2policy"
    instructions, task_of_ep = {}, {}
    for ep, (task, _, _) in enumerate(EPISODES):
        task_of_ep[ep] = 0 if task == "open the drawer" else 1
    for ti, texts in TEXTS.items():
        d = side / "instructions" / f"{ti:03d}"
        (d / "audio").mkdir(parents=True, exist_ok=True)
        audio, goals, demos = [], [], []
        for k, (voice, split) in enumerate([("en-us", "train"), ("en-gb", "test")]):
            p = d / "audio" / f"0_{voice}.wav"
            _write_wav(p, 0.4 + 0.1 * k + 0.2 * ti, 300 + 200 * ti + 50 * k)
            audio.append({"path": str(p.relative_to(root)), "voice": voice, "text_index": 0, "split": split})
        for ep in [e for e, t in task_of_ep.items() if t == ti]:
            split = EPISODES[ep][2]
            g = d / f"goal_{ep}.png"
            Image.fromarray(clips[ep][-1]).save(g)
            goals.append({"path": str(g.relative_to(root)), "episode_index": ep, "split": split})
            v = d / f"demo_{ep}.mp4"
            _write_mp4(v, clips[ep], FPS)
            demos.append({"path": str(v.relative_to(root)), "episode_index": ep, "fps": FPS, "split": split})
        instructions[str(ti)] = {"name": f"task{ti}", "task": texts[0], "texts": texts, "audio": audio,
                                 "goal_images": goals, "demo_videos": demos,
                                 "text_splits": ["train"] * (len(texts) - 1) + ["test"]}
    (side / "instructions.json").write_text(json.dumps(instructions, indent=2))
    episodes = {str(ep): {"episode_index": ep, "task": task, "split": split, "seed": ep, "success": True}
                for ep, (task, _, split) in enumerate(EPISODES)}
    (side / "episodes.json").write_text(json.dumps(episodes, indent=2))
    return root
