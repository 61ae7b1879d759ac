"""Chamfer distance (the paper's equation: the sum of the two mean squared NN distances)."""

from __future__ import annotations

import numpy as np
import torch

from kittishape.ops.knn import nn_sq_dist


def chamfer_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Bidirectional Chamfer distance, mean of squared nearest-neighbour distances each way.

    Args:
        a: (B, N, 3) or (N, 3).
        b: (B, M, 3) or (M, 3).

    Returns:
        (B,) (or a scalar for unbatched input), in squared input units. Multiply by 1e4 for the
        paper's ×10⁴ figures.
    """
    unbatched = a.dim() == 2
    if unbatched:
        a, b = a[None], b[None]
    d_ab = nn_sq_dist(a, b).mean(dim=1)
    d_ba = nn_sq_dist(b, a).mean(dim=1)
    out = d_ab + d_ba
    return out[0] if unbatched else out


def chamfer_np(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance of two (N, 3) / (M, 3) numpy clouds, computed in float64."""
    ta = torch.as_tensor(np.asarray(a, np.float64))
    tb = torch.as_tensor(np.asarray(b, np.float64))
    return float(chamfer_distance(ta, tb))
