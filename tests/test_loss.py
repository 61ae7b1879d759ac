"""The losses: Chamfer, EMD with known correspondence, translation Huber, Laplacian."""

from __future__ import annotations

import pytest
import torch

from kittishape.loss import chamfer_distance, emd_corresponding, laplacian_loss, translation_huber
from kittishape.ops import knn_indices


def test_losses():
    torch.manual_seed(0)
    a = torch.rand(2, 100, 3)
    assert torch.allclose(chamfer_distance(a, a), torch.zeros(2), atol=1e-6)  # fp32 rounding
    assert float(chamfer_distance(a[0].double(), a[0].double())) < 1e-14
    b = a + torch.tensor([0.1, 0, 0])
    assert torch.allclose(emd_corresponding(a, b), torch.full((2,), 0.1))
    # CD of a 0.1 shift is at most 2 · 0.01 and positive
    cd = chamfer_distance(a, b)
    assert (cd > 0).all() and (cd <= 0.02 + 1e-6).all()
    h = translation_huber(torch.zeros(1, 3), torch.tensor([[3.0, 4.0, 0.0]]), delta=2.0)
    assert float(h) == pytest.approx(2.0 * (5.0 - 1.0))  # linear part of Huber past δ
    nbr = knn_indices(a, a, 6)[..., 1:]
    assert torch.allclose(laplacian_loss(a + 0.3, a, nbr), torch.zeros(2), atol=1e-10)
    assert (laplacian_loss(a + 0.01 * torch.randn_like(a), a, nbr) > 0).all()
