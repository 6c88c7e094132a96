"""Fresh initial object/goal positions per episode, with train/val/test splits that never share one.

``gym.make('Meta-World/MT1', ...)`` only cycles through 50 preset positions per task, so evaluation
on it re-visits training layouts. Here every episode draws its own reset vector uniformly from the
task's own ``_random_reset_space`` (the ranges Meta-World samples from). Space is cut into 2 cm cells,
each cell owned by exactly one split (by a fixed hash of its integer coordinates, 7/1/2).

The rule is applied to every **3-D part** of the reset vector on its own (the object's start, the goal,
each target of a multi-goal scene): a layout belongs to a split only if each of its parts lies in a cell
of that split. Hashing the whole vector instead (12-D for a three-target scene) kept the 12-D cells apart
but not the positions that matter: a test layout's target typically sat ~1 cm from some training
layout's target. Now no test object or target starts in a cell that any training episode's object or
target can occupy. Because the reset space is a box, the parts are independent, and each one is drawn
by rejection within its own sub-box (drawing the whole vector until every part agreed would need
~1/0.1^4 tries for a val layout of four parts).

A task's own reset constraints (e.g. reach/push/pick-place re-sample until object and goal are
>= 0.15 m apart) stay in Meta-World's ``reset_model``: it simply asks for another vector, and the
sampler hands out the next split-valid draw from the same seeded stream, so episodes stay
reproducible and constraints are honoured without duplicating them here.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

# Which rule decided a layout's split: written into every recorded episode, so a recording made under
# another rule is not resumed into one dataset with these (its training layouts may sit in test cells now).
SPLIT_RULE = "per-part"  # recordings that name no rule used "whole-vector" (one hash over the vector)
SPLITS = ("train", "val", "test")
SPLIT_FRACTIONS = (0.7, 0.1, 0.2)  # the paper's 7/1/2 episode split
CELL_M = 0.02  # cell edge in metres: two layouts in one cell are "the same position"
MIN_CELLS = 200  # narrow spaces (drawer-open varies 0.2 m in x only) get smaller cells, so that
# every split owns many cells: with 10 cells the val split would own none 35 % of the time


def stable_hash(*parts: object) -> int:
    """A process-independent 32-bit hash (Python's ``hash`` of str is salted per process)."""
    return zlib.crc32("\x1f".join(map(str, parts)).encode())


def cell_size(low: np.ndarray, high: np.ndarray) -> float:
    """Cell edge for a reset space: CELL_M, or smaller so that the space holds >= MIN_CELLS cells."""
    span = np.asarray(high, np.float64) - np.asarray(low, np.float64)
    span = span[span > 1e-9]
    if span.size == 0:
        raise ValueError("the reset space has no extent: every episode would start the same")
    if np.prod(np.ceil(span / CELL_M)) >= MIN_CELLS:
        return CELL_M
    return float((np.prod(span) / MIN_CELLS) ** (1.0 / span.size))


def cell_split(vec: np.ndarray, cell_m: float = CELL_M) -> str:
    """The split that owns the cell containing reset vector `vec` [D]."""
    cell = np.floor(np.asarray(vec, np.float64) / cell_m).astype(np.int64)
    u = zlib.crc32(cell.tobytes()) / 2**32
    edges = np.cumsum(SPLIT_FRACTIONS)
    return SPLITS[int(np.searchsorted(edges, u, side="right"))]


def split_of_episode(index: int) -> str:
    """Episode i of a task -> its split: indices 0-6 train, 7 val, 8-9 test in every block of 10."""
    r = index % 10
    return "train" if r < 7 else "val" if r < 8 else "test"


def layout_parts(dim: int) -> list[slice]:
    """The 3-D parts of a reset vector [dim] that are split on their own: object, goal, each target.

    Every Meta-World reset space in the suite is a stack of 3-D positions; anything else is one part."""
    return [slice(k, k + 3) for k in range(0, dim, 3)] if dim % 3 == 0 else [slice(0, dim)]


def layout_split(vec: np.ndarray, cells: list[tuple[slice, float]]) -> str | None:
    """The split owning every part of reset vector `vec`, None when its parts' cells disagree.

    `cells`: (part, cell edge) per part with an extent (``PositionSampler.cells``)."""
    owners = {cell_split(np.asarray(vec)[part], cell_m) for part, cell_m in cells}
    return owners.pop() if len(owners) == 1 else None


@dataclass
class PositionSampler:
    """A seeded stream of reset vectors inside [low, high] whose every part (:func:`layout_parts`) lies in
    a cell of `split`.

    `key` names the stream (the task, or the family for multi-goal scenes, so that one seed gives one
    layout whichever goal of the family is asked).
    """

    low: np.ndarray  # [D] lower corner of the task's reset space
    high: np.ndarray  # [D] upper corner
    split: str  # "train" | "val" | "test"
    key: str  # stream name
    seed: int  # episode seed
    max_draws: int = 10_000  # a split with no cell in the space would otherwise loop forever

    def __post_init__(self):
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        self.low, self.high = np.asarray(self.low, np.float64), np.asarray(self.high, np.float64)
        # (part, cell edge) for every part that varies; a fixed part is the same in every split
        self.cells = [(p, cell_size(self.low[p], self.high[p])) for p in layout_parts(self.low.size)
                      if np.any(self.high[p] - self.low[p] > 1e-9)]
        if not self.cells:
            raise ValueError(f"{self.key}: the reset space has no extent: every episode would start the same")
        self._rng = np.random.default_rng([stable_hash(self.key), SPLITS.index(self.split), int(self.seed)])

    def draw(self) -> np.ndarray:
        """The next reset vector [D]: each varying part drawn uniformly over its sub-box until its cell is
        the split's (the box's parts are independent, so this is the uniform law on the split's layouts)."""
        vec = self._rng.uniform(self.low, self.high)
        for part, cell_m in self.cells:
            for _ in range(self.max_draws):
                if cell_split(vec[part], cell_m) == self.split:
                    break
                vec[part] = self._rng.uniform(self.low[part], self.high[part])
            else:
                raise RuntimeError(f"{self.key}: no {self.split} cell found for reset-vector coordinates "
                                   f"{part.start}-{part.stop - 1} after {self.max_draws} draws")
        return vec
