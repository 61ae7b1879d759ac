"""Furthest point sampling.

Three implementations, one result: a C kernel on the CPU (``native/fps.c``, built by
``setup.py``), the NumPy loop it replaced (the reference, and the fallback where the kernel was
not built) and a torch loop for other devices. All three compute ``d = (dx² + dy²) + dz²`` in
float32 and take the **first** maximum of the running minimum distance (NumPy's and torch's
argmax rule), so they return identical indices, duplicates included: among copies of a point
the one with the smallest index is picked, and once every distinct point is taken (all
distances 0) every further pick is index 0.

Why not the ``fpsample`` package: its current release (1.0.2) has no wheel for this Python
(it builds from source with CMake), its exact loop takes the *last* of equal maxima, and 0.3.3's
(which has wheels) was slower than the batched NumPy loop; its bucket variants returned another
first index for ``start_idx=0``.
"""

from __future__ import annotations

import numpy as np
import torch

from kittishape.native import fps_kernel as _fps_native  # None: the NumPy loop, same indices


def furthest_point_sample(points: torch.Tensor, k: int, start: int = 0) -> torch.Tensor:
    """Indices of ``k`` points chosen by iterative furthest point sampling.

    Deterministic (starts at index ``start``; ties to the smallest index, see the module). FPS
    is greedy, so its order is prefix-consistent: the first k' < k indices are exactly
    ``furthest_point_sample(points, k')``, and FPS of that prefix subset gives the same prefix
    again; it is also invariant to rigid motions of the cloud (up to float32 rounding of the
    moved coordinates). The network uses both facts to run one FPS for all its resolutions.

    Args:
        points: (B, N, 3), finite; any float dtype (sampled in float32), any device.
        k: 1 ≤ k ≤ N. k = N gives the whole FPS order (a permutation while the points are
            distinct).
        start: the first index, 0 ≤ start < N.

    Returns:
        (B, k) int64, on the points' device.

    Raises:
        ValueError: points not (B, N, 3) or not finite, k or start out of range.
    """
    _check_fps(points, k, start)
    if points.device.type != "cpu":
        if not bool(torch.isfinite(points).all()):
            raise ValueError("furthest_point_sample: points must be finite")
        return _fps_torch(points, k, start)
    p = points.detach()
    # cast by NumPy: a torch cast or reduction runs on the intra-op pool, whose barrier stalls
    # for milliseconds on a busy machine (more than the whole kernel takes)
    p = np.asarray((p if p.dtype in (torch.float32, torch.float64) else p.float()).numpy(),
                   np.float32)
    if not np.isfinite(p).all():  # NaN would make the argmax rules disagree
        raise ValueError("furthest_point_sample: points must be finite")
    if _fps_native is None:
        return torch.from_numpy(_fps_numpy(p, k, start))
    # the clouds over the torch thread count (with passive OpenMP waits, an idle core is free)
    return torch.from_numpy(_fps_c(p, k, start, max(1, torch.get_num_threads())))


def _check_fps(points: torch.Tensor, k: int, start: int) -> None:
    if not isinstance(points, torch.Tensor) or points.dim() != 3 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise ValueError(f"furthest_point_sample: points must be (B, N, 3), got {shape}")
    n = points.shape[1]
    if not points.is_floating_point():
        raise ValueError(f"furthest_point_sample: points must be floating point, "
                         f"got {points.dtype}")
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= n:
        raise ValueError(f"furthest_point_sample: need 1 ≤ k ≤ N = {n}, got k = {k!r}")
    if not isinstance(start, int) or isinstance(start, bool) or not 0 <= start < n:
        raise ValueError(f"furthest_point_sample: need 0 ≤ start < N = {n}, got {start!r}")


def _soa(points: np.ndarray) -> np.ndarray:
    # coordinates as contiguous rows (B, 3, N): each step then streams three arrays
    return np.ascontiguousarray(points.transpose(0, 2, 1), dtype=np.float32)


def _fps_c(points: np.ndarray, k: int, start: int, threads: int = 1) -> np.ndarray:
    """(B, N, 3) float32 → (B, k) int64 with the C kernel; ``threads`` > 1 splits the clouds
    over threads (same indices)."""
    p = _soa(points)
    b, _, n = p.shape
    idx = np.empty((b, k), np.int64)
    _fps_native.fps(p, b, n, k, start, idx, int(threads))
    return idx


def _fps_numpy(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """Reference (and fallback): (B, N, 3) float32 → (B, k) int64, vectorised over the batch."""
    p = _soa(points)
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


def _fps_torch(points: torch.Tensor, k: int, start: int) -> torch.Tensor:
    """The same loop in torch for non-CPU devices: (B, N, 3) → (B, k) int64 on that device.

    The sum is spelt out in x, y, z order (a ``.sum(-1)`` may reduce in another order and round
    differently from the NumPy reference)."""
    pts = points.detach().float()
    b, n, _ = pts.shape
    dev = pts.device
    idx = torch.empty(b, k, dtype=torch.long, device=dev)
    dist = torch.full((b, n), float("inf"), device=dev)
    cur = torch.full((b,), start, dtype=torch.long, device=dev)
    ar = torch.arange(b, device=dev)
    for i in range(k):
        idx[:, i] = cur
        d = pts - pts[ar, cur][:, None]
        d = d * d
        torch.minimum(dist, d[..., 0] + d[..., 1] + d[..., 2], out=dist)
        cur = dist.argmax(-1)
    return idx


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, K) → (B, K, C)."""
    return torch.gather(points, 1, idx[..., None].expand(-1, -1, points.shape[-1]))
