"""Damaged and awkward input: truncated MCAP, bad Image length, out-of-order log times, laziness."""

from __future__ import annotations

import numpy as np
import pytest
from _synth_recordings import JOINTS, T0, Rosbag2Writer, write_ros1_bag

from any2policy.common.errors import DataError, TruncatedRecording
from any2policy.data.readers.base import open_recording
from any2policy.data.writers.ros2_mcap import Ros2McapWriter

N = 300


def _write_many(path, order=None, chunk_size=4096):
    """N joint states 10 ms apart (written in `order`), small chunks so a cut lands mid-file."""
    order = range(N) if order is None else order
    with Ros2McapWriter(path, chunk_size=chunk_size) as w:
        w.metadata("episode", {"task": "t"})
        for i in order:
            w.joint_state("/joint_states", T0 + i * 10_000_000, JOINTS, [i, 2 * i, 3 * i])
            if i % 10 == 0:
                w.string("/marker", T0 + i * 10_000_000 + 1, f"m{i}")


@pytest.mark.parametrize("keep", [0.3, 0.7])
def test_truncated_mcap_salvages_prefix_then_raises(tmp_path, keep):
    full = tmp_path / "full.mcap"
    _write_many(full)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    rec = open_recording(cut)
    assert rec.damaged  # no footer
    streams = {s.name: s for s in rec.streams()}  # by a scan of the readable part
    n_js = streams["/joint_states"].count
    assert 0 < n_js < N
    got = []
    with pytest.raises(TruncatedRecording) as e:
        for item in rec.messages(["/joint_states"]):
            got.append(item)  # noqa: PERF402  (collect until the generator raises)
    assert len(got) == n_js
    pos = [m.position[0] for _, _, m in got]
    assert pos == list(range(n_js))  # the prefix, in order, nothing invented
    assert e.value.t_ns == got[-1][1] and e.value.file == str(cut)
    assert "cut.mcap" in str(e.value) and "damaged" in str(e.value)
    assert rec.metadata() == {"episode": {"task": "t"}}  # written before the cut, so salvaged too
    # the intact file raises nothing
    assert len(list(open_recording(full).messages(["/joint_states"]))) == N


def test_out_of_order_log_times_come_out_sorted(tmp_path):
    rng = np.random.default_rng(0)
    order = np.arange(N)
    for start in range(0, N, 20):  # locally shuffled, as a writer with several threads produces
        rng.shuffle(order[start:start + 20])
    p = tmp_path / "shuffled.mcap"
    _write_many(p, order=order.tolist())
    times = [t for _, t, _ in open_recording(p).messages()]
    assert times == sorted(times) and len(times) == N + N // 10
    # the same file without its footer is read linearly, through the bounded reorder buffer
    cut = tmp_path / "shuffled_cut.mcap"
    cut.write_bytes(p.read_bytes()[:-200])
    got = []
    with pytest.raises(TruncatedRecording):
        for _, t, m in open_recording(cut).messages(["/joint_states"]):
            got.append(t)
    assert got == sorted(got) and len(got) == N


def test_bad_image_length_names_file_topic_time(tmp_path):
    p = tmp_path / "bad.mcap"
    with Ros2McapWriter(p) as w:
        w.image("/cam", T0, np.zeros((6, 8, 3), np.uint8))
        Image = w.typestore.types["sensor_msgs/msg/Image"]
        bad = Image(header=w.header(T0 + 500_000_000), height=6, width=8, encoding="rgb8", is_bigendian=0, step=24,
                    data=np.zeros(100, np.uint8))
        w.write("/cam", T0 + 500_000_000, bad)
    rec = open_recording(p)
    it = rec.messages(["/cam"])
    assert next(it)[2].pixels.shape == (6, 8, 3)
    with pytest.raises(DataError) as e:
        next(it)
    msg = str(e.value)
    assert "bad.mcap" in msg and "/cam @ 1700000000.500000000 s" in msg and "100 bytes" in msg and "\n" not in msg


def test_unsupported_image_encoding_is_data_error(tmp_path):
    p = tmp_path / "yuv.mcap"
    with Ros2McapWriter(p) as w:
        w.image("/cam", T0, np.zeros((4, 4, 2), np.uint8), encoding="yuv422")
    with pytest.raises(DataError, match="unsupported image encoding 'yuv422'"):
        list(open_recording(p).messages())


def test_messages_is_lazy(tmp_path):
    """The first message arrives after reading a small part of a large file (one chunk, not the file)."""
    p = tmp_path / "big.mcap"
    rng = np.random.default_rng(0)
    with Ros2McapWriter(p, chunk_size=256 << 10) as w:
        for i in range(60):
            w.image("/cam", T0 + i * 33_000_000, rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    size = p.stat().st_size
    assert size > 3_000_000

    def rchar():
        return int(dict(line.split(": ") for line in open("/proc/self/io").read().splitlines())["rchar"])

    rec = open_recording(p)
    rec.streams()
    before = rchar()
    it = rec.messages(["/cam"])
    first = next(it)
    read = rchar() - before
    assert first[2].pixels.shape == (120, 160, 3)
    assert read < size / 4, (read, size)
    it.close()


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_truncated_ros1_bag_salvages_prefix(tmp_path, compression):
    """rosbags cannot open a bag without its index: it is read linearly, the prefix comes out, then
    TruncatedRecording."""
    p = tmp_path / "run.bag"
    truth = write_ros1_bag(p, compression, n=400, chunk_bytes=4096)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(p.read_bytes()[: int(p.stat().st_size * 0.5)])
    rec = open_recording(cut)
    assert rec.damaged and "cannot open bag" in rec.damaged
    s = {x.name: x for x in rec.streams()}
    n = s["/joint_states"].count
    assert 0 < n < 400 and s["/joint_states"].type_name == "sensor_msgs/msg/JointState"
    got = []
    with pytest.raises(TruncatedRecording) as e:
        for item in rec.messages():
            got.append(item)  # noqa: PERF402  (collect until the generator raises)
    ts = [t for _, t, _ in got]
    assert ts == sorted(ts) and e.value.t_ns == ts[-1] and "cut.bag" in str(e.value)
    pos = np.stack([m.position for topic, _, m in got if topic == "/joint_states"])
    assert len(pos) == n
    np.testing.assert_allclose(pos, truth["positions"][:n])
    info = next(m for topic, _, m in got if topic == "/camera/camera_info")
    assert info.K[0, 0] == 50.0  # decoded with the bag's own (ROS 1) definitions
    assert next(m for topic, _, m in got if topic == "/instruction").text == "pick the cube"


def test_garbage_bag_is_one_clear_line(tmp_path):
    p = tmp_path / "junk.bag"
    p.write_bytes(b"#ROSBAG V2.0\n" + b"\xff" * 64)
    rec = open_recording(p)
    with pytest.raises(DataError) as e:
        list(rec.messages())
    assert "junk.bag" in str(e.value) and "\n" not in str(e.value)


def test_ros2idl_schema_decodes_standard_types(tmp_path):
    """mcap_ros2 reads only `ros2msg` schemas; CDR with an IDL schema falls back to rosbags' type store."""
    from mcap.writer import Writer

    from any2policy.data.writers.ros2_mcap import ros2_typestore

    ts = ros2_typestore()
    msg = ts.types["std_msgs/msg/String"](data="from an idl schema")
    p = tmp_path / "idl.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("std_msgs/msg/String", "ros2idl", b"module std_msgs { module msg { struct String { string data; }; }; };")
        cid = w.register_channel("/s", "cdr", sid)
        w.add_message(cid, log_time=T0, data=bytes(ts.serialize_cdr(msg, "std_msgs/msg/String")), publish_time=T0)
        w.finish()
    ((topic, t, m),) = list(open_recording(p).messages(["/s"]))
    assert (topic, t, m.text) == ("/s", T0, "from an idl schema")


def test_mcap_without_statistics_counts_from_message_indexes(tmp_path):
    """The statistics record is optional in MCAP: counts then come from the message indexes."""
    from mcap.writer import Writer

    from any2policy.data.writers.ros2_mcap import ros2_typestore

    ts = ros2_typestore()
    text, _ = ts.generate_msgdef("std_msgs/msg/String", ros_version=2)
    p = tmp_path / "nostats.mcap"
    with open(p, "wb") as f:
        w = Writer(f, chunk_size=64, use_statistics=False)
        w.start(profile="ros2", library="test")
        cid = w.register_channel("/s", "cdr", w.register_schema("std_msgs/msg/String", "ros2msg", text.encode()))
        for i in range(7):
            data = bytes(ts.serialize_cdr(ts.types["std_msgs/msg/String"](data=f"m{i}"), "std_msgs/msg/String"))
            w.add_message(cid, log_time=T0 + i * 1000, data=data, publish_time=T0)
        w.finish()
    from mcap.reader import make_reader

    with open(p, "rb") as f:
        assert make_reader(f).get_summary().statistics is None
    rec = open_recording(p)
    assert rec.damaged is None
    (s,) = rec.streams()
    assert (s.count, s.start_ns, s.end_ns) == (7, T0, T0 + 6000)
    assert [m.text for _, _, m in rec.messages()] == [f"m{i}" for i in range(7)]


def test_cut_ros2_bag_on_mcap_storage_is_salvaged(tmp_path):
    """rosbags cannot open a ROS 2 bag whose .mcap has no footer; the MCAP reader salvages it."""
    bag = tmp_path / "bag"
    rng = np.random.default_rng(0)
    with Rosbag2Writer(bag, "mcap") as w:  # rosbags writes 1 MiB chunks: 120 x 30 kB images = 4 chunks
        for i in range(120):
            w.image("/cam", T0 + i * 33_000_000, rng.integers(0, 256, (100, 100, 3), dtype=np.uint8), frame_id=str(i))
    (storage,) = bag.glob("*.mcap")
    storage.write_bytes(storage.read_bytes()[: int(storage.stat().st_size * 0.6)])
    rec = open_recording(bag)
    assert rec.damaged
    got = []
    with pytest.raises(TruncatedRecording):
        for _, _, m in rec.messages(["/cam"]):
            got.append(int(m.frame_id))
    assert 0 < len(got) < 120 and got == list(range(len(got)))
