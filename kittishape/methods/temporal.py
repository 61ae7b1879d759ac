"""``temporal``: the paper's network, online, batched across tracklets."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kittishape import settings
from kittishape.geometry.alignment import alignment_box
from kittishape.methods.base import Capabilities, Completion, CompletionMethod, MethodOptions
from kittishape.methods.pose_gate import PoseGate, box_tilt_deg, gate_poses
from kittishape.model.network import TemporalCompletionNet, TrackState
from kittishape.tracking.frames import NormalisedFrame
from kittishape.tracking.smoother import SmootherConfig, smooth_boxes

WEIGHTS_NAME = "temporal_cpu512.safetensors"
SMOOTHED = "smoothed"  # the decision of a box the offline pass took from the smoothed tracklet


@dataclass
class TemporalState(TrackState):
    """A tracklet's network memory, and (offline) its boxes for the smoother.

    Attributes:
        boxes: the first pass's boxes, one tuple per completed frame: (frame, (4, 4) box pose
            in the sensor frame (metric), centre sigma m, heading sigma rad).
        smoothed: after the first pass, frame → the smoothed (4, 4) box pose.
    """

    boxes: list[tuple[int, np.ndarray, float, float]] = field(default_factory=list)
    smoothed: dict[int, np.ndarray] | None = None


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
        gate: how far each refined box may move from the tracker's
            (:mod:`kittishape.methods.pose_gate`); None: the registration's pose as it is.
            Offline, the first pass's gated boxes of each tracklet are smoothed forward and
            backward (:mod:`kittishape.tracking.smoother`) and the second pass places every
            frame by its smoothed box.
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
                 pose_refine: bool = True, gate: PoseGate | None = PoseGate(),
                 smoother: SmootherConfig = SmootherConfig()) -> None:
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
        self.gate = gate
        self.smoother = smoother
        self.input_points = self.net.cfg.n_points

    @classmethod
    def default_weights(cls) -> Path:
        return default_weights()

    @classmethod
    def build(cls, o: MethodOptions) -> TemporalMethod:
        return cls.from_weights(o.weights, precision=o.precision, device=o.device,
                                pad_to=o.batch_size, offline=o.offline,
                                pose_refine=o.pose_refine, align_iters=o.align_iters,
                                gate=PoseGate() if o.pose_gate else None)

    @property
    def passes(self) -> int:
        return 2 if self.offline else 1

    @property
    def smoothing(self) -> bool:
        """Whether the offline pass places the boxes by the smoothed tracklet."""
        return self.offline and self.pose_refine and self.gate is not None

    def next_pass(self, states: list[TrackState]) -> None:
        for s in states:  # the final memory seeds every frame of the replay
            s.replay, s.window = s.hidden, []
            if self.smoothing and isinstance(s, TemporalState):
                s.smoothed = _smooth(s.boxes, self.smoother)

    @classmethod
    def from_weights(cls, path: Path | None = None, precision: str = "fp32",
                     device: str = "cpu", **kw: Any) -> TemporalMethod:
        from kittishape.model.io import load_weights

        path = Path(path) if path else default_weights()
        net, info = load_weights(path, device=device)
        return cls(net, info, precision, device, weights=path, **kw)

    def config(self) -> dict:
        gate = None if self.gate is None else vars(self.gate)
        return {"method": self.name, "weights": str(self.weights), "refine": self.refine,
                "temporal": self.temporal, "align_iters": self.align_iters,
                "offline": self.offline, "pose_refine": self.pose_refine, "gate": gate,
                "smoother": vars(self.smoother) if self.smoothing else None,
                "model": self.net.cfg.to_dict(),
                "trained": {k: self.info.get(k) for k in ("stage", "steps", "date")}}

    def new_state(self, seed: int) -> TemporalState:
        return TemporalState()

    def step(self, states: list[TrackState], frames: list[NormalisedFrame]) -> list[Completion]:
        x = torch.as_tensor(np.stack([f.points for f in frames]), device=self.device)
        box = np.array([[f.row.l, f.row.w, f.row.h] for f in frames], np.float64)
        box /= np.array([f.scale for f in frames])[:, None]
        # each observed point once: the crop itself, or the input where it is a subset of it
        sources = [f.observed if len(f.observed) <= len(f.points) else f.points for f in frames]
        return self.complete(states, x.to(self.dtype), torch.as_tensor(box, dtype=torch.float32),
                             sources, [f.n_observed for f in frames], frames)

    def complete(self, states: list[TrackState], x: torch.Tensor,
                 box: torch.Tensor | None = None, sources: list[np.ndarray] | None = None,
                 n_observed: list[int] | None = None,
                 frames: list[NormalisedFrame] | None = None) -> list[Completion]:
        """(B, N, 3) inputs of ``len(states)`` tracklets → completions (states updated).

        ``box`` (B, 3): the tracker boxes' l, w, h / diagonal (read by networks with
        ``box_input``; ignored by the others). ``sources``: each input's distinct points, for
        the pose refinement (default: found in ``x``); ``n_observed``: each crop's distinct
        points, for the gate (default: the sources'). ``frames``: where each box is (the gate's
        upright test; offline, the smoother's boxes; without them the T-Net's tilt decides
        and nothing is smoothed).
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
            # a tracker's box is upright in the sensor frame; without the boxes, the T-Net's
            # answer is all there is to go by
            box_up = (None if frames is None or self.gate is None else
                      np.array([box_tilt_deg(f.obj_to_velo) < self.gate.tilt_gate_deg
                                for f in frames]))
            rot[:b], tr[:b], _ = refine_poses(sources, coarse, r0, t0,
                                              starts_for=None if box_up is None else ~box_up)
            if self.gate is not None:
                from kittishape.methods.registration import tilt_deg

                own = rot[:b].copy(), tr[:b].copy()
                n_obs = [len(s) for s in sources] if n_observed is None else n_observed
                upright = (box_up if box_up is not None
                           else [tilt_deg(r) < self.gate.tilt_gate_deg for r in r0])
                dims = (None if frames is None or self.gate.max_dims is None else
                        np.array([(f.row.l, f.row.w, f.row.h) for f in frames]))
                rot[:b], tr[:b], decisions = gate_poses(own[0], own[1], np.asarray(n_obs),
                                                        np.asarray(upright), self.gate, dims)
                if frames is not None and self.smoothing:
                    self._offline_boxes(states[:b], frames, rot, tr, n_obs, decisions)
            # the output's control points are observed points placed by the T-Net's pose: move
            # them with the correction, so the observation lands on itself under the refined
            # pose (the decoded points stay: they come from the shape code, not the pose)
            nc = self.net.cfg.n_control
            idx = out.enc.fps_order[:b, :nc].cpu().numpy()
            xc = np.take_along_axis(x[:b].double().cpu().numpy(), idx[:, :, None], axis=1)
            moved = (xc @ rot[:b].transpose(0, 2, 1) + tr[:b, None]
                     - xc @ r0.transpose(0, 2, 1) - t0[:, None])
            pts[:b, :nc] += moved.astype(np.float32)
            if self.gate is not None:
                return [Completion(points=pts[i], rotation=rot[i], translation=tr[i],
                                   network_pose=(own[0][i], own[1][i]), decision=decisions[i])
                        for i in range(b)]
        return [Completion(points=pts[i], rotation=rot[i], translation=tr[i]) for i in range(b)]

    def _offline_boxes(self, states: list[TrackState], frames: list[NormalisedFrame],
                       rot: np.ndarray, tr: np.ndarray, n_obs: list[int],
                       decisions: list[str]) -> None:
        """Offline: in the first pass keep each gated box for the smoother; in the second
        replace each alignment (``rot``, ``tr``, in place) by its smoothed box's."""
        cfg = self.smoother
        for i, (s, f) in enumerate(zip(states, frames)):
            if not isinstance(s, TemporalState):
                continue
            if s.smoothed is None:  # first pass
                # the box in the sensor frame: the tracker's box ∘ the inverse alignment
                pose = f.obj_to_velo @ alignment_box(rot[i], tr[i], f.scale)
                rng = float(np.hypot(*f.obj_to_velo[:2, 3]))
                # the tracker error model's noise for this range and crop; where the
                # network's box is used, no better is assumed
                s.boxes.append((f.frame, pose, cfg.centre_sigma(rng, n_obs[i]),
                                math.radians(cfg.heading_sigma_deg)))
            elif f.frame in s.smoothed:
                m = np.linalg.inv(f.obj_to_velo) @ s.smoothed[f.frame]  # box in tracker frame
                r = m[:3, :3].T
                rot[i], tr[i] = r, -r @ m[:3, 3] / f.scale
                decisions[i] = SMOOTHED


def _smooth(boxes: list[tuple[int, np.ndarray, float, float]], cfg: SmootherConfig
            ) -> dict[int, np.ndarray]:
    """A tracklet's first-pass boxes → frame → the smoothed box: each box turned about the
    sensor's vertical by its heading's correction and moved to its smoothed centre (so a
    tilted box keeps its tilt)."""
    if not boxes:
        return {}
    boxes = sorted(boxes, key=lambda b: b[0])
    frames = np.array([b[0] for b in boxes])
    poses = np.stack([b[1] for b in boxes])
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    centres, yaw_s = smooth_boxes(frames, poses[:, :3, 3], yaw, np.array([b[2] for b in boxes]),
                                  np.array([b[3] for b in boxes]), cfg)
    out = {}
    for k, f in enumerate(frames):
        d = yaw_s[k] - yaw[k]
        c, s = math.cos(d), math.sin(d)
        m = poses[k].copy()
        m[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ m[:3, :3]
        m[:3, 3] = centres[k]
        out[int(f)] = m
    return out
