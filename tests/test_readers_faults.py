"""Damaged and awkward input: truncated MCAP, bad Image length, out-of-order log times, laziness."""

from __future__ import annotations

import numpy as np
import pytest
from _synth_recordings import JOINTS, T0, Rosbag2Writer, write_ros1_bag

from any2policy.common.errors import DataError, TruncatedRecording
from any2policy.data.readers import open_recording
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


def _cut_at(tmp_path, data: bytes, keep: float):
    cut = tmp_path / f"cut_{int(keep * 100)}.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    return cut


@pytest.mark.parametrize("keep", [0.1, 0.2, 0.45, 0.7, 0.95])
def test_truncated_mcap_without_summary_is_scanned_at_every_cut(tmp_path, keep):
    """No summary to count from: streams() counts the readable prefix, and messages() yields exactly that."""
    full = tmp_path / "full.mcap"
    _write_many(full)
    cut = _cut_at(tmp_path, full.read_bytes(), keep)
    rec = open_recording(cut)
    assert rec.damaged
    counts = {s.name: s.count for s in rec.streams()}
    assert 0 < counts["/joint_states"] <= N
    got = []
    with pytest.raises(TruncatedRecording):
        for topic, _, m in rec.messages():
            got.append((topic, m))
    js = [m.position[0] for topic, m in got if topic == "/joint_states"]
    assert js == list(range(counts["/joint_states"]))
    assert sum(topic == "/marker" for topic, _ in got) == counts["/marker"]


M = 3000  # ~340 KiB of joint states: one chunk of three compressed blocks (zstd/lz4 blocks are <= 128 KiB)


@pytest.fixture(scope="module")
def one_chunk(tmp_path_factory):
    """{compression: bytes of a file whose every message sits in one chunk}."""
    out = {}
    for comp in ("zstd", "lz4", "none"):
        p = tmp_path_factory.mktemp("one") / f"{comp}.mcap"
        with Ros2McapWriter(p, chunk_size=8 << 20, compression=comp) as w:
            for i in range(M):
                w.joint_state("/joint_states", T0 + i * 10_000_000, JOINTS, [i, 2 * i, 3 * i])
        out[comp] = p.read_bytes()
    return out


def _chunk_span(data: bytes) -> tuple[int, int]:
    """(start, end) byte offsets of the first Chunk record (opcode 0x06): top-level records are opcode u8, length u64, body."""
    import struct

    pos = 8
    while True:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            return pos, pos + 9 + length
        pos += 9 + length


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("frac", [0.5, 0.9])
def test_cut_single_chunk_recovers_complete_records(tmp_path, one_chunk, compression, frac):
    """The file is one chunk, cut inside it: the complete records of its decodable prefix come out."""
    data = one_chunk[compression]
    start, end = _chunk_span(data)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: start + int((end - start) * frac)])
    rec = open_recording(cut)
    n = {s.name: s.count for s in rec.streams()}["/joint_states"]
    # the decoded prefix ends at the last complete compressed block (none for the raw chunk)
    assert (M // 4 if compression != "none" else int(M * frac) - 20) < n < M
    assert "first chunk" in rec.damaged and f"{n} messages recovered" in rec.damaged
    got = []
    with pytest.raises(TruncatedRecording) as e:
        for _, t, m in rec.messages(["/joint_states"]):
            got.append((t, m.position.copy()))
    assert [p[0] for _, p in got] == list(range(n))
    np.testing.assert_array_equal(got[-1][1], [n - 1, 2 * (n - 1), 3 * (n - 1)])
    assert e.value.t_ns == got[-1][0] and "messages recovered" in str(e.value)


def test_cut_single_chunk_with_nothing_decodable_says_so(tmp_path, one_chunk):
    """Cut before zstd's first block is complete: one clear TruncatedRecording, not "topic missing"."""
    data = one_chunk["zstd"]
    start, _ = _chunk_span(data)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: start + 2000])
    rec = open_recording(cut)
    with pytest.raises(TruncatedRecording) as e:
        rec.streams()
    msg = str(e.value)
    assert "cut.mcap" in msg and "first chunk" in msg and "no message survives" in msg and "\n" not in msg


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
    # where (the record the cut ends inside) and why, then what rosbags said
    assert rec.damaged.startswith("damaged at byte ") and "the file ends inside a " in rec.damaged
    assert "rosbags cannot open it" in rec.damaged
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


def test_a_folder_of_recordings_with_a_csv_beside_them_is_not_one_episode(tmp_path):
    """recs/ holding run_01.mcap and labels.csv: the MCAP is the recording (the folder was taken for an
    episode folder, the MCAP never seen, and labels.csv failed as a stream); a CSV without the t_ns
    header does not make a folder an episode either."""
    from _synth_recordings import write_json_mcap

    from any2policy.data.readers.registry import discover_recordings

    recs = tmp_path / "recs"
    recs.mkdir()
    write_json_mcap(recs / "run_01.mcap")
    (recs / "labels.csv").write_text("episode,label\nrun_01,good\n")
    assert discover_recordings(recs) == [recs / "run_01.mcap"]
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "labels.csv").write_text("episode,label\n")
    assert discover_recordings(notes) == []
    episode = tmp_path / "episode"
    episode.mkdir()
    (episode / "joints.csv").write_text("t_ns,j0\n1,0.5\n")
    assert discover_recordings(episode) == [episode]
