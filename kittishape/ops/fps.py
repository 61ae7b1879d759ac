"""Furthest point sampling."""

from __future__ import annotations

import numpy as np
import torch


def furthest_point_sample(points: torch.Tensor, k: int, start: int = 0) -> torch.Tensor:
    """Indices of ``k`` points chosen by iterative furthest point sampling.

    Deterministic (starts at index ``start``). FPS is greedy, so its order is prefix-consistent:
    the first k' < k indices are exactly ``furthest_point_sample(points, k')``, and FPS of that
    prefix subset gives the same prefix again; it is also invariant to rigid motions of the
    cloud. The network uses both facts to run one FPS for all its resolutions.

    Args:
        points: (B, N, 3).

    Returns:
        (B, k) int64.
    """
    b, n, _ = points.shape
    if k >= n:
        return torch.arange(n, device=points.device).expand(b, n).clone()
    if points.device.type == "cpu":
        return torch.from_numpy(_fps_numpy(points.detach().float().numpy(), k, start))
    pts = points.detach().float()
    idx = torch.empty(b, k, dtype=torch.long, device=points.device)
    dist = torch.full((b, n), float("inf"), device=points.device)
    cur = torch.full((b,), start, dtype=torch.long, device=points.device)
    ar = torch.arange(b, device=points.device)
    for i in range(k):
        idx[:, i] = cur
        d = ((pts - pts[ar, cur][:, None]) ** 2).sum(-1)
        torch.minimum(dist, d, out=dist)
        cur = dist.argmax(-1)
    return idx


def _fps_numpy(points: np.ndarray, k: int, start: int) -> np.ndarray:
    # coordinates as contiguous rows (B, 3, N): each step is a few vectorised passes over N,
    # ~4x faster on the CPU than the same loop in torch (per-op dispatch dominates there)
    p = np.ascontiguousarray(points.transpose(0, 2, 1))
    b, _, n = p.shape
    idx = np.empty((b, k), np.int64)
    dist = np.full((b, n), np.inf, np.float32)
    cur = np.full(b, start, np.int64)
    ar = np.arange(b)
    for i in range(k):
        idx[:, i] = cur
        d = p - p[ar, :, cur][:, :, None]
        d *= d
        np.minimum(dist, d[:, 0] + d[:, 1] + d[:, 2], out=dist)
        cur = dist.argmax(-1)
    return idx


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, K) → (B, K, C)."""
    return torch.gather(points, 1, idx[..., None].expand(-1, -1, points.shape[-1]))
