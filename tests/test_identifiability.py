"""R², coverage, CDR² and oracle return on hand-made data with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from any2policy.rl import identifiability as ident


def test_linear_probe_recovers_a_linear_map_on_held_out_data():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(400, 3))
    phi = s @ rng.normal(size=(3, 3)) + 2.0  # invertible linear map + offset
    assert ident.linear_probe_r2(phi[:200], s[:200], phi[200:], s[200:]) == pytest.approx(1.0, abs=1e-9)
    noise = rng.normal(size=(400, 3))  # unrelated features: R² ~ 0 (negative on held-out data)
    assert ident.linear_probe_r2(noise[:200], s[:200], noise[200:], s[200:]) < 0.05
    squashed = np.tanh(3 * s)  # monotone but non-linear: in between
    assert 0.3 < ident.linear_probe_r2(squashed[:200], s[:200], squashed[200:], s[200:]) < 0.99


def test_probe_drops_constant_state_dimensions():
    rng = np.random.default_rng(1)
    s = np.concatenate([rng.normal(size=(100, 2)), np.full((100, 1), 7.0)], axis=1)  # a dim of zero variance
    phi = s[:, :2] * 3
    assert ident.linear_probe_r2(phi, s, phi, s) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="variance"):
        ident.linear_probe_r2(phi, s[:, 2:], phi, s[:, 2:])


def test_r2_matches_the_definition():
    y = np.array([[1.0, 2.0], [2.0, 4.0], [3.0, 9.0]])
    pred = np.array([[1.0, 3.0], [2.0, 4.0], [4.0, 8.0]])
    expect = np.mean([1 - 1 / 2, 1 - 2 / ((2 - 5) ** 2 + 1 + 16)])
    assert ident.r2_score(y, pred) == pytest.approx(expect)


def test_coverage_counts_unique_floored_cells():
    xy = np.array([[[0.1, 0.2], [0.9, 0.99], [1.5, 0.1]], [[-0.5, 0.0], [-0.1, 0.5], [2.0, 3.0]]])
    assert ident.state_coverage(xy, (0, 1)) == 4  # (0,0) (1,0) (-1,0) (2,3)
    assert ident.state_coverage(xy, (0,)) == 4  # x only: 0, 1, -1, 2
    assert ident.state_coverage(np.zeros((48, 10, 5)), (0, 1)) == 1


def test_cdr2_is_a_harmonic_mean_that_punishes_either_side():
    assert ident.cdr2(50, 100, 1.0) == pytest.approx(2 * 0.5 / 1.5)
    assert ident.cdr2(1, 1000, 0.99) < 0.01  # collapsed agent with a perfect probe
    assert ident.cdr2(100, 100, -3.0) == 0.0  # negative R² counts as zero
    assert ident.cdr2(300, 100, 0.8) == pytest.approx(2 * 0.8 / 1.8)  # relative coverage capped at 1


def test_oracle_return_is_the_best_discounted_rollout():
    r = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 10.0]])
    assert ident.oracle_return(r, gamma=0.5) == pytest.approx(2.5)  # 0.25·10 = 2.5 > 1.75
    assert ident.oracle_return(r, gamma=1.0) == 10.0


def test_identifiability_on_rollouts_and_differences(tmp_path):
    rng = np.random.default_rng(2)
    states = np.cumsum(rng.normal(size=(8, 21, 2)), axis=1)  # 8 rollouts of random walks
    feats = states @ np.array([[2.0, 1.0], [0.0, 1.0]])
    m = ident.identifiability(feats, states, rng.normal(size=(8, 20)), (0, 1), horizon=2, max_coverage=500)
    assert m["r2_phi"] == pytest.approx(1.0) and m["r2_delta"] == pytest.approx(1.0)
    assert m["r2_phi_pos"] == pytest.approx(1.0)
    assert m["coverage"] == ident.state_coverage(states, (0, 1))
    assert m["cdr2_phi"] == pytest.approx(ident.cdr2(m["coverage"], 500, 1.0))
    assert ident.differences(states, 2).shape == (8 * 19, 2)
    out = ident.plot_phi_trajectories(feats, rng.normal(size=(8, 2)), tmp_path / "phi.png")
    assert out.stat().st_size > 1000
    rows = [{"step": 10, "ident/r2_phi": 0.5, "ident/r2_delta": 0.4, "ident/coverage": 3, "ident/oracle_return": 1}]
    assert ident.plot_identifiability_curves(rows, tmp_path / "curves.png").stat().st_size > 1000
