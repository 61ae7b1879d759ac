"""Ball query: the neighbours of each centre within a radius (PointNet++ style)."""

from __future__ import annotations

import torch

from kittishape.neighbours.search import knn_np
from kittishape.ops.knn import as_float64, check_clouds, knn_dense, tree_workers, use_tree


def ball_query(centres: torch.Tensor, points: torch.Tensor, radius: float, k: int
               ) -> torch.Tensor:
    """Up to ``k`` nearest points of ``points`` within ``radius`` of every centre.

    The k nearest points by the tie rule of :mod:`kittishape.ops.knn` (nearest first, equal
    distances by index); a slot whose point is farther than ``radius`` (d² > radius², float64)
    repeats slot 0, the nearest point, so every centre gets exactly ``k`` indices and an empty
    ball still sees its closest point (PointNet++). With k > N the slots past N repeat the
    nearest point too: the shape is always (B, M, k).

    Args:
        centres: (B, M, 3).
        points: (B, N, 3), N ≥ 1.
        radius: > 0, input units.
        k: ≥ 1.

    Returns:
        (B, M, k) int64 indices into ``points``, on the centres' device; no gradient.

    Raises:
        ValueError: shapes that do not fit, k < 1, radius ≤ 0.
    """
    check_clouds("ball_query", centres, points, k)
    if not radius > 0:
        raise ValueError(f"ball_query: radius must be > 0, got {radius!r}")
    if not use_tree(centres, points):
        return _ball_dense(centres, points, radius, k)
    # on the host (C kernel or cKDTree): small torch ops go through the intra-op pool, which
    # stalls on a busy machine
    idx, _ = knn_np(as_float64(centres), as_float64(points), k, bound=radius, ball=True,
                    workers=tree_workers())
    return torch.from_numpy(idx)


def _ball_dense(centres: torch.Tensor, points: torch.Tensor, radius: float, k: int
                ) -> torch.Tensor:
    kf = min(k, points.shape[1])
    idx, key = knn_dense(centres, points, kf)
    idx = torch.where(key > radius * radius, idx[..., :1], idx)
    if kf < k:
        idx = torch.cat([idx, idx[..., :1].expand(-1, -1, k - kf)], dim=-1)
    return idx


def ball_query_naive(centres: torch.Tensor, points: torch.Tensor, radius: float, k: int
                     ) -> torch.Tensor:
    """Dense reference of :func:`ball_query` (B·M·N float64 keys); tests only."""
    check_clouds("ball_query_naive", centres, points, k)
    return _ball_dense(centres, points, radius, k)


def group(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, M, k) → (B, M, k, C)."""
    b, m, k = idx.shape
    flat = torch.gather(points, 1, idx.reshape(b, m * k, 1).expand(-1, -1, points.shape[-1]))
    return flat.reshape(b, m, k, points.shape[-1])
