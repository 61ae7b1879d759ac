"""Pose refinement by registration: the observed crop ICP'd onto the network's own completion.

The T-Net regresses the alignment in one shot; its residual is largest in roll and pitch under
the paper's ±20° disturbance. The decoder's coarse shape P_r is a whole car in the canonical
frame computed from the shape code alone, so registering the observed points onto it (from the
T-Net's pose) measures and removes that residual. P_r, not the refined P_f: P_f contains the
aligned input itself (its control points), onto which ICP would stay where it started.

A car on the road is upright. Where the T-Net finds the input upright (tilt below
``tilt_gate_deg``) ICP runs about z only (yaw and translation), and only its yaw is kept, applied
about the T-Net's centre, with the T-Net's roll and pitch: a full 6-DoF registration onto an
approximate shape adds ~1.5° of spurious tilt to an upright car, and its shift follows the
completion's extent (a completion 10 cm short moves the centre 5 cm), which made the centre
worse on the real meshes and on real KITTI while the yaw got better everywhere (measured,
docs/design.md). A tilted input (the paper's disturbance) is registered in 6 DoF, centre
included. Corrections beyond ``max_rot_deg`` / ``max_shift`` are refused (the T-Net's pose is
kept): ICP onto a wrong shape can slide.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class PoseRefineConfig:
    """Trimmed point-to-point ICP settings (normalised units: the box diagonal is 1)."""

    iterations: int = 30
    keep: float = 1.0  # fraction of the closest pairs used per iteration (1: every pair)
    tol: float = 1e-5  # stop once an iteration moves the points less than this (rms)
    tilt_gate_deg: float = 3.0  # T-Net tilt below this: yaw + translation only
    max_rot_deg: float = 20.0
    max_shift: float = 0.15


def tilt_deg(rot: np.ndarray) -> float:
    """Angle (degrees) between the canonical z axis and the input's z axis, for
    ``canonical = rot · input + t``: 0 for an upright alignment (any yaw)."""
    return math.degrees(math.acos(float(np.clip(rot[2, 2], -1.0, 1.0))))


def _kabsch(a: np.ndarray, b: np.ndarray, upright: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (r, t) minimising Σ‖r·a + t − b‖² for paired (K, 3) points; ``upright``: r about z."""
    ca, cb = a.mean(0), b.mean(0)
    a0, b0 = a - ca, b - cb
    if upright:
        th = math.atan2(float((a0[:, 0] * b0[:, 1] - a0[:, 1] * b0[:, 0]).sum()),
                        float((a0[:, 0] * b0[:, 0] + a0[:, 1] * b0[:, 1]).sum()))
        c, s = math.cos(th), math.sin(th)
        r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    else:
        u, _, vt = np.linalg.svd(a0.T @ b0)
        d = np.sign(np.linalg.det(vt.T @ u.T))
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


def refine_pose(source: np.ndarray, target: np.ndarray, rot: np.ndarray, trans: np.ndarray,
                cfg: PoseRefineConfig = PoseRefineConfig()
                ) -> tuple[np.ndarray, np.ndarray, bool]:
    """ICP of the input onto the canonical completion, from the T-Net's alignment.

    Args:
        source: (N, 3) the observed points in the tracker box's normalised frame.
        target: (M, 3) the completed shape in the canonical frame (the decoder's P_r).
        rot, trans: (3, 3), (3,) the T-Net's alignment, ``canonical = rot · input + trans``.

    Returns:
        The refined (rot, trans), and whether the refinement was accepted (False: the inputs
        returned unchanged).
    """
    src = np.asarray(source, np.float64)
    r0, t0 = np.asarray(rot, np.float64), np.asarray(trans, np.float64)
    if len(src) < 3 or len(target) < 3:
        return r0, t0, False
    upright = tilt_deg(r0) < cfg.tilt_gate_deg
    tree = cKDTree(np.asarray(target, np.float64))
    r, t = r0, t0
    for _ in range(cfg.iterations):
        y = src @ r.T + t
        d, j = tree.query(y)
        if cfg.keep < 1.0:
            m = d <= np.quantile(d, cfg.keep)
            y, j = y[m], j[m]
        dr, dt = _kabsch(y, tree.data[j], upright)
        r, t = dr @ r, dr @ t + dt
        moved = np.sqrt(np.mean(((y @ dr.T + dt) - y) ** 2))
        if moved < cfg.tol:
            break
    if upright:  # keep the T-Net's centre: yaw applied about it (see the module docstring)
        t = (r @ r0.T) @ t0
    step = r @ r0.T  # the correction, in the canonical frame
    angle = math.degrees(math.acos(float(np.clip((np.trace(step) - 1.0) / 2.0, -1.0, 1.0))))
    # where the input frame's origin lands, before and after: the shift of the box centre
    if (angle > cfg.max_rot_deg or np.linalg.norm(r.T @ t - r0.T @ t0) > cfg.max_shift
            or not np.all(np.isfinite(r))):
        return r0, t0, False
    return r, t, True
