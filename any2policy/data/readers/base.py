"""The reader interface every recording format implements.

    rec = open_recording("run_01.mcap")   # any2policy.data.readers.open_recording (registry.py picks the reader)
    rec.streams()            # [StreamInfo], from the file's summary/index when it has one (no scan)
    rec.metadata()           # {"episode": {...}} e.g. MCAP metadata records; {} if none
    for stream, log_time_ns, msg in rec.messages(streams={"/camera/image_raw"}):
        ...                  # msg is one of any2policy.data.messages.*, lazily decoded, in log-time order

``messages`` never loads the whole recording. A damaged file yields every readable message and then
raises :class:`~any2policy.common.errors.TruncatedRecording` naming the file, where it is damaged (byte
offset), why, and the last good time, so the caller can salvage the prefix (default) or fail
(``--on-error fail``). ``rec.check()`` runs the integrity pass of :mod:`.integrity` (every record,
CRCs, indexes; nothing decoded) and returns its :class:`~.integrity.Damage` or None.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from any2policy.data.messages import Message


@dataclass
class StreamInfo:
    """One topic (stream) of a recording."""

    name: str                # topic, e.g. "/camera/scene/image_raw"
    type_name: str           # e.g. "sensor_msgs/msg/Image", "foxglove.CompressedImage"
    encoding: str            # message encoding: "cdr", "ros1", "protobuf", "json", "folder"
    count: int               # number of messages (0 if unknown without a scan)
    start_ns: int | None = None
    end_ns: int | None = None
    extra: dict = field(default_factory=dict)  # format specifics (schema encoding, channel ids, ...)

    @property
    def rate_hz(self) -> float | None:
        if self.count > 1 and self.start_ns is not None and self.end_ns and self.end_ns > self.start_ns:
            return (self.count - 1) / ((self.end_ns - self.start_ns) / 1e9)
        return None


class Recording(ABC):
    """An opened recording. Cheap to construct; work happens in :meth:`messages`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    @abstractmethod
    def streams(self) -> list[StreamInfo]: ...

    def metadata(self) -> dict:
        return {}

    @property
    def damaged(self) -> str | None:
        """Why the recording is read without its index (cut file, corrupt index), or None when intact.
        ``messages()`` of a damaged recording ends with :class:`TruncatedRecording`."""
        return None

    def check(self):
        """The first damage an integrity pass over the file's bytes finds (:mod:`.integrity`), or None
        (also for formats without such a pass)."""

    def with_damage(self, error):
        """A decode error (`error`, a DataError) that may come from damaged bytes: add what the integrity
        pass finds, if anything, so it reads as damage rather than as a bad message."""
        from any2policy.common.errors import TruncatedRecording

        if isinstance(error, TruncatedRecording):
            return error
        damage = self.check()
        if damage is not None:
            error.message += f" (the file is {damage.text()})"
            error.args = (str(error),)
        return error

    @abstractmethod
    def messages(self, streams: Iterable[str] | None = None) -> Iterator[tuple[str, int, Message]]:
        """Yield ``(stream, log_time_ns, message)`` in log-time order for the chosen streams (all if None)."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
