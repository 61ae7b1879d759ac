"""``temporal``: the paper's network, online, batched across tracklets."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from kittishape import settings
from kittishape.methods.base import Capabilities, Completion, CompletionMethod, MethodOptions
from kittishape.model.network import TemporalCompletionNet, TrackState
from kittishape.tracking.frames import NormalisedFrame

WEIGHTS_NAME = "temporal_cpu512.safetensors"


def default_weights() -> Path:
    """``$KITTISHAPE_WEIGHTS``, else the weights shipped in the repository's ``weights/``."""
    return settings.weights() or Path(__file__).resolve().parents[2] / "weights" / WEIGHTS_NAME


class TemporalMethod(CompletionMethod):
    """Temporal completion network; per-tracklet GRU memory and window in :class:`TrackState`.

    Args:
        precision: ``fp32`` or ``bf16`` (weights and activations cast to bfloat16: AMX matmuls).
        refine / temporal: the ablations (no stage 2; no memory and window).
        align_iters: T-Net passes (>1: each T-Net re-aligns its own output; see the encoder).
        offline: two passes over each tracklet; in the second every frame starts from the
            tracklet's final memory (its whole past and future) instead of its running memory.
        pose_refine: refine each alignment by ICP of the input onto the decoder's coarse
            completion (:mod:`kittishape.methods.registration`); the shapes are unchanged.
        pad_to: run every batch at this many rows (dummy rows discarded). Matrix products round
            differently at different row counts, so without it a tracklet's output would depend
            in its last bits on how many tracklets happen to share its batch (and a resumed run,
            which skips finished tracklets, would not reproduce an uninterrupted one). They
            round differently by row too: the stream keeps each crop's row
            (:mod:`kittishape.run.batches`).
    """

    name = "temporal"
    # torch releases the GIL in its ops (io_threads: reading and writing overlap them), and
    # the outputs do not depend on the torch thread count (concurrent_steps)
    capabilities = Capabilities(network=True, pose_refine=True, offline=True, realign=True,
                                io_threads=True, concurrent_steps=True)

    def __init__(self, net: TemporalCompletionNet, info: dict | None = None,
                 precision: str = "fp32", device: str = "cpu", refine: bool = True,
                 temporal: bool = True, weights: Path | None = None,
                 align_iters: int = 1, pad_to: int | None = None, offline: bool = False,
                 pose_refine: bool = True) -> None:
        self.precision, self.device = precision, torch.device(device)
        self.dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        self.net = net.to(self.device, self.dtype).eval()
        self.net.gru.float()  # the memory stays fp32: it integrates over a whole track
        self.info = info or {}
        self.refine, self.temporal = refine, temporal
        self.weights = weights
        self.align_iters = align_iters
        self.net.encoder.align_iters = align_iters
        self.pad_to = pad_to
        self.offline = offline
        self.pose_refine = pose_refine
        self.input_points = self.net.cfg.n_points

    @classmethod
    def default_weights(cls) -> Path:
        return default_weights()

    @classmethod
    def build(cls, o: MethodOptions) -> TemporalMethod:
        return cls.from_weights(o.weights, precision=o.precision, device=o.device,
                                pad_to=o.batch_size, offline=o.offline,
                                pose_refine=o.pose_refine, align_iters=o.align_iters)

    @property
    def passes(self) -> int:
        return 2 if self.offline else 1

    def next_pass(self, states: list[TrackState]) -> None:
        for s in states:  # the final memory seeds every frame of the replay
            s.replay, s.window = s.hidden, []

    @classmethod
    def from_weights(cls, path: Path | None = None, precision: str = "fp32",
                     device: str = "cpu", **kw: Any) -> TemporalMethod:
        from kittishape.model.io import load_weights

        path = Path(path) if path else default_weights()
        net, info = load_weights(path, device=device)
        return cls(net, info, precision, device, weights=path, **kw)

    def config(self) -> dict:
        return {"method": self.name, "weights": str(self.weights), "refine": self.refine,
                "temporal": self.temporal, "align_iters": self.align_iters,
                "offline": self.offline, "pose_refine": self.pose_refine,
                "model": self.net.cfg.to_dict(),
                "trained": {k: self.info.get(k) for k in ("stage", "steps", "date")}}

    def new_state(self, seed: int) -> TrackState:
        return TrackState()

    def step(self, states: list[TrackState], frames: list[NormalisedFrame]) -> list[Completion]:
        x = torch.as_tensor(np.stack([f.points for f in frames]), device=self.device)
        box = np.array([[f.row.l, f.row.w, f.row.h] for f in frames], np.float64)
        box /= np.array([f.scale for f in frames])[:, None]
        # each observed point once: the crop itself, or the input where it is a subset of it
        sources = [f.observed if len(f.observed) <= len(f.points) else f.points for f in frames]
        return self.complete(states, x.to(self.dtype), torch.as_tensor(box, dtype=torch.float32),
                             sources)

    def complete(self, states: list[TrackState], x: torch.Tensor,
                 box: torch.Tensor | None = None, sources: list[np.ndarray] | None = None
                 ) -> list[Completion]:
        """(B, N, 3) inputs of ``len(states)`` tracklets → completions (states updated).

        ``box`` (B, 3): the tracker boxes' l, w, h / diagonal (read by networks with
        ``box_input``; ignored by the others). ``sources``: each input's distinct points, for
        the pose refinement (default: found in ``x``).
        """
        box = box.to(self.device) if box is not None and self.net.cfg.box_input else None
        for s in states:
            if s.replay is not None:
                s.hidden = s.replay
        b = len(states)
        x = x.to(self.device, self.dtype)
        if self.pad_to is not None and b < self.pad_to:
            extra = self.pad_to - b
            x = torch.cat([x, x[:1].expand(extra, -1, -1)])
            box = None if box is None else torch.cat([box, box[:1].expand(extra, -1)])
            states = [*states, *(TrackState() for _ in range(extra))]
        out = self.net.step(states, x, refine=self.refine, temporal=self.temporal, box=box)
        pts = out.final.float().cpu().numpy()
        rot = out.rotation.double().cpu().numpy()
        tr = out.translation.double().cpu().numpy()
        if self.pose_refine:
            from kittishape.methods.registration import refine_poses

            if sources is None:  # the lifted input repeats points: ICP needs each once
                sources = [np.unique(s, axis=0) for s in x[:b].float().cpu().numpy()]
            coarse = out.coarse[:b].float().cpu().numpy()
            r0, t0 = rot[:b].copy(), tr[:b].copy()
            rot[:b], tr[:b], _ = refine_poses(sources, coarse, r0, t0)
            # the output's control points are observed points placed by the T-Net's pose: move
            # them with the correction, so the observation lands on itself under the refined
            # pose (the decoded points stay: they come from the shape code, not the pose)
            nc = self.net.cfg.n_control
            idx = out.enc.fps_order[:b, :nc].cpu().numpy()
            xc = np.take_along_axis(x[:b].double().cpu().numpy(), idx[:, :, None], axis=1)
            moved = (xc @ rot[:b].transpose(0, 2, 1) + tr[:b, None]
                     - xc @ r0.transpose(0, 2, 1) - t0[:, None])
            pts[:b, :nc] += moved.astype(np.float32)
        return [Completion(points=pts[i], rotation=rot[i], translation=tr[i]) for i in range(b)]
