"""The hierarchical bootstrap (training seeds, then scenes) on synthetic logs whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from any2policy.eval.records import EpisodeRecord
from any2policy.eval.stats import hierarchical_bootstrap, paired_difference, scene_of, success_interval

GOALS = ("reach-yellow", "reach-blue", "reach-green")


def _family_log(p_scene, rng, policy="p", train_seed=0, condition="own") -> list[EpisodeRecord]:
    """Every goal of reach-colors on scenes 0..len(p_scene)-1; the episodes of scene i succeed with p_scene[i]."""
    return [EpisodeRecord(policy, task, "reach-colors", "text:image", seed, bool(rng.random() < p), 10, 0.0,
                          condition=condition, train_seed=train_seed)
            for seed, p in enumerate(p_scene) for task in GOALS]


def test_interval_covers_a_known_success_rate():
    """Scenes drawn from a known population (easy ones and hard ones: the goals of a scene are correlated
    through it), the policy's success probability known per scene: the 95 % interval covers the
    population's mean success rate in about 95 of 100 synthetic logs."""
    population = np.array([0.05, 0.4, 0.9, 0.7])
    truth = population.mean()
    rng = np.random.default_rng(1)
    covered = []
    for _ in range(300):
        p_scene = rng.choice(population, size=40)  # 40 test scenes, 120 episodes
        iv = success_interval(_family_log(p_scene, rng), draws=1000)
        assert iv.low <= iv.estimate <= iv.high and (iv.n, iv.units, iv.seeds) == (120, 40, 1)
        covered.append(iv.low <= truth <= iv.high)
    assert 0.9 <= np.mean(covered) <= 0.985, np.mean(covered)


def test_episodes_sharing_a_scene_are_resampled_together():
    """Three goals of a scene that all succeed or all fail are one observation, not three: the interval is
    about sqrt(3) wider than if every episode were its own scene (what a Wilson interval assumes)."""
    outcome = np.repeat(np.arange(30) % 2 == 0, 3).astype(float)  # 30 scenes x 3 goals, half the scenes won
    together = hierarchical_bootstrap(outcome, [0] * 90, np.repeat(np.arange(30), 3))
    apart = hierarchical_bootstrap(outcome, [0] * 90, np.arange(90))
    assert together.estimate == apart.estimate == 0.5 and together.clustered and not apart.clustered
    ratio = (together.high - together.low) / (apart.high - apart.low)
    assert 1.4 < ratio < 2.1, ratio


def test_training_seeds_are_the_upper_level():
    """Three training seeds, one that solves every scene, one half of them, one none: the seed is what
    varies, and the interval says so (a seed drawn three times is a possible run); pooled as if one seed,
    the same 180 episodes look precise. With one training seed the seed level is degenerate: the interval
    is the bootstrap over scenes alone, whatever that seed is called."""
    scenes = [f"s{i:02d}" for i in range(60)]
    values = np.concatenate([np.ones(60), np.arange(60) % 2, np.zeros(60)])
    seeds = np.repeat([0, 1, 2], 60)
    hier = hierarchical_bootstrap(values, seeds, scenes * 3)
    flat = hierarchical_bootstrap(values, [0] * 180, [(s, c) for s, c in zip(seeds, scenes * 3)])
    assert hier.estimate == flat.estimate == pytest.approx(0.5) and hier.seeds == 3 and flat.seeds == 1
    assert hier.low < 0.2 and hier.high > 0.8 and flat.high - flat.low < 0.2

    one = values[60:120]
    got = hierarchical_bootstrap(one, [7] * 60, scenes, draws=2000, seed=3)
    assert got == hierarchical_bootstrap(one, [0] * 60, scenes, draws=2000, seed=3)
    rng = np.random.default_rng(3)  # the same draws by hand: scenes with replacement, nothing else
    means = one[rng.integers(60, size=(2000, 60))].mean(axis=1)
    assert (got.low, got.high) == tuple(np.quantile(means, [0.025, 0.975]))


def test_a_paired_difference_of_a_policy_with_itself_is_exactly_zero():
    rng = np.random.default_rng(0)
    recs = _family_log(np.full(12, 0.5), rng) + _family_log(np.full(12, 0.5), rng, train_seed=1)
    d = paired_difference(recs, recs)
    assert (d.estimate, d.low, d.high, d.n, d.units, d.seeds) == (0.0, 0.0, 0.0, 72, 24, 2)


def test_a_paired_difference_uses_only_the_units_both_have():
    """A at training seeds 0 and 1 on scenes 0-9, B at seed 0 on scenes 5-14: only (seed 0, scenes 5-9)
    enter, B's other episodes change nothing, and within a shared scene only the goals both ran pair."""
    rng = np.random.default_rng(2)
    a = _family_log(np.full(10, 0.8), rng) + _family_log(np.full(10, 0.8), rng, train_seed=1)
    b = [r for r in _family_log(np.full(15, 0.3), rng, policy="b") if r.seed >= 5]
    d = paired_difference(a, b)
    shared = [(x, y) for x in a for y in b if (x.train_seed, x.task, x.seed) == (y.train_seed, y.task, y.seed)]
    assert {x.seed for x, _ in shared} == set(range(5, 10)) and {x.train_seed for x, _ in shared} == {0}
    assert (d.n, d.units, d.seeds) == (15, 5, 1)
    assert d.estimate == pytest.approx(np.mean([x.success - y.success for x, y in shared]))
    flipped = [EpisodeRecord(**{**r.__dict__, "success": not r.success}) if r.seed >= 10 else r for r in b]
    assert paired_difference(a, flipped) == d
    # scene 5 with B's blue goal missing: 14 pairs, still 5 units (the scene is shared through its other goals)
    fewer = [r for r in b if not (r.seed == 5 and r.task == "reach-blue")]
    assert (paired_difference(a, fewer).n, paired_difference(a, fewer).units) == (14, 5)
    assert paired_difference(a, [r for r in b if r.train_seed == 1]) is None  # nothing shared


def test_a_scene_is_the_family_layout_or_the_stock_task():
    fam = EpisodeRecord("p", "push-blue", "push-colors", "text:image", 4, True, 1, 0.0)
    assert scene_of(fam) == scene_of(EpisodeRecord("p", "push-green", "push-colors", "audio:image", 4, False, 1, 0.0))
    assert scene_of(EpisodeRecord("p", "drawer-open", "", "text:image", 4, True, 1, 0.0)) == ("drawer-open", 4)
    with pytest.raises(ValueError, match="no episodes"):
        hierarchical_bootstrap([], [], [])
