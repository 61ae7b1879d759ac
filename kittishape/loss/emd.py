"""Earth mover's distance between point sets whose correspondence is known.

The aligned clouds ``P_align^i = R_i · P_i + T_i`` and their targets ``P_ogt^i`` are the *same*
input points (the same FPS indices), before and after the true alignment, so the bijection that
EMD searches for is known: point k ↔ point k. EMD is then exactly the mean distance between
corresponding points (no auction or Sinkhorn approximation, O(N)). See docs/design.md.
"""

from __future__ import annotations

import torch


def emd_corresponding(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance between corresponding points.

    Args:
        a, b: (B, N, 3), row k of ``a`` matched to row k of ``b``.

    Returns:
        (B,).
    """
    return (a - b).norm(dim=-1).mean(dim=-1)
