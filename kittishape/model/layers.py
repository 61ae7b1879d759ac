"""Shared building blocks: point-wise MLPs on channels-last tensors."""

from __future__ import annotations

import itertools

from torch import nn


class PointMLP(nn.Sequential):
    """Shared per-point MLP: (..., C_in) → (..., C_out), ReLU between (and after, if ``last_act``).

    Channels-last Linear layers (not Conv1d) so every layer is one matmul: the fast path for
    bf16/AMX on CPU.
    """

    def __init__(self, widths: tuple[int, ...] | list[int], last_act: bool = True) -> None:
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.Linear(a, b))
            if last_act or i < len(widths) - 2:
                layers.append(nn.LayerNorm(b))
                layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)
