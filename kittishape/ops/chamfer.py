"""Chamfer distance (the paper's equation: the sum of the two mean squared NN distances)."""

from __future__ import annotations

import torch

from kittishape.neighbours.search import chamfer_np
from kittishape.ops.knn import check_clouds, gathered_sq_dist, knn_exact, nn_sq_dist_naive

__all__ = ["chamfer_distance", "chamfer_distance_naive", "chamfer_np"]


def chamfer_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Bidirectional Chamfer distance, mean of squared nearest-neighbour distances each way.

    Nearest neighbours come from :mod:`kittishape.ops.knn` (exact; k-d trees on the CPU above
    B · N · M = 2¹³, the dense pass below that and on other devices), found without
    gradient; the distances are then taken from the gathered points, so the result is
    differentiable with respect to both clouds (each point's gradient goes to its nearest
    neighbour, the smaller index on ties).

    Args:
        a: (B, N, 3) or (N, 3).
        b: (B, M, 3) or (M, 3), same number of dimensions as ``a``.

    Returns:
        (B,) (or a scalar for unbatched input), in squared input units, ``a``'s dtype (float32
        for half inputs). Multiply by 1e4 for the paper's ×10⁴ figures.

    Raises:
        ValueError: shapes that do not fit or an empty cloud.
    """
    a, b, unbatched = _batched("chamfer_distance", a, b)
    d_ab = gathered_sq_dist(a, b, knn_exact(a, b, 1)[..., 0]).mean(dim=1)
    d_ba = gathered_sq_dist(b, a, knn_exact(b, a, 1)[..., 0]).mean(dim=1)
    out = d_ab + d_ba.to(d_ab.dtype)
    return out[0] if unbatched else out


def chamfer_distance_naive(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Dense reference of :func:`chamfer_distance` (B·N·M distances); tests only."""
    a, b, unbatched = _batched("chamfer_distance_naive", a, b)
    out = nn_sq_dist_naive(a, b).mean(dim=1) + nn_sq_dist_naive(b, a).mean(dim=1)
    return out[0] if unbatched else out


def _batched(op: str, a: torch.Tensor, b: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, bool]:
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dim() != b.dim():
        raise ValueError(f"{op}: a {tuple(a.shape)} and b {tuple(b.shape)} must both be "
                         "(N, 3) or both (B, N, 3)")
    unbatched = isinstance(a, torch.Tensor) and a.dim() == 2
    if unbatched:
        a, b = a[None], b[None]
    check_clouds(op, a, b)
    return a, b, unbatched
