"""The continuous 6D rotation representation (Zhou et al., CVPR 2019)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Gram–Schmidt of two 3-vectors into a rotation matrix with columns (b1, b2, b3).

    Args:
        d6: (..., 6), the vectors a1 = d6[..., :3] and a2 = d6[..., 3:].

    Returns:
        (..., 3, 3) orthonormal, det +1.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (..., 6): its first two columns."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def rotation_angle_deg(r: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (...,) rotation angle in degrees."""
    tr = r.diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1.0, 1.0)))
