"""ROS 1 ``.bag`` files (uncompressed, bz2, lz4 chunks) and ROS 2 bag folders (sqlite3 or mcap storage).

Both go through ``rosbags.highlevel.AnyReader``, which merges connections in log-time order from the
bag's index and deserialises without a ROS install (ROS 1 messages are converted to ROS 2 field
names). Connections that share a topic and type (e.g. ``/rosout`` from several publishers) form one
stream. Spans come from the ROS 1 index; for ROS 2 bags, whose metadata has only per-topic counts,
``streams()`` scans the raw message times once (no deserialisation).

A ROS 1 bag rosbags cannot open (no index: a killed recorder or a cut copy) is read linearly by
:mod:`.rosbag1_salvage` instead; ``damaged`` says why and where (:func:`.integrity.check_bag`: the
byte offset, the reason, the last intact message), and ``messages()`` ends with
:class:`TruncatedRecording` after the readable prefix. A corrupt chunk in an indexed bag ends the
read the same way.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from any2policy.common.errors import DataError, TruncatedRecording, one_line
from any2policy.data.readers.base import Recording, StreamInfo
from any2policy.data.readers.integrity import Damage, check_bag, check_recording
from any2policy.data.readers.normalize import Normalizer, audio_info_companions, normalized
from any2policy.data.readers.ordering import ReorderBuffer
from any2policy.data.readers.rosbag1_salvage import BagDamage, Ros1Types, iter_bag
from any2policy.data.writers.ros2_mcap import ros2_typestore

log = logging.getLogger(__name__)


class RosbagRecording(Recording):
    """A ROS 1 bag file or a ROS 2 bag folder (the folder holding ``metadata.yaml``)."""

    def __init__(self, path: str | Path):
        super().__init__(path)
        self._streams: list[StreamInfo] | None = None
        self.is_ros1 = self.path.is_file()
        self._salvage: str | None = None  # why rosbags could not open the bag (ROS 1: read it linearly)
        self._damage: Damage | None = None
        self._checked = False
        self._damaged: str | None = None  # damage met while reading with the index
        try:
            self._reader = self._open()
        except DataError as e:
            if not self.is_ros1:
                raise
            damage = self.check()
            lib = e.message.removeprefix("cannot open bag: ")
            self._reader = None
            self._salvage = (f"{damage.text()} (rosbags cannot open it: {lib})" if damage is not None
                             else f"cannot open bag ({lib})")
            log.warning("%s: %s; reading the bag linearly without its index", self.path, self._salvage)

    @property
    def damaged(self) -> str | None:
        return self._salvage or self._damaged

    def check(self) -> Damage | None:
        """The integrity pass over every record (:mod:`.integrity`), once: ROS 1 bags, and ROS 2 bag
        folders on mcap storage (sqlite3 storage is not checked)."""
        if not self._checked:
            self._checked = True
            self._damage = check_bag(self.path) if self.is_ros1 else check_recording(self.path)
        return self._damage

    def _open(self):
        reader = self._any_reader([self.path])
        if self.path.is_dir() and sum(c.msgcount for c in reader.connections) > 0 \
                and next(iter(reader.messages()), None) is None:
            # rosbags matches metadata.yaml connections to the storage's by QoS too; bags whose
            # metadata.yaml QoS differs from the storage's (e.g. ros2/rosbag2's own test bags) then
            # read as empty. The storage files themselves carry topics, types and messages: read those.
            files = [self.path / f for f in self._relative_files()]
            reader.close()
            if not files:
                raise DataError("bag folder lists no storage files in metadata.yaml", file=str(self.path))
            log.debug("%s: reading storage files %s directly", self.path, [f.name for f in files])
            reader = self._any_reader(files)
        return reader

    def _any_reader(self, paths):
        from rosbags.highlevel import AnyReader

        reader = AnyReader(paths, default_typestore=ros2_typestore())
        try:
            reader.open()
        except Exception as e:  # noqa: BLE001  (rosbags raises several unrelated classes for a damaged bag)
            why = f"{type(e).__name__}: {one_line(e)}" if str(e) else f"{type(e).__name__} (no message)"
            raise DataError(f"cannot open bag: {why}", file=str(self.path)) from None
        return reader

    def _relative_files(self) -> list[str]:
        import yaml

        info = yaml.safe_load((self.path / "metadata.yaml").read_text()) or {}
        info = info.get("rosbag2_bagfile_information", {})
        if info.get("compression_mode"):
            raise DataError("compressed bag whose metadata.yaml does not match its storage; "
                            "run `ros2 bag reindex` on it", file=str(self.path))
        return list(info.get("relative_file_paths", []))

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def _groups(self) -> dict[tuple[str, str], list]:
        groups: dict[tuple[str, str], list] = {}
        for c in self._reader.connections if self._reader is not None else self._scan()[0].values():
            groups.setdefault((c.topic, c.msgtype), []).append(c)
        return groups

    def _scan(self):
        """Salvage mode: connections and per-connection (count, first, last) from one linear pass."""
        if getattr(self, "_scanned", None) is None:
            conns: dict = {}
            stats: dict[int, list] = {}
            try:
                for conn, t, _ in iter_bag(self.path, conns):
                    st = stats.setdefault(conn.id, [0, t, t])
                    st[0] += 1
                    st[1], st[2] = min(st[1], t), max(st[2], t)
            except BagDamage:
                pass
            self._scanned = (conns, stats)
        return self._scanned

    def _salvage_streams(self) -> list[StreamInfo]:
        _, stats = self._scan()
        out = []
        for (topic, msgtype), cs in sorted(self._groups().items()):
            st = [stats[c.id] for c in cs if c.id in stats]
            out.append(StreamInfo(name=topic, type_name=msgtype, encoding="ros1", count=sum(x[0] for x in st),
                                  start_ns=min((x[1] for x in st), default=None),
                                  end_ns=max((x[2] for x in st), default=None),
                                  extra={"connections": len(cs), "decodable": True, "salvaged": True,
                                         "known_type": Normalizer(str(self.path)).knows(msgtype)}))
        return out

    def streams(self) -> list[StreamInfo]:
        if self._streams is not None:
            return self._streams
        if self._reader is None:
            self._streams = self._salvage_streams()
            return self._streams
        spans = self._spans()
        out = []
        for (topic, msgtype), conns in sorted(self._groups().items()):
            ext = conns[0].ext
            encoding = "ros1" if self.is_ros1 else getattr(ext, "serialization_format", "cdr")
            lo = [spans[id(c)][0] for c in conns if id(c) in spans]
            hi = [spans[id(c)][1] for c in conns if id(c) in spans]
            out.append(StreamInfo(name=topic, type_name=msgtype, encoding=encoding,
                                  count=sum(int(c.msgcount) for c in conns),
                                  start_ns=min(lo) if lo else None, end_ns=max(hi) if hi else None,
                                  extra={"connections": len(conns), "decodable": True,
                                         "known_type": Normalizer(str(self.path)).knows(msgtype)}))
        self._streams = out
        return out

    def _spans(self) -> dict[int, tuple[int, int]]:
        """id(connection) -> (first, last) log time."""
        spans: dict[int, tuple[int, int]] = {}
        inner = self._reader.readers[0]
        indexes = getattr(inner, "indexes", None)
        if indexes is not None:  # ROS 1: the bag index has every message time
            by_key = {(c.topic, c.msgtype, c.ext.callerid if hasattr(c.ext, "callerid") else None): c
                      for c in self._reader.connections}
            for c in inner.connections:
                idx = indexes.get(c.id) or []
                outer = by_key.get((c.topic, c.msgtype, getattr(c.ext, "callerid", None)))
                if idx and outer is not None:
                    spans[id(outer)] = (min(i.time for i in idx), max(i.time for i in idx))
            return spans
        for conn, t, _ in self._reader.messages():
            old = spans.get(id(conn))
            spans[id(conn)] = (t, t) if old is None else (min(old[0], t), max(old[1], t))
        return spans

    def metadata(self) -> dict:
        """ROS 2 bags: ``custom_data`` of metadata.yaml (rosbag2 >= Iron, ``ros2 bag record --custom-data``,
        where recorders put episode information); ROS 1 bags carry none."""
        if self.is_ros1:
            return {}
        import yaml

        try:
            info = yaml.safe_load((self.path / "metadata.yaml").read_text()) or {}
        except yaml.YAMLError as e:
            raise DataError(f"metadata.yaml is not valid YAML: {e}", file=str(self.path)) from None
        custom = (info.get("rosbag2_bagfile_information") or {}).get("custom_data") or {}
        return {"custom_data": {str(k): str(v) for k, v in custom.items()}} if custom else {}

    def messages(self, streams: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """Yield (topic, log_time_ns, message) in log-time order; AudioData pulls in its AudioInfo topic."""
        groups = self._groups()
        topics = {t for t, _ in groups}
        requested = None if streams is None else set(streams)
        if requested is not None and requested - topics:
            raise DataError(f"no such topic(s): {', '.join(sorted(requested - topics))} "
                            f"(topics: {', '.join(sorted(topics))})", file=str(self.path))
        companions = audio_info_companions(requested, list(groups))
        conns = [c for (t, _), cs in groups.items() for c in cs
                 if requested is None or t in requested or t in companions]
        if self._salvage is not None:
            wanted = None if requested is None else requested | companions
            items, damage = self._salvage_items(wanted)
        else:
            items, damage = self._indexed_items(conns)
        last_t = None
        try:
            for topic, t, msg in normalized(str(self.path), items, companions, generic=requested):
                last_t = t
                yield topic, t, msg
        except DataError as e:
            raise self.with_damage(e) from None
        if damage:
            if self._salvage is None:  # rosbags failed mid-read: say where, by the integrity pass
                found = self.check()
                self._damaged = found.text() if found is not None else f"damaged: {damage[0]}"
                why = self._damaged + ("" if found is None else f" (rosbags: {damage[0]})")
            else:
                why = damage[0]
            raise TruncatedRecording(why, file=str(self.path), t_ns=last_t,
                                     offset=self._damage.offset if self._damage is not None else None)

    def _indexed_items(self, conns):
        """rosbags' index-ordered messages; an error mid-file (corrupt chunk) ends them, noted in `damage`."""
        damage: list[str] = []

        def items():
            it = self._reader.messages(connections=conns)
            while True:
                try:
                    conn, t, raw = next(it)
                except StopIteration:
                    return
                except Exception as e:  # noqa: BLE001  (rosbags/bz2/lz4/sqlite errors on a damaged chunk or page)
                    damage.append(f"{type(e).__name__}: {one_line(e)}" if str(e) else f"{type(e).__name__} (no message)")
                    return
                yield conn.topic, conn.msgtype, t, (lambda raw=raw, ty=conn.msgtype: self._reader.deserialize(raw, ty))

        return items(), damage

    def _salvage_items(self, wanted: set[str] | None):
        """Messages of an unindexed/cut ROS 1 bag, read linearly through the bounded reorder buffer."""
        damage = [self._salvage]  # the integrity pass's description; BagDamage only adds nothing new
        types = Ros1Types()

        def items():
            buf = ReorderBuffer(what=str(self.path))
            conns: dict = {}
            try:
                for conn, t, raw in iter_bag(self.path, conns):
                    if wanted is None or conn.topic in wanted:
                        buf.push(t, len(raw), (conn, raw))
                        for t_out, item in buf.ready():
                            yield self._salvaged(types, t_out, *item)
            except BagDamage as e:
                log.debug("%s: linear read ends: %s", self.path, e)
            for t_out, item in buf.drain():
                yield self._salvaged(types, t_out, *item)

        return items(), damage

    @staticmethod
    def _salvaged(types, t, conn, raw):
        return conn.topic, conn.msgtype, t, (lambda: types.deserialize(conn, raw))
