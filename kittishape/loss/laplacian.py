"""Scale-dependent Laplacian loss: keep the local structure of a graph through a deformation.

For each vertex i with neighbours A(i) the scale-dependent Laplacian coordinate is
``δ_i = Σ_j w_ij (x_i − x_j)`` with ``w_ij = (1/‖x_i − x_j‖) / Σ_k (1/‖x_i − x_k‖)`` (weights
taken on the undeformed graph, so closer neighbours count more and the coordinate is
scale-aware). The loss is the mean ‖δ_i(P_f) − δ_i(P_in)‖²: the GCN may move points, but not
tear or crumple their neighbourhoods (GCC's use of it; see docs/design.md).
"""

from __future__ import annotations

import torch

from kittishape.ops.ball_query import group


def laplacian_coordinates(points: torch.Tensor, nbr: torch.Tensor, weights: torch.Tensor
                          ) -> torch.Tensor:
    """points (B, M, 3), nbr (B, M, k), weights (B, M, k) → δ (B, M, 3)."""
    diff = points[:, :, None, :] - group(points, nbr)
    return (weights[..., None] * diff).sum(dim=2)


def scale_dependent_weights(points: torch.Tensor, nbr: torch.Tensor, eps: float = 1e-6
                            ) -> torch.Tensor:
    """Inverse-distance weights, normalised per vertex: (B, M, k)."""
    d = (points[:, :, None, :] - group(points, nbr)).norm(dim=-1)
    w = 1.0 / (d + eps)
    return w / w.sum(dim=-1, keepdim=True)


def laplacian_loss(deformed: torch.Tensor, original: torch.Tensor, nbr: torch.Tensor
                   ) -> torch.Tensor:
    """Mean squared change of the scale-dependent Laplacian coordinates.

    Args:
        deformed, original: (B, M, 3) the same vertices after / before the deformation.
        nbr: (B, M, k) neighbour indices (the graph A).

    Returns:
        (B,).
    """
    w = scale_dependent_weights(original, nbr).detach()
    d_new = laplacian_coordinates(deformed, nbr, w)
    d_old = laplacian_coordinates(original, nbr, w)
    return ((d_new - d_old) ** 2).sum(-1).mean(-1)
