"""Shared building blocks: point-wise MLPs on channels-last tensors."""

from __future__ import annotations

import itertools

import torch
from torch import nn

from kittishape.ops import fused


class PointMLP(nn.Sequential):
    """Shared per-point MLP: (..., C_in) → (..., C_out), ReLU between (and after, if ``last_act``).

    Channels-last Linear layers (not Conv1d) so every layer is one matmul: the fast path for
    bf16/AMX on CPU. :meth:`fused` is the inference path of the refiner's local feature, whose
    first layer and max-pool the fused kernels fold in: each ``Linear → LayerNorm → ReLU`` one
    ``torch.mm`` and one fused pass (:mod:`kittishape.ops.fused`). Other MLP calls stay on the
    torch layers: fused there they were slower, and so was the encoder's concatenation folded
    into a per-cloud bias (docs/history.md).
    """

    def __init__(self, widths: tuple[int, ...] | list[int], last_act: bool = True) -> None:
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.Linear(a, b))
            if last_act or i < len(widths) - 2:
                layers.append(nn.LayerNorm(b))
                layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)

    def blocks(self) -> list[tuple[nn.Linear, nn.LayerNorm | None]]:
        """The layers as (Linear, LayerNorm or None) pairs (each LayerNorm is followed by a
        ReLU)."""
        mods = list(self)
        out, i = [], 0
        while i < len(mods):
            lin = mods[i]
            norm = mods[i + 1] if i + 1 < len(mods) and isinstance(mods[i + 1], nn.LayerNorm) \
                else None
            out.append((lin, norm))
            i += 3 if norm is not None else 1
        return out

    def fused(self, x: torch.Tensor, pool: bool = False, start: int = 0) -> torch.Tensor:
        """The fused path (callers check :func:`kittishape.ops.fused.usable`).

        Args:
            x: (..., P, C) (``pool``) or (..., C), the input of layer ``start``.
            pool: max over the P rows of each group after the last layer.
            start: skip the layers before this one (a caller ran them).
        """
        lead = x.shape[:-1]
        h = x.reshape(-1, x.shape[-1])
        if not h.is_contiguous():
            h = h.contiguous()
        blocks = self.blocks()[start:]
        group = x.shape[-2] if pool else 0
        for i, (lin, norm) in enumerate(blocks):
            last = i == len(blocks) - 1
            if norm is None:  # a plain Linear (the last layer, without activation)
                h = torch.nn.functional.linear(h, lin.weight, lin.bias)
                continue
            # intermediates (and a pooled layer's rows) in two alternating scratch buffers;
            # what the caller gets is always a fresh tensor
            slot = f"mlp{i % 2}" if pool or not last else None
            h = fused.ln_relu(fused.mm(h, lin.weight, slot), lin.bias, norm, group if last else 0)
        if pool and blocks[-1][1] is None:
            return h.view(*lead, h.shape[-1]).amax(dim=-2)
        return h.view(*(lead[:-1] if pool else lead), h.shape[-1])
