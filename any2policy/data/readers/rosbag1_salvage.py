"""Read a ROS 1 bag without its index: a killed ``rosbag record`` (``.bag.active``), a cut copy.

rosbags needs the index at the end of the file. The data before it is a plain sequence of records
(ROS bag format 2.0): ``header_len u32, header (u32-prefixed "name=value" fields, op = record type),
data_len u32, data``. Chunks (op 0x05) hold connection (0x07) and message (0x02) records, compressed
with none / bz2 / lz4 (the lz4 frame format of roslz4). We walk the records one chunk at a time,
decompress, and hand out every message before the first unreadable byte. A chunk cut by the end of
the file is decoded as far as it goes (uncompressed and lz4 chunks as a stream, bz2 by whole blocks)
and its complete records are kept. Types come from the connections' own message definitions, so
custom messages decode too.
"""

from __future__ import annotations

import bz2
import logging
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

log = logging.getLogger(__name__)

OP_MSG_DATA, OP_BAG_HEADER, OP_INDEX_DATA, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
MAGIC = b"#ROSBAG V2.0\n"


class BagDamage(Exception):
    """Where the readable part of the bag ends (the caller turns it into TruncatedRecording)."""


@dataclass
class Connection:
    id: int
    topic: str
    msgtype: str   # rosbags spelling: pkg/msg/Name
    msgdef: str


def _fields(header: bytes) -> dict[str, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(header):
        (n,) = struct.unpack_from("<I", header, pos)
        pos += 4
        name, _, value = header[pos:pos + n].partition(b"=")
        out[name.decode("latin-1")] = value  # field names are ASCII; changed bytes must not raise here
        pos += n
    return out


def _records(buf: BinaryIO | memoryview, size: int | None = None) -> Iterator[tuple[dict[str, bytes], bytes]]:
    """(header fields, data) per record of a file object, or of an in-memory chunk (memoryview)."""
    if isinstance(buf, memoryview):
        pos = 0
        while pos < len(buf):
            if pos + 4 > len(buf):
                raise BagDamage("chunk ends inside a record header")
            (hl,) = struct.unpack_from("<I", buf, pos)
            header = bytes(buf[pos + 4:pos + 4 + hl])
            pos += 4 + hl
            if pos + 4 > len(buf):
                raise BagDamage("chunk ends inside a record")
            (dl,) = struct.unpack_from("<I", buf, pos)
            data = bytes(buf[pos + 4:pos + 4 + dl])
            if len(data) != dl or len(header) != hl:
                raise BagDamage("chunk ends inside a record")
            pos += 4 + dl
            yield _fields(header), data
        return
    while True:
        at = buf.tell()
        head = buf.read(4)
        if not head:
            return
        if len(head) < 4:
            raise BagDamage(f"file ends inside a record header at byte {at}")
        (hl,) = struct.unpack("<I", head)
        header = buf.read(hl)
        dlen = buf.read(4)
        if len(header) < hl or len(dlen) < 4:
            raise BagDamage(f"file ends inside a record header at byte {at}")
        (dl,) = struct.unpack("<I", dlen)
        data = buf.read(dl)
        if len(data) < dl:
            raise _CutRecord(f"file ends inside the record at byte {at}", _fields(header), data)
        yield _fields(header), data


class _CutRecord(BagDamage):
    """The file ends inside a record: its header fields and the part of its data that is there."""

    def __init__(self, message: str, fields: dict[str, bytes], data: bytes):
        super().__init__(message)
        self.fields, self.data = fields, data


def _cut_chunk_prefix(kind: bytes, data: bytes) -> bytes:
    """What a cut chunk's compressed prefix decodes to (possibly nothing)."""
    try:
        if kind == b"none":
            return data
        if kind == b"lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(data)
        if kind == b"bz2":
            return bz2.BZ2Decompressor().decompress(data)
    except Exception:  # noqa: BLE001  (a prefix that decodes to nothing usable)
        return b""
    return b""


def _complete_records(plain: bytes):
    """The complete records at the start of a cut chunk's decoded prefix."""
    pos = 0
    while pos + 4 <= len(plain):
        (hl,) = struct.unpack_from("<I", plain, pos)
        if pos + 4 + hl + 4 > len(plain):
            return
        (dl,) = struct.unpack_from("<I", plain, pos + 4 + hl)
        if pos + 8 + hl + dl > len(plain):
            return
        yield _fields(plain[pos + 4:pos + 4 + hl]), plain[pos + 8 + hl:pos + 8 + hl + dl]
        pos += 8 + hl + dl


def _decompress(kind: bytes, data: bytes) -> bytes:
    if kind == b"none":
        return data
    if kind == b"bz2":
        return bz2.decompress(data)
    if kind == b"lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise BagDamage(f"unknown chunk compression {kind.decode(errors='replace')!r}")


def _time_ns(value: bytes) -> int:
    sec, nsec = struct.unpack("<II", value)
    return sec * 1_000_000_000 + nsec


def ros2_name(msgtype: str) -> str:
    """``sensor_msgs/Image`` -> ``sensor_msgs/msg/Image`` (the spelling rosbags and our normaliser use)."""
    pkg, _, name = msgtype.partition("/")
    return msgtype if "/msg/" in msgtype or not name else f"{pkg}/msg/{name}"


def iter_bag(path: Path, connections: dict[int, Connection]) -> Iterator[tuple[Connection, int, bytes]]:
    """(connection, log time ns, raw ROS 1 bytes) in file order; fills `connections` as they appear.
    Raises :class:`BagDamage` where the readable part ends; ends quietly at a clean end of file."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise BagDamage("not a ROS bag 2.0 file")
        try:
            for fields, data in _records(f):
                op = (fields.get("op", b"") or b"\x00")[0]
                if op == OP_CHUNK:
                    try:
                        inner = _decompress(fields.get("compression", b"none"), data)
                    except BagDamage:
                        raise
                    except Exception as e:  # noqa: BLE001  (bz2/lz4 raise their own classes on a corrupt chunk)
                        raise BagDamage(f"corrupt chunk ({type(e).__name__}: {e})") from None
                    for ifields, idata in _records(memoryview(inner)):
                        yield from _one(ifields, idata, connections)
                else:
                    yield from _one(fields, data, connections)
        except _CutRecord as cut:
            if cut.fields.get("op", b"\x00")[:1] == bytes([OP_CHUNK]):
                plain = _cut_chunk_prefix(cut.fields.get("compression", b"none"), cut.data)
                for ifields, idata in _complete_records(plain):
                    yield from _one(ifields, idata, connections)
            raise BagDamage(str(cut)) from None


def _one(fields: dict[str, bytes], data: bytes, connections: dict[int, Connection]):
    try:
        yield from _one_record(fields, data, connections)
    except (KeyError, IndexError, struct.error, UnicodeDecodeError) as e:  # a record whose bytes changed
        raise BagDamage(f"a malformed record ({type(e).__name__}: {e})") from None


def _one_record(fields: dict[str, bytes], data: bytes, connections: dict[int, Connection]):
    op = fields.get("op", b"\x00")[:1] or b"\x00"
    op = op[0]
    if op == OP_CONNECTION:
        (cid,) = struct.unpack("<I", fields["conn"])
        if cid not in connections:
            conn_fields = _fields(data)
            connections[cid] = Connection(cid, fields["topic"].decode(), ros2_name(conn_fields["type"].decode()),
                                          conn_fields.get("message_definition", b"").decode())
    elif op == OP_MSG_DATA:
        (cid,) = struct.unpack("<I", fields["conn"])
        conn = connections.get(cid)
        if conn is not None:
            yield conn, _time_ns(fields["time"]), data


class Ros1Types:
    """A type store built from the bag's own message definitions (falls back to Noetic's)."""

    def __init__(self):
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS1_NOETIC)
        self._known: set[str] = set()

    def deserialize(self, conn: Connection, raw: bytes):
        if conn.msgtype not in self._known:
            from rosbags.typesys import get_types_from_msg

            if conn.msgdef:
                try:
                    self.ts.register(get_types_from_msg(conn.msgdef, conn.msgtype))
                except Exception as e:  # noqa: BLE001  (a definition rosbags cannot parse: keep Noetic's)
                    log.debug("%s: own definition of %s not usable (%s); using Noetic's", conn.topic, conn.msgtype, e)
            self._known.add(conn.msgtype)
        return self.ts.deserialize_ros1(raw, conn.msgtype)
