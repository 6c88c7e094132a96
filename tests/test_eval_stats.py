"""Wilson intervals on known values, and pairing names."""

from __future__ import annotations

import math

import pytest

from any2policy.common.errors import ConfigError
from any2policy.eval.pairings import Pairing, parse_pairings, table1_pairings
from any2policy.eval.stats import wilson_interval


@pytest.mark.parametrize("k, n, lo, hi", [
    # Reference values: Wilson (1927) score interval, z = 1.95996 (R: prop.test(..., correct=FALSE)).
    (8, 10, 0.4901625, 0.9433178),
    (0, 10, 0.0, 0.2775328),
    (10, 10, 0.7224672, 1.0),
    (5, 10, 0.2365931, 0.7634069),
    (50, 100, 0.4038315, 0.5961685),
    (1, 20, 0.0088814, 0.2361312),
])
def test_wilson_known_values(k, n, lo, hi):
    got = wilson_interval(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-6) and got[1] == pytest.approx(hi, abs=1e-6)


def test_wilson_properties():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for n in (1, 7, 30):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
    # Narrower with more trials at the same rate.
    small, large = wilson_interval(5, 10), wilson_interval(50, 100)
    assert small[1] - small[0] > large[1] - large[0]
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    assert math.isclose(sum(wilson_interval(3, 10)) / 2, (3 / 10 + 1.96 ** 2 / 20) / (1 + 1.96 ** 2 / 10), rel_tol=1e-3)


def test_pairings_parse_and_groups():
    assert len(table1_pairings()) == 12
    allp = parse_pairings("all")
    assert len(allp) == 19 and allp[0].name == "text:image"
    # Order-insensitive, canonical order in the name.
    p = Pairing.parse("image_goal+text:pointcloud+image")
    assert p == Pairing(("text", "image_goal"), ("image", "pointcloud"))
    assert p.name == "text+image_goal:image+pointcloud" and not p.is_single
    assert parse_pairings("text:image, text:image,audio:video") == [Pairing.parse("text:image"),
                                                                    Pairing.parse("audio:video")]
    for bad in ("text", "text:", "smell:image", "text:lidar"):
        with pytest.raises(ConfigError):
            parse_pairings(bad)
