"""TokenLearner v1.1: weights normalised over positions, permutation equivariance, zero weight on padding."""

from __future__ import annotations

import torch

from any2policy.policy import TokenLearner

torch.set_num_threads(1)


def test_weights_sum_to_one_over_positions_and_padding_gets_zero():
    torch.manual_seed(0)
    tl = TokenLearner(16, 8, hidden=32)
    x = torch.randn(3, 50, 16)
    mask = torch.ones(3, 50, dtype=torch.bool)
    mask[1, 30:] = False
    w = tl.weights(x, mask)  # [B, S, N]
    assert w.shape == (3, 8, 50)
    torch.testing.assert_close(w.sum(-1), torch.ones(3, 8))
    assert (w[1, :, 30:] == 0).all()
    # padding content is irrelevant
    x2 = x.clone()
    x2[1, 30:] = 1e4
    torch.testing.assert_close(tl(x2, mask), tl(x, mask))
    # and equals running on the real positions only
    torch.testing.assert_close(tl(x, mask)[1], tl(x[1:2, :30])[0], atol=1e-6, rtol=1e-5)


def test_permutation_of_inputs_permutes_weights_and_keeps_outputs():
    torch.manual_seed(1)
    tl = TokenLearner(16, 4, hidden=32)
    x = torch.randn(2, 20, 16)
    perm = torch.randperm(20)
    torch.testing.assert_close(tl(x[:, perm]), tl(x), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(tl.weights(x[:, perm]), tl.weights(x)[:, :, perm])


def test_outputs_are_convex_combinations_of_unnormalised_inputs():
    torch.manual_seed(2)
    tl = TokenLearner(8, 3, hidden=16)
    x = torch.randn(1, 10, 8) * 5 + 3  # far from LayerNorm's output range
    out = tl(x)
    assert (out <= x.max(1).values[:, None] + 1e-5).all() and (out >= x.min(1).values[:, None] - 1e-5).all()
    torch.testing.assert_close(out, tl.weights(x) @ x)


def test_empty_input_is_finite():
    tl = TokenLearner(8, 3)
    out = tl(torch.randn(2, 5, 8), torch.zeros(2, 5, dtype=torch.bool))
    assert torch.isfinite(out).all()
