"""Huber (smooth-L1) loss on the norm of the translation error, δ = 2.0 as in the paper."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def translation_huber(t_pred: torch.Tensor, t_gt: torch.Tensor, delta: float = 2.0
                      ) -> torch.Tensor:
    """Huber(‖t_pred − t_gt‖, δ).

    Args:
        t_pred, t_gt: (B, 3).

    Returns:
        (B,).
    """
    err = (t_pred - t_gt).norm(dim=-1)
    return F.huber_loss(err, torch.zeros_like(err), reduction="none", delta=delta)
