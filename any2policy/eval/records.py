"""The per-episode log: one JSON line per rollout. Every reported number is recomputed from it.

Lines are appended and flushed one by one, so a killed evaluation keeps every finished episode and a
rerun skips them (`done_keys`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from any2policy.common.errors import DataError


@dataclass
class EpisodeRecord:
    """One rollout's outcome."""

    policy: str  # policy label, e.g. "any2policy", "blind", "expert"
    task: str  # suite task name, e.g. "drawer-open" or "reach-goal-red"
    family: str  # multi-goal scene family ("" for a stock single-scene task)
    pairing: str  # Pairing.name, e.g. "text:image"
    seed: int  # environment seed (test-split initial state)
    success: bool  # the task's success flag was raised at some step
    steps: int  # control steps taken (success ends the episode early)
    ret: float  # sum of the environment reward (0 where the env exposes none)
    wall_s: float = 0.0  # seconds for this rollout (rendering + policy)
    video: str = ""  # rollout mp4 relative to the eval folder, "" when not saved
    extra: dict = field(default_factory=dict)  # anything else worth keeping (instruction used, ...)
    # "own": the instruction of `task`; "swap": a sibling goal's of the same family (the swap control),
    # success still measured on `task`'s goal
    condition: str = "own"
    instruction_task: str = ""  # the task whose instruction assets were given ("" in logs before the swap control)
    train_seed: int = 0  # training seed of the evaluated model (the bootstrap's upper level)

    @property
    def key(self) -> tuple[str, str, str, int, str, int]:
        """What makes an episode done on resume: one per (policy, task, pairing, seed, condition, training seed)."""
        return (self.policy, self.task, self.pairing, self.seed, self.condition, self.train_seed)

    @property
    def instructed(self) -> str:
        """The task whose instruction the policy was given."""
        return self.instruction_task or self.task

    @property
    def group(self) -> str:
        """`multi-goal` for a family task (only the instruction tells the goal), else `stock`."""
        return "multi-goal" if self.family else "stock"


def append_record(path: str | os.PathLike, rec: EpisodeRecord) -> None:
    """Append one line and fsync: a kill loses at most the episode in flight."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _drop_torn_line(path)
    with open(path, "a", encoding="utf-8") as f:
        f.write(_line(rec))
        f.flush()
        os.fsync(f.fileno())


def _line(rec: EpisodeRecord) -> str:
    """One record as its log line (`ret` is written as `return`)."""
    d = asdict(rec)
    d["return"] = d.pop("ret")
    return json.dumps(d, sort_keys=True) + "\n"


def _drop_torn_line(path: Path) -> None:
    """Cut the partial last line a kill left (no newline at the end), so the next record starts a line:
    appended to the fragment, it was lost, and the line after it made the whole log unreadable."""
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, "rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) == b"\n":
            return
        f.seek(0)
        f.truncate(f.read().rfind(b"\n") + 1)


def read_records(paths: Iterable[str | os.PathLike]) -> list[EpisodeRecord]:
    """Read JSONL logs; a torn last line of a killed run is ignored, any other bad line is an error."""
    out: list[EpisodeRecord] = []
    for path in paths:
        path = Path(path)
        if not path.exists():
            continue
        lines = path.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
                d["ret"] = d.pop("return")
                out.append(EpisodeRecord(**d))
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                if i == len(lines) - 1:
                    break  # the line a kill cut short
                raise DataError(f"line {i + 1}: not an episode record ({e})", file=str(path)) from None
    return out


def done_keys(path: str | os.PathLike) -> set[tuple[str, str, str, int, str, int]]:
    """The `EpisodeRecord.key` of every episode in the log."""
    return {r.key for r in read_records([path])}


def drop_records(path: str | os.PathLike, drop: Callable[[EpisodeRecord], bool]) -> int:
    """Rewrite the log without the records `drop` selects (atomically); returns how many went.

    Used when a model is trained again: its old episodes would otherwise be kept as "done" (`done_keys`)
    and mixed with the new model's."""
    from any2policy.common.io import atomic_write_text

    path = Path(path)
    if not path.exists():
        return 0
    records = read_records([path])
    kept = [r for r in records if not drop(r)]
    if len(kept) < len(records):
        atomic_write_text(path, "".join(map(_line, kept)))
    return len(records) - len(kept)
