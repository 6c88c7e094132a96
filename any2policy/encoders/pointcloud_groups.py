"""Point-BERT-style grouping: farthest-point-sampled centres and k-nearest-neighbour groups, padding-aware.

Padded points (mask False) are never chosen as centres and never enter a group. A cloud with fewer
real points than `num_groups` yields that many distinct centres; the remaining slots are marked
invalid (mask False) so the policy's TokenLearner gives them zero weight.
"""

from __future__ import annotations

import numpy as np
import torch


def farthest_point_sample(xyz: torch.Tensor, mask: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """xyz `[B, N, 3]`, mask `[B, N]` bool -> centre indices `[B, m]` long, valid `[B, m]` bool.

    Vanilla FPS over the real points only (`fpsample`, compiled: ~1 ms per 1024-point cloud where a
    torch loop of m steps takes ~90 ms), deterministic: it starts from the first real point and then
    repeatedly takes the real point farthest from the chosen set. Clouds with n_real < m fill the
    remaining slots with their first centre, marked invalid.
    """
    import fpsample

    b = xyz.shape[0]
    idx = torch.zeros(b, m, dtype=torch.long)
    valid = torch.zeros(b, m, dtype=torch.bool)
    pts, real = xyz.detach().cpu().numpy(), mask.cpu().numpy()
    for i in range(b):
        where = np.flatnonzero(real[i])
        n = min(m, len(where))
        if n == 0:
            continue
        chosen = where[fpsample.fps_sampling(np.ascontiguousarray(pts[i, where], np.float32), n, start_idx=0).astype(np.int64)]
        idx[i, :n] = torch.from_numpy(chosen)
        idx[i, n:] = int(chosen[0])
        valid[i, :n] = True
    return idx.to(xyz.device), valid.to(xyz.device)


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
