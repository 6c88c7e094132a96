"""Adaptive gradient descent from the local Lipschitz constant of the gradient (`optim.name: adgd`).

Gradient descent whose one scalar step size λ_k is set every step from two estimates, after Malitsky
& Mishchenko, "Adaptive gradient descent without descent" (ICML 2020), the family of methods the
Flatland abstract (docs/training.md) builds on:

    L_k = ‖g_k − g_{k−1}‖ / ‖x_k − x_{k−1}‖                     local Lipschitz estimate of ∇f
    λ_k = min( sqrt(1 + θ_{k−1}) · λ_{k−1},  1 / (2 L_k),  cap_k )
    λ_k = max( λ_k, floor · cap_k )                             (floor = 0: the method as published)
    θ_k = λ_k / λ_{k−1}
    x_{k+1} = x_k − λ_k g_k

with λ_0 = min(lr0, cap_0) and θ_0 = +∞, so the first estimate alone sets λ_1. The first term lets
the step grow by at most a factor sqrt(1 + θ) per step; the second keeps it below half the inverse of
the curvature the last step actually met. Nothing forces the loss to fall monotonically: on a
quadratic with Hessian spectrum [μ, L] the step settles where λ·L may exceed 2 (the edge of stability)
while the iterates still converge; on an L-smooth function L_k ≤ L, so without a cap λ_k ≥ 1/(2L) for
every k ≥ 1 (θ_0 = +∞ makes λ_1 = 1/(2 L_1), and the growth term never lowers the step).

Safeguards (the theory is for full-batch gradients; the trainer feeds minibatch ones):
- ``cap_k`` = the param group's ``lr``, which the trainer's LR schedule (warm-up, decay) moves every
  step. A cap bounds the step when two minibatch gradients happen to agree (‖Δg‖ ≈ 0 says "flat"
  although the loss is not), and it is the knob of the abstract's "let GD enter slightly sharper
  valleys": GD at step λ can only settle where the sharpness is ≤ ~2/λ, so a lower cap admits sharper
  minima. ``lr = inf`` with a constant schedule is the published method.
- ‖Δg‖ = 0 or ‖Δx‖ = 0 gives no curvature information: only the growth term and the cap apply (a
  zero ‖Δx‖ would otherwise set λ = 0 and, through θ = 0, keep it there forever).
- Same-batch differences (``same_batch``, the trainer's default for ``optim.name: adgd``): with
  minibatches, g_k and g_{k−1} are gradients of two *different* functions, and their difference holds
  the sampling noise even where Δx → 0. L_k then over-estimates the curvature, and the recursion
  λ_k ≈ λ_{k−1}·‖g_{k−1}‖/(2‖Δg‖) shrinks the step geometrically (measured on the trainer's toy
  regression at batch 8: λ fell from 1e-4 to 5e-8 in 12 steps). The trainer then evaluates
  ∇f_{ξ_k}(x_{k−1}), the gradient of this step's batch at the previous iterate with this step's RNG draws
  (same dropout masks), and stores it as ``ref_grad``; L_k = ‖g_k − ref_grad‖/‖Δx‖ is the curvature of
  one function again. One extra forward + backward per step. Without ``ref_grad`` (full batch, or
  ``same_batch`` off) the published consecutive difference is used.
- ``floor``: the step never falls below ``floor · cap_k``. A last resort when even same-batch
  estimates are too noisy; it trades the method's guarantee for progress; 0 by default.
- L2 weight decay per group (``weight_decay``, coupled: g = ∇f + wd·x) keeps it gradient descent on one
  function, so the Lipschitz estimate is of that function's gradient.

State (``state_dict()`` round-trips through the trainer's safetensors checkpoints): per parameter
``prev_param`` and ``prev_grad`` (tensors, the iterate and gradient of the previous step; a ``ref_grad``
is consumed by the step that reads it, so no checkpoint holds one), and on the
first parameter the scalars ``step`` (int), ``step_size`` (λ of the last step), ``theta`` and
``lipschitz`` (the last L_k; 0 before the second step) as plain floats — JSON, exact on a round trip.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

import torch


class AdGD(torch.optim.Optimizer):
    """Adaptive gradient descent (see the module docstring). One step size for all parameters.

    Args:
      params: parameters or param groups (``weight_decay`` may differ per group; ``lr`` should not:
        the cap is the smallest group ``lr``).
      lr: the cap on the step size (scheduled by the trainer); ``math.inf`` = no cap.
      lr0: the first step, taken before any curvature estimate exists. Not tiny: the first estimate
        differences two gradients λ_0·L apart, and in float32 (resolution ~6e-8·‖g‖) a λ_0·L of 1e-6 leaves
        that difference mostly rounding; 1e-4 keeps it to ~1e-3 for curvatures L ≳ 1 and is still a small
        step for L up to ~1e4.
      floor: lower bound on the step as a fraction of the cap (0 = none, the published rule).
      weight_decay: L2 coefficient added to the gradient (coupled, unlike AdamW).
      same_batch: ask the trainer for same-batch reference gradients (``ref_grad``, see above); the
        optimiser itself only reads them when present.
    """

    def __init__(self, params: Iterable[torch.Tensor] | Iterable[dict[str, Any]], lr: float = math.inf, *,
                 lr0: float = 1e-4, floor: float = 0.0, weight_decay: float = 0.0, same_batch: bool = False):
        if not lr > 0:
            raise ValueError(f"AdGD: lr (the step cap) must be > 0, got {lr}")
        if not (lr0 > 0 and math.isfinite(lr0)):
            raise ValueError(f"AdGD: lr0 must be a finite number > 0, got {lr0}")
        if not 0.0 <= floor <= 1.0:
            raise ValueError(f"AdGD: floor must be in [0, 1], got {floor}")
        if floor > 0 and not math.isfinite(lr):
            raise ValueError("AdGD: a floor is a fraction of the cap, so it needs a finite lr")
        defaults = {"lr": lr, "lr0": lr0, "floor": floor, "weight_decay": weight_decay, "same_batch": same_batch}
        super().__init__(params, defaults)

    @property
    def same_batch(self) -> bool:
        return bool(self.defaults["same_batch"])

    # -- the scalars live on the first parameter, so torch's state_dict packs them -------------------
    def _params(self) -> list[tuple[torch.Tensor, float]]:
        """(parameter, its group's weight decay) for every parameter with a gradient, in group order."""
        return [(p, g["weight_decay"]) for g in self.param_groups for p in g["params"] if p.grad is not None]

    def _anchor(self) -> dict[str, Any]:
        """The state dict of the first parameter of the first group holding one (it stores the scalars)."""
        first = next(p for g in self.param_groups for p in g["params"])
        return self.state[first]

    @property
    def last_step_size(self) -> float:
        """λ of the most recent step (nan before the first)."""
        return float(self._anchor().get("step_size", math.nan))

    @property
    def last_lipschitz(self) -> float:
        """The most recent local Lipschitz estimate L_k (nan before the second step, inf never)."""
        return float(self._anchor().get("lipschitz", math.nan))

    def _before(self, p: torch.Tensor, wd: float, ref: bool) -> torch.Tensor:
        """The gradient Δg subtracts: this batch's at x_{k−1} (``ref_grad`` + decay) or the previous step's."""
        st = self.state[p]
        if not ref:
            return st["prev_grad"]
        return st["ref_grad"].add(st["prev_param"], alpha=wd) if wd else st["ref_grad"]

    def _cap(self) -> float:
        return min(float(g["lr"]) for g in self.param_groups)

    @torch.no_grad()
    def step(self, closure: Callable[[], torch.Tensor] | None = None) -> torch.Tensor | None:
        """One step from the gradients in ``p.grad``; returns ``closure()`` if given (torch convention)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        params = self._params()
        if not params:
            return loss
        grads = [p.grad.add(p, alpha=wd) if wd else p.grad for p, wd in params]  # g = ∇f + wd·x
        anchor = self._anchor()
        group = self.param_groups[0]
        cap = self._cap()
        if "step" not in anchor:  # λ_0, θ_0 = +∞: the next step's estimate alone decides
            lam, theta, lip = min(group["lr0"], cap), math.inf, 0.0
        else:
            # Norms over the whole parameter vector, accumulated in float64: the step is one scalar.
            # A parameter without a previous iterate (its first gradient) has no difference to add.
            seen = [(p, wd, g) for (p, wd), g in zip(params, grads) if "prev_param" in self.state[p]]
            ref = bool(seen) and all("ref_grad" in self.state[p] for p, _, _ in seen)
            dx_norm = dg_norm = 0.0
            if seen:
                dx = torch.stack([torch.linalg.vector_norm(p - self.state[p]["prev_param"], dtype=torch.float64)
                                  for p, _, _ in seen])
                dg = torch.stack([torch.linalg.vector_norm(g - self._before(p, wd, ref), dtype=torch.float64)
                                  for p, wd, g in seen])
                dx_norm, dg_norm = torch.linalg.vector_norm(torch.stack([dx, dg]), dim=1).tolist()  # one sync
            prev, theta_prev = float(anchor["step_size"]), float(anchor["theta"])
            grow = math.sqrt(1.0 + theta_prev) * prev  # inf when θ = inf
            if dx_norm > 0 and dg_norm > 0 and math.isfinite(dg_norm / dx_norm):
                lip = dg_norm / dx_norm
                local = 0.5 / lip
            else:  # no curvature seen (or a non-finite one): growth term and cap only
                lip, local = float(anchor.get("lipschitz", 0.0)), math.inf
            lam = min(grow, local, cap)
            lam = max(lam, group["floor"] * cap)
            if not (math.isfinite(lam) and lam > 0):
                # only reachable with no cap and no estimate yet (e.g. two zero gradients): keep the last step
                lam = prev
            theta = lam / prev
        for (p, _), g in zip(params, grads):
            st = self.state[p]
            st.pop("ref_grad", None)  # one step's: never reused, never checkpointed
            if "prev_param" not in st:
                st["prev_param"], st["prev_grad"] = p.detach().clone(), g.detach().clone()
            else:
                st["prev_param"].copy_(p)
                st["prev_grad"].copy_(g)
            p.add_(g, alpha=-lam)
        anchor["step"] = int(anchor.get("step", 0)) + 1
        anchor["step_size"], anchor["theta"], anchor["lipschitz"] = float(lam), float(theta), float(lip)
        return loss
