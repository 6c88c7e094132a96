"""Sharpness: the largest eigenvalue of the training loss's Hessian, by power iteration on Hessian-vector
products, and the step size it is compared with (`train.sharpness_every`, docs/training.md).

    S(θ) = λ_max(∇²L(θ))                         on one fixed probe batch, modules in eval mode
    Hv   = ∇_θ (∇_θ L(θ) · v)                    one double backward per product (no Hessian is formed)
    v_{i+1} = H v_i / ‖H v_i‖,  S ≈ v_iᵀ H v_i   at most `iters` products, stopped early at `tol`

Power iteration converges to the eigenvalue of largest *magnitude*. Away from a minimum that can be a
negative one; :func:`top_eigenvalue` then iterates on H − μI (μ that negative estimate, every shifted
eigenvalue ≥ ~0) and adds μ back, so the answer is the largest *algebraic* eigenvalue either way.

Vectors are lists of tensors shaped like the parameters (no flattening copy of the model).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import nn

Vector = list[torch.Tensor]  # one tensor per parameter, each the parameter's shape
HVP = Callable[[Vector], Vector]


def dot(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor]) -> torch.Tensor:
    """Σ_i <a_i, b_i> over the parameter list, as a 0-d float64 tensor."""
    return sum((x.double() * y.double()).sum() for x, y in zip(a, b))


def norm(a: Sequence[torch.Tensor]) -> torch.Tensor:
    """‖a‖₂ over the parameter list, as a 0-d float64 tensor."""
    return dot(a, a).sqrt()


def hvp_fn(loss: torch.Tensor, params: Sequence[torch.Tensor],
           reduce: Callable[[Vector], Vector] | None = None) -> HVP:
    """``v -> H v`` for the Hessian of the scalar ``loss`` w.r.t. ``params`` at their current values.

    The gradient graph is built once (``create_graph=True``) and reused by every product. A parameter
    the loss does not reach has a zero row and column. ``reduce`` (e.g. a mean over data-parallel
    processes) is applied to every product, so all processes iterate on the Hessian of the mean loss.
    """
    grads = torch.autograd.grad(loss, list(params), create_graph=True, allow_unused=True)
    live = [i for i, g in enumerate(grads) if g is not None and g.requires_grad]

    def hvp(v: Vector) -> Vector:
        out = [torch.zeros_like(p) for p in params]
        if live:
            hv = torch.autograd.grad([grads[i] for i in live], [params[i] for i in live],
                                     grad_outputs=[v[i] for i in live], retain_graph=True, allow_unused=True)
            for i, h in zip(live, hv):
                if h is not None:
                    out[i] = h.detach()
        return reduce(out) if reduce is not None else out

    return hvp


def _power(hvp: HVP, v: Vector, iters: int, tol: float, shift: float) -> tuple[float, int]:
    """Power iteration on H − shift·I from unit ``v``: (Rayleigh quotient of H − shift·I, products used)."""
    est, used = math.nan, 0
    for used in range(1, iters + 1):
        hv = hvp(v)
        if shift:
            hv = [h - shift * x for h, x in zip(hv, v)]
        new = float(dot(v, hv))  # vᵀ(H − shift I)v with ‖v‖ = 1
        n = float(norm(hv))
        if n == 0 or not math.isfinite(n):  # v in the null space (or a non-finite Hessian): nothing to iterate
            return new, used
        v[:] = [h / n for h in hv]
        if math.isfinite(est) and abs(new - est) <= tol * max(abs(new), 1e-12):
            return new, used
        est = new
    return est, used


def top_eigenvalue(hvp: HVP, like: Sequence[torch.Tensor], iters: int = 20, *, tol: float = 1e-3,
                   generator: torch.Generator | None = None) -> tuple[float, int]:
    """The largest algebraic eigenvalue of the symmetric operator ``hvp`` and the products spent.

    Args:
      hvp: ``v -> H v`` on parameter-shaped lists (:func:`hvp_fn`).
      like: tensors giving the shapes, dtypes and devices of ``v``.
      iters: products per power iteration (at most ``2 * iters`` in all, when a shift is needed).
      tol: stop when the estimate changes by less than ``tol`` relative.
      generator: CPU generator of the random start vector (the caller's RNG streams stay untouched).
    """
    v = [torch.randn(p.shape, generator=generator, dtype=p.dtype).to(p.device) for p in like]
    n = float(norm(v))
    v = [x / n for x in v]
    start = [x.clone() for x in v]
    est, used = _power(hvp, v, iters, tol, 0.0)
    if est < 0:  # the dominant eigenvalue is negative: look for the top one of H - est·I (all >= ~0)
        shifted, more = _power(hvp, start, iters, tol, est)
        est, used = shifted + est, used + more
    return est, used


@contextmanager
def probe_mode(modules: Sequence[nn.Module]) -> Iterator[None]:
    """Eval mode (dropout off: every product sees one function), the math attention kernel (fused ones
    have no double backward), and the global RNGs saved and restored, so a probe changes nothing a
    training step would see."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    flags = [(m, m.training) for top in modules for m in top.modules()]
    devices = sorted({p.device.index for top in modules for p in top.parameters()
                      if p.device.type == "cuda" and p.device.index is not None})
    try:
        with torch.random.fork_rng(devices=devices), sdpa_kernel(SDPBackend.MATH):
            for top in modules:
                top.eval()
            yield
    finally:
        for m, training in flags:
            m.train(training)


def sharpness(loss_fn: Callable[[], torch.Tensor], params: Sequence[torch.Tensor], iters: int = 20, *,
              tol: float = 1e-3, seed: int = 0, reduce: Callable[[Vector], Vector] | None = None) -> tuple[float, int]:
    """λ_max of the Hessian of ``loss_fn()`` (a scalar, recomputed once with a graph) w.r.t. ``params``.

    Returns (sharpness, Hessian-vector products used). The start vector is drawn from a generator
    seeded with ``seed``, so the same weights and batch give the same value (resume-safe).
    Call it inside :func:`probe_mode` when the model has dropout or fused attention.
    """
    params = [p for p in params if p.requires_grad]
    if not params:
        return math.nan, 0
    with torch.enable_grad():
        loss = loss_fn()
        hvp = hvp_fn(loss, params, reduce)
        return top_eigenvalue(hvp, params, iters, tol=tol, generator=torch.Generator().manual_seed(seed))


def step_size(optimizer: torch.optim.Optimizer, before: Sequence[torch.Tensor], after: Sequence[torch.Tensor],
              grads: Sequence[torch.Tensor]) -> float:
    """The scalar step the optimiser just took, for ``lr_x_sharpness``.

    - :class:`~any2policy.train.adgd.AdGD`: its λ_k.
    - ``torch.optim.SGD`` without momentum: the group ``lr`` (one scalar step, as in GD).
    - anything else (Adam, AdamW): the *effective* step ‖θ_{k+1} − θ_k‖ / ‖g_k‖, the step plain GD would
      need to move as far as the update did (equal to the lr for GD; decoupled decay is part of the move).
    ``before``/``after`` are the parameters around the step, ``grads`` the (clipped) gradients it used.
    """
    from any2policy.train.adgd import AdGD

    if isinstance(optimizer, AdGD):
        return optimizer.last_step_size
    if isinstance(optimizer, torch.optim.SGD) and all(not g.get("momentum") for g in optimizer.param_groups):
        return float(optimizer.param_groups[0]["lr"])
    moved = norm([a - b for a, b in zip(after, before)])
    g = norm(grads)
    return float(moved / g) if float(g) > 0 else math.nan
