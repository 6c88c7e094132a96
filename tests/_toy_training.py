"""A toy regression for the trainer's tests: 40 fixed samples of y = x·w + 0.1 (or tanh of it), a small
MLP with dropout (it draws from the global torch RNG every step, which resume and the sharpness probe must
leave as an uninterrupted run would), and its MSE update."""

from __future__ import annotations

import torch
from torch import nn


class Toy(torch.utils.data.Dataset):
    def __init__(self, n: int = 40, squash: bool = False):
        g = torch.Generator().manual_seed(1)
        self.x = torch.randn(n, 4, generator=g)
        z = self.x @ torch.tensor([1.0, -2.0, 0.5, 3.0])
        self.y = (torch.tanh(z) if squash else z) + 0.1

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i], "y": self.y[i]}


def make_model(act: type[nn.Module] = nn.ReLU) -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(4, 16), nn.Dropout(0.2), act(), nn.Linear(16, 1))


def mse_update(model):
    def update(batch, ctx):
        loss = (model(batch["x"]).squeeze(-1) - batch["y"]).pow(2).mean()
        ctx.optimize(loss)
        return {"loss": loss.detach()}
    return update
