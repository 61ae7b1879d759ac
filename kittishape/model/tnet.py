"""T-Nets: the input alignment (6D rotation + translation) and the feature transform (C × C)."""

from __future__ import annotations

import torch
from torch import nn

from kittishape.model.layers import PointMLP
from kittishape.ops.rotation6d import rotation_6d_to_matrix


class AlignTNet(nn.Module):
    """Regresses the alignment of a point cloud: ``P_align = R · P + T``.

    The paper's modified T-Net: a PointNet (shared MLP, max-pool, FC) whose head outputs a 6D
    rotation (Zhou et al.) and a 3D translation instead of an unconstrained 3×3 matrix, so R is
    always a rotation. The head starts at the identity.
    """

    def __init__(self, widths: tuple[int, ...], fc: tuple[int, ...]) -> None:
        super().__init__()
        self.mlp = PointMLP((3, *widths))
        self.fc = PointMLP((widths[-1], *fc))
        self.head = nn.Linear(fc[-1], 9)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0]))

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points (B, N, 3) → R (B, 3, 3), T (B, 3)."""
        g = self.mlp(points).max(dim=1).values
        out = self.head(self.fc(g)).float()
        return rotation_6d_to_matrix(out[:, :6]), out[:, 6:]


class FeatureTNet(nn.Module):
    """PointNet's feature transform: a C × C matrix applied to intermediate features."""

    def __init__(self, channels: int, widths: tuple[int, ...], fc: tuple[int, ...]) -> None:
        super().__init__()
        self.c = channels
        self.mlp = PointMLP((channels, *widths))
        self.fc = PointMLP((widths[-1], *fc))
        self.head = nn.Linear(fc[-1], channels * channels)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.copy_(torch.eye(channels).flatten())

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feats (B, N, C) → transformed feats (B, N, C) and the matrix (B, C, C)."""
        m = self.head(self.fc(self.mlp(feats).max(dim=1).values)).view(-1, self.c, self.c)
        return feats @ m.to(feats.dtype), m


def orthogonality_penalty(m: torch.Tensor) -> torch.Tensor:
    """PointNet's regulariser ‖I − M Mᵀ‖²_F for feature transforms: (B, C, C) → (B,)."""
    eye = torch.eye(m.shape[-1], device=m.device, dtype=m.dtype)
    return ((eye - m @ m.transpose(1, 2)) ** 2).sum(dim=(1, 2))
