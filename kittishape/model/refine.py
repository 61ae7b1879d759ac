"""Stage-2 refinement: local features over a sliding window, SE attention, graph deformation.

``P_in`` = FPS(P_align⁰, n_control) ∪ FPS(P_r, n_coarse) (the decoder emits exactly n_coarse
points, so the second FPS is the identity). Around every point p of P_in, FE groups the aligned
points of the current frame, and separately of the past frames of the window, inside a ball
(relative coordinates → shared MLP → max-pool). ``f_align = MLP[FE(p, P^t), FE(p, P^{t−i}), p,
is_control]``, ``f_refine = SE(f_align)``, and a GCN over the k-NN graph A of P_in regresses the
deformation: ``P_f = P_in + GCN(f_refine, A)``.
"""

from __future__ import annotations

import itertools

import torch
from torch import nn

from kittishape.model.config import ModelConfig
from kittishape.model.layers import PointMLP
from kittishape.ops import fused
from kittishape.ops.ball_query import ball_query, group
from kittishape.ops.knn import knn_indices


class LocalFeature(nn.Module):
    """FE(p, P): PointNet over the points of P in a ball around each centre p."""

    def __init__(self, widths: tuple[int, ...], radius: float, k: int) -> None:
        super().__init__()
        self.radius, self.k = radius, k
        self.mlp = PointMLP((3, *widths))

    def forward(self, centres: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """centres (B, M, 3), points (B, N, 3) → (B, M, C)."""
        idx = ball_query(centres, points, self.radius, self.k)
        first, norm = self.mlp.blocks()[0]
        if fused.usable(points) and norm is not None:
            # the first layer straight from the indices (the grouped coordinates are never
            # built), the rest on the (B·M·k, C) rows, max over each centre's k slots fused
            b, m, k = idx.shape
            h = fused.ball_linear_ln_relu(points, centres, idx, self.radius, first, norm,
                                          slot=None if len(self.mlp.blocks()) == 1 else "ball")
            if len(self.mlp.blocks()) == 1:
                return h.view(b, m, k, -1).amax(dim=2)
            return self.mlp.fused(h.view(b * m, k, -1), pool=True, start=1).view(b, m, -1)
        rel = (group(points, idx) - centres[:, :, None]) / self.radius
        return self.mlp(rel).max(dim=2).values


class SqueezeExcitation(nn.Module):
    """Channel attention over all points: (B, M, C) → (B, M, C) · σ(MLP(mean over M))."""

    def __init__(self, channels: int, reduction: int) -> None:
        super().__init__()
        hid = max(channels // reduction, 4)
        self.fc = nn.Sequential(nn.Linear(channels, hid), nn.ReLU(inplace=True),
                                nn.Linear(hid, channels), nn.Sigmoid())

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return f * self.fc(f.mean(dim=1))[:, None]


class GraphConv(nn.Module):
    """h'_i = ReLU(LN(W_s h_i + W_n · mean_{j ∈ A(i)} h_j))."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.self_w = nn.Linear(c_in, c_out)
        self.nbr_w = nn.Linear(c_in, c_out, bias=False)
        self.norm = nn.LayerNorm(c_out)

    def forward(self, h: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        """h (B, M, C), nbr (B, M, k) → (B, M, C_out)."""
        if fused.usable(h):
            # the neighbours' mean by one gather-and-average (embedding_bag), both products
            # into one buffer, then bias + LayerNorm + ReLU in one pass
            b, m, c = h.shape
            flat = h.reshape(b * m, c)
            rows = (nbr + torch.arange(b)[:, None, None] * m).reshape(b * m, -1)
            agg = torch.nn.functional.embedding_bag(rows, flat, mode="mean")
            y = torch.mm(flat, self.self_w.weight.t()).addmm_(agg, self.nbr_w.weight.t())
            return fused.ln_relu(y, self.self_w.bias, self.norm).view(b, m, -1)
        agg = group(h, nbr).mean(dim=2)
        return torch.relu(self.norm(self.self_w(h) + self.nbr_w(agg)))


class Refiner(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.fe = LocalFeature(cfg.fe_widths, cfg.ball_radius, cfg.ball_k)
        c_fe = cfg.fe_widths[-1]
        self.mlp = PointMLP((2 * c_fe + 4, *cfg.refine_widths))
        self.se = SqueezeExcitation(cfg.refine_widths[-1], cfg.se_reduction)
        widths = (cfg.refine_widths[-1], *cfg.gcn_widths)
        self.gcn = nn.ModuleList(GraphConv(a, b) for a, b in itertools.pairwise(widths))
        self.head = nn.Linear(widths[-1], 3)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, p_in: torch.Tensor, is_control: torch.Tensor, current: torch.Tensor,
                past: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Deform P_in.

        Args:
            p_in: (B, M, 3); is_control: (M,) bool, True for points taken from P_align⁰.
            current: (B, N, 3) P_align⁰ of this frame.
            past: (B, W·N, 3) the window's past aligned frames stacked (this frame if none).

        Returns:
            P_f (B, M, 3) and the graph A as neighbour indices (B, M, graph_k).
        """
        nbr = knn_indices(p_in.detach().float(), p_in.detach().float(), self.cfg.graph_k + 1)
        nbr = nbr[..., 1:]  # drop self
        flag = is_control.to(p_in.dtype)[None, :, None].expand(p_in.shape[0], -1, 1)
        f = torch.cat([self.fe(p_in, current), self.fe(p_in, past), p_in, flag], dim=-1)
        h = self.se(self.mlp(f))
        for layer in self.gcn:
            h = layer(h, nbr)
        offset = self.cfg.max_offset * torch.tanh(self.head(h).float())
        return p_in.float() + offset, nbr
