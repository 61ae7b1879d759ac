"""Ball query: the neighbours of each centre within a radius (PointNet++ style)."""

from __future__ import annotations

import torch

from kittishape.ops.knn import _sq_dists


def ball_query(centres: torch.Tensor, points: torch.Tensor, radius: float, k: int
               ) -> torch.Tensor:
    """Up to ``k`` nearest points of ``points`` within ``radius`` of every centre.

    Slots with no point in the ball repeat the nearest neighbour (so every centre gets ``k``
    indices and an empty ball still sees its closest point, as in PointNet++).

    Args:
        centres: (B, M, 3).
        points: (B, N, 3).

    Returns:
        (B, M, k) int64.
    """
    d = _sq_dists(centres, points)
    k = min(k, points.shape[1])
    dist, idx = d.topk(k, dim=-1, largest=False)
    outside = dist > radius * radius
    return torch.where(outside, idx[..., :1].expand_as(idx), idx)


def group(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, M, k) → (B, M, k, C)."""
    b, m, k = idx.shape
    flat = torch.gather(points, 1, idx.reshape(b, m * k, 1).expand(-1, -1, points.shape[-1]))
    return flat.reshape(b, m, k, points.shape[-1])
