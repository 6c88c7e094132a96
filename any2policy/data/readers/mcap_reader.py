"""MCAP files of any profile: ``ros2msg``/CDR, ``ros1msg``/ros1, protobuf (Foxglove schemas) and JSON.

An intact file is read through its summary and chunk indexes (``mcap.reader.make_reader``): ``streams()``
costs a footer read, a check of the summary's CRC, plus the message indexes, and ``messages()``
decompresses one chunk at a time in log-time order (the library's index-driven merge), checking each
chunk's CRC. A file without a usable footer/summary (recording killed, copy cut short, a summary that
fails its CRC) is read linearly with ``StreamReader``, through a bounded reorder buffer
(:mod:`.ordering`), yielding every message before the damage and then raising
:class:`TruncatedRecording`. A chunk cut by the end of the file is decoded as a stream (zstd/lz4
frames) and its complete records are kept, so a one-chunk recording cut short still yields what was
written before the cut's last compressed block.

Damage is described by :func:`.integrity.check_mcap` (a pass over every record: offsets, CRCs,
indexes), run once when the reader first meets it (or when asked: :meth:`McapRecording.check`), so
every message reads ``damaged at byte N of S: reason; ... the last intact message at T on TOPIC``.
"""

from __future__ import annotations

import json
import logging
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from any2policy.common.errors import DataError, TruncatedRecording, one_line
from any2policy.data.readers.base import Recording, StreamInfo
from any2policy.data.readers.integrity import Damage, check_mcap
from any2policy.data.readers.normalize import Normalizer, audio_info_companions, normalized
from any2policy.data.readers.ordering import ReorderBuffer, ReorderConfig

log = logging.getLogger(__name__)

MESSAGE_INDEX_OPCODE = int(Opcode.MESSAGE_INDEX)
MCAP_MAGIC = b"\x89MCAP0\r\n"

# What a damaged file raises while being read: the library's errors and those of its decompressors
# (zstd raises ZstdError, lz4 RuntimeError, a cut record struct.error / EOF).
_READ_ERRORS = (McapError, EOFError, ValueError, OSError, KeyError, IndexError, RuntimeError, struct.error,
                zstandard.ZstdError)


def _decoder_factories():
    from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
    from mcap_ros1.decoder import DecoderFactory as Ros1Factory
    from mcap_ros2.decoder import DecoderFactory as Ros2Factory

    return [Ros2Factory(), Ros1Factory(), ProtobufFactory()]


@dataclass
class _Channel:
    """What a pass needs per channel: its topic, type and decoder (None = unknown encoding)."""

    topic: str
    type_name: str
    encoding: str
    decode: Callable[[bytes], Any] | None


def _exc_text(e: BaseException | None) -> str:
    """An exception as a reason that is never empty (the library raises some without a message)."""
    if e is None:
        return "unknown damage"
    if isinstance(e, (EOFError, struct.error)) or type(e).__name__ == "EndOfFile":
        return f"the file ends mid-record ({type(e).__name__}{': ' + str(e) if str(e) else ''})"
    return f"{type(e).__name__}: {one_line(e)}" if str(e) else f"{type(e).__name__} (no message)"


def _summary_crc_ok(path: Path) -> bool:
    """The footer's summary CRC matches the summary section (True when the writer stored none)."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        size = f.tell()
        if size < 8 + 29 + 8:
            return False
        f.seek(size - 8 - 29)
        footer = f.read(29)
        opcode, length, start, _offset_start, crc = struct.unpack("<BQQQI", footer)
        if opcode != int(Opcode.FOOTER) or length != 20:
            return False
        if not crc:
            return True
        summary = b""
        if start:
            if start > size - 8 - 29:
                return False
            f.seek(start)
            summary = f.read(size - 8 - 29 - start)
        return zlib.crc32(footer[:25], zlib.crc32(summary)) == crc


def _message_index_times(blob: bytes) -> Iterator[tuple[int, np.ndarray]]:
    """Parse the MessageIndex records after a chunk: opcode u8, length u64, channel u16, then a u32-prefixed
    array of (log_time u64, offset u64). Yields (channel id, [n] log times)."""
    pos = 0
    while pos + 9 <= len(blob):
        opcode, length = struct.unpack_from("<BQ", blob, pos)
        body = pos + 9
        if opcode == MESSAGE_INDEX_OPCODE and length >= 6:
            channel_id, n_bytes = struct.unpack_from("<HI", blob, body)
            pairs = np.frombuffer(blob, "<u8", count=n_bytes // 8, offset=body + 6).reshape(-1, 2)
            if len(pairs):
                yield channel_id, pairs[:, 0]
        pos = body + length


def _cut_by_eof(f, start: int, size: int) -> bool:
    """The record at byte `start` runs past the end of the file (a cut, not changed bytes)."""
    f.seek(start)
    head = f.read(9)
    if len(head) < 9:
        return True
    _, length = struct.unpack("<BQ", head)
    return start + 9 + length > size


def _cut_chunk_records(f, start: int, first: bool) -> tuple[list, str] | None:
    """The complete records inside a Chunk cut short by the end of the file, at byte ``start``.

    A cut chunk cannot be decompressed whole, but zstd and lz4 frames decode as a stream: everything
    up to the last complete compressed block comes out, and every record wholly inside that prefix is
    intact. ``first``: no chunk before this one was read. Returns (records, what happened) or None when
    the record at ``start`` is not a chunk.
    """
    f.seek(start)
    blob = f.read()
    # opcode u8, length u64, start/end time u64 x2, uncompressed size u64, crc u32, compression str, data u64
    if len(blob) < 41 or blob[0] != int(Opcode.CHUNK):
        return None
    (uncompressed_size,) = struct.unpack_from("<Q", blob, 25)
    (n_name,) = struct.unpack_from("<I", blob, 37)
    compression = blob[41:41 + n_name].decode("utf-8", "replace")
    data = blob[41 + n_name + 8:]
    try:
        if compression == "zstd":
            plain = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        elif compression == "lz4":
            import lz4.frame

            plain = lz4.frame.LZ4FrameDecompressor().decompress(data)
        elif compression == "":
            plain = data
        else:
            return [], f"the cut chunk at byte {start} uses {compression!r} and was dropped"
    except (zstandard.ZstdError, RuntimeError) as e:
        return [], f"the cut chunk at byte {start} could not be decompressed ({type(e).__name__}: {e})"
    # Keep only the records that end inside the decoded prefix (opcode u8, length u64, body).
    pos = 0
    while pos + 9 <= len(plain):
        (length,) = struct.unpack_from("<Q", plain, pos + 1)
        if pos + 9 + length > len(plain):
            break
        pos += 9 + length
    records = breakup_chunk(Chunk(compression="", data=plain[:pos], message_end_time=0, message_start_time=0,
                                  uncompressed_crc=0, uncompressed_size=pos))
    n_msg = sum(isinstance(r, Message) for r in records)
    which = "the first chunk" if first else "the last chunk"
    note = (f"{which} (byte {start}) is cut: {n_msg} messages recovered from the first {pos} of its "
            f"{uncompressed_size} uncompressed bytes")
    if first and n_msg == 0:
        # zstd/lz4 emit nothing before a whole compressed block (up to 128 KiB) has arrived.
        note += "; it holds everything before the cut, so no message survives"
    return records, note


class McapRecording(Recording):
    """One ``.mcap`` file. ``reorder`` bounds the buffer used when the file has no index."""

    def __init__(self, path: str | Path, reorder: ReorderConfig | None = None):
        super().__init__(path)
        self.reorder = reorder or ReorderConfig()
        self._summary = None
        self._damaged: str | None = None  # why the file is damaged (None while no damage was met)
        self._damage: Damage | None = None   # where (the integrity check's finding)
        self._checked = False
        self._streams: list[StreamInfo] | None = None
        self._metadata: dict | None = None
        self._factories = None
        self._probe()

    # -- opening ---------------------------------------------------------------------------------
    def _probe(self) -> None:
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                self._header = reader.get_header()
                self._summary = reader.get_summary()
            if self._summary is not None and not _summary_crc_ok(self.path):
                raise McapError("the summary does not match the footer's CRC")
        except _READ_ERRORS as e:
            # No footer (cut file) or a broken summary: fall back to a linear read.
            self._mark_damaged(e)
            self._summary = None
            try:
                with open(self.path, "rb") as f:
                    self._header = next(iter(StreamReader(f, skip_magic=False).records))
            except _READ_ERRORS as e2:
                raise DataError(f"not a readable MCAP file ({type(e2).__name__}: {e2})", file=str(self.path)) from None
        # Without chunk indexes the library would sort the whole file in memory: read those linearly.
        self._indexed = self._summary is not None and bool(self._summary.chunk_indexes)

    @property
    def damaged(self) -> str | None:
        """Why and where the file is damaged, as far as reading it has shown (None: no damage met)."""
        return self._damaged

    def check(self) -> Damage | None:
        """The integrity pass over every record (:func:`.integrity.check_mcap`), once; it also marks the
        file damaged for :meth:`messages`."""
        if not self._checked:
            self._checked = True
            self._damage = check_mcap(self.path)
            if self._damage is not None and self._damaged is None:
                self._damaged = self._damage.text()
        return self._damage

    def _mark_damaged(self, e: BaseException | None, note: str = "") -> None:
        """Reading met damage (`e`): describe it by the integrity pass (once), else by the exception."""
        if self._damaged is not None and not note:
            return
        damage = self.check()
        text = damage.text() if damage is not None else f"damaged: {_exc_text(e)}"
        self._damaged = text + (f"; {note}" if note else "")

    def _truncated(self, suffix: str = "", t_ns: int | None = None) -> TruncatedRecording:
        return TruncatedRecording(f"{self._damaged}{suffix}", file=str(self.path), t_ns=t_ns,
                                  offset=self._damage.offset if self._damage is not None else None)

    @property
    def profile(self) -> str:
        return getattr(self._header, "profile", "")

    def _channel(self, schema: Schema | None, channel: Channel) -> _Channel:
        type_name = schema.name if schema is not None else ""
        enc = channel.message_encoding
        decode = None
        if enc == "json":
            decode = lambda data: json.loads(data)
        elif schema is not None:
            if self._factories is None:
                self._factories = _decoder_factories()
            for factory in self._factories:
                try:
                    decode = factory.decoder_for(enc, schema)
                except Exception as e:  # noqa: BLE001  (a schema the decoder cannot parse: treat as undecodable)
                    log.debug("%s: %s: %s decoder failed on schema %s: %s", self.path, channel.topic,
                              type(factory).__module__, type_name, e)
                    decode = None
                if decode is not None:
                    break
        if decode is None and enc == "cdr" and type_name:
            # e.g. a `ros2idl` schema, which mcap_ros2 cannot parse: standard types are in rosbags' store.
            from any2policy.data.writers.ros2_mcap import ros2_typestore

            ts, name = ros2_typestore(), type_name if "/msg/" in type_name else type_name.replace("/", "/msg/", 1)
            if name in ts.types:
                decode = lambda data, ts=ts, name=name: ts.deserialize_cdr(data, name)
        return _Channel(channel.topic, type_name, enc, decode)

    # -- streams ---------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        if self._streams is None and self._indexed:
            try:
                self._streams = self._streams_from_summary()
            except _READ_ERRORS as e:  # a summary that parsed but points at nonsense: read linearly
                self._mark_damaged(e)
                self._summary, self._indexed = None, False
        if self._streams is None:
            self._streams = self._streams_by_scan()
        return self._streams

    def _stream_info(self, schema, channel, count, start, end) -> StreamInfo:
        ch = self._channel(schema, channel)
        return StreamInfo(name=channel.topic, type_name=ch.type_name, encoding=ch.encoding, count=count,
                          start_ns=start, end_ns=end,
                          extra={"channel_id": channel.id, "schema_encoding": schema.encoding if schema else "",
                                 "decodable": ch.decode is not None,
                                 "known_type": Normalizer(str(self.path)).knows(ch.type_name)})

    def _streams_from_summary(self) -> list[StreamInfo]:
        s = self._summary
        spans = self._channel_spans()
        # The statistics record is optional in MCAP; the message indexes count the same messages.
        counts = s.statistics.channel_message_counts if s.statistics else {c: n for c, (_, _, n) in spans.items()}
        out = []
        for cid, channel in sorted(s.channels.items()):
            schema = s.schemas.get(channel.schema_id)
            start, end, _ = spans.get(cid, (None, None, 0))
            out.append(self._stream_info(schema, channel, int(counts.get(cid, 0)), start, end))
        return out

    def _channel_spans(self) -> dict[int, tuple[int, int, int]]:
        """Exact (first, last log time, count) per channel from the message indexes (no chunk is decompressed)."""
        spans: dict[int, tuple[int, int, int]] = {}
        with open(self.path, "rb") as f:
            for ci in self._summary.chunk_indexes:
                if not ci.message_index_offsets:
                    continue
                f.seek(ci.chunk_start_offset + ci.chunk_length)
                blob = f.read(ci.message_index_length)
                for channel_id, times in _message_index_times(blob):
                    lo, hi, n = int(times.min()), int(times.max()), len(times)
                    if lo < ci.message_start_time or hi > ci.message_end_time or channel_id not in self._summary.channels:
                        raise McapError(f"the message index after the chunk at byte {ci.chunk_start_offset} "
                                        "disagrees with its chunk index")
                    old = spans.get(channel_id)
                    spans[channel_id] = (lo, hi, n) if old is None else (min(old[0], lo), max(old[1], hi), old[2] + n)
        return spans

    def _streams_by_scan(self) -> list[StreamInfo]:
        """Count messages by a linear pass over the readable part (no decoding)."""
        stats: dict[int, list] = {}
        chans: dict[int, tuple] = {}
        for kind, a, b in self._records():
            if kind == "channel":
                chans[b.id] = (a, b)
            elif kind == "message":
                st = stats.setdefault(b.channel_id, [0, None, None])
                st[0] += 1
                st[1] = b.log_time if st[1] is None else min(st[1], b.log_time)
                st[2] = b.log_time if st[2] is None else max(st[2], b.log_time)
        if not chans and self._damaged:
            # Say "damaged" here: an empty topic list would surface later as "required topic missing".
            raise self._truncated("; no channel is readable before the damage")
        return [self._stream_info(schema, ch, *stats.get(cid, [0, None, None])) for cid, (schema, ch) in sorted(chans.items())]

    def metadata(self) -> dict:
        if self._metadata is None:
            self._metadata = {}
            if self._summary is not None:
                try:
                    with open(self.path, "rb") as f:
                        for m in make_reader(f).iter_metadata():
                            self._metadata[m.name] = dict(m.metadata)
                except _READ_ERRORS as e:  # a metadata index pointing at nonsense
                    self._mark_damaged(e)
                    self._metadata = {}
                    for kind, a, _ in self._records():
                        if kind == "metadata":
                            self._metadata[a.name] = dict(a.metadata)
            else:
                for kind, a, _ in self._records():
                    if kind == "metadata":
                        self._metadata[a.name] = dict(a.metadata)
        return self._metadata

    # -- linear reading (damaged or unindexed files) ---------------------------------------------
    def _records(self) -> Iterator[tuple[str, Any, Any]]:
        """Yield ("channel", schema, channel) | ("message", channel, message) | ("metadata", m, None)
        | ("chunk_end", None, None) from a linear read; stops quietly at the first damaged record."""
        schemas: dict[int, Schema] = {}
        n_chunks = 0
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            records = StreamReader(f, skip_magic=False, emit_chunks=True).records
            while True:
                # The reader is lazy and suspends after each record, so this is where the next one starts.
                start = max(f.tell(), len(MCAP_MAGIC))
                try:
                    rec = next(records)
                    inner = breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else [rec]
                except StopIteration:
                    return
                except _READ_ERRORS as e:
                    # Only a chunk the end of the file cuts is decoded as a stream: one whose bytes changed
                    # (a CRC or decompression error inside the file) gives nothing.
                    salvaged = _cut_chunk_records(f, start, first=n_chunks == 0) if _cut_by_eof(f, start, size) else None
                    if salvaged is not None:
                        inner, note = salvaged
                        for r in inner:
                            yield from self._record(r, schemas)
                        self._mark_damaged(e, note)
                    else:
                        self._mark_damaged(e)
                    return
                for r in inner:
                    yield from self._record(r, schemas)
                if isinstance(rec, Chunk):
                    n_chunks += 1
                    yield "chunk_end", None, None

    @staticmethod
    def _record(rec, schemas):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            yield "channel", schemas.get(rec.schema_id), rec
        elif isinstance(rec, Message):
            yield "message", rec.channel_id, rec
        elif isinstance(rec, Metadata):
            yield "metadata", rec, None

    def _raw_linear(self, wanted: Callable[[str], bool]) -> Iterator[tuple[Any, Any, Message]]:
        chans: dict[int, tuple] = {}
        buf = ReorderBuffer(self.reorder, what=str(self.path))
        for kind, a, b in self._records():
            if kind == "channel":
                chans[b.id] = (a, b)
            elif kind == "message":
                schema, ch = chans.get(a, (None, None))
                if ch is None or not wanted(ch.topic):
                    continue
                buf.push(b.log_time, len(b.data), (schema, ch, b))
                for _, item in buf.ready():
                    yield item
        for _, item in buf.drain():
            yield item

    # -- messages --------------------------------------------------------------------------------
    def messages(self, streams: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """Yield (topic, log_time_ns, message) in log-time order.

        ``streams=None`` reads every topic and yields :class:`UnknownMsg` for messages whose encoding has
        no decoder; naming such a topic explicitly raises a :class:`DataError` instead. Asking for an
        AudioData topic also reads its namespace's AudioInfo (for the sample rate) without yielding it.
        """
        infos = self.streams()
        requested = None if streams is None else set(streams)
        known = {s.name for s in infos}
        if requested is not None:
            missing = requested - known
            if missing:
                raise DataError(f"no such topic(s): {', '.join(sorted(missing))} (topics: {', '.join(sorted(known))})",
                                file=str(self.path))
            for s in infos:
                if s.name in requested and not s.extra.get("decodable"):
                    raise DataError(f"cannot decode message encoding {s.encoding!r} with schema {s.type_name!r} "
                                    f"(schema encoding {s.extra.get('schema_encoding')!r})", file=str(self.path),
                                    topic=s.name)
        companions = audio_info_companions(requested, [(s.name, s.type_name) for s in infos])
        wanted = (lambda t: True) if requested is None else (lambda t: t in requested or t in companions)
        chan_cache: dict[int, _Channel] = {}
        if self._indexed:
            raw = self._raw_indexed(None if requested is None else sorted(requested | companions))
        else:
            raw = self._raw_linear(wanted)

        def items():  # read errors end `raw` and set self._damaged
            for schema, channel, message in raw:
                ch = chan_cache.get(channel.id)
                if ch is None:
                    ch = chan_cache[channel.id] = self._channel(schema, channel)
                decode = None if ch.decode is None else (lambda d=ch.decode, data=message.data: d(data))
                yield ch.topic, ch.type_name or ch.encoding, message.log_time, decode

        last_t: int | None = None
        try:
            for topic, t, msg in normalized(str(self.path), items(), companions, generic=requested):
                last_t = t
                yield topic, t, msg
        except DataError as e:
            raise self.with_damage(e) from None
        if self._damaged:
            raise self._truncated(t_ns=last_t)

    def _raw_indexed(self, topics: list[str] | None) -> Iterator[tuple[Any, Any, Message]]:
        """The library's index-driven merge; a chunk that fails to read or its CRC (changed bytes, a cut
        file with an intact-looking summary) ends the pass and marks the file damaged."""
        with open(self.path, "rb") as f:
            it = make_reader(f, validate_crcs=True).iter_messages(topics=topics, log_time_order=True)
            while True:
                try:
                    item = next(it)
                except StopIteration:
                    return
                except _READ_ERRORS as e:
                    self._mark_damaged(e)
                    return
                yield item
