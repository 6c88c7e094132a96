"""A bounded reorder buffer: log-time order from a stream that is only *nearly* sorted.

Indexed MCAP files are sorted by the library from their chunk/message indexes. Sources without an index
(a truncated MCAP read linearly, unindexed chunks written out of order) are only sorted locally: writers
flush chunks in arrival order, so out-of-order messages are close to where they belong. We hold at most
``max_items`` raw (still undecoded) messages, and at most ``max_bytes`` of their payloads, in a heap and
release the earliest whenever either bound is exceeded. That sorts any disorder shorter than the window
with memory that does not grow with the recording. A message that arrives later than one already
released (disorder longer than the window) is released as it is and counted, with one warning, so the
aligner's timestamp repair (recipe ``timestamps: repair``) can report it.
"""

from __future__ import annotations

import heapq
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)


@dataclass
class ReorderConfig:
    max_items: int = 4096          # messages held back at most
    max_bytes: int = 256 << 20     # payload bytes held back at most (256 MiB)


class ReorderBuffer:
    """``push(t_ns, size, item)`` then iterate :meth:`ready`; :meth:`drain` at the end."""

    def __init__(self, config: ReorderConfig | None = None, what: str = ""):
        self.config = config or ReorderConfig()
        self.what = what
        self._heap: list[tuple[int, int, int, Any]] = []
        self._seq = 0
        self._bytes = 0
        self.last_out: int | None = None
        self.late = 0  # messages released behind an earlier-released time

    def push(self, t_ns: int, size: int, item: Any) -> None:
        heapq.heappush(self._heap, (t_ns, self._seq, size, item))
        self._seq += 1
        self._bytes += size

    def _pop(self) -> tuple[int, Any]:
        t, _, size, item = heapq.heappop(self._heap)
        self._bytes -= size
        if self.last_out is not None and t < self.last_out:
            if not self.late:
                log.warning("%s: messages out of log-time order by more than the reorder window "
                            "(%d messages / %d MiB); they are passed on unsorted", self.what,
                            self.config.max_items, self.config.max_bytes >> 20)
            self.late += 1
        else:
            self.last_out = t
        return t, item

    def ready(self) -> Iterator[tuple[int, Any]]:
        while self._heap and (len(self._heap) > self.config.max_items or self._bytes > self.config.max_bytes):
            yield self._pop()

    def drain(self) -> Iterator[tuple[int, Any]]:
        while self._heap:
            yield self._pop()


def reorder(items: Iterable[tuple[int, int, Any]], config: ReorderConfig | None = None,
            what: str = "") -> Iterator[tuple[int, Any]]:
    """Sort ``(t_ns, size_bytes, item)`` tuples within the window; yields ``(t_ns, item)``."""
    buf = ReorderBuffer(config, what)
    for t, size, item in items:
        buf.push(t, size, item)
        yield from buf.ready()
    yield from buf.drain()
