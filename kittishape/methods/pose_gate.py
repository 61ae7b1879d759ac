"""The pose gate: how much of the network's refined box to trust over the tracker's, per box.

The registration (:mod:`kittishape.registration`) gives each box a second estimate of its pose,
from the crop and the network's completion. On real KITTI that estimate is about as accurate as
the tracker's own box, and its errors are largely independent of the tracker's: regressing the
tracker's yaw error on the difference of the two estimates gives a weight of 0.46 on sequence
0000 and 0.53 on 0012 (fitted on each alone; docs/design.md, "The pose gate"). Two estimates
of equal accuracy and independent errors are best averaged, so the gate does just that, and
keeps the tracker's where the crop is too sparse for the registration to mean anything. A
heading needs more points than a centre (an edge, against a blob), so each has its own floor:

- an upright box with fewer than ``min_points`` crop points: the tracker's box (alignment =
  identity) — ``tracker``;
- an upright box (tilted less than ``tilt_gate_deg`` from the sensor's vertical: every tracker
  box is, KITTI's calibrations put them 0.6–0.9° off the velodyne's z; where the box's pose is
  not known, the T-Net's tilt, the registration's own test): the box is a tracker's, upright
  with a heading error of a degree or two. The centre in the ground plane
  = the tracker's + ``centre_weight`` × the network's shift (1: the network's centre, which beat
  the tracker's on both sequences), its height the tracker's (the crop is cut above the box's
  bottom, so the network never sees where the car meets the ground, and its height was the
  worse on 0000: 0.076 m against the tracker's 0.050); heading = the tracker's +
  ``yaw_weight`` × the registration's correction from ``yaw_min_points`` crop points on
  (``fused``), the tracker's below (``centre``); levelled, as the tracker's boxes are;
- an upright box longer, wider or taller than every box the network was trained on
  (``max_dims``): its heading as above, its centre the tracker's (``heading``). On real
  crops of a van (5.53 × 1.90 × 2.20 m) the network's centre was two to three times the
  perturbed box's error at every crop size, while its heading was still the better one;
- a tilted box (a disturbance no tracker makes, e.g. the paper's ±20°), whatever its points:
  the network's pose, as the registration left it (``network``): a box tilted by the
  disturbance is no prior worth keeping (on real crops under the paper's disturbance the
  network's pose beat the disturbed box at every crop size, under 10 points too). The T-Net's
  own tilt is no such evidence: on real upright boxes it exceeded 3° for a quarter of them
  (0000), where the tracker's box was still the better prior for the heading.

Nothing in the gate reads the registration's residual: on both real sequences neither how far
the registration lowered its residual nor where it ended predicted whether its heading was the
better one (correlation with the gain below 0.03 in magnitude).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kittishape.geometry.rotations import yaw_of

TRACKER, CENTRE, FUSED, NETWORK = "tracker", "centre", "fused", "network"  # the decisions
HEADING = "heading"  # a box beyond the training boxes: the tracker's centre, the gated heading
# (l, w, h) m: the training cars' largest (kittishape.sim.shapes.KITTI_CAR_DIMS' 99th
# percentiles, where sample_dims cuts) × the training's box slack (train --box-slack
# 0.04,0.10,0.05, weights/README.md): no larger box was ever the network's input
TRAINED_MAX_DIMS = (4.915 * 1.04, 1.878 * 1.10, 1.911 * 1.05)


@dataclass(frozen=True)
class PoseGate:
    """The gate's settings (see the module docstring; docs/design.md for how each was
    chosen: fitted on one real sequence, confirmed on the other)."""

    min_points: int = 30  # distinct crop points below which an upright box is the tracker's
    yaw_min_points: int = 50  # … below which an upright box keeps the tracker's heading
    yaw_weight: float = 0.5  # share of the registration's heading correction applied
    centre_weight: float = 1.0  # share of the network's centre shift applied
    tilt_gate_deg: float = 3.0  # a box tilted less than this is upright (a tracker's)
    max_dims: tuple[float, float, float] | None = TRAINED_MAX_DIMS  # (l, w, h) m; None: off


def box_tilt_deg(obj_to_sensor: np.ndarray) -> float:
    """Angle (°) between a box's vertical axis and the sensor's, for its (4, 4) pose."""
    z = np.asarray(obj_to_sensor, np.float64)[:3, 2]
    return math.degrees(math.acos(float(np.clip(z[2] / np.linalg.norm(z), -1.0, 1.0))))


def _rz(yaw: np.ndarray) -> np.ndarray:
    """(B,) radians → (B, 3, 3) rotations about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros((len(yaw), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = 1.0
    return out


def gate_poses(rot: np.ndarray, trans: np.ndarray, n_points: np.ndarray, upright: np.ndarray,
               gate: PoseGate = PoseGate(), dims: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Blend each network alignment with the tracker's (the identity), per the gate.

    Args:
        rot, trans: (B, 3, 3), (B, 3) the refined alignments, ``canonical = rot · input + t``
            in the tracker box's normalised frame (the tracker's own box: rot = I, t = 0).
        n_points: (B,) distinct points in each crop.
        upright: (B,) whether each box is upright (a tracker's: see the module docstring).
        dims: (B, 3) each tracker box's l, w, h in metres (None: none is beyond the training
            boxes).

    Returns:
        The gated rotations (B, 3, 3) and translations (B, 3), float64, and each box's decision
        (``tracker``, ``centre``, ``fused``, ``heading`` or ``network``).
    """
    r = np.array(rot, np.float64).reshape(-1, 3, 3)
    t = np.array(trans, np.float64).reshape(-1, 3)
    n = np.asarray(n_points).reshape(-1)
    up = np.asarray(upright, bool).reshape(-1)
    weak = up & (n < gate.min_points)
    fuse = up & ~weak
    turn = n >= gate.yaw_min_points
    big = np.zeros(len(n), bool)
    if dims is not None and gate.max_dims is not None:
        big = fuse & (np.asarray(dims, np.float64).reshape(-1, 3) > gate.max_dims).any(1)
    decision = [TRACKER if w else HEADING if g else (FUSED if y else CENTRE) if f else NETWORK
                for w, f, y, g in zip(weak, fuse, turn, big)]
    r[weak], t[weak] = np.eye(3), 0.0
    if fuse.any():
        # the box in the tracker's frame: axes rotᵀ, centre −rotᵀ t; its heading and centre
        # moved part of the way from the tracker's (0, origin), then turned back into an
        # alignment
        rf, tf = r[fuse], t[fuse]
        heading = np.where(turn[fuse], gate.yaw_weight, 0.0) * yaw_of(rf.transpose(0, 2, 1))
        # a box beyond the training boxes takes none of the network's shift
        weight = np.where(big[fuse], 0.0, gate.centre_weight)[:, None]
        centre = -weight * np.einsum("bji,bj->bi", rf, tf)
        centre[:, 2] = 0.0  # the tracker's height (the box frame's z is up)
        rg = _rz(heading).transpose(0, 2, 1)
        r[fuse], t[fuse] = rg, -np.einsum("bij,bj->bi", rg, centre)
    return r, t, decision
