"""CSF: Contrastive Successor Features (Zheng, Tuyls, Peng, Eysenbach, ICLR 2025), and a DIAYN-style
baseline from the same code.

Symbols as in the paper (official code: Princeton-RL/contrastive-successor-features, ``MetraSf``):

    Δ    = φ(s') − φ(s)                 feature difference;   "state" parametrisation: Δ = φ(s')
    L_φ  = −mean_i( Δ_iᵀ z_i − ξ · logsumexp_j Δ_iᵀ z_j )    z_j, j = 1..256: fresh skills from Unif(S^{d−1})
    r    = Δᵀ z                         intrinsic reward (the −ξ·lse term is not part of it)
    ψ_k(s, a, z) ∈ R^d                  twin successor-feature critics, Q_k = ψ_kᵀ z
    y    = Δ + γ ψ̄_{k*}(s', a', z),   a' ~ π(·|s', z),   k* = argmin_k ψ̄_k(s', a', z)ᵀ z   (dones ignored)
    L_ψ  = Σ_k MSE(ψ_k(s, a, z), y)
    L_π  = mean( α log π(a|s, z) − min_k ψ_k(s, a, z)ᵀ z )
    L_α  = −mean( α (log π + H̄) ),  H̄ = −|A| / 2,  α0 = 0.01

The ``state`` parametrisation learns ``I(s'; z)`` (DIAYN-like: the skill is read from the state
itself, not from the transition); the identifiability paper's Fig. 2 contrasts it with CSF's
``I(s, s'; z)`` difference form, which identifies the state up to a linear map.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def feature_delta(phi_s: torch.Tensor, phi_next: torch.Tensor, parametrisation: str = "difference") -> torch.Tensor:
    """Δ ``[B, d]``: ``φ(s') − φ(s)`` (CSF) or ``φ(s')`` (``state``, DIAYN-style)."""
    if parametrisation == "difference":
        return phi_next - phi_s
    if parametrisation == "state":
        return phi_next
    raise ValueError(f"parametrisation {parametrisation!r}: expected difference or state")


def representation_loss(delta: torch.Tensor, z: torch.Tensor, negatives: torch.Tensor,
                        xi: float = 5.0) -> tuple[torch.Tensor, dict[str, float]]:
    """CSF's contrastive φ loss. ``delta, z [B, d]``; ``negatives [N, d]`` fresh unit skills."""
    pos = (delta * z).sum(-1)  # [B]   Δᵀz
    lse = torch.logsumexp(delta @ negatives.T, dim=-1)  # [B]   log Σ_j exp(Δᵀ z_j)
    loss = -(pos - xi * lse).mean()
    return loss, {"csf/loss_phi": float(loss.detach()), "csf/pos": float(pos.detach().mean()),
                  "csf/lse": float(lse.detach().mean())}


def intrinsic_reward(delta: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``r = Δᵀ z`` ``[B]``."""
    return (delta * z).sum(-1)


def successor_feature_target(delta: torch.Tensor, psi_next_target: torch.Tensor, z: torch.Tensor,
                             gamma: float | torch.Tensor) -> torch.Tensor:
    """``y = Δ + γ ψ̄_{k*}(s', a', z)`` ``[B, d]`` with ``psi_next_target [2, B, d]``; the head is the
    one whose value ``ψ̄_kᵀ z`` is smaller (clipped double-Q, per sample). `gamma`: a float, or the
    replay's per-sample discount ``γ·d [B]`` (0 after a terminal state: nothing bootstrapped past it)."""
    q = (psi_next_target * z).sum(-1)  # [2, B]
    k = q.argmin(0)  # [B]
    psi = psi_next_target.gather(0, k[None, :, None].expand(1, *psi_next_target.shape[1:]))[0]
    return delta + torch.as_tensor(gamma, dtype=psi.dtype, device=psi.device).reshape(-1, 1) * psi


def successor_feature_loss(psi: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``Σ_k MSE(ψ_k, y)`` for ``psi [2, B, d]``, ``target [B, d]`` (no gradient into the target)."""
    return sum(F.mse_loss(p, target.detach()) for p in psi)


def actor_loss(log_prob: torch.Tensor, psi: torch.Tensor, z: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """``mean(α log π − min_k ψ_kᵀ z)`` for ``psi [2, B, d]``."""
    q = (psi * z).sum(-1).min(0).values
    return (alpha.detach() * log_prob - q).mean()
