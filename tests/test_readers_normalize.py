"""Unit tests of the normaliser's decoders on hand-made bytes (layouts the writers do not produce)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from any2policy.common.errors import DataError
from any2policy.data.messages import DepthMsg
from any2policy.data.readers.normalize import Normalizer, compressed_image, raw_image, stamp_ns, unpack_points

WHERE = {"file": "x.mcap", "topic": "/t", "t_ns": 5}


def test_compressed_depth_32fc1_inverse_quantisation():
    """image_transport's compressedDepth for 32FC1 stores v = A / d + B as 16-bit PNG."""
    depth = np.array([[0.5, 1.0], [2.5, 0.0]], np.float32)
    a = 100.0 * 101.0  # depth_quantization * (depth_quantization + 1)
    b = 1.0 - a / 10.0  # depth_max = 10 m
    v = np.where(depth > 0, a / np.maximum(depth, 1e-6) + b, 0).round().astype(np.uint16)
    header = np.array([0], "<i4").tobytes() + np.array([a, b], "<f4").tobytes()
    png = cv2.imencode(".png", v)[1].tobytes()
    out = compressed_image("32FC1; compressedDepth png", header + png, WHERE)
    assert isinstance(out, DepthMsg)
    np.testing.assert_allclose(out.depth_m, depth, atol=2e-3)


def test_pointcloud_separate_colour_fields_and_vector_field():
    n = 5
    dt = np.dtype({"names": ["x", "y", "z", "r", "g", "b", "normal"],
                   "formats": ["<f8", "<f8", "<f8", "u1", "u1", "u1", ("<f4", (3,))],
                   "offsets": [0, 8, 16, 24, 25, 26, 28], "itemsize": 48})
    rec = np.zeros(n, dt)
    rec["x"] = np.arange(n)
    rec["r"], rec["g"], rec["b"] = 10, 20, 30
    rec["normal"] = [0, 0, 1]
    rec["z"][2] = np.inf  # non-finite points are dropped too
    fields = [("x", 0, np.dtype("f8"), 1), ("y", 8, np.dtype("f8"), 1), ("z", 16, np.dtype("f8"), 1),
              ("r", 24, np.dtype("u1"), 1), ("g", 25, np.dtype("u1"), 1), ("b", 26, np.dtype("u1"), 1),
              ("normal", 28, np.dtype("f4"), 3)]
    pc = unpack_points(rec.tobytes(), fields, 48, 1, n, 0, False, WHERE)
    assert pc.xyz.dtype == np.float32 and pc.xyz[:, 0].tolist() == [0, 1, 3, 4]
    assert pc.rgb.tolist() == [[10, 20, 30]] * 4
    assert pc.fields["normal"].shape == (4, 3)


@pytest.mark.parametrize("order", ["<", ">"])
def test_pointcloud_packed_rgb_in_either_byte_order(order):
    """PCL packs 0x00RRGGBB into a float32 `rgb` field; a big-endian cloud stores its bytes reversed."""
    dt = np.dtype({"names": ["x", "y", "z", "rgb"], "formats": [f"{order}f4"] * 3 + [f"{order}u4"],
                   "offsets": [0, 4, 8, 12], "itemsize": 16})
    rec = np.zeros(2, dt)
    rec["rgb"] = [0xFF0A05, 0x102030]
    fields = [("x", 0, np.dtype("f4"), 1), ("y", 4, np.dtype("f4"), 1), ("z", 8, np.dtype("f4"), 1),
              ("rgb", 12, np.dtype("f4"), 1)]
    pc = unpack_points(rec.tobytes(), fields, 16, 1, 2, 0, order == ">", WHERE)
    assert pc.rgb.tolist() == [[255, 10, 5], [16, 32, 48]]


def test_pointcloud_without_xyz_is_data_error():
    with pytest.raises(DataError, match="no 'z' field"):
        unpack_points(b"\x00" * 8, [("x", 0, np.dtype("f4"), 1), ("y", 4, np.dtype("f4"), 1)], 8, 1, 1, 8, False, WHERE)


def test_raw_image_big_endian_mono16_and_short_step():
    px = np.array([[1, 256], [513, 65535]], np.uint16)
    img = raw_image(2, 2, "mono16", 4, px.astype(">u2").tobytes(), True, WHERE)
    np.testing.assert_array_equal(img.pixels, px)
    with pytest.raises(DataError, match="needs step >= 6"):
        raw_image(2, 2, "rgb8", 4, b"\x00" * 8, False, WHERE)


def test_stamps_in_every_spelling():
    class Ros1:
        secs, nsecs = 3, 7
    assert stamp_ns({"sec": 1, "nanosec": 2}) == 1_000_000_002
    assert stamp_ns(Ros1()) == 3_000_000_007
    assert stamp_ns({"seconds": 4, "nanos": 5}) == 4_000_000_005
    assert stamp_ns({"sec": 6, "nsec": 0}) == 6_000_000_000
    assert stamp_ns({"sec": 0, "nsec": 0}) is None  # a zero stamp means "no stamp"


def test_unknown_type_and_malformed_message():
    n = Normalizer("x.mcap")
    (m,) = n.convert("/t", "my_pkg/msg/Thing", object(), 1)
    assert m.type_name == "my_pkg/msg/Thing"
    with pytest.raises(DataError, match="x.mcap: /t .*malformed sensor_msgs/msg/JointState"):
        n.convert("/t", "sensor_msgs/msg/JointState", {"header": {}}, 1)


def test_reorder_buffer_sorts_within_its_window_and_counts_the_rest():
    from any2policy.data.readers.ordering import ReorderConfig, reorder

    near = [3, 1, 2, 6, 4, 5, 9, 7, 8]  # disorder of 2 < window of 3
    assert [t for t, _ in reorder(((t, 0, t) for t in near), ReorderConfig(max_items=3))] == sorted(near)
    far = [10, 11, 12, 13, 1]  # 1 arrives 4 messages late: past a window of 2, passed on and counted
    out = [t for t, _ in reorder(((t, 0, t) for t in far), ReorderConfig(max_items=2))]
    assert sorted(out) == sorted(far) and out != sorted(far)
    # the byte bound releases early too: 3 payloads of 10 bytes with max_bytes 15 hold at most one back
    assert [t for t, _ in reorder(((t, 10, t) for t in [2, 1, 3]), ReorderConfig(max_items=99, max_bytes=15))] == [1, 2, 3]
