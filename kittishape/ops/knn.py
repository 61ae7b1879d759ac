"""Nearest-neighbour queries between point clouds (dense, chunked to bound memory)."""

from __future__ import annotations

import torch


def _sq_dists(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # |a|² + |b|² − 2ab, clamped: the expansion is fast but can dip below zero by rounding
    d = (a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(-2) - 2 * a @ b.transpose(-1, -2)
    return d.clamp_min_(0.0)


def nn_sq_dist(a: torch.Tensor, b: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Squared distance from every point of ``a`` to its nearest neighbour in ``b``.

    Args:
        a: (B, N, 3) queries.
        b: (B, M, 3) references.

    Returns:
        (B, N), differentiable with respect to both inputs.
    """
    out = [
        _sq_dists(a[:, i : i + chunk], b).min(dim=-1).values for i in range(0, a.shape[1], chunk)
    ]
    return torch.cat(out, dim=1)


def knn_indices(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest points of ``ref`` for every point of ``query``.

    Args:
        query: (B, N, 3).
        ref: (B, M, 3).

    Returns:
        (B, N, k) int64, nearest first.
    """
    return _sq_dists(query, ref).topk(k, dim=-1, largest=False).indices
