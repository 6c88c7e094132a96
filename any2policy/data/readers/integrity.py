"""Find where a recording is damaged: one pass over its bytes, checking structure, CRCs and indexes.

    damage = check_recording("run_01.mcap")     # None for an intact file
    print(damage.text())  # damaged at byte 9904 of 107330: chunk fails its CRC (...); ...

Readers read a file through its index and notice damage only where they happen to read; a summary
that is intact says nothing about the chunks it points to. This pass reads every record and nothing is
decoded (no CDR / ROS 1 / protobuf): what it checks, per format:

* **MCAP**: the magic at both ends; every record fits the file and has a known opcode; each chunk
  decompresses to its declared size and matches its CRC; the records inside a chunk parse, each
  message belongs to a channel declared before it and lies inside its chunk's time range; each
  message index points at a message of that channel and time; attachments match their CRC; the data
  section matches ``DataEnd.data_section_crc``; the summary's chunk indexes point at those chunks,
  its statistics count the messages found, and it matches ``Footer.summary_crc``.
* **ROS 1 bag** (format 2.0): the bag header's index position; every record fits; each chunk
  decompresses (none / bz2 / lz4) to its declared size and its records parse, each message on a
  connection declared before it; each index record points at a message of that connection and time;
  the index section's chunk infos point at those chunks with their counts and time ranges.

The first problem found is returned as a :class:`Damage`: its byte offset, the reason, the last intact
message before it (topic, log time) and, where known, the damaged chunk's time range and topics.
CRC fields written as 0 (CRCs disabled by the writer) are not checked.
"""

from __future__ import annotations

import bz2
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from any2policy.common.errors import TruncatedRecording, format_time_ns

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROSBAG1_MAGIC = b"#ROSBAG V2.0\n"
_MCAP_OPCODES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message",
                 0x06: "Chunk", 0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment",
                 0x0A: "AttachmentIndex", 0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex",
                 0x0E: "SummaryOffset", 0x0F: "DataEnd"}


@dataclass
class Damage:
    """Where and why a recording is damaged."""

    file: str
    offset: int | None            # first damaged byte (None: somewhere in a CRC'd region that parsed)
    size: int                     # file size in bytes
    reason: str                   # what is wrong there
    last_topic: str | None = None  # the last intact message before the damage (file order)
    last_t_ns: int | None = None   # ... and the latest log time among the intact messages
    intact_messages: int = 0
    span_ns: tuple[int, int] | None = None  # the damaged chunk's message time range, when known
    topics: list[str] = field(default_factory=list)  # topics in the damaged chunk, when known
    data_intact: bool = False      # every message record is intact: the damage is in an index/summary

    def where(self) -> str:
        return (f"damaged at byte {self.offset} of {self.size}" if self.offset is not None
                else f"damaged (somewhere in its first {self.size} bytes)")

    def text(self) -> str:
        """One line without the file name: ``damaged at byte N of S: reason; context``."""
        parts = [f"{self.where()}: {self.reason}"]
        if self.span_ns is not None or self.topics:
            what = "the damaged chunk holds"
            if self.span_ns is not None:
                a, b = self.span_ns
                what += f" messages of {format_time_ns(a)} to {format_time_ns(b)}"
            if self.topics:
                what += f" on {', '.join(self.topics[:6])}" + (" ..." if len(self.topics) > 6 else "")
            parts.append(what)
        if self.data_intact:
            parts.append(f"every message record ({self.intact_messages}) is intact")
        elif self.last_t_ns is not None:
            parts.append(f"{self.intact_messages} messages before it are intact, the last at "
                         f"{format_time_ns(self.last_t_ns)}" + (f" on {self.last_topic}" if self.last_topic else ""))
        else:
            parts.append("no message before it is intact")
        return "; ".join(parts)

    def error(self, suffix: str = "") -> TruncatedRecording:
        return TruncatedRecording(self.text() + suffix, file=self.file, t_ns=self.last_t_ns, offset=self.offset)


class _Bad(Exception):
    """A problem at a byte offset (raised inside the walkers, turned into a Damage)."""

    def __init__(self, offset: int | None, reason: str, *, span=None, topics=None, data_intact=False):
        super().__init__(reason)
        self.offset, self.reason, self.span, self.topics, self.data_intact = offset, reason, span, topics, data_intact


class _Cursor:
    """Bounds-checked little-endian reads over one record body; `base` is its offset in the file."""

    def __init__(self, buf: bytes | memoryview, base: int, what: str):
        self.buf, self.pos, self.base, self.what = buf, 0, base, what

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.buf):
            raise _Bad(self.base + self.pos, f"the {self.what} record ends inside a field (needs {n} bytes, "
                                             f"{len(self.buf) - self.pos} left)")
        out = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return out

    def u(self, fmt: str) -> int:
        size = struct.calcsize("<" + fmt)
        return struct.unpack("<" + fmt, self.take(size))[0]

    def string(self) -> str:
        raw = self.take(self.u("I"))
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise _Bad(self.base + self.pos - len(raw), f"a {self.what} string is not UTF-8") from None

    def rest(self) -> bytes:
        return self.take(len(self.buf) - self.pos)


def check_recording(path: str | Path) -> Damage | None:
    """The first damage in `path` (an MCAP file, a ROS 1 bag or a ROS 2 bag folder on mcap storage), or
    None when every check passes (and for formats without byte-level structure to check)."""
    path = Path(path)
    if path.is_dir():
        for storage in sorted(path.glob("*.mcap")):
            d = check_mcap(storage)
            if d is not None:
                return d
        return None
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(MCAP_MAGIC):
        return check_mcap(path)
    if head.startswith(ROSBAG1_MAGIC):
        return check_bag(path)
    return None


# ---------------------------------------------------------------------------------------------
# MCAP
# ---------------------------------------------------------------------------------------------
class _McapState:
    def __init__(self):
        self.channels: dict[int, str] = {}        # channel id -> topic
        self.chunks: dict[int, tuple[int, int, int, int]] = {}  # offset -> (record length, start, end, n msgs)
        self.last_chunk: dict[int, tuple[int, int]] | None = None  # offset in chunk -> (channel, log time)
        self.last_chunk_offset: int | None = None
        self.messages = 0
        self.per_channel: dict[int, int] = {}
        self.last_topic: str | None = None
        self.last_t: int | None = None

    def message(self, channel: int, t: int) -> None:
        self.messages += 1
        self.per_channel[channel] = self.per_channel.get(channel, 0) + 1
        self.last_topic = self.channels.get(channel)
        self.last_t = t if self.last_t is None else max(self.last_t, t)


def check_mcap(path: str | Path) -> Damage | None:
    """The first damage in an MCAP file (module docstring), or None."""
    return _first_damage(Path(path), _walk_mcap)


def _first_damage(path: Path, walk) -> Damage | None:
    """Run `walk(path, size, state)` over the whole file; its first :class:`_Bad` (or any other failure) as
    the file's Damage, with the last good topic, time and message count the walk had reached."""
    size = path.stat().st_size
    st = _McapState()  # for a bag the same bookkeeping: connections as channels
    try:
        walk(path, size, st)
    except _Bad as e:
        return Damage(str(path), e.offset, size, e.reason, st.last_topic, st.last_t, st.messages,
                      e.span, list(e.topics or []), e.data_intact)
    except Exception as e:  # noqa: BLE001  (a structure no check above foresaw: still damage, never a traceback)
        return Damage(str(path), None, size, f"could not be read to the end ({type(e).__name__}: {e})",
                      st.last_topic, st.last_t, st.messages)
    return None


def _walk_mcap(path: Path, size: int, st: _McapState) -> None:
    with open(path, "rb") as f:
        magic = f.read(8)
        if magic != MCAP_MAGIC:
            raise _Bad(0, "no MCAP magic at the start")
        data_crc = zlib.crc32(magic)
        pos = 8
        while True:
            head = f.read(9)
            if not head:
                raise _Bad(pos, "the file ends before its DataEnd record, summary and footer: the recording "
                                "was not closed (a killed recorder) or the copy is cut short")
            if len(head) < 9:
                raise _Bad(pos, f"the file ends inside a record header ({len(head)} of 9 bytes): cut short")
            opcode, length = struct.unpack("<BQ", head)
            name = _MCAP_OPCODES.get(opcode)
            if name is None and opcode < 0x80:
                raise _Bad(pos, f"unknown record opcode 0x{opcode:02x}: this is no record boundary (bytes before "
                                "it changed or are missing)")
            if pos + 9 + length > size:
                raise _Bad(pos, f"the file ends inside a {name or 'private'} record: it needs {length} bytes, "
                                f"the file has {size - pos - 9} after its header (cut short, or its length changed)")
            body = f.read(length)
            if opcode == 0x0F:  # DataEnd
                (stored,) = struct.unpack_from("<I", body.ljust(4, b"\0"))
                if stored and stored != data_crc:
                    raise _Bad(None, f"the data section (bytes 0 to {pos}) does not match its CRC (stored 0x{stored:08x}, "
                                     f"computed 0x{data_crc:08x}): a byte changed outside every chunk's own CRC",
                               data_intact=True)
                _walk_mcap_summary(f, pos + 9 + length, size, st)
                return
            data_crc = zlib.crc32(body, zlib.crc32(head, data_crc))
            _mcap_record(opcode, name, body, pos, st, inside_chunk=False)
            pos += 9 + length


def _mcap_record(opcode: int, name: str | None, body: bytes | memoryview, pos: int, st: _McapState,
                 inside_chunk: bool, chunk_span=None, chunk_offset: int | None = None) -> None:
    """Check one record at file offset `pos` (body starts at pos + 9)."""
    c = _Cursor(body, pos + 9, name or "private")
    if opcode == 0x03:  # Schema
        c.u("H"), c.string(), c.string(), c.take(c.u("I"))
    elif opcode == 0x04:  # Channel
        cid, _schema = c.u("H"), c.u("H")
        topic = c.string()
        c.string()
        c.take(c.u("I"))
        st.channels[cid] = topic
    elif opcode == 0x05:  # Message
        cid, _seq, log_t = c.u("H"), c.u("I"), c.u("Q")
        c.u("Q")
        if cid not in st.channels:
            raise _Bad(pos, f"a message of channel id {cid}, which no channel record declares (a changed byte)",
                       span=chunk_span)
        if chunk_span is not None and not chunk_span[0] <= log_t <= chunk_span[1]:
            raise _Bad(pos, f"a message on {st.channels[cid]} logged at {format_time_ns(log_t)}, outside its chunk's "
                            f"range (a changed byte)", span=chunk_span, topics=[st.channels[cid]])
        if inside_chunk:
            st.last_chunk[pos - chunk_offset] = (cid, log_t)
        st.message(cid, log_t)
    elif opcode == 0x06:  # Chunk
        if inside_chunk:
            raise _Bad(pos, "a chunk inside a chunk (a changed byte)")
        _mcap_chunk(c, pos, len(body), st)
    elif opcode == 0x07:  # MessageIndex
        cid = c.u("H")
        entries = c.take(c.u("I"))
        if len(entries) % 16:
            raise _Bad(pos, "a message index of a length that is no whole number of entries")
        known = st.last_chunk or {}
        for k in range(0, len(entries), 16):
            t, off = struct.unpack_from("<QQ", entries, k)
            if known.get(off) != (cid, t):
                topic = st.channels.get(cid, f"channel id {cid}")
                raise _Bad(pos, f"the message index of {topic} names a message at {format_time_ns(t)}, offset {off} "
                                f"of the chunk at byte {st.last_chunk_offset}, which holds no such message",
                           data_intact=True)
    elif opcode == 0x09:  # Attachment
        c.u("Q"), c.u("Q"), c.string(), c.string()
        data = c.take(c.u("Q"))
        stored = c.u("I")
        if stored:
            pre = bytes(body[:c.pos - 4])
            if zlib.crc32(pre) != stored:
                raise _Bad(pos, f"an attachment ({len(data)} bytes) does not match its CRC")
    elif opcode == 0x0C:  # Metadata
        c.string()
        c.take(c.u("I"))


def _mcap_chunk(c: _Cursor, pos: int, length: int, st: _McapState) -> None:
    start, end, usize, crc = c.u("Q"), c.u("Q"), c.u("Q"), c.u("I")
    compression = c.string()
    data = c.take(c.u("Q"))
    span = (start, end)
    if start > end:
        raise _Bad(pos, "a chunk whose start time is after its end time (a changed byte)", span=None)
    try:
        if compression == "zstd":
            import zstandard

            plain = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        elif compression == "lz4":
            import lz4.frame

            plain = lz4.frame.decompress(data)
        elif compression == "":
            plain = data
        else:
            raise _Bad(pos, f"a chunk compressed with {compression!r}, which no MCAP reader knows (a changed byte?)",
                       span=span)
    except _Bad:
        raise
    except Exception as e:  # noqa: BLE001  (zstd / lz4 raise their own classes on corrupt data)
        raise _Bad(pos, f"a {compression} chunk does not decompress ({type(e).__name__}: {e})", span=span) from None
    if len(plain) != usize:
        raise _Bad(pos, f"a chunk decompresses to {len(plain)} bytes, not the {usize} it declares", span=span)
    if crc and zlib.crc32(plain) != crc:
        raise _Bad(pos, f"a chunk does not match its CRC (stored 0x{crc:08x}, computed 0x{zlib.crc32(plain):08x}): "
                        "its bytes changed after it was written", span=span)
    st.last_chunk, st.last_chunk_offset = {}, pos
    n_before = st.messages
    view = memoryview(plain)
    k = 0
    while k < len(plain):
        if k + 9 > len(plain):
            raise _Bad(pos, "a chunk's records end inside a record header", span=span)
        opcode, rlen = struct.unpack_from("<BQ", plain, k)
        name = _MCAP_OPCODES.get(opcode)
        if opcode not in (0x03, 0x04, 0x05) and opcode < 0x80:
            raise _Bad(pos, f"a chunk holds a record of opcode 0x{opcode:02x} ({name or 'unknown'}), which chunks "
                            "never hold", span=span)
        if k + 9 + rlen > len(plain):
            raise _Bad(pos, "a chunk's last record is longer than the chunk", span=span)
        # inner offsets are relative to the chunk's records: report them at the chunk's file offset
        try:
            _mcap_record(opcode, name, view[k + 9:k + 9 + rlen], pos, st, inside_chunk=True, chunk_span=span,
                         chunk_offset=pos - k)
        except _Bad as e:
            raise _Bad(pos, f"inside the chunk: {e.reason}", span=span, topics=e.topics) from None
        k += 9 + rlen
    st.chunks[pos] = (9 + length, start, end, st.messages - n_before)


def _walk_mcap_summary(f, pos: int, size: int, st: _McapState) -> None:
    """From after DataEnd: summary records, then the footer (checked against what the data section held)."""
    summary_start = pos
    blob = f.read()
    k = 0
    while True:
        if k + 9 > len(blob):
            raise _Bad(pos + k, "the file ends inside the summary, before its footer (cut short)")
        opcode, length = struct.unpack_from("<BQ", blob, k)
        name = _MCAP_OPCODES.get(opcode)
        if name is None and opcode < 0x80:
            raise _Bad(pos + k, f"unknown record opcode 0x{opcode:02x} in the summary (a changed byte)", data_intact=True)
        if k + 9 + length > len(blob):
            raise _Bad(pos + k, f"the file ends inside the summary's {name or 'private'} record (cut short)")
        body = blob[k + 9:k + 9 + length]
        c = _Cursor(body, pos + k + 9, name or "private")
        at = pos + k
        if opcode == 0x02:  # Footer
            s_start, s_off, stored = c.u("Q"), c.u("Q"), c.u("I")
            if stored:
                summary = blob[:k] if s_start else b""
                crc = zlib.crc32(struct.pack("<BQQQ", 0x02, 20, s_start, s_off), zlib.crc32(summary))
                if crc != stored:
                    raise _Bad(None, f"the summary (bytes {summary_start} to {at}) does not match the footer's CRC "
                                     f"(stored 0x{stored:08x}, computed 0x{crc:08x})", data_intact=True)
            tail = blob[k + 9 + length:]
            if tail != MCAP_MAGIC:
                raise _Bad(at + 9 + length, "the file does not end with the MCAP magic after its footer"
                           + (" (cut short)" if len(tail) < 8 else " (bytes changed or appended)"), data_intact=True)
            return
        if opcode == 0x08:  # ChunkIndex
            start, end, off, clen = c.u("Q"), c.u("Q"), c.u("Q"), c.u("Q")
            entries = c.take(c.u("I"))
            chans = [struct.unpack_from("<H", entries, j)[0] for j in range(0, len(entries) - 9, 10)]
            topics = sorted({st.channels.get(ch, f"channel id {ch}") for ch in chans})
            seen = st.chunks.get(off)
            if seen is None:
                raise _Bad(at, f"the summary's chunk index points at byte {off}, where the data section has no chunk",
                           span=(start, end), topics=topics, data_intact=True)
            if (seen[0], seen[1], seen[2]) != (clen, start, end):
                raise _Bad(at, f"the summary's chunk index of the chunk at byte {off} disagrees with it (length "
                                f"{clen} vs {seen[0]}, times {start}-{end} vs {seen[1]}-{seen[2]})",
                           span=(start, end), topics=topics, data_intact=True)
        elif opcode == 0x0B:  # Statistics
            n = c.u("Q")
            if n != st.messages:
                raise _Bad(at, f"the summary's statistics count {n} messages, the data section holds {st.messages}",
                           data_intact=True)
        k += 9 + length


# ---------------------------------------------------------------------------------------------
# ROS 1 bags
# ---------------------------------------------------------------------------------------------
def _fields(header: bytes, at: int) -> dict[str, bytes]:
    out, pos = {}, 0
    while pos < len(header):
        if pos + 4 > len(header):
            raise _Bad(at, "a record header ends inside a field length")
        (n,) = struct.unpack_from("<I", header, pos)
        pos += 4
        if pos + n > len(header):
            raise _Bad(at, "a record header field is longer than the header (a changed byte)")
        name, sep, value = header[pos:pos + n].partition(b"=")
        if not sep:
            raise _Bad(at, "a record header field has no '=' (a changed byte)")
        out[name.decode("latin-1")] = value
        pos += n
    return out


def _bag_time(v: bytes) -> int:
    sec, nsec = struct.unpack("<II", v)
    return sec * 1_000_000_000 + nsec


def _u32(fields: dict, key: str, at: int, what: str) -> int:
    v = fields.get(key)
    if v is None or len(v) != 4:
        raise _Bad(at, f"a {what} record without a valid {key!r} field")
    return struct.unpack("<I", v)[0]


def check_bag(path: str | Path) -> Damage | None:
    """The first damage in a ROS 1 bag (format 2.0; module docstring), or None."""
    return _first_damage(Path(path), _walk_bag)


_BAG_OPS = {0x02: "message", 0x03: "bag header", 0x04: "index", 0x05: "chunk", 0x06: "chunk info", 0x07: "connection"}


def _bag_records(buf, base: int, end: int, where: str):
    """(offset, op, fields, data) of the records in buf[0:end] (offsets + base = file offsets)."""
    pos = 0
    while pos < end:
        at = base + pos
        if pos + 4 > end:
            raise _Bad(at, f"{where} ends inside a record header (cut short)")
        (hl,) = struct.unpack_from("<I", buf, pos)
        if pos + 4 + hl + 4 > end:
            raise _Bad(at, f"{where} ends inside a record (its header claims {hl} bytes; cut short or a changed byte)")
        fields = _fields(bytes(buf[pos + 4:pos + 4 + hl]), at)
        (dl,) = struct.unpack_from("<I", buf, pos + 4 + hl)
        data_at = pos + 8 + hl
        if data_at + dl > end:
            op = fields.get("op", b"")
            kind = _BAG_OPS.get(op[0], "") if len(op) == 1 else ""
            if kind == "chunk" and where == "the file":
                raise _Bad(at, f"the file ends inside a chunk (its data needs {dl} bytes, {end - data_at} are there: "
                               "cut short); the complete records of its readable part can still be read")
            raise _Bad(at, f"{where} ends inside a {kind or 'record'}'s data (it claims {dl} bytes, {end - data_at} "
                           "left: cut short or a changed byte)")
        op = fields.get("op", b"")
        if len(op) != 1 or op[0] not in _BAG_OPS:
            raise _Bad(at, f"a record of unknown op {op!r} (no record boundary: a changed byte)")
        yield at, op[0], fields, buf[data_at:data_at + dl], pos
        pos = data_at + dl


def _walk_bag(path: Path, size: int, st: _McapState) -> None:
    data = path.read_bytes()
    if not data.startswith(ROSBAG1_MAGIC):
        raise _Bad(0, "no '#ROSBAG V2.0' magic at the start")
    base = len(ROSBAG1_MAGIC)
    view = memoryview(data)[base:]
    index_pos = None
    chunk_msgs: dict[int, dict[int, tuple[int, int]]] = {}  # chunk offset -> {offset in chunk: (conn, t)}
    chunk_info: dict[int, tuple[int, int, dict[int, int]]] = {}  # chunk offset -> (start, end, conn counts)
    last_chunk = None
    expect_end = len(view)
    for at, op, fields, body, _ in _bag_records(view, base, len(view), "the file"):
        if op == 0x03:
            ip = fields.get("index_pos")
            if ip is None or len(ip) != 8:
                raise _Bad(at, "the bag header has no valid index_pos")
            index_pos = struct.unpack("<Q", ip)[0]
            header_counts = (_u32(fields, "conn_count", at, "bag header"), _u32(fields, "chunk_count", at, "bag header"))
            if index_pos == 0 or index_pos > size:
                expect_end = None  # no index to reach: reported after the records
            else:
                expect_end = index_pos - base
                if index_pos < at:
                    raise _Bad(at, f"the bag header's index position {index_pos} lies before the header")
        elif index_pos is None:
            raise _Bad(at, "a record before the bag header")
        elif expect_end is not None and at - base >= expect_end:
            break  # the index section: checked below
        elif op == 0x05:
            comp = fields.get("compression", b"none")
            usize = _u32(fields, "size", at, "chunk")
            try:
                if comp == b"none":
                    plain = bytes(body)
                elif comp == b"bz2":
                    plain = bz2.decompress(bytes(body))
                elif comp == b"lz4":
                    import lz4.frame

                    plain = lz4.frame.decompress(bytes(body))
                else:
                    raise _Bad(at, f"a chunk with unknown compression {comp.decode('latin-1')!r}")
            except _Bad:
                raise
            except Exception as e:  # noqa: BLE001  (bz2 / lz4 raise their own classes)
                raise _Bad(at, f"a {comp.decode('latin-1')} chunk does not decompress ({type(e).__name__}: {e})") \
                    from None
            if len(plain) != usize:
                raise _Bad(at, f"a chunk decompresses to {len(plain)} bytes, not the {usize} it declares")
            msgs: dict[int, tuple[int, int]] = {}
            for _, iop, ifields, idata, ipos in _bag_records(memoryview(plain), at, len(plain), "a chunk"):
                _bag_inner(iop, ifields, idata, at, st, msgs, ipos)
            chunk_msgs[at] = msgs
            last_chunk = at
        elif op == 0x04:
            if _u32(fields, "ver", at, "index") != 1:
                raise _Bad(at, f"an index record of version {_u32(fields, 'ver', at, 'index')}, not 1 (a changed byte)")
            conn = _u32(fields, "conn", at, "index")
            count = _u32(fields, "count", at, "index")
            if len(body) != 12 * count:
                raise _Bad(at, f"an index record of {count} entries has {len(body)} bytes, not {12 * count}")
            known = chunk_msgs.get(last_chunk, {})
            for k in range(count):
                t = _bag_time(bytes(body[12 * k:12 * k + 8]))
                (off,) = struct.unpack_from("<I", body, 12 * k + 8)
                if known.get(off) != (conn, t):  # no CRC in a bag: either side may be the changed one
                    topic = st.channels.get(conn, f"connection {conn}")
                    raise _Bad(at, f"the index of {topic} names a message at {format_time_ns(t)}, offset {off} of the "
                                   f"chunk at byte {last_chunk}, which holds no such message (the index or the "
                                   "chunk changed)")
        elif op in (0x07, 0x02):
            _bag_inner(op, fields, body, at, st, None, None)
    if index_pos is None:
        raise _Bad(base, "no bag header")
    if expect_end is None:
        raise _Bad(size if index_pos == 0 else min(index_pos, size),
                   "the bag has no index (its header's index position is 0: `rosbag record` was killed, or the "
                   "file is a .bag.active)" if index_pos == 0 else
                   f"the index at byte {index_pos} is missing: the file ends at byte {size} (cut short)")
    # the index section: connections, then one chunk info per chunk
    n_conns = 0
    for at, op, fields, body, _ in _bag_records(view[expect_end:], index_pos, len(view) - expect_end, "the index"):
        if op == 0x07:
            _bag_inner(op, fields, body, at, None, None, None)
            n_conns += 1
        elif op == 0x06:
            if _u32(fields, "ver", at, "chunk info") != 1:
                raise _Bad(at, f"a chunk info record of version {_u32(fields, 'ver', at, 'chunk info')}, not 1 "
                               "(a changed byte)", data_intact=True)
            pos_v = fields.get("chunk_pos")
            if pos_v is None or len(pos_v) != 8 or "start_time" not in fields or "end_time" not in fields:
                raise _Bad(at, "a chunk info record without chunk_pos / start_time / end_time", data_intact=True)
            cpos = struct.unpack("<Q", pos_v)[0]
            start, end = _bag_time(fields["start_time"]), _bag_time(fields["end_time"])
            n = _u32(fields, "count", at, "chunk info")
            if len(body) != 8 * n:
                raise _Bad(at, f"a chunk info record of {n} connections has {len(body)} bytes, not {8 * n} (a changed "
                               "byte)", data_intact=True)
            counts = {struct.unpack_from("<I", body, 8 * k)[0]: struct.unpack_from("<I", body, 8 * k + 4)[0]
                      for k in range(min(n, len(body) // 8))}
            chunk_info[cpos] = (start, end, counts)
            msgs = chunk_msgs.get(cpos)
            if msgs is None:
                raise _Bad(at, f"the index's chunk info points at byte {cpos}, where there is no chunk",
                           span=(start, end), data_intact=True)
            found: dict[int, int] = {}
            for conn, t in msgs.values():
                found[conn] = found.get(conn, 0) + 1
                if not start <= t <= end:
                    raise _Bad(cpos, f"a message of {format_time_ns(t)} lies outside its chunk's time range "
                                     "(a changed byte)", span=(start, end))
            if found != counts:
                raise _Bad(at, f"the index's chunk info of the chunk at byte {cpos} counts {sum(counts.values())} "
                               f"messages, the chunk holds {sum(found.values())}", span=(start, end), data_intact=True)
        else:
            raise _Bad(at, f"a {_BAG_OPS[op]} record inside the index section (a changed byte)", data_intact=True)
    missing = sorted(set(chunk_msgs) - set(chunk_info))
    if missing:
        raise _Bad(missing[0], f"the chunk at byte {missing[0]} has no chunk info in the index", data_intact=True)
    if header_counts != (n_conns, len(chunk_info)):
        raise _Bad(base, f"the bag header counts {header_counts[0]} connections and {header_counts[1]} chunks, the "
                         f"index holds {n_conns} and {len(chunk_info)} (a changed byte)", data_intact=True)


_PARSED: set[tuple[str, str]] = set()


def _bag_msgdef(info: dict[str, bytes], topic: str, at: int) -> None:
    """The connection's message definition parses (rosbags cannot open a bag whose definition does not)."""
    from rosbags.typesys import get_types_from_msg

    from any2policy.common.errors import one_line

    msgtype, text = info["type"].decode(), info["message_definition"].decode()
    if not text.strip() or (msgtype, text) in _PARSED:
        return
    name = msgtype if "/msg/" in msgtype else msgtype.replace("/", "/msg/", 1)
    try:
        get_types_from_msg(text, name)
    except Exception as e:  # noqa: BLE001  (rosbags' parser raises its own classes)
        raise _Bad(at, f"the message definition of {topic} ({msgtype}) does not parse: a changed byte, or a "
                       f"definition rosbags cannot read ({one_line(e, 160)})") from None
    _PARSED.add((msgtype, text))


def _utf8(value: bytes, at: int, what: str) -> str:
    try:
        return value.decode("utf-8")
    except UnicodeDecodeError:
        raise _Bad(at, f"a connection record's {what} is not UTF-8 (a changed byte)") from None


def _bag_inner(op, fields, body, at, st, msgs, ipos) -> None:
    if op == 0x07:
        conn = _u32(fields, "conn", at, "connection")
        topic = fields.get("topic")
        if topic is None:
            raise _Bad(at, "a connection record without a topic")
        topic_s = _utf8(topic, at, "topic")
        info = _fields(bytes(body), at)
        for key in ("type", "md5sum", "message_definition"):
            if key not in info:
                raise _Bad(at, f"the connection record of {topic_s} has no {key!r} field (a changed byte)")
            _utf8(info[key], at, key)
        md5 = info["md5sum"]
        if len(md5) != 32 or any(c not in b"0123456789abcdef*" for c in md5):
            raise _Bad(at, f"the connection record of {topic_s} has a malformed md5sum (a changed byte)")
        _bag_msgdef(info, topic_s, at)
        if st is not None:
            st.channels.setdefault(conn, topic_s)
    elif op == 0x02:
        conn = _u32(fields, "conn", at, "message")
        tv = fields.get("time")
        if tv is None or len(tv) != 8:
            raise _Bad(at, "a message record without a valid time")
        t = _bag_time(tv)
        if conn not in st.channels:
            raise _Bad(at, f"a message on connection {conn}, which no connection record declares (a changed byte)")
        if msgs is not None:
            msgs[ipos] = (conn, t)
        st.message(conn, t)
    else:
        raise _Bad(at, f"a {_BAG_OPS.get(op, 'unknown')} record where only connections and messages belong")
