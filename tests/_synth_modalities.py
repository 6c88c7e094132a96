"""Tiny LeRobot v3 datasets written through the real lerobot API, for the instruction and card tests.

Frames carry their own identity (episode index and frame index painted as intensities) so a test can
check that an asset really came from the designated episode and frame, through video compression.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CAMERA = "observation.images.scene"
H, W = 32, 48


def frame_pixels(episode: int, frame: int) -> np.ndarray:
    """``[H, W, 3]`` uint8: red = 40 * episode + 20, green = 8 * frame, blue a gradient (for h264)."""
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 40 * episode + 20
    img[..., 1] = min(8 * frame, 255)
    img[..., 2] = np.linspace(0, 200, W, dtype=np.uint8)[None, :]
    return img


def identify(img: np.ndarray) -> tuple[int, int]:
    """Invert :func:`frame_pixels` on a decoded frame: (episode, frame)."""
    red, green = float(img[..., 0].mean()), float(img[..., 1].mean())
    return round((red - 20) / 40), round(green / 8)


def make_dataset(root: Path, episodes: list[tuple[str, int]], fps: int = 10, camera_dtype: str = "video") -> Path:
    """Write a LeRobot dataset at `root`: one episode per (task text, number of frames).

    camera_dtype: "video" (mp4, lerobot's default) or "image" (PNG frames inside the parquet files).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        CAMERA: {"dtype": camera_dtype, "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["j1", "j2"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["j1", "j2"]},
        "instruction.text": {"dtype": "string", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(f"local/{root.name}", fps, features, root=root, robot_type="sawyer",
                               use_videos=camera_dtype == "video")
    for e, (task, n) in enumerate(episodes):
        for k in range(n):
            ds.add_frame({CAMERA: frame_pixels(e, k),
                          "observation.state": np.array([e, k], np.float32),
                          "action": np.array([k, -k], np.float32),
                          "instruction.text": task, "task": task})
        ds.save_episode()
    ds.finalize()
    return root


OUSTER = Path("ouster_os1_mcap") / "ouster_os1_64.mcap"


def read_ouster(real_data: Path) -> dict:
    """The real Ouster OS1-64 recording decoded with mcap_ros1 (independent of the project's readers):
    ``{"clouds": [(t_ns, xyz [M, 3])], "range": [(t_ns, uint8 [64, 2048])], "tf": [dict]}``."""
    from mcap.reader import make_reader
    from mcap_ros1.decoder import DecoderFactory

    out: dict = {"clouds": [], "range": [], "tf": []}
    with open(real_data / OUSTER, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = ["/os1_cloud_node/points", "/img_node/range_image", "/tf_static"]
        for _, channel, message, msg in reader.iter_decoded_messages(topics=topics):
            if channel.topic == "/os1_cloud_node/points":
                off = {fld.name: fld.offset for fld in msg.fields}
                dt = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3,
                               "offsets": [off["x"], off["y"], off["z"]], "itemsize": msg.point_step})
                p = np.frombuffer(msg.data, dtype=dt)
                out["clouds"].append((message.log_time, np.stack([p["x"], p["y"], p["z"]], 1)))
            elif channel.topic == "/img_node/range_image":
                img = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, :msg.width]
                out["range"].append((message.log_time, img.copy()))
            else:
                for tf in msg.transforms:
                    tr, q = tf.transform.translation, tf.transform.rotation
                    out["tf"].append({"parent": tf.header.frame_id, "child": tf.child_frame_id,
                                      "translation": [tr.x, tr.y, tr.z], "rotation_xyzw": [q.x, q.y, q.z, q.w]})
    return out
