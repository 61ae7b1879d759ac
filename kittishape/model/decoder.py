"""Stage-1 decoder: shape code → coarse complete cloud P_r (fully connected, as PCN / GCC)."""

from __future__ import annotations

import torch
from torch import nn

from kittishape.model.layers import PointMLP


class CoarseDecoder(nn.Module):
    def __init__(self, code_dim: int, widths: tuple[int, ...], n_points: int) -> None:
        super().__init__()
        self.n = n_points
        self.mlp = PointMLP((code_dim, *widths))
        self.out = nn.Linear(widths[-1], 3 * n_points)

    def forward(self, code: torch.Tensor) -> torch.Tensor:
        """code (B, C) → P_r (B, n_points, 3)."""
        return self.out(self.mlp(code)).view(-1, self.n, 3)
