"""The global temporal unit: a GRU over the shape code (its hidden state is the track's memory)."""

from __future__ import annotations

import torch
from torch import nn


class ShapeGRU(nn.Module):
    """``S' , h = GRU(S_final, h)``; S' is the last layer's new hidden state."""

    def __init__(self, code_dim: int, layers: int) -> None:
        super().__init__()
        self.layers = layers
        self.gru = nn.GRU(code_dim, code_dim, num_layers=layers, batch_first=True)

    def forward(self, code: torch.Tensor, hidden: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """code (B, C), hidden (layers, B, C) or None → S' (B, C), new hidden (layers, B, C)."""
        out, h = self.gru(code[:, None].float(), None if hidden is None else hidden.float())
        return out[:, 0], h
