"""Confidence intervals for success rates and for paired differences.

A success rate from n = 10 or 20 rollouts is a coarse number; the Wilson score interval is the
standard choice for small n (it never leaves [0, 1] and does not collapse to a point at 0/n or n/n,
unlike the normal approximation). It assumes independent episodes; where episodes share a test scene
or several training seeds are pooled, :func:`hierarchical_bootstrap` resamples training seeds, then
scenes, and gives the interval of a rate or of a paired difference (the swap gap, a margin, an A/B).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from any2policy.eval.records import EpisodeRecord

Z95 = 1.959963984540054  # two-sided 95 % standard-normal quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95 % Wilson score interval for `successes` out of `n` Bernoulli trials.

    >>> [round(x, 4) for x in wilson_interval(8, 10)]
    [0.4902, 0.9433]
    >>> wilson_interval(0, 0)
    (0.0, 1.0)
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # At k = 0 and k = n the bounds are exactly 0 and 1; say so rather than return 1 - 1e-16.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


# ------------------------------------------------------------------------------------------------
# Hierarchical bootstrap over training seeds, then scenes
#
# Episodes are not independent trials: every goal of a family is asked on the same scene, every pairing
# reruns the same scenes, and the training seed alone moves a model more than most differences measured.
# The unit of resampling is therefore (training seed, scene); the seed level is resampled first, then the
# scenes within each drawn seed, and the statistic is recomputed over the drawn units' episodes.

BOOTSTRAP_DRAWS = 4000  # resamples per interval: the percentile bounds move by < 1 point between RNG seeds


@dataclass(frozen=True)
class Interval:
    """A mean over episodes (a success rate, or a mean paired difference) with its 95 % bootstrap interval."""

    estimate: float  # the mean over the episodes as observed (a fraction, or a difference of fractions)
    low: float  # 2.5 % percentile of the resampled means
    high: float  # 97.5 % percentile
    n: int  # episodes (for a difference: matched pairs)
    units: int  # distinct (training seed, scene) units they fall in
    seeds: int  # distinct training seeds

    @property
    def clustered(self) -> bool:
        """Whether episodes share a unit or several training seeds are pooled: then a binomial interval
        (Wilson) treats dependent episodes as independent and is too narrow."""
        return self.seeds > 1 or self.n > self.units


def hierarchical_bootstrap(values: Sequence[float], train_seeds: Sequence[Hashable], scenes: Sequence[Hashable],
                           draws: int = BOOTSTRAP_DRAWS, level: float = 0.95, seed: int = 0) -> Interval:
    """Percentile interval of the mean of `values` [n] under a two-level bootstrap.

    Each draw picks as many training seeds as there are, with replacement; within each picked seed, as
    many of its scenes as it has, with replacement; the statistic is the mean of the values of the
    episodes in the picked (seed, scene) units (a unit picked twice counts twice). With one training seed
    the first level is degenerate and this is a bootstrap over scenes. Seeded: the same data give the
    same interval.
    """
    v = np.asarray(values, np.float64)
    if not (len(v) == len(train_seeds) == len(scenes)):
        raise ValueError(f"values, train_seeds and scenes differ in length ({len(v)}, {len(train_seeds)}, {len(scenes)})")
    if len(v) == 0:
        raise ValueError("no episodes to bootstrap")
    # per-unit sums and counts, grouped by training seed (sorted: the result does not depend on input order)
    sums: dict[Hashable, dict[Hashable, list[float]]] = defaultdict(lambda: defaultdict(lambda: [0.0, 0.0]))
    for x, s, c in zip(v, train_seeds, scenes):
        acc = sums[s][c]
        acc[0] += x
        acc[1] += 1
    # [2, units of the seed]: value sums, episode counts (one contiguous row each: gathers are 10x faster)
    per_seed = [np.array([sums[s][c] for c in sorted(sums[s], key=repr)]).T.copy() for s in sorted(sums, key=repr)]
    rng = np.random.default_rng(seed)
    k = len(per_seed)
    picked = rng.integers(k, size=(draws, k)) if k > 1 else np.zeros((draws, 1), np.int64)
    tot = np.zeros((2, draws))
    for i, (unit_sum, unit_n) in enumerate(per_seed):  # vectorised over draws: one block of scene draws per seed
        rows = np.nonzero(picked == i)[0]  # the draw of every slot that picked seed i (a draw may repeat)
        if rows.size:
            idx = rng.integers(len(unit_n), size=(rows.size, len(unit_n)))  # [slots, scenes of the seed]
            tot[0] += np.bincount(rows, weights=unit_sum[idx].sum(axis=1), minlength=draws)
            tot[1] += np.bincount(rows, weights=unit_n[idx].sum(axis=1), minlength=draws)
    means = tot[0] / tot[1]
    tail = (1.0 - level) / 2
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return Interval(float(v.mean()), float(low), float(high), len(v), sum(u.shape[1] for u in per_seed), k)


def scene_of(r: EpisodeRecord) -> tuple[str, int]:
    """A record's test scene: (family, seed) for a family task - every goal of that scene together, since
    they share one layout - and (task, seed) for a stock task."""
    return (r.family or r.task, r.seed)


def success_interval(records: Sequence[EpisodeRecord], **kw) -> Interval:
    """Success rate of `records` with its bootstrap interval over (training seed, scene) units."""
    return hierarchical_bootstrap([float(r.success) for r in records], [r.train_seed for r in records],
                                  [scene_of(r) for r in records], **kw)


def episode_match(r: EpisodeRecord) -> tuple[int, str, int]:
    """What pairs two episodes of a paired difference: the same training seed, task and seed."""
    return (r.train_seed, r.task, r.seed)


def paired_episodes(a: Iterable[EpisodeRecord], b: Iterable[EpisodeRecord],
                    match: Callable[[EpisodeRecord], Hashable] = episode_match) -> list[tuple[EpisodeRecord, EpisodeRecord]]:
    """(a's episode, b's episode) for every `match` key both sides have, in a's order; where a side logged a
    key twice (logs merged from several folders), its first episode counts."""
    theirs: dict[Hashable, EpisodeRecord] = {}
    for r in b:
        theirs.setdefault(match(r), r)
    mine: dict[Hashable, EpisodeRecord] = {}
    for r in a:
        mine.setdefault(match(r), r)
    return [(r, theirs[k]) for k, r in mine.items() if k in theirs]


def paired_difference(a: Iterable[EpisodeRecord], b: Iterable[EpisodeRecord],
                      match: Callable[[EpisodeRecord], Hashable] = episode_match, **kw) -> Interval | None:
    """Mean of (a's success - b's success) over the matched episodes (:func:`paired_episodes`: one
    pairing and condition of a policy against another's, or a control's scenes), with its bootstrap
    interval; None when they share none.

    Only the (training seed, scene) units both sides have enter, and each unit's pairs are resampled
    together, so a unit's luck cancels in the difference; a policy against itself is exactly 0.
    """
    pairs = paired_episodes(a, b, match)
    if not pairs:
        return None
    return hierarchical_bootstrap([float(x.success) - float(y.success) for x, y in pairs],
                                  [x.train_seed for x, _ in pairs], [scene_of(x) for x, _ in pairs], **kw)
