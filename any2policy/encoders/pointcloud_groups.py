"""Point-BERT-style grouping: farthest-point-sampled centres and k-nearest-neighbour groups, padding-aware.

Padded points (mask False) are never chosen as centres and never enter a group. A cloud with fewer
real points than `num_groups` yields that many distinct centres; the remaining slots are marked
invalid (mask False) so the policy's TokenLearner gives them zero weight.
"""

from __future__ import annotations

import torch


def farthest_point_sample(xyz: torch.Tensor, mask: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """xyz `[B, N, 3]`, mask `[B, N]` bool -> centre indices `[B, m]` long, valid `[B, m]` bool.

    Deterministic: starts from the first real point, then repeatedly takes the real point farthest
    from the chosen set (ties -> lowest index).
    """
    b, n, _ = xyz.shape
    idx = torch.zeros(b, m, dtype=torch.long, device=xyz.device)
    # Distance to the chosen set; -1 on padding so argmax never picks it while a real point is left.
    dist = torch.where(mask, torch.full((b, n), float("inf"), device=xyz.device), torch.full((b, n), -1.0, device=xyz.device))
    far = mask.float().argmax(1)  # first real point (0 when none is real; masked invalid below)
    rows = torch.arange(b, device=xyz.device)
    for i in range(m):
        idx[:, i] = far
        d = (xyz - xyz[rows, far][:, None]).pow(2).sum(-1)  # [B, N]
        dist = torch.where(mask, torch.minimum(dist, d), dist)
        far = dist.argmax(1)
    valid = torch.arange(m, device=xyz.device)[None] < mask.sum(1, keepdim=True)  # the first n_real are distinct
    return idx, valid


def group_points(xyz: torch.Tensor, mask: torch.Tensor, num_groups: int, group_size: int
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> neighbour indices `[B, G, k]`, centres `[B, G, 3]`, valid `[B, G]`.

    Neighbours are the k nearest real points of each centre; when a cloud has fewer than k real
    points the missing slots repeat the centre itself (a zero offset, harmless under max-pooling).
    """
    mask = mask.bool()
    centre_idx, valid = farthest_point_sample(xyz, mask, num_groups)
    centres = xyz.gather(1, centre_idx[..., None].expand(-1, -1, 3))  # [B, G, 3]
    d = torch.cdist(centres, xyz)  # [B, G, N]
    d = d.masked_fill(~mask[:, None], float("inf"))
    k = min(group_size, xyz.shape[1])
    nd, nbr = d.topk(k, dim=-1, largest=False)  # [B, G, k], nearest first (the centre itself at 0)
    nbr = torch.where(torch.isinf(nd), centre_idx[..., None].expand_as(nbr), nbr)
    if k < group_size:  # fewer points than k in the whole cloud: pad with the centre
        nbr = torch.cat([nbr, centre_idx[..., None].expand(-1, -1, group_size - k)], -1)
    return nbr, centres, valid
