"""Nearest-neighbour queries between point clouds (dense, chunked to bound memory)."""

from __future__ import annotations

import torch


def _sq_dists(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N, 3), (B, M, 3) → (B, N, M) squared distances in one matmul.

    [a, |a|², 1] · [−2b, 1, |b|²] = |a|² − 2ab + |b|²: a single output pass instead of three
    full-size temporaries (the matrix is memory-bound at 2048²); clamped, as rounding can dip
    below zero.
    """
    if a.dtype in (torch.float16, torch.bfloat16):  # neighbour ranks need the precision
        a, b = a.float(), b.float()
    b = b.to(a.dtype)
    one_a = torch.ones_like(a[..., :1])
    one_b = torch.ones_like(b[..., :1])
    aa = torch.cat([a, (a * a).sum(-1, keepdim=True), one_a], dim=-1)
    bb = torch.cat([-2.0 * b, one_b, (b * b).sum(-1, keepdim=True)], dim=-1)
    return (aa @ bb.transpose(-1, -2)).clamp_min_(0.0)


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
