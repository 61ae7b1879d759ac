"""Pose refinement by registration: the observed crop ICP'd onto the network's own completion.

The T-Net regresses the alignment in one shot; its residual is largest in roll and pitch under
the paper's ±20° disturbance. The decoder's coarse shape P_r is a whole car in the canonical
frame computed from the shape code alone, so registering the observed points onto it (from the
T-Net's pose) measures and removes that residual. P_r, not the refined P_f: P_f contains the
aligned input itself (its control points), onto which ICP would stay where it started.

A car on the road is upright. Where the T-Net finds the input upright (tilt below
``tilt_gate_deg``) ICP runs about z only (yaw and translation), and only its yaw is kept, applied
about the T-Net's centre, and the car is levelled (``level``: roll and pitch 0, as the tracker's
own boxes are): a full 6-DoF registration onto an
approximate shape adds ~1.5° of spurious tilt to an upright car, and its shift follows the
completion's extent (a completion 10 cm short moves the centre 5 cm), which made the centre
worse on the real meshes and on real KITTI while the yaw got better everywhere
(docs/history.md). A tilted input (the paper's disturbance) is registered in 6 DoF, centre
included. Corrections beyond ``max_rot_deg`` / ``max_shift`` are refused (the T-Net's pose is
kept): ICP onto a wrong shape can slide. A one-sided crop barely turns in roll and pitch under
point-to-point ICP, so a tilted input is registered from a grid of roll / pitch starts too
(``tilt_starts``), the end closest to the completion kept, then turned by point-to-plane ICP
(:func:`point_to_plane`), which slides along the body where point-to-point sticks
(:func:`refine_poses`).

:func:`refine_pose` is the reference (one object, NumPy and cKDTree); :func:`refine_poses` runs a
batch through the C kernel ``_nn_native.icp`` where it is built (the same loop: the grid's exact
nearest neighbour, and Horn's quaternion rotation in place of the SVD: the same rotation), about
ten times faster, and falls back to the reference otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from kittishape.geometry.rotations import euler_to_matrix, rotation_angle, yaw_of
from kittishape.native import nn_kernel as _nn_native  # None: refine_poses loops in NumPy

_NATIVE = _nn_native is not None  # tests switch it off


@dataclass(frozen=True)
class PoseRefineConfig:
    """Trimmed point-to-point ICP settings (normalised units: the box diagonal is 1)."""

    iterations: int = 30
    keep: float = 1.0  # fraction of the closest pairs used per iteration (1: every pair)
    tol: float = 1e-5  # stop once an iteration moves the points less than this (rms)
    tilt_gate_deg: float = 3.0  # T-Net tilt below this: yaw + translation only
    max_rot_deg: float = 20.0
    max_shift: float = 0.15
    level: bool = True  # an upright car is levelled: the T-Net's roll and pitch set to 0
    # a tilted input is registered from the T-Net's pose turned by each of these (roll, pitch)
    # offsets too (degrees, about the crop's centre), and the end with the lowest residual kept
    tilt_starts: tuple[tuple[float, float], ...] = tuple(
        (r, p) for r in (-10.0, -5.0, 0.0, 5.0, 10.0) for p in (-5.0, 0.0, 5.0))
    # … then point-to-plane ICP from the kept end (the completion's PCA normals): it slides
    # along the body where point-to-point sticks
    tilt_plane: bool = True
    plane_iterations: int = 40
    plane_keep: float = 0.9  # fraction of the closest pairs each point-to-plane step uses
    plane_k: int = 12  # neighbours of a normal
    plane_centre: bool = False  # False: the point-to-plane step turns the crop about its centroid


def tilt_deg(rot: np.ndarray) -> float:
    """Angle (degrees) between the canonical z axis and the input's z axis, for
    ``canonical = rot · input + t``: 0 for an upright alignment (any yaw)."""
    return math.degrees(math.acos(float(np.clip(rot[2, 2], -1.0, 1.0))))


def _level(r: np.ndarray) -> np.ndarray:
    """(B, 3, 3) the rotations about z with the yaw of each of ``r`` (B, 3, 3): roll, pitch 0."""
    yaw = yaw_of(r)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros_like(r)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = 1.0
    return out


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
    rs, ts, ok = _finish(r[None], t[None], r0[None], t0[None], np.array([upright]),
                         np.array([np.all(np.isfinite(r))]), cfg)
    return rs[0], ts[0], bool(ok[0])


def _finish(r: np.ndarray, t: np.ndarray, r0: np.ndarray, t0: np.ndarray, up: np.ndarray,
            valid: np.ndarray, cfg: PoseRefineConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """After the ICP iterations, (B, 3, 3) / (B, 3) each: upright objects keep the T-Net's
    centre (their yaw applied about it) and are levelled; corrections beyond the config's bounds,
    non-finite results and objects not ``valid`` (B,) are refused. Returns rots, trans, accepted."""
    if cfg.level:
        r = np.where(up[:, None, None], _level(r), r)
    step = r @ r0.transpose(0, 2, 1)  # the corrections, in the canonical frame
    t = np.where(up[:, None], (step @ t0[:, :, None])[:, :, 0], t)
    angle = np.degrees(rotation_angle(step))
    # where the input frame's origin lands, before and after: the shift of the box centre
    shift = np.linalg.norm((r.transpose(0, 2, 1) @ t[:, :, None] - r0.transpose(0, 2, 1)
                            @ t0[:, :, None])[:, :, 0], axis=1)
    ok = (valid & ~(angle > cfg.max_rot_deg) & ~(shift > cfg.max_shift)
          & np.isfinite(r).all(axis=(1, 2)))
    return np.where(ok[:, None, None], r, r0), np.where(ok[:, None], t, t0), ok


def refine_poses(sources: list[np.ndarray], targets: np.ndarray, rots: np.ndarray,
                 trans: np.ndarray, cfg: PoseRefineConfig = PoseRefineConfig(), workers: int = 1,
                 starts_for: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`refine_poses_once`, and for tilted inputs (the T-Net's tilt at least
    ``cfg.tilt_gate_deg``) again from each of ``cfg.tilt_starts``: the accepted end whose crop
    lies closest to the completion (mean nearest-neighbour distance) is kept. ``starts_for``
    (B,) bool narrows which inputs may take the extra starts (the pipeline: those whose box is
    tilted; a tracker's upright box is levelled by the pose gate whatever the tilt).

    Point-to-point ICP of a one-sided crop stops where it starts in roll and pitch: from the
    T-Net's pose it removed a fifth of the residual tilt on sim-v3 test cars, also onto the true
    shape (docs/history.md, "The T-Nets' tilt"). Upright inputs (every tracker's box) take one
    start, as before. Same arguments and returns as :func:`refine_poses_once`.
    """
    r, t, ok = refine_poses_once(sources, targets, rots, trans, cfg, workers)
    b = len(sources)
    if b == 0 or not cfg.tilt_starts:
        return r, t, ok
    r0 = np.asarray(rots, np.float64).reshape(b, 3, 3)
    t0 = np.asarray(trans, np.float64).reshape(b, 3)
    tilted = np.array([tilt_deg(x) >= cfg.tilt_gate_deg for x in r0])
    tilted &= np.array([len(s) >= 3 for s in sources])
    if starts_for is not None:
        tilted &= np.asarray(starts_for, bool).reshape(-1)
    if not tilted.any():
        return r, t, ok
    idx = np.flatnonzero(tilted)
    tgt = np.asarray(targets, np.float64).reshape(b, -1, 3)
    src = [np.asarray(sources[i], np.float64) for i in idx]
    trees = [cKDTree(tgt[i]) for i in idx]

    def residual(rr: np.ndarray, tt: np.ndarray) -> np.ndarray:
        return np.array([tree.query(s @ rr[k].T + tt[k])[0].mean()
                         for k, (s, tree) in enumerate(zip(src, trees))])

    best_r, best_t, best_ok = r[idx].copy(), t[idx].copy(), ok[idx].copy()
    best_e = np.where(best_ok, residual(best_r, best_t), np.inf)
    # about the crop's centre in the canonical frame, so a start turns the car, not moves it
    cent = np.stack([(s @ r0[i].T + t0[i]).mean(0) for s, i in zip(src, idx)])
    for roll, pitch in cfg.tilt_starts:
        if roll == 0.0 and pitch == 0.0:
            continue
        q = euler_to_matrix(np.radians(np.array([roll, pitch, 0.0])))
        rs = q[None] @ r0[idx]
        ts = (q[None] @ (t0[idx] - cent)[:, :, None])[:, :, 0] + cent
        rr, tt, _ = refine_poses_once(src, tgt[idx], rs, ts, replace(cfg, max_rot_deg=math.inf,
                                                                    max_shift=math.inf,
                                                                    tilt_gate_deg=-1.0), workers)
        # the bounds hold against the T-Net's pose, not the start's
        rr, tt, good = _finish(rr, tt, r0[idx], t0[idx], np.zeros(len(idx), bool),
                               np.ones(len(idx), bool), replace(cfg, level=False))
        e = np.where(good, residual(rr, tt), np.inf)
        m = e < best_e
        best_r[m], best_t[m], best_ok[m], best_e[m] = rr[m], tt[m], True, e[m]
    if cfg.tilt_plane:
        for k, i in enumerate(idx):
            if not best_ok[k]:
                continue
            rp, tp = point_to_plane(src[k], trees[k], surface_normals(trees[k], cfg.plane_k),
                                    best_r[k], best_t[k], cfg)
            if not cfg.plane_centre:  # the crop's centroid stays where point-to-point put it
                c = src[k].mean(0)
                tp = best_r[k] @ c + best_t[k] - rp @ c
            rp, tp, good = _finish(rp[None], tp[None], r0[i:i + 1], t0[i:i + 1],
                                   np.zeros(1, bool), np.ones(1, bool), replace(cfg, level=False))
            if good[0]:
                best_r[k], best_t[k] = rp[0], tp[0]
    r, t, ok = r.copy(), t.copy(), ok.copy()
    r[idx], t[idx], ok[idx] = best_r, best_t, best_ok
    return r, t, ok


def surface_normals(tree: cKDTree, k: int) -> np.ndarray:
    """(M, 3) unit normals of the points of ``tree`` (the smallest principal axis of each
    point's k nearest; unoriented)."""
    pts = tree.data
    _, j = tree.query(pts, min(k, len(pts)))
    nb = pts[j] - pts[j].mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("mki,mkj->mij", nb, nb))
    return vec[:, :, 0]


def point_to_plane(src: np.ndarray, tree: cKDTree, normals: np.ndarray, r: np.ndarray,
                   t: np.ndarray, cfg: PoseRefineConfig) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-plane ICP (Gauss-Newton on the linearised rotation) of ``src`` (N, 3)
    onto the points of ``tree`` with ``normals`` (M, 3), from ``canonical = r · src + t``."""
    r, t = np.array(r, np.float64), np.array(t, np.float64)
    for _ in range(cfg.plane_iterations):
        y = src @ r.T + t
        d, j = tree.query(y)
        m = d <= np.quantile(d, cfg.plane_keep)
        y, q, n = y[m], tree.data[j[m]], normals[j[m]]
        a = np.c_[np.cross(y, n), n]
        if len(a) < 6:  # too few pairs to fix six unknowns
            break
        x = np.linalg.lstsq(a, ((q - y) * n).sum(1), rcond=None)[0]  # min-norm where singular
        th = float(np.linalg.norm(x[:3]))
        dr = np.eye(3)
        if th > 1e-12:  # Rodrigues of the small rotation x[:3]
            kx = np.cross(np.eye(3), x[:3] / th)
            dr = np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx
        r, t = dr @ r, dr @ t + x[3:]
        if th < 1e-7 and np.linalg.norm(x[3:]) < 1e-7:
            break
    return r, t


def refine_poses_once(sources: list[np.ndarray], targets: np.ndarray, rots: np.ndarray,
                      trans: np.ndarray, cfg: PoseRefineConfig = PoseRefineConfig(),
                      workers: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`refine_pose` for a batch: the iterations in the C kernel where it is built.

    Args:
        sources: B arrays (N_i, 3), each object's observed points (any N_i; fewer than 3: refused).
        targets: (B, M, 3) the completions; rots (B, 3, 3), trans (B, 3) the T-Net's alignments.
        workers: threads over the objects (native path).

    The native path refuses an object with non-finite points (the reference raises).

    Returns:
        rots (B, 3, 3), trans (B, 3) refined (the input's where refused), accepted (B,) bool.
    """
    b = len(sources)
    r0 = np.asarray(rots, np.float64).reshape(b, 3, 3)
    t0 = np.asarray(trans, np.float64).reshape(b, 3)
    tgt = np.ascontiguousarray(targets, np.float64).reshape(b, np.shape(targets)[-2], 3)
    m = tgt.shape[1]
    # trimmed ICP: the reference only (as are the empty cases, refused there)
    if not _NATIVE or cfg.keep != 1.0 or b == 0 or m < 3:
        out = [refine_pose(s, tgt[i], r0[i], t0[i], cfg) for i, s in enumerate(sources)]
        if not out:
            return r0.copy(), t0.copy(), np.zeros(0, bool)
        return (np.stack([o[0] for o in out]), np.stack([o[1] for o in out]),
                np.array([o[2] for o in out]))
    n_valid = np.array([len(s) for s in sources], np.int64)
    n = max(int(n_valid.max()), 1)
    src = np.zeros((b, n, 3))  # rows past an object's count are never read
    for i, s in enumerate(sources):
        src[i, :len(s)] = s
    # non-finite points (where cKDTree raises) would stall the grid: those objects are refused
    finite = np.isfinite(src).all(axis=(1, 2)) & np.isfinite(tgt).all(axis=(1, 2))
    n_valid = np.where(finite, n_valid, 0)
    # tilt_deg per object (math.acos), so the gate decides as refine_pose's does
    up = np.array([tilt_deg(r) < cfg.tilt_gate_deg for r in r0])
    r, t = r0.copy(), t0.copy()
    _nn_native.icp(src, n_valid, tgt, b, n, m, r, t, up.astype(np.int64),
                   max(0, int(cfg.iterations)), float(cfg.tol), max(1, int(workers)))
    return _finish(r, t, r0, t0, up, n_valid >= 3, cfg)
