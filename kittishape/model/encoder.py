"""Stage-1 encoder: multi-resolution alignment and shape codes.

FPS takes the input to N, N/2 and N/4 points; each resolution has its own alignment T-Net and
PCN-style encoder (shared MLP, feature T-Net on the intermediate features, max-pool, the global
feature concatenated to every point, MLP, max-pool). The three codes are concatenated and reduced
by an MLP to the shape code S_final.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from kittishape.model.config import ModelConfig
from kittishape.model.layers import PointMLP
from kittishape.model.tnet import AlignTNet, FeatureTNet
from kittishape.ops.fps import furthest_point_sample, gather_points


class ResolutionEncoder(nn.Module):
    """Aligned points (B, n, 3) → shape code (B, C) and the feature transform (B, c, c)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c1 = cfg.enc_widths1[-1]
        self.mlp1 = PointMLP((3, *cfg.enc_widths1))
        self.ftnet = FeatureTNet(c1, cfg.ftnet_widths, cfg.tnet_fc)
        self.mlp2 = PointMLP((2 * c1, *cfg.enc_widths2))

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.mlp1(points)
        f, m = self.ftnet(f)
        g = f.max(dim=1, keepdim=True).values.expand_as(f)
        return self.mlp2(torch.cat([f, g], dim=-1)).max(dim=1).values, m


@dataclass
class EncoderOutput:
    """Per resolution i: indices into the input (B, N_i), R_i (B, 3, 3), T_i (B, 3),
    P_align^i (B, N_i, 3); the feature transforms; S_final (B, code_dim); the FPS order."""

    idx: list[torch.Tensor]
    rot: list[torch.Tensor]
    trans: list[torch.Tensor]
    aligned: list[torch.Tensor]
    feat_transforms: list[torch.Tensor]
    code: torch.Tensor
    fps_order: torch.Tensor  # (B, K) FPS order of the input; its prefixes are the resolutions


class MultiResolutionEncoder(nn.Module):
    """Per resolution: T-Net alignment, then the PCN-style encoder; codes reduced to S_final.

    ``align_iters`` > 1 applies each T-Net again to its own aligned output and composes the
    alignments (an inference-time choice: the T-Nets are trained on the mixture of no error,
    tracker error and the paper's disturbance, so they also see small residuals).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.align_iters = 1
        self.tnets = nn.ModuleList(AlignTNet(cfg.tnet_widths, cfg.align_fc or cfg.tnet_fc)
                                   for _ in range(cfg.n_resolutions))
        self.encoders = nn.ModuleList(ResolutionEncoder(cfg) for _ in range(cfg.n_resolutions))
        c = cfg.enc_widths2[-1] * cfg.n_resolutions + (3 if cfg.box_input else 0)
        self.reduce = PointMLP((c, cfg.code_dim, cfg.code_dim), last_act=False)

    def align(self, points: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor],
                                                   list[torch.Tensor], list[torch.Tensor],
                                                   torch.Tensor]:
        """The alignment alone: per resolution the indices into the input (B, N_i), R_i
        (B, 3, 3), T_i (B, 3) and P_align^i (B, N_i, 3) (float32), and the FPS order (B, K)."""
        b, n, _ = points.shape
        # nested FPS N → N/2 → N/4 equals prefixes of one FPS order (see ops.fps)
        order = self.fps_order(points)
        idx = [torch.arange(n, device=points.device).expand(b, n)]
        idx += [order[:, : n >> i] for i in range(1, self.cfg.n_resolutions)]
        clouds = [points] + [gather_points(points, i) for i in idx[1:]]
        rots, transs, aligned = [], [], []
        for cloud, tnet in zip(clouds, self.tnets):
            r, t = tnet(cloud)
            a = cloud.float() @ r.transpose(1, 2) + t[:, None]
            for _ in range(self.align_iters - 1):
                r2, t2 = tnet(a.to(points.dtype))
                r, t = r2 @ r, (r2 @ t[:, :, None])[:, :, 0] + t2
                a = cloud.float() @ r.transpose(1, 2) + t[:, None]
            rots.append(r)
            transs.append(t)
            aligned.append(a)
        return idx, rots, transs, aligned, order

    def forward(self, points: torch.Tensor, box: torch.Tensor | None = None) -> EncoderOutput:
        """points (B, N, 3), disturbed input in the tracker's normalised frame; box (B, 3) the
        tracker box's l, w, h / diagonal (used when ``cfg.box_input``)."""
        idx, rots, transs, aligned, order = self.align(points)
        fts, codes = [], []
        for a, enc in zip(aligned, self.encoders):
            code, m = enc(a.to(points.dtype))
            fts.append(m)
            codes.append(code)
        if self.cfg.box_input:
            if box is None:
                raise ValueError("this network reads the tracker box's l, w, h: pass box (B, 3)")
            codes.append(box.to(codes[0].dtype))
        return EncoderOutput(idx, rots, transs, aligned, fts, self.reduce(torch.cat(codes, -1)),
                             order)

    def fps_order(self, points: torch.Tensor) -> torch.Tensor:
        """(B, K) the FPS order of the input, long enough for every user of FPS downstream."""
        n = points.shape[1]
        k = max(n >> 1, self.cfg.n_control, self.cfg.n_fe)
        return furthest_point_sample(points, min(k, n))
